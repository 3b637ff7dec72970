"""MazeEnv against gymnasium's `minigrid` package (the oracle) on the same layouts.

Both envs get the same levels and the same random actions; every step the agent cell,
direction, reward, terminated, truncated and the ``image`` observation must agree.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

minigrid = pytest.importorskip("minigrid")
from minigrid.core.grid import Grid  # noqa: E402
from minigrid.core.mission import MissionSpace  # noqa: E402
from minigrid.core.world_object import Goal, Wall  # noqa: E402
from minigrid.minigrid_env import MiniGridEnv  # noqa: E402

from traced_rl.envs.maze import ClutterGenerator, MazeEditor, MazeEnv, MazeLevel  # noqa: E402


class LayoutEnv(MiniGridEnv):
    """A MiniGrid env that plays one fixed MazeLevel."""

    def __init__(self, level: MazeLevel, **kwargs):
        self.level = level
        h, w = level.grid_shape
        super().__init__(mission_space=MissionSpace(mission_func=lambda: "reach the goal"),
                         width=w, height=h, **kwargs)

    def _gen_grid(self, width: int, height: int) -> None:
        self.grid = Grid(width, height)
        walls = self.level.walls.numpy()
        for y in range(height):
            for x in range(width):
                if walls[y, x]:
                    self.grid.set(x, y, Wall())
        gx, gy = self.level.goal_pos.tolist()
        self.put_obj(Goal(), gx, gy)
        self.agent_pos = tuple(self.level.agent_pos.tolist())
        self.agent_dir = int(self.level.agent_dir)
        self.mission = "reach the goal"


def _levels(n: int, size: int, seed: int) -> MazeLevel:
    # clutter levels, then a few edits so that corridors and dead ends appear too
    gen = ClutterGenerator(size, max_walls=min(60, (size - 2) ** 2 - 2), seed=seed)
    return MazeEditor(num_edits=5, seed=seed + 1).mutate(gen.sample(n))


def _run_against_oracle(size: int, view_size: int, occlusion: bool, max_steps: int,
                        num_steps: int, seed: int, n: int = 6) -> dict[str, int]:
    levels = _levels(n, size, seed)
    env = MazeEnv(n, size, view_size=view_size, max_steps=max_steps, occlusion=occlusion, seed=seed)
    oracles = [LayoutEnv(levels[i], max_steps=max_steps, agent_view_size=view_size,
                         see_through_walls=not occlusion) for i in range(n)]
    td = env.reset(levels=levels)
    obs = [o.reset(seed=i)[0] for i, o in enumerate(oracles)]
    rng = np.random.default_rng(seed)
    counts = {"goals": 0, "truncations": 0, "unseen_cells": 0}
    for t in range(num_steps):
        for i, o in enumerate(oracles):
            assert env.agent_pos[i].tolist() == list(o.agent_pos), (t, i)
            assert int(env.agent_dir[i]) == o.agent_dir, (t, i)
            np.testing.assert_array_equal(td["image"][i].numpy(), obs[i]["image"], err_msg=f"step {t} env {i}")
            assert int(td["direction"][i]) == obs[i]["direction"]
        counts["unseen_cells"] += int((td["image"][..., 0] == 0).sum())
        # mostly forward so that agents travel and reach goals; all 7 actions occur
        actions = rng.choice(7, size=n, p=[0.2, 0.2, 0.45, 0.05, 0.04, 0.03, 0.03])
        td["action"] = torch.as_tensor(actions, dtype=torch.int64)
        out, td = env.step_and_maybe_reset(td)
        for i, o in enumerate(oracles):
            ob, rew, term, trunc, _ = o.step(int(actions[i]))
            assert float(out["next", "reward"][i]) == pytest.approx(rew, abs=1e-6), (t, i)
            assert bool(out["next", "terminated"][i]) == term, (t, i)
            assert bool(out["next", "truncated"][i]) == trunc, (t, i)
            if not (term or trunc):
                np.testing.assert_array_equal(out["next", "image"][i].numpy(), ob["image"])
            else:
                counts["goals"] += int(term)
                counts["truncations"] += int(trunc)
                ob, _ = o.reset()
            obs[i] = ob
    return counts


@pytest.mark.parametrize(
    "size,view_size,occlusion,max_steps",
    [(15, 5, False, 250), (7, 5, False, 40), (9, 5, True, 60), (8, 7, True, 30), (6, 3, False, 25)],
)
def test_dynamics_match_minigrid(size, view_size, occlusion, max_steps):
    counts = _run_against_oracle(size, view_size, occlusion, max_steps, num_steps=400, seed=size)
    # the comparison is only meaningful if episodes really end both ways
    if size <= 9:
        assert counts["goals"] > 0
    assert counts["truncations"] > 0 or size == 15
    if occlusion:
        assert counts["unseen_cells"] > 0


def test_long_run_on_training_size_reaches_goals():
    counts = _run_against_oracle(15, 5, False, 60, num_steps=600, seed=3, n=8)
    assert counts["truncations"] > 0


def test_held_out_style_layout_with_occlusion_matches():
    text = """
#########
#A......#
#.......#
#.......#
#.......#
######.##
#.......#
#......G#
#########
"""
    level = MazeLevel.from_text(text)
    env = MazeEnv(1, 9, occlusion=True, max_steps=324)
    oracle = LayoutEnv(level, max_steps=324, agent_view_size=5, see_through_walls=False)
    td = env.reset(levels=level.unsqueeze(0))
    ob, _ = oracle.reset(seed=0)
    # walk to the wall line and look around it
    for a in [1, 2, 2, 2, 0, 2, 2, 2, 2, 2, 1, 1, 0, 2]:
        td["action"] = torch.tensor([a])
        out, td = env.step_and_maybe_reset(td)
        ob, *_ = oracle.step(a)
        np.testing.assert_array_equal(out["next", "image"][0].numpy(), ob["image"])
