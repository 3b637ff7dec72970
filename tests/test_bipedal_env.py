"""BipedalLevelEnv and its ParallelEnv variant: specs, levels in through reset, AutoReplay,
bad input; the held-out suite."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase
from torchrl.envs.utils import check_env_specs

pytest.importorskip("Box2D")  # a dependency below Python 3.14 only (pyproject)

from traced_rl.envs.bipedal import (
    SUITES,
    BipedalLevel,
    BipedalLevelEnv,
    EasyGenerator,
    FullGenerator,
    ParamBipedalWalker,
    load_bipedal_suite,
    load_suite,
    make_parallel_bipedal_env,
)
from traced_rl.envs.suites import SUITES as ANY_SUITES
from traced_rl.envs.suites import load_suite as load_any_suite

PIT = [0.0, 5, 5, 0, 0, 0, 0, 1]
STUMP = [1.0, 0, 0, 2, 2, 0, 0, 1]


def _levels(*rows, seeds=None) -> BipedalLevel:
    seeds = list(range(len(rows))) if seeds is None else seeds
    return BipedalLevel.from_params(torch.tensor(rows), torch.tensor(seeds))


def _actions(steps: int, shape, seed: int = 0) -> torch.Tensor:
    return torch.rand(steps, *shape, 4, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def _play(env: EnvBase, actions: torch.Tensor) -> TensorDict:
    """``step_and_maybe_reset`` through ``actions`` (AutoReplay on); the stacked step outputs."""
    td = env.reset()
    outs = []
    for a in actions:
        td["action"] = a
        out, td = env.step_and_maybe_reset(td)
        outs.append(out.clone())
    return torch.stack(outs, -1)


# ---------------------------------------------------------------------------- serial env
def test_check_env_specs_and_keys():
    env = BipedalLevelEnv(2, seed=0)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].shape == (2, 24) and td["observation"].dtype == torch.float32
    assert td["level_id"].tolist() == [0, 1] and td["level_id"].dtype == torch.int64
    assert env.action_spec.shape == (2, 4)
    assert torch.equal(env.action_spec.space.low, -torch.ones(2, 4))
    assert env.level_spec["params"].shape == (2, 8) and env.level_spec["seed"].dtype == torch.int64
    assert env.level_spec.is_in(env.levels.to_tensordict().select("params", "seed"))
    # until levels are loaded the slots play EASY levels drawn from the env's seed
    assert torch.equal(env.levels.params[:, 1:], EasyGenerator(seed=0).sample(2).params[:, 1:])


def test_reset_loads_levels_and_ids():
    env = BipedalLevelEnv(2, seed=0)
    levels = _levels(PIT, STUMP, seeds=[7, 8])
    td = env.reset(levels=levels, level_ids=torch.tensor([40, 41]))
    assert td["level_id"].tolist() == [40, 41]
    assert torch.equal(env.levels.params, levels.params) and env.levels.seed.tolist() == [7, 8]
    assert [o["kind"] for o in env.walkers[0].plan.obstacles] == ["pit"] * len(env.walkers[0].plan.obstacles)
    # the slot's terrain is the standalone walker's for the same level
    alone = ParamBipedalWalker(STUMP, 8)
    obs, _ = alone.reset()
    assert np.array_equal(td["observation"][1].numpy(), obs)
    assert np.array_equal(env.walkers[1].terrain_vertices[0], alone.terrain_vertices[0])
    # without ids they continue after the largest seen
    assert env.reset(levels=levels)["level_id"].tolist() == [42, 43]
    # a partial reset loads only the flagged slots
    mask = torch.tensor([[False], [True]])
    td = env.reset(TensorDict({"_reset": mask}, [2]), levels=_levels(PIT, seeds=[9]))
    assert env.level_ids.tolist() == [42, 44] and env.levels.seed.tolist() == [7, 9]


def test_bad_levels_raise_before_any_change():
    env = BipedalLevelEnv(2, seed=0)
    env.reset(levels=_levels(PIT, STUMP))
    before = env.levels
    bad = _levels(PIT, STUMP)
    bad.params[1, 0] = float("nan")
    with pytest.raises(ValueError, match=r"ground_roughness is NaN or infinite at env slots \[1\]"):
        env.reset(levels=bad)
    bad = _levels(PIT, STUMP)
    bad.params[0, 5] = 6.0
    with pytest.raises(ValueError, match=r"stair_height_a is outside its FULL range \[0, 5\].*env slots \[0\]"):
        env.reset(levels=bad)
    wrong = BipedalLevel(params=torch.zeros(2, 7), seed=torch.zeros(2, dtype=torch.int64), batch_size=[2])
    with pytest.raises(ValueError, match=r"params must have shape \(2, 8\)"):
        env.reset(levels=wrong)
    with pytest.raises(ValueError, match="2 env slots are being reset"):
        env.reset(levels=_levels(PIT))
    with pytest.raises(ValueError, match="level_ids must be int64"):
        env.reset(levels=_levels(PIT, STUMP), level_ids=torch.tensor([1.0, 2.0]))
    with pytest.raises(ValueError, match="level_ids given without levels"):
        env.reset(level_ids=torch.tensor([1, 2]))
    with pytest.raises(ValueError, match="must be a BipedalLevel"):
        env.reset(levels=torch.zeros(2, 8))
    assert torch.equal(env.levels.params, before.params) and torch.equal(env.levels.seed, before.seed)
    td = env.reset()
    td["action"] = torch.tensor([[0.0, 0, 0, 0], [0, float("nan"), 0, 0]])
    with pytest.raises(ValueError, match=r"action is NaN or infinite for env slots \[1\]"):
        env.step(td)


def test_fast_step_equals_envbase_step():
    a, b = BipedalLevelEnv(2, seed=0), BipedalLevelEnv(2, seed=0)
    levels = _levels(PIT, STUMP)
    td_a, td_b = a.reset(levels=levels), b.reset(levels=levels)
    for act in _actions(15, (2,)):
        td_a["action"], td_b["action"] = act, act.clone()
        out_a, out_b = a.step(td_a), EnvBase.step(b, td_b)
        assert set(out_a.keys(True)) == set(out_b.keys(True))
        assert (out_a == out_b).all()
        for key in out_a.keys(True, True):
            assert out_a[key].dtype == out_b[key].dtype and out_a[key].shape == out_b[key].shape
        td_a, td_b = out_a["next"].clone(), out_b["next"].clone()


def test_rewards_done_and_time_limit():
    env = BipedalLevelEnv(1, max_steps=6, seed=0)
    env.reset(levels=_levels(PIT))
    out = _play(env, torch.zeros(7, 1, 4))
    trunc = out["next", "truncated"].reshape(-1).tolist()
    assert trunc == [False] * 5 + [True, False]  # 6 steps, then AutoReplay starts over
    assert out["next", "done"].reshape(-1).tolist() == trunc
    assert not out["next", "terminated"].any()
    # falling: -100 and terminated, as gymnasium
    env = BipedalLevelEnv(1, seed=0)
    env.reset(levels=_levels([0.0, 0, 0, 0, 0, 0, 0, 1]))
    out = _play(env, torch.tensor([1.0, 1.0, -1.0, -1.0]).expand(120, 1, 4))
    term = out["next", "terminated"].reshape(-1)
    first = int(term.nonzero()[0])
    assert out["next", "reward"].reshape(-1)[first] == -100 and not out["next", "truncated"].any()
    # raw actions are fine: gymnasium clips the torque, so 3 and 1 act alike
    x, y = BipedalLevelEnv(1, seed=0), BipedalLevelEnv(1, seed=0)
    tx, ty = x.reset(levels=_levels(PIT)), y.reset(levels=_levels(PIT))
    tx["action"], ty["action"] = torch.tensor([[3.0, -2, 1.5, -7]]), torch.tensor([[1.0, -1, 1, -1]])
    assert torch.equal(x.step(tx)["next", "observation"], y.step(ty)["next", "observation"])


def test_autoreplay_replays_the_identical_terrain():
    env = BipedalLevelEnv(2, max_steps=12, seed=0)
    env.reset(levels=_levels([4.0, 1, 3, 0.5, 2, 0.3, 2.5, 6], STUMP), level_ids=torch.tensor([5, 6]))
    line_before = [w.terrain_vertices for w in env.walkers]
    actions = _actions(12, (2,))
    out = _play(env, torch.cat([actions, actions]))
    assert out["next", "done"][:, 11].all() and not out["next", "done"][:, :11].any()
    # episode 2 (steps 12..23) is episode 1 again: same level, ids, observations, rewards
    assert torch.equal(out["next", "observation"][:, :12], out["next", "observation"][:, 12:])
    assert torch.equal(out["next", "reward"][:, :12], out["next", "reward"][:, 12:])
    assert (out["level_id"] == torch.tensor([[5], [6]])).all()
    assert torch.equal(out["observation"][:, 0], out["observation"][:, 12])  # the restart observation
    for (line, boxes), walker in zip(line_before, env.walkers, strict=True):
        line_now, boxes_now = walker.terrain_vertices
        assert np.array_equal(line, line_now) and all(np.array_equal(p, q) for p, q in zip(boxes, boxes_now,
                                                                                              strict=True))


def test_resample_seeds_draws_a_new_terrain_per_episode():
    env = BipedalLevelEnv(1, max_steps=3, resample_seeds=True, seed=1)
    env.reset(levels=_levels([5.0, 0, 0, 0, 0, 0, 0, 1]))
    seeds, lines = [], []
    td = env.reset()
    for _ in range(3):
        for _ in range(3):
            td["action"] = torch.zeros(1, 4)
            _, td = env.step_and_maybe_reset(td)
        seeds.append(int(env.levels.seed))
        lines.append(env.walkers[0].terrain_vertices[0])
    assert len(set(seeds)) == 3 and not np.array_equal(lines[0], lines[1])
    assert torch.equal(env.levels.params[0], torch.tensor([5.0, 0, 0, 0, 0, 0, 0, 1]))


# ---------------------------------------------------------------------------- parallel env
@pytest.fixture(scope="module")
def parallel_env():
    env = make_parallel_bipedal_env(2, 1, max_steps=15, seed=0)  # spawn: TorchRL's default
    yield env
    env.close()


def test_parallel_env_specs_and_default_ids(parallel_env):
    check_env_specs(parallel_env)
    td = parallel_env.reset()
    assert td.batch_size == (2, 1) and td["observation"].shape == (2, 1, 24)
    assert parallel_env.level_spec["params"].shape == (2, 1, 8)


def test_parallel_matches_serial(parallel_env):
    levels = FullGenerator(seed=3).sample(2)
    serial = BipedalLevelEnv(2, max_steps=15, seed=0)
    serial.reset(levels=levels, level_ids=torch.tensor([10, 11]))
    parallel_env.reset(levels=levels, level_ids=torch.tensor([10, 11]))
    actions = _actions(40, (2,), seed=2)  # 40 steps: AutoReplay restarts at 15 and 30
    out_s = _play(serial, actions)
    out_p = _play(parallel_env, actions.view(40, 2, 1, 4))
    assert torch.equal(out_p["next", "observation"].reshape(2, 40, 24), out_s["next", "observation"])
    assert torch.equal(out_p["next", "reward"].reshape(2, 40, 1), out_s["next", "reward"])
    assert torch.equal(out_p["next", "done"].reshape(2, 40, 1), out_s["next", "done"])
    assert (out_p["level_id"].reshape(2, 40) == torch.tensor([[10], [11]])).all()
    assert torch.equal(parallel_env.levels.params.reshape(2, 8), levels.params)


def test_parallel_partial_reset_and_bad_levels(parallel_env):
    parallel_env.reset(levels=_levels(PIT, STUMP), level_ids=torch.tensor([1, 2]))
    mask = torch.tensor([[[False]], [[True]]])
    td = parallel_env.reset(TensorDict({"_reset": mask}, [2, 1]), levels=_levels(PIT, seeds=[77]))
    ids = parallel_env.level_ids.reshape(-1).tolist()
    assert ids[0] == 1 and ids[1] > 2  # a new id, after every id the env has seen
    assert parallel_env.levels.seed.reshape(-1).tolist() == [0, 77]
    assert td["level_id"].reshape(-1)[1] == ids[1]  # (other slots: ParallelEnv repeats the last step)
    bad = _levels(PIT, STUMP)
    bad.params[1, 4] = -1.0
    with pytest.raises(ValueError, match=r"stump_height_b is outside.*env slots \[1\]"):
        parallel_env.reset(levels=bad)
    assert parallel_env.level_ids.reshape(-1).tolist() == ids  # nothing changed


# ---------------------------------------------------------------------------- suite
def test_suite_has_the_six_terrains_with_the_reference_values():
    suite = load_suite("bipedal")
    assert list(suite) == ["BipedalWalker-v3", "BipedalWalkerHardcore-v3", "Stairs", "PitGap", "Stump", "Roughness"]
    assert load_bipedal_suite() == suite and load_any_suite("bipedal") == suite
    assert set(SUITES) <= set(ANY_SUITES)
    assert all(t.solved_threshold == 230 for t in suite.values())
    assert suite["Stairs"].params == (0, 0, 0, 0, 0, 2, 2, 5)
    assert suite["PitGap"].params == (0, 5, 5, 0, 0, 0, 0, 1)
    assert suite["Stump"].params == (0, 0, 0, 2, 2, 0, 0, 1)
    assert suite["Roughness"].params == (5, 0, 0, 0, 0, 0, 0, 1)
    assert suite["BipedalWalker-v3"].is_gymnasium and suite["BipedalWalker-v3"].max_steps == 1600
    assert [t.max_steps for t in suite.values()][1:] == [2000] * 5
    levels = suite["PitGap"].levels(3, seed=4)
    assert torch.equal(levels.seed, suite["PitGap"].levels(3, seed=4).seed)
    with pytest.raises(ValueError, match="gymnasium's own env"):
        suite["BipedalWalkerHardcore-v3"].levels(1)
    with pytest.raises(ValueError, match="unknown BipedalWalker suite"):
        load_suite("minigrid")
    assert "SixteenRooms" in load_any_suite("minigrid")  # the dispatcher leaves the maze suites alone


@pytest.mark.parametrize("name", ["BipedalWalker-v3", "BipedalWalkerHardcore-v3", "Stairs", "PitGap", "Stump",
                                  "Roughness"])
def test_suite_terrains_build_and_step(name):
    env = load_suite()[name].make_env(1, seed=0)
    assert env.batch_size == (1,)
    out = env.rollout(5, break_when_any_done=False)
    assert out["next", "observation"].shape == (1, 5, 24) and out["next", "reward"].shape == (1, 5, 1)
    assert torch.isfinite(out["next", "reward"]).all()
    if not load_suite()[name].is_gymnasium:
        plan = env.walkers[0].plan
        kinds = {o["kind"] for o in plan.obstacles}
        assert kinds == {"Stairs": {"stairs"}, "PitGap": {"pit"}, "Stump": {"stump"}, "Roughness": set()}[name]
        if name == "PitGap":
            assert all(o["width"] == 6.0 for o in plan.obstacles)
    env.close()
