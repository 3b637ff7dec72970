"""Hypothesis strategies shared by the tests."""

from __future__ import annotations

import torch
from hypothesis import strategies as st

from traced_rl.envs.maze import MazeLevel


def random_walled_levels(n: int, h: int, w: int, density: float, g: torch.Generator) -> MazeLevel:
    """``n`` valid levels: interior walls with probability ``density``, agent and goal on
    two distinct random interior cells (cleared), random directions."""
    level = MazeLevel.empty(h, w, batch_size=[n])
    level.walls[:, 1:-1, 1:-1] = torch.rand(n, h - 2, w - 2, generator=g) < density
    cells = torch.rand(n, (h - 2) * (w - 2), generator=g).argsort(-1)[:, :2]
    xy = torch.stack([cells % (w - 2) + 1, cells // (w - 2) + 1], -1)
    level.agent_pos, level.goal_pos = xy[:, 0].clone(), xy[:, 1].clone()
    ar = torch.arange(n)
    level.walls[ar, level.agent_pos[:, 1], level.agent_pos[:, 0]] = False
    level.walls[ar, level.goal_pos[:, 1], level.goal_pos[:, 0]] = False
    level.agent_dir = torch.randint(0, 4, (n,), generator=g)
    return level.validate()


@st.composite
def maze_levels(draw, heights=(4, 16), widths=(4, 70), max_batch=6, densities=None):
    """Batches of valid levels of one random size; ``densities`` a list to sample from,
    else a float in [0, 0.6]."""
    h = draw(st.integers(*heights))
    w = draw(st.integers(*widths))
    n = draw(st.integers(1, max_batch))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    density = draw(st.sampled_from(densities) if densities else st.floats(0.0, 0.6))
    return random_walled_levels(n, h, w, density, g)
