"""`MazeLevel`: one typed, batchable record per maze layout.

A level is everything that fixes an episode's start state: the wall grid (border
included), the agent's start cell and direction, and the goal cell.  It is a
tensordict ``@tensorclass``, so a batch of levels stacks, indexes, moves between
devices, pickles with ``torch.save`` and lives in TorchRL storages
(``LazyTensorStorage``) like any tensordict.

Conventions (the same as MiniGrid's):

* ``walls[..., y, x]``: rows are ``y`` (top to bottom), columns are ``x``.
* positions are ``(x, y)`` pairs, int64.
* directions: 0 = east (+x), 1 = south (+y), 2 = west (-x), 3 = north (-y).

Metrics (:meth:`MazeLevel.num_blocks`, :meth:`MazeLevel.shortest_path_length`,
:meth:`MazeLevel.is_solvable`) are computed for the whole batch at once; the
breadth-first search expands all levels' frontiers together with tensor ops.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import tensorclass

__all__ = ["MazeLevel", "parse_layout", "unsolvable_length", "view_offsets", "DIR_TO_VEC"]

# (dx, dy) for directions 0..3, MiniGrid's DIR_TO_VEC.
DIR_TO_VEC = torch.tensor([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=torch.int64)

_WALL, _EMPTY, _AGENT, _GOAL, _CANDIDATE = "#", ".", "A", "G", "g"


def unsolvable_length(height: int, width: int) -> int:
    """Sentinel that :meth:`MazeLevel.shortest_path_length` returns for unsolvable levels.

    It is the number of interior cells plus one (170 on a 15x15 grid), the value the
    reference code logs, so buffer averages of path length match its curves.
    """
    return (height - 2) * (width - 2) + 1


def parse_layout(text: str) -> tuple[torch.Tensor, list[tuple[int, int]], list[tuple[int, int]], list[tuple[int, int]]]:
    """Parse the text layout format into walls and marked cells.

    Lines starting with ``;`` are comments; blank lines are ignored. Characters:
    ``#`` wall, ``.`` empty, ``A`` agent start, ``G`` goal, ``g`` candidate goal cell.

    Returns:
        ``(walls, agents, goals, candidates)``: ``walls`` is ``bool[H, W]``; the others are
        lists of ``(x, y)`` cells carrying that mark (in row-major order).
    """
    rows = [line.rstrip("\r\n") for line in text.splitlines()]
    rows = [r.rstrip() for r in rows if r.strip() and not r.lstrip().startswith(";")]
    if not rows:
        raise ValueError("layout text has no grid rows")
    width = len(rows[0])
    bad = [i for i, r in enumerate(rows) if len(r) != width]
    if bad:
        raise ValueError(f"layout rows must all have width {width}; rows {bad} differ")
    allowed = {_WALL, _EMPTY, _AGENT, _GOAL, _CANDIDATE}
    walls = torch.zeros(len(rows), width, dtype=torch.bool)
    agents, goals, candidates = [], [], []
    for y, row in enumerate(rows):
        for x, ch in enumerate(row):
            if ch not in allowed:
                raise ValueError(f"layout has unknown character {ch!r} at (x={x}, y={y})")
            if ch == _WALL:
                walls[y, x] = True
            elif ch == _AGENT:
                agents.append((x, y))
            elif ch == _GOAL:
                goals.append((x, y))
            elif ch == _CANDIDATE:
                candidates.append((x, y))
    return walls, agents, goals, candidates


def view_offsets(view_size: int) -> torch.Tensor:
    """World offsets ``(dx, dy)`` of egocentric view cell ``[i, j]`` per direction, ``int64[4, V, V, 2]``.

    View cell ``(i, j)`` lies ``V - 1 - j`` cells ahead of the agent and ``i - V // 2``
    cells to its right (MiniGrid's slice + rotate, written as one formula).
    """
    v = view_size
    i = torch.arange(v).view(v, 1, 1)
    j = torch.arange(v).view(1, v, 1)
    out = []
    for d in range(4):
        fwd, right = DIR_TO_VEC[d], DIR_TO_VEC[(d + 1) % 4]
        out.append(fwd * (v - 1 - j) + right * (i - v // 2))
    return torch.stack(out)


@tensorclass
class MazeLevel:
    """A (batch of) maze level(s).

    Fields (``*B`` is the batch shape):
        walls: ``bool[*B, H, W]``, the full grid including the border, ``walls[..., y, x]``.
        agent_pos: ``int64[*B, 2]``, agent start ``(x, y)``.
        agent_dir: ``int64[*B]``, agent start direction (0 east, 1 south, 2 west, 3 north).
        goal_pos: ``int64[*B, 2]``, goal ``(x, y)``.

    Build one with :meth:`from_text`, :meth:`empty` or the generators in
    :mod:`traced_rl.envs.maze.generators`; ``torch.stack`` / ``torch.cat`` batch them.
    """

    walls: torch.Tensor
    agent_pos: torch.Tensor
    agent_dir: torch.Tensor
    goal_pos: torch.Tensor

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_text(cls, text: str, agent_dir: int = 0) -> MazeLevel:
        """Parse one level from the text format (see :func:`parse_layout`).

        The layout must contain exactly one ``A`` and one ``G``; files with ``g``
        candidate cells describe a level *family* (see :mod:`traced_rl.envs.maze.suite`).
        """
        walls, agents, goals, candidates = parse_layout(text)
        if candidates:
            raise ValueError(
                "layout has 'g' candidate-goal cells: it is a level family, not one level; "
                "pick a goal first (traced_rl.envs.maze.suite does this for the corridors)"
            )
        if len(agents) != 1:
            raise ValueError(f"layout must have exactly one 'A' (agent), found {len(agents)}")
        if len(goals) != 1:
            raise ValueError(f"layout must have exactly one 'G' (goal), found {len(goals)}")
        level = cls(
            walls=walls,
            agent_pos=torch.tensor(agents[0], dtype=torch.int64),
            agent_dir=torch.tensor(agent_dir, dtype=torch.int64),
            goal_pos=torch.tensor(goals[0], dtype=torch.int64),
            batch_size=[],
        )
        level.validate()
        return level

    @classmethod
    def empty(
        cls,
        height: int,
        width: int | None = None,
        batch_size: Sequence[int] = (),
        device: torch.device | str | None = None,
    ) -> MazeLevel:
        """Border walls only, agent at ``(1, 1)`` facing east, goal in the far corner."""
        width = height if width is None else width
        if height < 3 or width < 3 or height * width < 11:
            raise ValueError(f"a maze needs at least two interior cells, got {height}x{width}")
        batch_size = tuple(batch_size)
        walls = torch.zeros(*batch_size, height, width, dtype=torch.bool, device=device)
        walls[..., 0, :] = True
        walls[..., -1, :] = True
        walls[..., :, 0] = True
        walls[..., :, -1] = True
        agent = torch.tensor([1, 1], dtype=torch.int64, device=device).expand(*batch_size, 2)
        goal = torch.tensor([width - 2, height - 2], dtype=torch.int64, device=device)
        return cls(
            walls=walls,
            agent_pos=agent.clone(),
            agent_dir=torch.zeros(batch_size, dtype=torch.int64, device=device),
            goal_pos=goal.expand(*batch_size, 2).clone(),
            batch_size=list(batch_size),
        )

    def to_text(self) -> str:
        """The grid in the text format (one unbatched level)."""
        if self.batch_dims != 0:
            raise ValueError(f"to_text takes one level, got batch shape {tuple(self.batch_size)}")
        walls = self.walls.cpu()
        ax, ay = (int(v) for v in self.agent_pos.cpu())
        gx, gy = (int(v) for v in self.goal_pos.cpu())
        lines = []
        for y in range(walls.shape[0]):
            row = []
            for x in range(walls.shape[1]):
                if (x, y) == (ax, ay):
                    row.append(_AGENT)
                elif (x, y) == (gx, gy):
                    row.append(_GOAL)
                else:
                    row.append(_WALL if walls[y, x] else _EMPTY)
            lines.append("".join(row))
        return "\n".join(lines) + "\n"

    # ------------------------------------------------------------------ checks
    @property
    def grid_shape(self) -> tuple[int, int]:
        """``(H, W)`` of the grid."""
        return tuple(self.walls.shape[-2:])

    def invalid_mask(self) -> dict[str, torch.Tensor]:
        """Per-field boolean masks (shape ``[*B]``) of the levels that break a rule.

        Assumes dtypes and shapes are right (checked by :meth:`validate`).
        """
        h, w = self.grid_shape
        walls = self.walls
        flat = walls.flatten(-2)

        def bad_cell(pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            out = (pos[..., 0] < 0) | (pos[..., 0] >= w) | (pos[..., 1] < 0) | (pos[..., 1] >= h)
            idx = (pos[..., 1].clamp(0, h - 1) * w + pos[..., 0].clamp(0, w - 1)).unsqueeze(-1)
            in_wall = flat.gather(-1, idx).squeeze(-1) & ~out
            return out, in_wall

        agent_out, agent_wall = bad_cell(self.agent_pos)
        goal_out, goal_wall = bad_cell(self.goal_pos)
        border = torch.cat(
            [walls[..., 0, :], walls[..., -1, :], walls[..., :, 0], walls[..., :, -1]], dim=-1
        )
        return {
            "walls (border must be all walls)": ~border.all(-1),
            "agent_pos (outside the grid)": agent_out,
            "agent_pos (inside a wall)": agent_wall,
            "goal_pos (outside the grid)": goal_out,
            "goal_pos (inside a wall)": goal_wall,
            "agent_pos (on the goal)": (self.agent_pos == self.goal_pos).all(-1),
            "agent_dir (must be in 0..3)": (self.agent_dir < 0) | (self.agent_dir > 3),
        }

    def validate(self, expected_shape: tuple[int, int] | None = None) -> MazeLevel:
        """Raise ``ValueError`` naming the field and the offending batch indices.

        Args:
            expected_shape: if given, the required ``(H, W)`` of the grid.

        Returns:
            ``self``, so that ``level = MazeLevel(...).validate()`` reads naturally.
        """
        b = tuple(self.batch_size)
        problems = []
        if self.walls.dtype != torch.bool:
            problems.append(f"walls must be bool, got {self.walls.dtype}")
        if self.walls.dim() != len(b) + 2:
            problems.append(f"walls must be [*B, H, W] with B={b}, got {tuple(self.walls.shape)}")
        for name, shape in (("agent_pos", (*b, 2)), ("goal_pos", (*b, 2)), ("agent_dir", b)):
            t = getattr(self, name)
            if t.dtype != torch.int64:
                problems.append(f"{name} must be int64, got {t.dtype}")
            if tuple(t.shape) != shape:
                problems.append(f"{name} must have shape {shape}, got {tuple(t.shape)}")
        if problems:
            raise ValueError("invalid MazeLevel: " + "; ".join(problems))
        if expected_shape is not None and self.grid_shape != tuple(expected_shape):
            raise ValueError(
                f"invalid MazeLevel: walls grid is {self.grid_shape[0]}x{self.grid_shape[1]}, "
                f"expected {expected_shape[0]}x{expected_shape[1]}"
            )
        h, w = self.grid_shape
        if h < 3 or w < 3:
            raise ValueError(f"invalid MazeLevel: grid {h}x{w} is smaller than 3x3")
        for field, mask in self.invalid_mask().items():
            if mask.any():
                where = mask.nonzero().tolist() if mask.dim() > 0 else []
                raise ValueError(f"invalid MazeLevel: {field} at batch indices {where}")
        return self

    # ------------------------------------------------------------------ metrics
    def num_blocks(self) -> torch.Tensor:
        """Number of interior wall cells, ``int64[*B]``."""
        return self.walls[..., 1:-1, 1:-1].sum((-1, -2))

    def distance_map(self, source: str = "agent") -> torch.Tensor:
        """BFS move counts from the agent (or goal) to every cell, ``int64[*B, H, W]``.

        Unreachable cells and walls are ``-1``. 4-connected moves, turns not counted.
        """
        pos = self.agent_pos if source == "agent" else self.goal_pos
        return _bfs(self.walls, pos, target=None)

    def shortest_path_length(self, unsolvable: int | None = None) -> torch.Tensor:
        """BFS moves from agent to goal, ``int64[*B]``.

        Args:
            unsolvable: value for levels whose goal cannot be reached; defaults to
                :func:`unsolvable_length` (interior cells + 1, 170 on 15x15).
        """
        h, w = self.grid_shape
        d = _bfs(self.walls, self.agent_pos, target=self.goal_pos)
        fill = unsolvable_length(h, w) if unsolvable is None else unsolvable
        return torch.where(d < 0, torch.full_like(d, fill), d)

    def is_solvable(self) -> torch.Tensor:
        """Whether the goal is reachable from the agent start, ``bool[*B]``."""
        return _bfs(self.walls, self.agent_pos, target=self.goal_pos) >= 0

    def metrics(self) -> dict[str, torch.Tensor]:
        """``num_blocks``, ``shortest_path_length`` and ``solvable`` (``[*B]`` each) from one BFS."""
        h, w = self.grid_shape
        d = _bfs(self.walls, self.agent_pos, target=self.goal_pos)
        return {
            "num_blocks": self.num_blocks(),
            "shortest_path_length": torch.where(d < 0, torch.full_like(d, unsolvable_length(h, w)), d),
            "solvable": d >= 0,
        }


def _bfs(walls: torch.Tensor, source: torch.Tensor, target: torch.Tensor | None) -> torch.Tensor:
    """Batched breadth-first search on the 4-connected grid.

    All levels expand together, one ring of cells per iteration; the loop stops when
    no level's frontier grows (or, with ``target``, when every target is settled).
    Distances to a target on grids up to 62 wide use rows packed into int64 bit masks
    (a ring is a few shifts and ands on ``[B, H]``), 10x faster than boolean grids.

    Args:
        walls: ``bool[*B, H, W]``.
        source: ``int64[*B, 2]`` ``(x, y)``.
        target: ``int64[*B, 2]`` or ``None``.

    Returns:
        With ``target``: distance to it, ``int64[*B]`` (-1 if unreachable).
        Without: the distance map ``int64[*B, H, W]`` (-1 where unreachable).
    """
    batch = walls.shape[:-2]
    h, w = walls.shape[-2:]
    walls = walls.reshape(-1, h, w)
    src = source.reshape(-1, 2)
    if target is not None and w <= 62:
        if walls.device.type == "cpu" and walls.shape[0] <= 256:
            # small CPU batches: the same algorithm in numpy, whose per-op cost is ~3x lower
            dist = _bfs_bits_numpy(walls.numpy(), src.numpy(), target.reshape(-1, 2).numpy())
            return torch.from_numpy(dist).reshape(batch)
        return _bfs_bits(walls, src, target.reshape(-1, 2)).reshape(batch)
    n = walls.shape[0]
    free = ~walls
    ar = torch.arange(n, device=walls.device)
    reached = torch.zeros_like(walls)
    reached[ar, src[:, 1], src[:, 0]] = True
    reached &= free
    dist = torch.full((n, h, w), -1, dtype=torch.int64, device=walls.device)
    dist[reached] = 0
    if target is not None:
        tgt = target.reshape(n, 2)
        tgt_idx = (tgt[:, 1] * w + tgt[:, 0]).unsqueeze(-1)
    frontier = reached.clone()
    for k in range(1, h * w + 1):
        grow = torch.zeros_like(frontier)
        grow[:, 1:, :] |= frontier[:, :-1, :]
        grow[:, :-1, :] |= frontier[:, 1:, :]
        grow[:, :, 1:] |= frontier[:, :, :-1]
        grow[:, :, :-1] |= frontier[:, :, 1:]
        frontier = grow & free & ~reached
        if target is not None:
            done = reached.flatten(1).gather(1, tgt_idx).squeeze(1) | ~frontier.flatten(1).any(1)
            if bool(done.all()):
                break
        elif not bool(frontier.any()):
            break
        reached |= frontier
        dist[frontier] = k
    if target is not None:
        return dist.flatten(1).gather(1, tgt_idx).squeeze(1).reshape(batch)
    return dist.reshape(*batch, h, w)


def _bfs_bits(walls: torch.Tensor, src: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
    """Distance from ``src`` to ``tgt`` with each grid row packed into one int64 (W <= 62).

    Every 8 rings the levels already settled (target reached or frontier empty) are
    dropped from the working set: most levels finish long before the slowest one.
    """
    n, h, w = walls.shape
    dev = walls.device
    bits = torch.bitwise_left_shift(torch.ones(w, dtype=torch.int64, device=dev), torch.arange(w, device=dev))
    open_cells = ((~walls).long() * bits).sum(-1)  # [n, h]
    ar = torch.arange(n, device=dev)
    frontier = torch.zeros(n, h, dtype=torch.int64, device=dev)
    frontier[ar, src[:, 1]] = torch.bitwise_left_shift(torch.ones_like(src[:, 0]), src[:, 0])
    frontier &= open_cells
    unreached = open_cells ^ frontier
    tbit = torch.bitwise_left_shift(torch.ones_like(tgt[:, 0]), tgt[:, 0])
    trow = tgt[:, 1:2]
    dist = torch.where((frontier.gather(1, trow).squeeze(1) & tbit) != 0, 0, -1)
    out = dist.clone()
    alive_idx = ar  # original index of each working row
    for k in range(1, h * w + 1):
        grow = (frontier << 1) | (frontier >> 1)
        grow[:, 1:] |= frontier[:, :-1]
        grow[:, :-1] |= frontier[:, 1:]
        frontier = grow & unreached
        unreached ^= frontier
        dist = torch.where((frontier.gather(1, trow).squeeze(1) & tbit) != 0, k, dist)
        if k % 8 == 0 or k == h * w:
            alive = (dist < 0) & (frontier != 0).any(1)
            out[alive_idx] = dist
            if not bool(alive.any()):
                break
            if int(alive.sum()) < 0.75 * alive.numel():
                keep = alive.nonzero().squeeze(1)
                frontier, unreached, dist = frontier[keep], unreached[keep], dist[keep]
                tbit, trow, alive_idx = tbit[keep], trow[keep], alive_idx[keep]
    out[alive_idx] = dist
    return out


def _bfs_bits_numpy(walls: np.ndarray, src: np.ndarray, tgt: np.ndarray) -> np.ndarray:
    """:func:`_bfs_bits` in numpy (CPU), for small batches where per-op overhead dominates."""
    n, h, w = walls.shape
    bits = np.left_shift(np.int64(1), np.arange(w, dtype=np.int64))
    open_cells = ((~walls).astype(np.int64) * bits).sum(-1)  # [n, h]
    ar = np.arange(n)
    frontier = np.zeros((n, h), dtype=np.int64)
    frontier[ar, src[:, 1]] = np.left_shift(np.int64(1), src[:, 0])
    frontier &= open_cells
    unreached = open_cells ^ frontier
    tbit = np.left_shift(np.int64(1), tgt[:, 0])
    trow = tgt[:, 1]
    dist = np.where((frontier[ar, trow] & tbit) != 0, 0, -1)
    grow = np.empty_like(frontier)
    for k in range(1, h * w + 1):
        np.bitwise_or(frontier << 1, frontier >> 1, out=grow)
        grow[:, 1:] |= frontier[:, :-1]
        grow[:, :-1] |= frontier[:, 1:]
        frontier = grow & unreached
        unreached ^= frontier
        hit = (frontier[ar, trow] & tbit) != 0
        dist[hit] = k
        if k % 8 == 0 and not ((dist < 0) & frontier.any(1)).any():
            break
    return dist
