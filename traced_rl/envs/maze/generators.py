"""Batched level generators and the ACCEL maze editor.

Every class draws from its own ``torch.Generator`` (pass ``seed=`` or a generator),
works on a whole batch at once and returns valid :class:`MazeLevel` batches:

* :class:`EmptyRoomGenerator`: ACCEL/TRACED new levels: an empty room with a uniformly
  random goal, agent cell and direction (spec §4.1; the reference's "adversary" places
  the goal, then the agent, on an empty 15x15 room).
* :class:`ClutterGenerator`: DR / PLR⊥ new levels: a uniform number of walls in
  ``[0, max_walls)``, then goal and agent (spec §4.1): distinct walls and free cells
  (``draw="distinct"``), or the official code's random adversary, whose placements may
  collide (``draw="adversary"``).
* :class:`MazeEditor`: ACCEL mutation: up to ``num_edits`` interior cells, each turned
  into wall / empty / goal (spec §3.2).

Random cell choice is "argmax of uniform noise over the allowed cells", which is a
uniform draw per level and vectorizes over the batch.
"""

from __future__ import annotations

import torch

from traced_rl.envs._rng import make_rng
from traced_rl.envs.maze.level import MazeLevel

__all__ = ["EmptyRoomGenerator", "ClutterGenerator", "CLUTTER_DRAWS", "MazeEditor", "make_generator"]


def pick_cells(allowed: torch.Tensor, rng: torch.Generator) -> torch.Tensor:
    """One uniformly random allowed cell per level.

    Args:
        allowed: ``bool[B, C]`` over flattened cells; every row needs one True.

    Returns:
        ``int64[B]`` flat cell indices.
    """
    noise = torch.rand(allowed.shape, generator=rng, device=allowed.device)
    return torch.where(allowed, noise, -1.0).argmax(-1)


def _interior_mask(h: int, w: int, device) -> torch.Tensor:
    m = torch.zeros(h, w, dtype=torch.bool, device=device)
    m[1:-1, 1:-1] = True
    return m.flatten()


def to_xy(flat: torch.Tensor, w: int) -> torch.Tensor:
    """Flat cell indices ``int64[*B]`` of a width-``w`` grid -> ``(x, y)`` pairs ``int64[*B, 2]``."""
    return torch.stack([flat % w, flat // w], -1)


class _Sampler:
    """Shared seeding, shape and rejection logic of the generators."""

    def __init__(self, size: int | tuple[int, int], seed, generator, device, reject_unsolvable, max_tries):
        self.height, self.width = (size, size) if isinstance(size, int) else tuple(size)
        if self.height < 3 or self.width < 3 or (self.height - 2) * (self.width - 2) < 2:
            raise ValueError(f"size {self.height}x{self.width} leaves fewer than 2 interior cells")
        self.device = torch.device(device)
        self.rng = make_rng(seed, generator, self.device)
        self.reject_unsolvable = reject_unsolvable
        if max_tries < 1:
            raise ValueError(f"max_tries must be >= 1, got {max_tries}")
        self.max_tries = max_tries

    def _draw(self, n: int) -> MazeLevel:
        raise NotImplementedError

    def sample(self, n: int) -> MazeLevel:
        """``n`` new levels, ``MazeLevel[n]``."""
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        levels = self._draw(n)
        if not self.reject_unsolvable:
            return levels
        for _ in range(self.max_tries - 1):
            bad = ~levels.is_solvable()
            if not bad.any():
                return levels
            idx = bad.nonzero().squeeze(-1)
            levels[idx] = self._draw(idx.numel())
        if (~levels.is_solvable()).any():
            raise RuntimeError(f"no solvable level after {self.max_tries} draws")
        return levels

    def _place_goal_agent(self, walls: torch.Tensor, n: int) -> MazeLevel:
        """Goal then agent on distinct free interior cells; uniform direction."""
        h, w = self.height, self.width
        free = ~walls.flatten(1) & _interior_mask(h, w, self.device)
        goal = pick_cells(free, self.rng)
        free[torch.arange(n, device=self.device), goal] = False
        agent = pick_cells(free, self.rng)
        return MazeLevel(
            walls=walls,
            agent_pos=to_xy(agent, w),
            agent_dir=torch.randint(0, 4, (n,), generator=self.rng, device=self.device),
            goal_pos=to_xy(goal, w),
            batch_size=[n],
        )


class EmptyRoomGenerator(_Sampler):
    """Empty rooms with uniformly random goal, agent cell and direction.

    Args:
        size: grid side (border included), or ``(height, width)``. Default 15.
        seed / generator: randomness source (a given generator is used as is).
        device: where the levels are made.
    """

    def __init__(self, size: int | tuple[int, int] = 15, *, seed: int | None = None,
                 generator: torch.Generator | None = None, device="cpu"):
        super().__init__(size, seed, generator, device, reject_unsolvable=False, max_tries=1)

    def _draw(self, n: int) -> MazeLevel:
        walls = MazeLevel.empty(self.height, self.width, batch_size=[n], device=self.device).walls
        return self._place_goal_agent(walls, n)


CLUTTER_DRAWS = ("distinct", "adversary")


class ClutterGenerator(_Sampler):
    """Rooms with a uniformly random number of random interior walls, then goal and agent.

    ``draw="distinct"``: ``k ~ U{0, .., max_walls - 1}`` distinct walls (``num_blocks() == k``),
    then goal and agent on distinct free cells.

    ``draw="adversary"``: the official code's DR / PLR⊥ levels
    (``GoalLastVariableBlocksAdversarialEnv`` played by a uniformly random adversary, spec §4.1):
    ``max_walls + 1`` interior cells ``c_0, c_1, ..`` are drawn uniformly and independently; the
    first also sets the wall budget ``k = floor(c_0 * max_walls / C)`` (``C`` interior cells);
    ``c_0 .. c_{k-1}`` become walls (a repeated cell is one wall), the goal goes on ``c_k`` and
    the agent on ``c_{k+1}``, each clearing a wall there; an agent drawn onto the goal goes to a
    uniformly random free cell. So a level has at most ``k`` walls: 25.9 on average for the
    paper's 15x15 maze and ``max_walls=60``, against 29.5 with ``"distinct"``.

    Args:
        max_walls: exclusive upper bound on the wall count (60 in the paper).
        draw: ``"distinct"`` or ``"adversary"`` (above).
        reject_unsolvable: redraw levels whose goal is unreachable (up to ``max_tries``).
    """

    def __init__(self, size: int | tuple[int, int] = 15, max_walls: int = 60, *, draw: str = "distinct",
                 reject_unsolvable: bool = False, max_tries: int = 100, seed: int | None = None,
                 generator: torch.Generator | None = None, device="cpu"):
        super().__init__(size, seed, generator, device, reject_unsolvable, max_tries)
        interior = (self.height - 2) * (self.width - 2)
        if not 1 <= max_walls <= interior - 1:
            raise ValueError(f"max_walls must be in [1, {interior - 1}] for this size, got {max_walls}")
        if draw not in CLUTTER_DRAWS:
            raise ValueError(f"draw must be one of {CLUTTER_DRAWS}, got {draw!r}")
        self.max_walls, self.draw = max_walls, draw

    def _draw(self, n: int) -> MazeLevel:
        return self._draw_distinct(n) if self.draw == "distinct" else self._draw_adversary(n)

    def _draw_distinct(self, n: int) -> MazeLevel:
        h, w = self.height, self.width
        interior = _interior_mask(h, w, self.device)
        k = torch.randint(0, self.max_walls, (n, 1), generator=self.rng, device=self.device)
        # rank of each interior cell in a random order; the k lowest become walls
        noise = torch.rand(n, h * w, generator=self.rng, device=self.device)
        noise = torch.where(interior, noise, 2.0)
        rank = noise.argsort(-1).argsort(-1)
        walls = (rank < k) & interior
        walls = walls.view(n, h, w) | ~interior.view(1, h, w)
        return self._place_goal_agent(walls, n)

    def _draw_adversary(self, n: int) -> MazeLevel:
        cells = (self.height - 2) * (self.width - 2)
        actions = torch.randint(0, cells, (n, self.max_walls + 1), generator=self.rng, device=self.device)
        direction = torch.randint(0, 4, (n,), generator=self.rng, device=self.device)
        return self.from_actions(actions, direction)

    def from_actions(self, actions: torch.Tensor, direction: torch.Tensor) -> MazeLevel:
        """The levels the official adversary builds from its placements (``draw="adversary"``).

        Args:
            actions: ``int64[n, max_walls + 1]`` interior cells, numbered row by row from 0
                (the adversary's actions; those after the agent's are not used).
            direction: ``int64[n]`` start directions.

        Returns:
            ``MazeLevel[n]``; only an agent drawn onto the goal uses this generator's randomness.
        """
        n, h, w = actions.shape[0], self.height, self.width
        if actions.shape != (n, self.max_walls + 1):
            raise ValueError(f"actions must be [n, {self.max_walls + 1}], got {tuple(actions.shape)}")
        cells = (h - 2) * (w - 2)
        if n and (int(actions.min()) < 0 or int(actions.max()) >= cells):
            raise ValueError(f"actions must be interior cells in [0, {cells})")
        dev, ar = actions.device, torch.arange(n, device=actions.device)
        interior = _interior_mask(h, w, dev)
        flat = (actions // (w - 2) + 1) * w + actions % (w - 2) + 1  # interior numbering -> grid cells
        budget = actions[:, 0] * self.max_walls // cells  # integer form of int(loc / C * n_clutter)
        placed = torch.arange(self.max_walls + 1, device=dev) < budget.unsqueeze(1)
        walls = torch.zeros(n, h * w, dtype=torch.bool, device=dev)
        walls[ar.unsqueeze(1).expand_as(flat)[placed], flat[placed]] = True
        goal, agent = flat[ar, budget], flat[ar, budget + 1]
        walls[ar, goal] = False
        walls[ar, agent] = False
        on_goal = agent == goal
        if bool(on_goal.any()):  # DCD places the agent on a random empty cell instead
            free = ~walls & interior
            free[ar, goal] = False
            agent = torch.where(on_goal, pick_cells(free, self.rng), agent)
        walls = walls.view(n, h, w) | ~interior.view(1, h, w)
        return MazeLevel(walls=walls, agent_pos=to_xy(agent, w), agent_dir=direction.to(dev),
                         goal_pos=to_xy(goal, w), batch_size=[n])


class MazeEditor:
    """ACCEL's maze mutation (spec §3.2), batched.

    For each level: draw ``num_edits`` interior cells with replacement and keep the
    distinct ones (so at most ``num_edits`` edits); each cell is cleared (a wall, the
    goal or the agent start there is removed) and then gets one op uniformly from
    {wall, empty, goal}; "goal" moves the goal there. Afterwards a missing goal, then a
    missing agent, is put on a uniformly random free interior cell. If no free cell is
    left (an almost fully walled level), a random interior wall cell is cleared for it,
    so the child is always a valid level. The start direction is kept.

    Args:
        num_edits: draws per level (5 in the paper).
        reject_unsolvable: re-edit a child whose goal is unreachable, up to ``max_tries``
            times; a child still unsolvable then is returned as the unchanged parent.
    """

    WALL, EMPTY, GOAL = 0, 1, 2

    def __init__(self, num_edits: int = 5, *, reject_unsolvable: bool = False, max_tries: int = 100,
                 seed: int | None = None, generator: torch.Generator | None = None, device="cpu"):
        if num_edits < 1:
            raise ValueError(f"num_edits must be >= 1, got {num_edits}")
        if max_tries < 1:
            raise ValueError(f"max_tries must be >= 1, got {max_tries}")
        self.num_edits = num_edits
        self.reject_unsolvable = reject_unsolvable
        self.max_tries = max_tries
        self.rng = make_rng(seed, generator, torch.device(device))

    def mutate(self, levels: MazeLevel) -> MazeLevel:
        """Edited copies of ``levels`` (``MazeLevel[n]`` in, ``MazeLevel[n]`` out)."""
        if levels.batch_dims != 1:
            raise ValueError(f"mutate takes a 1-D batch of levels, got batch shape {tuple(levels.batch_size)}")
        levels.validate()
        child = self._edit(levels)
        if not self.reject_unsolvable:
            return child
        for _ in range(self.max_tries - 1):
            bad = ~child.is_solvable()
            if not bad.any():
                return child
            idx = bad.nonzero().squeeze(-1)
            child[idx] = self._edit(levels[idx])
        bad = ~child.is_solvable()
        if bad.any():
            idx = bad.nonzero().squeeze(-1)
            child[idx] = levels[idx].clone()
        return child

    def _edit(self, levels: MazeLevel) -> MazeLevel:
        n = levels.shape[0]
        h, w = levels.grid_shape
        dev = levels.walls.device
        ar = torch.arange(n, device=dev)
        interior = _interior_mask(h, w, dev)
        walls = levels.walls.flatten(1).clone()
        goal = levels.goal_pos[:, 1] * w + levels.goal_pos[:, 0]
        agent = levels.agent_pos[:, 1] * w + levels.agent_pos[:, 0]
        has_goal = torch.ones(n, dtype=torch.bool, device=dev)
        has_agent = torch.ones(n, dtype=torch.bool, device=dev)

        iy = torch.randint(1, h - 1, (n, self.num_edits), generator=self.rng, device=dev)
        ix = torch.randint(1, w - 1, (n, self.num_edits), generator=self.rng, device=dev)
        cells = iy * w + ix
        ops = torch.randint(0, 3, (n, self.num_edits), generator=self.rng, device=dev)
        for k in range(self.num_edits):
            c = cells[:, k]
            # a repeated location is one edit, as in the reference (locations are de-duplicated)
            active = ~(cells[:, :k] == c.unsqueeze(1)).any(1)
            op = ops[:, k]
            walls[ar, c] = torch.where(active, op == self.WALL, walls[ar, c])
            has_goal &= ~(active & (goal == c))
            has_agent &= ~(active & (agent == c))
            move_goal = active & (op == self.GOAL)
            goal = torch.where(move_goal, c, goal)
            has_goal |= move_goal

        for which in ("goal", "agent"):
            missing = ~has_goal if which == "goal" else ~has_agent
            if not bool(missing.any()):
                continue
            other = agent if which == "goal" else goal
            other_present = has_agent if which == "goal" else has_goal
            allowed = interior.expand(n, -1).clone()
            allowed[ar, other] &= ~other_present
            # prefer free cells (noise + 1); walls only when no free cell is left
            noise = torch.rand(n, h * w, generator=self.rng, device=dev) + (~walls).float()
            pick = torch.where(allowed, noise, -1.0).argmax(-1)
            walls[ar, pick] &= ~missing
            if which == "goal":
                goal = torch.where(missing, pick, goal)
                has_goal |= missing
            else:
                agent = torch.where(missing, pick, agent)
                has_agent |= missing

        return MazeLevel(
            walls=walls.view(n, h, w),
            agent_pos=to_xy(agent, w),
            agent_dir=levels.agent_dir.clone(),
            goal_pos=to_xy(goal, w),
            batch_size=[n],
        )


def make_generator(name: str, size: int | tuple[int, int] = 15, **kwargs) -> EmptyRoomGenerator | ClutterGenerator:
    """Generator by config name: ``"empty"`` or ``"clutter"``."""
    table = {"empty": EmptyRoomGenerator, "clutter": ClutterGenerator}
    if name not in table:
        raise ValueError(f"unknown level generator {name!r}; choose from {sorted(table)}")
    return table[name](size, **kwargs)
