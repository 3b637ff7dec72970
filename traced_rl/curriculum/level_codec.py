"""Maze levels to and from the continuous tensors ADD's diffusion model works on.

A level becomes ``float32[B, 5, H - 2, W - 2]`` over the *interior* cells (the border is
always walls, so the model never spends capacity on it), values in ``[-1, 1]``:

* channel 0: +1 wall, -1 free;
* channel 1: +1 at the agent's start cell, -1 elsewhere;
* channel 2: +1 at the goal cell, -1 elsewhere;
* channels 3, 4: the start direction's ``(dx, dy)`` (:data:`DIR_TO_VEC`) at the agent's cell,
  0 elsewhere.

The official code paints the same three entities into a padded 16x16 RGB image and marks the
direction with a half-intensity pixel in the faced neighbour; the two direction channels here
carry the same information without a neighbour that may be the border (docs/curriculum.md, ADD).

Decoding *repairs*, it never rejects: whatever the tensor (NaN and inf included), the result is
a valid :class:`MazeLevel`, and a mask says which levels needed a repair.
"""

from __future__ import annotations

import torch

from traced_rl.envs.maze.level import DIR_TO_VEC, MazeLevel

__all__ = ["NUM_CHANNELS", "CHANNEL_WALL", "CHANNEL_AGENT", "CHANNEL_GOAL", "encode_levels", "decode_levels"]

NUM_CHANNELS = 5
_WALL, _AGENT, _GOAL, _DX, _DY = range(NUM_CHANNELS)
CHANNEL_WALL, CHANNEL_AGENT, CHANNEL_GOAL = _WALL, _AGENT, _GOAL


def encode_levels(levels: MazeLevel) -> torch.Tensor:
    """Encode a batch of levels.

    Args:
        levels: ``MazeLevel[B]`` on an ``H x W`` grid.

    Returns:
        ``float32[B, 5, H - 2, W - 2]`` in ``[-1, 1]`` (layout in the module docstring).
    """
    if levels.batch_dims != 1:
        raise ValueError(f"levels must have one batch dim, got batch shape {tuple(levels.batch_size)}")
    h, w = levels.grid_shape
    b = levels.batch_size[0]
    dev = levels.walls.device
    inner = levels.walls[:, 1:-1, 1:-1].float() * 2 - 1
    out = torch.zeros(b, NUM_CHANNELS, h - 2, w - 2, device=dev)
    out[:, _WALL] = inner
    out[:, _AGENT] = -1.0
    out[:, _GOAL] = -1.0
    rows = torch.arange(b, device=dev)
    ax, ay = levels.agent_pos[:, 0] - 1, levels.agent_pos[:, 1] - 1
    gx, gy = levels.goal_pos[:, 0] - 1, levels.goal_pos[:, 1] - 1
    out[rows, _AGENT, ay, ax] = 1.0
    out[rows, _GOAL, gy, gx] = 1.0
    vec = DIR_TO_VEC.to(dev)[levels.agent_dir].float()  # [B, 2]
    out[rows, _DX, ay, ax] = vec[:, 0]
    out[rows, _DY, ay, ax] = vec[:, 1]
    return out


def decode_levels(
    x: torch.Tensor, wall_threshold: float = 0.0, max_walls: int | None = None
) -> tuple[MazeLevel, torch.Tensor]:
    """Decode tensors into valid levels, repairing what the rules forbid.

    Rules, in order: the agent takes the interior cell with the largest agent channel; the goal
    the largest goal channel among the other cells; walls are the cells whose wall channel
    exceeds ``wall_threshold``, never under the agent or the goal, at most ``max_walls`` of
    them (the strongest kept); the direction is the one whose ``(dx, dy)`` has the largest dot
    product with channels 3-4 at the agent's cell. NaN counts as -1 (inf as +-1).

    Args:
        x: ``float[B, 5, h, w]``, ``h * w >= 2`` interior cells.
        wall_threshold: wall channel level above which a cell is a wall.
        max_walls: cap on the number of walls (``None``: no cap).

    Returns:
        ``(levels, repaired)``: ``MazeLevel[B]`` on an ``(h + 2) x (w + 2)`` grid, always valid,
        and ``bool[B]``, True where a wall under the agent / goal was dropped, the goal's
        argmax was the agent's cell, or the cap dropped walls.
    """
    if x.dim() != 4 or x.shape[1] != NUM_CHANNELS or x.shape[2] * x.shape[3] < 2:
        raise ValueError(f"x must be [B, {NUM_CHANNELS}, h, w] with h * w >= 2, got {tuple(x.shape)}")
    x = torch.nan_to_num(x.detach().float(), nan=-1.0, posinf=1.0, neginf=-1.0)
    b, _, h, w = x.shape
    dev = x.device
    rows = torch.arange(b, device=dev)
    agent = x[:, _AGENT].flatten(1).argmax(-1)  # flat interior index, [B]
    goal_score = x[:, _GOAL].flatten(1).clone()
    goal_first = goal_score.argmax(-1)
    goal_score[rows, agent] = -float("inf")
    goal = goal_score.argmax(-1)
    wall_score = x[:, _WALL].flatten(1).clone()
    wall = wall_score > wall_threshold
    under = wall[rows, agent] | wall[rows, goal]
    wall[rows, agent] = False
    wall[rows, goal] = False
    capped = torch.zeros(b, dtype=torch.bool, device=dev)
    if max_walls is not None:
        # keep the max_walls strongest: rank the wall cells by score, drop the rest
        ranked = torch.where(wall, wall_score, -float("inf")).argsort(-1, descending=True)
        rank = torch.empty_like(ranked)
        rank.scatter_(1, ranked, torch.arange(h * w, device=dev).expand(b, -1))
        keep = wall & (rank < max_walls)
        capped = (wall & ~keep).any(-1)
        wall = keep
    d = torch.stack([x[rows, _DX].flatten(1)[rows, agent], x[rows, _DY].flatten(1)[rows, agent]], -1)
    direction = (d @ DIR_TO_VEC.to(dev).float().T).argmax(-1)  # [B]
    walls = torch.ones(b, h + 2, w + 2, dtype=torch.bool, device=dev)
    walls[:, 1:-1, 1:-1] = wall.view(b, h, w)

    def to_pos(flat: torch.Tensor) -> torch.Tensor:
        return torch.stack([flat % w + 1, flat // w + 1], -1)

    levels = MazeLevel(
        walls=walls, agent_pos=to_pos(agent), agent_dir=direction, goal_pos=to_pos(goal), batch_size=[b]
    )
    repaired = under | (goal_first == agent) | capped
    return levels, repaired
