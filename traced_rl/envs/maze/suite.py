"""Held-out maze evaluation suites (spec §5): the paper's MiniGrid mazes and large perfect mazes.

Two suites, loaded with :func:`load_suite`:

* ``"minigrid"``: the paper's 12 held-out mazes, in this order: SixteenRooms,
  SixteenRooms2, SimpleCrossing, FourRooms, SmallCorridor, LargeCorridor, Labyrinth,
  Labyrinth2, Maze, Maze2, Maze3, PerfectMazeMedium;
* ``"perfect_maze"``: PerfectMazeLarge (51x51) and PerfectMazeXL (101x101).

Each entry is a :class:`HeldOutMaze`: the grid size, episode limit and visibility rule
of the reference env, plus ``levels(n, seed)`` (the start states of ``n`` episodes as
``MazeLevel[n]``) and ``make_env(num_envs)`` (a :class:`MazeEnv` configured like the
reference env). Evaluating is ``env.reset(levels=entry.levels(num_envs))`` then rollouts.

Kinds of entries:

* fixed bitmaps (16Rooms, 16Rooms2, Labyrinth, Labyrinth2, Maze, Maze2, Maze3): one
  layout from ``data/*.txt``, repeated; agent faces east; ``max_steps = 2 * size**2``;
* corridors (Small/LargeCorridor): a fixed layout whose goal is drawn among the file's
  ``g`` cells (:func:`corridor`);
* procedural (SimpleCrossing, FourRooms, PerfectMaze*): a new layout per episode
  (:func:`simple_crossing`, :func:`four_rooms`, :func:`perfect_maze`).

Seeding: ``levels(n, seed)`` draws from ``torch.Generator().manual_seed(seed)``, so the
same ``(n, seed)`` gives identical levels (default seed 0). The reference seeds its
FourRooms envs with gym-minigrid's 1337 and its perfect mazes with MultiGrid's 52 in
every eval worker, so all its workers replay one fixed level sequence; ours is fixed per
seed too, but it is not the reference's sequence (different RNG), and different seeds
give independent level sets for error bars.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from traced_rl.envs.maze.env import MazeEnv
from traced_rl.envs.maze.generators import pick_cells as _pick_cells
from traced_rl.envs.maze.generators import to_xy as _xy
from traced_rl.envs.maze.level import MazeLevel, parse_layout

__all__ = [
    "HeldOutMaze",
    "SUITES",
    "load_suite",
    "get_maze",
    "simple_crossing",
    "four_rooms",
    "perfect_maze",
    "corridor",
    "CORRIDORS",
]

_DATA = Path(__file__).with_name("data")

SUITES: tuple[str, ...] = ("minigrid", "perfect_maze")

#: paper name -> layout file of the two corridor families
CORRIDORS: dict[str, str] = {"SmallCorridor": "SmallCorridor.txt", "LargeCorridor": "LargeCorridor.txt"}

# paper name -> layout file of the fixed bitmaps (16Rooms2 is the reference's "FewerDoors")
_FIXED_FILES: dict[str, str] = {
    "SixteenRooms": "SixteenRooms.txt",
    "SixteenRooms2": "SixteenRoomsFewerDoors.txt",
    "Labyrinth": "Labyrinth.txt",
    "Labyrinth2": "Labyrinth2.txt",
    "Maze": "Maze.txt",
    "Maze2": "Maze2.txt",
    "Maze3": "Maze3.txt",
}


# ---------------------------------------------------------------------------- helpers
@functools.cache
def _layout_text(file: str) -> str:
    return (_DATA / file).read_text()


@functools.cache
def _fixed_level(file: str) -> MazeLevel:
    # cached; callers get clones (see _repeat), so the cache cannot be mutated through them
    return MazeLevel.from_text(_layout_text(file), agent_dir=0)


def _repeat(level: MazeLevel, n: int) -> MazeLevel:
    """``n`` independent copies of one unbatched level, ``MazeLevel[n]``."""
    return level.expand(n).clone()


def _check_n(n: int) -> None:
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")


def _const_pos(x: int, y: int, n: int) -> torch.Tensor:
    return torch.tensor([x, y], dtype=torch.int64).expand(n, 2).clone()


# ---------------------------------------------------------------------------- generators
def simple_crossing(n: int, generator: torch.Generator) -> MazeLevel:
    """``MiniGrid-SimpleCrossingS9N1-v0`` layouts, ``MazeLevel[n]`` on a 9x9 grid.

    One wall "river" chosen uniformly among the vertical lines ``x in {2, 4, 6}`` and the
    horizontal lines ``y in {2, 4, 6}``, spanning the 7 interior cells, with one cell opened
    uniformly (``y in [1, 7]`` on a vertical river, ``x in [1, 7]`` on a horizontal one).
    Agent at ``(1, 1)`` facing east, goal at ``(7, 7)``. Always solvable.
    """
    _check_n(n)
    size = 9
    river = torch.randint(0, 6, (n, 1, 1), generator=generator)  # 0-2 vertical, 3-5 horizontal
    line = 2 + 2 * (river % 3)
    vertical = river < 3
    gap = torch.randint(1, size - 1, (n, 1, 1), generator=generator)
    ys = torch.arange(size).view(1, size, 1)
    xs = torch.arange(size).view(1, 1, size)
    on_river = torch.where(vertical, xs == line, ys == line)
    in_gap = torch.where(vertical, ys == gap, xs == gap)
    walls = MazeLevel.empty(size, batch_size=[n]).walls | (on_river & ~in_gap)
    return MazeLevel(
        walls=walls,
        agent_pos=_const_pos(1, 1, n),
        agent_dir=torch.zeros(n, dtype=torch.int64),
        goal_pos=_const_pos(size - 2, size - 2, n),
        batch_size=[n],
    )


def four_rooms(n: int, generator: torch.Generator) -> MazeLevel:
    """``MiniGrid-FourRooms-v0`` layouts, ``MazeLevel[n]`` on a 19x19 grid.

    Inner walls at ``x = 9`` and ``y = 9`` (their crossing ``(9, 9)`` stays wall) with one
    doorway per wall segment, uniform along it: ``(9, y)`` with ``y in [1, 8]`` and
    ``y in [10, 17]``, ``(x, 9)`` with ``x in [1, 8]`` and ``x in [10, 17]``. Agent on a
    uniform empty cell with a uniform direction; goal on a uniform empty cell other than
    the agent's (MiniGrid places the agent first). Always solvable.
    """
    _check_n(n)
    size, mid = 19, 9
    walls = MazeLevel.empty(size, batch_size=[n]).walls
    walls[:, mid, :] = True
    walls[:, :, mid] = True
    ar = torch.arange(n)
    lo = torch.randint(1, mid, (n, 2), generator=generator)  # upper / left doors
    hi = torch.randint(mid + 1, size - 1, (n, 2), generator=generator)  # lower / right doors
    walls[ar, lo[:, 0], mid] = False
    walls[ar, hi[:, 0], mid] = False
    walls[ar, mid, lo[:, 1]] = False
    walls[ar, mid, hi[:, 1]] = False
    free = ~walls.flatten(1)
    agent = _pick_cells(free, generator)
    free[ar, agent] = False
    goal = _pick_cells(free, generator)
    return MazeLevel(
        walls=walls,
        agent_pos=_xy(agent, size),
        agent_dir=torch.randint(0, 4, (n,), generator=generator),
        goal_pos=_xy(goal, size),
        batch_size=[n],
    )


@functools.cache
def _maze_edges(m: int) -> tuple[list[int], list[int], torch.Tensor]:
    """Edges of the ``m x m`` cell lattice: endpoint cell ids and the wall cell between them.

    Cell ``(cx, cy)`` (id ``cy * m + cx``) sits at grid ``(2cx + 1, 2cy + 1)``; the wall
    between two neighbours is their midpoint. Returns ``(a, b, wall_flat)`` with
    ``wall_flat`` an ``int64[E]`` flat index into the ``(2m + 1)^2`` grid, ``E = 2m(m - 1)``.
    """
    side = 2 * m + 1
    a, b, wall = [], [], []
    for cy in range(m):
        for cx in range(m):
            if cx + 1 < m:  # east neighbour
                a.append(cy * m + cx)
                b.append(cy * m + cx + 1)
                wall.append((2 * cy + 1) * side + 2 * cx + 2)
            if cy + 1 < m:  # south neighbour
                a.append(cy * m + cx)
                b.append((cy + 1) * m + cx)
                wall.append((2 * cy + 2) * side + 2 * cx + 1)
    return a, b, torch.tensor(wall, dtype=torch.int64)


def _kruskal(order: list[int], a: list[int], b: list[int], num_cells: int) -> list[int]:
    """Edges (indices) of the spanning tree that Kruskal keeps, visiting edges in ``order``."""
    parent = list(range(num_cells))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]  # path halving
            x = parent[x]
        return x

    kept = []
    for e in order:
        ra, rb = find(a[e]), find(b[e])
        if ra != rb:
            parent[ra] = rb
            kept.append(e)
            if len(kept) == num_cells - 1:  # tree complete: the rest would all be rejected
                break
    return kept


def perfect_maze(size: int, n: int, generator: torch.Generator) -> MazeLevel:
    """Random spanning-tree ("perfect") mazes, ``MazeLevel[n]`` on ``size x size`` grids.

    Cells at odd ``(x, y)`` are open, every other interior cell starts as wall; the
    lattice edges between neighbouring cells are visited in a uniformly random order and
    Kruskal (union-find) opens the wall between two cells whenever they are not yet
    connected, so every pair of cells is joined by exactly one path. Agent and goal are
    two distinct corners drawn uniformly from the four interior corners; agent faces east.
    The edge order is drawn for the whole batch from ``generator``; the union-find runs
    per maze in Python (``2m(m-1)`` edges for ``m = (size - 1) / 2``, a few ms at 101).

    Args:
        size: odd grid side including the border, >= 5 (21 / 51 / 101 in the suites).
    """
    _check_n(n)
    if size < 5 or size % 2 == 0:
        raise ValueError(f"perfect maze size must be odd and >= 5, got {size}")
    m = (size - 1) // 2
    a, b, wall_flat = _maze_edges(m)
    # a uniform random permutation of the edges per maze (ties have probability ~0)
    order = torch.rand(n, len(a), generator=generator).argsort(-1)
    walls = torch.ones(n, size, size, dtype=torch.bool)
    walls[:, 1::2, 1::2] = False
    flat = walls.view(n, size * size)
    for i in range(n):
        kept = _kruskal(order[i].tolist(), a, b, m * m)
        flat[i, wall_flat[kept]] = False
    corners = torch.tensor([[1, 1], [size - 2, 1], [1, size - 2], [size - 2, size - 2]], dtype=torch.int64)
    pick = torch.rand(n, 4, generator=generator).argsort(-1)  # first two = a uniform ordered pair
    return MazeLevel(
        walls=walls,
        agent_pos=corners[pick[:, 0]],
        agent_dir=torch.zeros(n, dtype=torch.int64),
        goal_pos=corners[pick[:, 1]],
        batch_size=[n],
    )


@functools.cache
def _corridor_family(name: str) -> tuple[MazeLevel, torch.Tensor]:
    """The corridor layout with a placeholder goal, and its candidate goals ``int64[K, 2]``."""
    if name not in CORRIDORS:
        raise ValueError(f"unknown corridor {name!r}; choose from {sorted(CORRIDORS)}")
    walls, agents, goals, candidates = parse_layout(_layout_text(CORRIDORS[name]))
    if len(agents) != 1 or goals or not candidates:
        raise ValueError(f"{CORRIDORS[name]}: expected one 'A', no 'G' and some 'g' cells")
    # The reference draws the goal column and row independently and uniformly; that is
    # uniform over the candidates exactly when they form a full cols x rows grid, which
    # both files do (5 x 2 = 10 and 8 x 2 = 16 cells). Check it rather than assume it.
    cols = sorted({x for x, _ in candidates})
    rows = sorted({y for _, y in candidates})
    if sorted(candidates) != sorted((x, y) for x in cols for y in rows):
        raise ValueError(f"{CORRIDORS[name]}: candidate goals do not form a full column x row grid")
    base = MazeLevel(
        walls=walls,
        agent_pos=torch.tensor(agents[0], dtype=torch.int64),
        agent_dir=torch.tensor(0, dtype=torch.int64),
        goal_pos=torch.tensor(candidates[0], dtype=torch.int64),
        batch_size=[],
    ).validate()
    return base, torch.tensor(candidates, dtype=torch.int64)


def corridor(name: str, n: int, generator: torch.Generator) -> MazeLevel:
    """SmallCorridor / LargeCorridor episodes, ``MazeLevel[n]`` (15x15 / 21x21).

    The layout is fixed; each episode's goal is drawn uniformly among the file's ``g``
    cells, the agent starts at ``A`` facing east. The reference draws one goal when an env
    object is built and keeps it for the whole run, so each eval worker measures a single
    goal; drawing per episode estimates the same expectation (the solve rate averaged over
    uniformly drawn goals) with lower variance.

    Args:
        name: ``"SmallCorridor"`` or ``"LargeCorridor"``.
    """
    _check_n(n)
    base, candidates = _corridor_family(name)
    levels = _repeat(base, n)
    levels.goal_pos = candidates[torch.randint(0, candidates.shape[0], (n,), generator=generator)]
    return levels


# ---------------------------------------------------------------------------- suite entries
Sampler = Callable[[int, torch.Generator], MazeLevel]


def _fixed_sampler(file: str) -> Sampler:
    def sample(n: int, generator: torch.Generator) -> MazeLevel:
        _check_n(n)
        return _repeat(_fixed_level(file), n)

    return sample


# name -> how its levels are drawn; kept out of the dataclass so its fields are plain data
_SAMPLERS: dict[str, Sampler] = {
    **{name: _fixed_sampler(file) for name, file in _FIXED_FILES.items()},
    "SimpleCrossing": simple_crossing,
    "FourRooms": four_rooms,
    "SmallCorridor": functools.partial(corridor, "SmallCorridor"),
    "LargeCorridor": functools.partial(corridor, "LargeCorridor"),
    "PerfectMazeMedium": functools.partial(perfect_maze, 21),
    "PerfectMazeLarge": functools.partial(perfect_maze, 51),
    "PerfectMazeXL": functools.partial(perfect_maze, 101),
}


@dataclass(frozen=True)
class HeldOutMaze:
    """One held-out evaluation maze (a fixed level or a level distribution).

    Attributes:
        name: paper name, e.g. ``"SixteenRooms2"``, ``"PerfectMazeXL"``.
        size: grid side including the border.
        max_steps: episode step limit of the reference env.
        occlusion: walls block sight (MiniGrid's ``see_through_walls=False``); True for the
            two MiniGrid envs, SimpleCrossing and FourRooms.
        env_id: the reference env id, e.g. ``"MultiGrid-SixteenRooms-v0"``.
    """

    name: str
    size: int
    max_steps: int
    occlusion: bool
    env_id: str

    @property
    def procedural(self) -> bool:
        """Whether levels differ between episodes (everything but the fixed bitmaps)."""
        return self.name not in _FIXED_FILES

    def levels(self, n: int, seed: int = 0) -> MazeLevel:
        """Start states of ``n`` episodes, ``MazeLevel[n]`` on ``size x size`` grids.

        Deterministic given ``seed``; a fixed layout is repeated ``n`` times (seed unused).
        """
        if self.name not in _SAMPLERS:
            raise ValueError(f"no level sampler for {self.name!r}; known: {sorted(_SAMPLERS)}")
        generator = torch.Generator().manual_seed(int(seed))
        return _SAMPLERS[self.name](n, generator)

    def make_env(self, num_envs: int, *, device: torch.device | str = "cpu", seed: int | None = None,
                 **kwargs) -> MazeEnv:
        """A :class:`MazeEnv` set up like the reference env: view 5, this maze's size,
        ``max_steps`` and visibility, start direction taken from the level.

        ``kwargs`` go to :class:`MazeEnv` and override these defaults (e.g. ``view_size``).
        Load levels with ``env.reset(levels=self.levels(num_envs))``.
        """
        options = dict(max_steps=self.max_steps, occlusion=self.occlusion, view_size=5,
                       randomize_start_dir=False)
        options.update(kwargs)
        return MazeEnv(num_envs, self.size, device=device, seed=seed, **options)


def _bitmap(name: str, env_name: str, size: int = 15) -> HeldOutMaze:
    return HeldOutMaze(name, size, 2 * size * size, False, f"MultiGrid-{env_name}-v0")


_ALL: dict[str, HeldOutMaze] = {
    m.name: m
    for m in (
        _bitmap("SixteenRooms", "SixteenRooms"),
        _bitmap("SixteenRooms2", "SixteenRoomsFewerDoors"),
        HeldOutMaze("SimpleCrossing", 9, 4 * 9 * 9, True, "MiniGrid-SimpleCrossingS9N1-v0"),
        HeldOutMaze("FourRooms", 19, 100, True, "MiniGrid-FourRooms-v0"),
        _bitmap("SmallCorridor", "SmallCorridor"),
        _bitmap("LargeCorridor", "LargeCorridor", 21),
        _bitmap("Labyrinth", "Labyrinth"),
        _bitmap("Labyrinth2", "Labyrinth2"),
        _bitmap("Maze", "Maze"),
        _bitmap("Maze2", "Maze2"),
        _bitmap("Maze3", "Maze3"),
        _bitmap("PerfectMazeMedium", "PerfectMazeMedium", 21),
        _bitmap("PerfectMazeLarge", "PerfectMazeLarge", 51),
        _bitmap("PerfectMazeXL", "PerfectMazeXL", 101),
    )
}

_SUITE_MEMBERS: dict[str, tuple[str, ...]] = {
    "minigrid": tuple(_ALL)[:12],
    "perfect_maze": ("PerfectMazeLarge", "PerfectMazeXL"),
}


def load_suite(name: str) -> dict[str, HeldOutMaze]:
    """The named suite as an ordered ``{maze name: HeldOutMaze}`` (a fresh dict).

    ``"minigrid"``: the paper's 12 held-out mazes; ``"perfect_maze"``: PerfectMazeLarge
    and PerfectMazeXL. Raises ``ValueError`` for other names.
    """
    if name not in _SUITE_MEMBERS:
        raise ValueError(f"unknown maze suite {name!r}; valid suites: {', '.join(SUITES)}")
    return {m: _ALL[m] for m in _SUITE_MEMBERS[name]}


def get_maze(name: str) -> HeldOutMaze:
    """Any held-out maze by paper name (the 14 of both suites)."""
    if name not in _ALL:
        raise ValueError(f"unknown held-out maze {name!r}; choose from {', '.join(_ALL)}")
    return _ALL[name]
