"""MazeEnv as a TorchRL env: specs, level loading, partial reset, AutoReplay, errors, devices."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from traced_rl.envs.maze import Actions, ClutterGenerator, EmptyRoomGenerator, MazeEnv, MazeLevel

CORRIDOR = """
#######
#A...G#
#######
"""


def _state(env: MazeEnv) -> dict[str, torch.Tensor]:
    return {
        "levels": env.levels.to_tensordict(),
        "ids": env.level_ids,
        "pos": env.agent_pos,
        "dir": env.agent_dir,
        "steps": env.step_count,
    }


def _assert_same_state(a, b):
    assert (a["levels"] == b["levels"]).all()
    for k in ("ids", "pos", "dir", "steps"):
        assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize("occlusion", [False, True])
def test_check_env_specs(occlusion):
    env = MazeEnv(3, 15, occlusion=occlusion, seed=0)
    check_env_specs(env)
    env.reset(levels=ClutterGenerator(15, seed=1).sample(3))
    check_env_specs(env)


def test_specs_have_batch_dims_and_level_spec():
    env = MazeEnv(4, 11, view_size=7)
    assert env.observation_spec["image"].shape == (4, 7, 7, 3)
    assert env.observation_spec["image"].dtype == torch.uint8
    assert env.action_spec.shape == (4,)
    assert env.reward_spec.shape == (4, 1)
    assert env.level_spec["walls"].shape == (4, 11, 11)
    assert env.level_spec.is_in(env.levels.to_tensordict())


def test_corridor_walk_reward_and_termination():
    level = MazeLevel.from_text(CORRIDOR)
    env = MazeEnv(1, (3, 7), max_steps=10)
    td = env.reset(levels=level)
    rewards = []
    for _ in range(4):
        td["action"] = torch.tensor([Actions.forward])
        out, td = env.step_and_maybe_reset(td)
        rewards.append(float(out["next", "reward"]))
    assert rewards[:3] == [0.0, 0.0, 0.0]
    assert rewards[3] == pytest.approx(1 - 0.9 * 4 / 10)
    assert bool(out["next", "terminated"]) and bool(out["next", "done"])
    assert not bool(out["next", "truncated"])
    # AutoReplay: the next root state is the same level from its start
    assert env.agent_pos.tolist() == [[1, 1]] and int(env.step_count) == 0


def test_truncation_at_max_steps():
    env = MazeEnv(2, 7, max_steps=5)
    td = env.reset(levels=EmptyRoomGenerator(7, seed=0).sample(2))
    for t in range(5):
        td["action"] = torch.full((2,), Actions.left)  # turning never reaches the goal
        out, td = env.step_and_maybe_reset(td)
        assert bool(out["next", "truncated"].all()) == (t == 4)
        assert not out["next", "terminated"].any()
    assert (env.step_count == 0).all()


def test_reset_loads_levels_and_fresh_unique_ids():
    env = MazeEnv(3, 15, seed=0)
    levels = ClutterGenerator(15, seed=2).sample(3)
    env.reset(levels=levels)
    assert (env.levels.to_tensordict() == levels.to_tensordict()).all()
    first = env.level_ids
    env.reset(levels=levels)
    second = env.level_ids
    assert len(set(first.tolist()) | set(second.tolist())) == 6
    env.reset(levels=levels, level_ids=torch.tensor([7, 8, 9]))
    assert env.level_ids.tolist() == [7, 8, 9]
    td = env.reset()
    assert td["level_id"].tolist() == [7, 8, 9]


def test_partial_reset_touches_only_masked_slots():
    env = MazeEnv(4, 15, seed=0)
    old = ClutterGenerator(15, seed=3).sample(4)
    td = env.reset(levels=old, level_ids=torch.arange(4))
    for _ in range(3):  # move agents away from their starts
        td["action"] = torch.full((4,), Actions.forward)
        _, td = env.step_and_maybe_reset(td)
        td["action"] = torch.full((4,), Actions.right)
        _, td = env.step_and_maybe_reset(td)
    before = _state(env)
    new = ClutterGenerator(15, seed=4).sample(2)
    mask = torch.tensor([[False], [True], [False], [True]])
    out = env.reset(TensorDict({"_reset": mask}, [4]), levels=new, level_ids=torch.tensor([10, 11]))
    after = _state(env)
    for i in (0, 2):
        assert (after["levels"][i] == before["levels"][i]).all()
        assert torch.equal(after["pos"][i], before["pos"][i])
        assert int(after["steps"][i]) == int(before["steps"][i]) == 6
    for j, i in enumerate((1, 3)):
        assert (after["levels"][i] == new[j].to_tensordict()).all()
        assert after["pos"][i].tolist() == new[j].agent_pos.tolist()
        assert int(after["steps"][i]) == 0
    assert env.level_ids.tolist() == [0, 10, 2, 11]
    # TorchRL fills the entries of non-reset slots from the input tensordict (here: padding)
    assert out["level_id"][torch.tensor([1, 3])].tolist() == [10, 11]


def test_auto_replay_restarts_same_level_in_each_slot():
    env = MazeEnv(3, 7, max_steps=7, seed=0)
    levels = ClutterGenerator(7, max_walls=10, seed=5).sample(3)
    env.reset(levels=levels, level_ids=torch.tensor([4, 5, 6]))
    ro = env.rollout(50, break_when_any_done=False, auto_reset=False,
                     tensordict=env.reset(levels=levels, level_ids=torch.tensor([4, 5, 6])))
    assert (ro["level_id"] == torch.tensor([4, 5, 6]).unsqueeze(1)).all()
    assert ro["next", "done"].sum() >= 3 * 7  # every slot ended several episodes
    # the first observation after each done equals the level's start observation
    start_image = env.reset(levels=levels, level_ids=torch.tensor([4, 5, 6]))["image"]
    done = ro["next", "done"].squeeze(-1)
    for i in range(3):
        for t in done[i, :-1].nonzero().squeeze(-1).tolist():
            assert torch.equal(ro["image"][i, t + 1], start_image[i])
    assert (env.levels.to_tensordict() == levels.to_tensordict()).all()


def test_seeded_determinism_same_seed_same_rollout():
    def run(seed):
        env = MazeEnv(5, 15, seed=seed, randomize_start_dir=True)
        env.set_seed(seed)
        torch.manual_seed(seed)  # rollout() samples random actions from the global RNG
        return env.rollout(100, break_when_any_done=False)

    a, b, c = run(1), run(1), run(2)
    assert (a == b).all()
    assert not torch.equal(a["image"], c["image"])


def test_randomize_start_dir_draws_directions_on_load_only():
    level = MazeLevel.from_text(CORRIDOR.replace("G", ".").replace("#A.", "#AG"))
    env = MazeEnv(64, (3, 7), randomize_start_dir=True, seed=0)
    env.reset(levels=level.expand(64).clone())
    dirs = env.levels.agent_dir
    assert set(dirs.tolist()) == {0, 1, 2, 3}
    env.reset()  # replay keeps the drawn directions
    assert torch.equal(env.agent_dir, dirs)
    fixed = MazeEnv(4, (3, 7))
    fixed.reset(levels=level.expand(4).clone())
    assert fixed.agent_dir.tolist() == [0, 0, 0, 0]


def test_default_levels_follow_seed_until_levels_are_loaded():
    a, b = MazeEnv(4, 15, seed=0), MazeEnv(4, 15, seed=123)
    b.set_seed(0)
    assert (a.levels.to_tensordict() == b.levels.to_tensordict()).all()
    mine = ClutterGenerator(15, seed=9).sample(4)
    a.reset(levels=mine)
    a.set_seed(5)  # seeding no longer replaces loaded levels
    assert (a.levels.to_tensordict() == mine.to_tensordict()).all()


def test_works_with_a_torchrl_collector():
    from torchrl.collectors import Collector

    env = MazeEnv(4, 9, max_steps=10, seed=0)
    collector = Collector(env, None, frames_per_batch=64, total_frames=128)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0].shape == (4, 16)
    assert batches[0]["next", "done"].any()


# ---------------------------------------------------------------------- bad input
def _bad(level: MazeLevel, **changes) -> MazeLevel:
    level = level.clone()
    for k, v in changes.items():
        setattr(level, k, v)
    return level


@pytest.fixture
def env_and_levels():
    env = MazeEnv(3, 9, seed=0)
    levels = ClutterGenerator(9, max_walls=10, seed=1).sample(3)
    env.reset(levels=levels, level_ids=torch.arange(3))
    return env, levels


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda lv: _bad(lv, walls=lv.walls.long()), "walls must be bool"),
        (lambda lv: MazeLevel.empty(11, batch_size=[3]), "grid is 11x11, expected 9x9"),
        (lambda lv: _bad(lv, agent_pos=lv.agent_pos.float()), "agent_pos must be int64"),
        (lambda lv: lv[:2], "2 env slots|3 env slots"),
    ],
)
def test_bad_level_shapes_and_dtypes_raise_and_change_nothing(env_and_levels, mutate, match):
    env, levels = env_and_levels
    before = _state(env)
    with pytest.raises(ValueError, match=match):
        env.reset(levels=mutate(levels))
    _assert_same_state(before, _state(env))


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("agent_pos", [9, 1], r"agent_pos \(outside the grid\) for env slots \[1\]"),
        ("agent_pos", [-1, 3], r"agent_pos \(outside the grid\) for env slots \[1\]"),
        ("goal_pos", [4, 20], r"goal_pos \(outside the grid\) for env slots \[1\]"),
        ("agent_pos", [0, 0], r"agent_pos \(inside a wall\) for env slots \[1\]"),
        ("goal_pos", [0, 4], r"goal_pos \(inside a wall\) for env slots \[1\]"),
        ("agent_dir", 4, r"agent_dir \(must be in 0..3\) for env slots \[1\]"),
    ],
)
def test_bad_level_values_name_field_and_slot(env_and_levels, field, value, match):
    env, levels = env_and_levels
    levels = levels.clone()
    getattr(levels, field)[1] = torch.tensor(value)
    before = _state(env)
    with pytest.raises(ValueError, match=match):
        env.reset(levels=levels)
    _assert_same_state(before, _state(env))


def test_agent_on_goal_and_open_border_raise(env_and_levels):
    env, levels = env_and_levels
    before = _state(env)
    on_goal = levels.clone()
    on_goal.agent_pos[2] = on_goal.goal_pos[2]
    with pytest.raises(ValueError, match=r"agent_pos \(on the goal\) for env slots \[2\]"):
        env.reset(levels=on_goal)
    open_border = levels.clone()
    open_border.walls[0, 0, 4] = False
    with pytest.raises(ValueError, match=r"border must be all walls\) for env slots \[0\]"):
        env.reset(levels=open_border)
    # slot numbers are env slots, not positions in the levels batch
    mask = torch.tensor([[False], [False], [True]])
    with pytest.raises(ValueError, match=r"agent_pos \(on the goal\) for env slots \[2\]"):
        env.reset(TensorDict({"_reset": mask}, [3]), levels=on_goal[2:])
    _assert_same_state(before, _state(env))


def test_bad_level_ids_and_kwargs(env_and_levels):
    env, levels = env_and_levels
    with pytest.raises(ValueError, match="level_ids must be int64 of shape"):
        env.reset(levels=levels, level_ids=torch.tensor([1, 2]))
    with pytest.raises(ValueError, match="level_ids given without levels"):
        env.reset(level_ids=torch.tensor([1, 2, 3]))
    with pytest.raises(ValueError, match="must be a MazeLevel"):
        env.reset(levels=levels.to_tensordict())
    with pytest.raises(TypeError, match="unexpected keyword"):
        env.reset(level=levels)


@pytest.mark.parametrize("action", [-1, 7, 100])
def test_out_of_range_action_raises(env_and_levels, action):
    env, _ = env_and_levels
    td = env.reset()
    before = _state(env)
    td["action"] = torch.tensor([0, action, 2])
    with pytest.raises(ValueError, match=r"action out of range 0..6 for env slots \[1\]"):
        env.step(td)
    _assert_same_state(before, _state(env))


def test_float_action_raises(env_and_levels):
    env, _ = env_and_levels
    td = env.reset()
    td["action"] = torch.tensor([0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="integer"):
        env.step(td)


@pytest.mark.parametrize("kwargs", [dict(num_envs=0), dict(size=2), dict(size=102), dict(view_size=4),
                                    dict(max_steps=0)])
def test_bad_constructor_arguments(kwargs):
    with pytest.raises(ValueError):
        MazeEnv(**kwargs)


# ---------------------------------------------------------------------- devices
@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    levels = ClutterGenerator(15, seed=0).sample(8)
    actions = torch.randint(0, 7, (200, 8), generator=torch.Generator().manual_seed(0))
    outs = {}
    for device in ("cpu", "cuda"):
        env = MazeEnv(8, 15, device=device, occlusion=True, max_steps=50)
        td = env.reset(levels=levels)
        images, rewards = [], []
        for a in actions:
            td["action"] = a.to(device)
            out, td = env.step_and_maybe_reset(td)
            images.append(out["next", "image"].cpu())
            rewards.append(out["next", "reward"].cpu())
        outs[device] = (torch.stack(images), torch.stack(rewards))
        assert env.levels.walls.device.type == device
    assert torch.equal(outs["cpu"][0], outs["cuda"][0])
    assert torch.allclose(outs["cpu"][1], outs["cuda"][1])


def test_fast_maybe_reset_equals_torchrl_generic_path():
    """MazeEnv.maybe_reset must give what EnvBase.maybe_reset gives, keys and values."""
    from torchrl.envs import EnvBase

    levels = ClutterGenerator(7, max_walls=8, seed=0).sample(6)
    fast, generic = MazeEnv(6, 7, max_steps=9, seed=0), MazeEnv(6, 7, max_steps=9, seed=0)
    td_f, td_g = fast.reset(levels=levels), generic.reset(levels=levels)
    actions = torch.randint(0, 3, (60, 6), generator=torch.Generator().manual_seed(0))
    resets = 0
    for a in actions:
        for td in (td_f, td_g):
            td["action"] = a
            td["logits"] = torch.randn(6, 7, generator=torch.Generator().manual_seed(1))  # a policy key
            td["hidden"] = TensorDict({"h": torch.ones(6, 3)}, [6])  # nested, e.g. recurrent state
        out_f = fast.step(td_f)
        out_g = generic.step(td_g)
        td_f = fast.maybe_reset(fast._step_mdp(out_f))
        td_g = EnvBase.maybe_reset(generic, generic._step_mdp(out_g))
        resets += int(out_f["next", "done"].any())
        assert set(td_f.keys(True, True)) == set(td_g.keys(True, True))
        assert (td_f == td_g).all(), td_f
        assert (out_f == out_g).all()
    assert resets >= 6


def test_levels_pass_through_a_transformed_env():
    from torchrl.envs import Compose, InitTracker, StepCounter, TransformedEnv

    env = TransformedEnv(MazeEnv(4, 9, max_steps=12, seed=0), Compose(InitTracker(), StepCounter()))
    levels = ClutterGenerator(9, max_walls=10, seed=1).sample(4)
    ids = torch.tensor([5, 6, 7, 8])
    check_env_specs(env)
    torch.manual_seed(0)  # rollout() draws random actions from the global RNG
    ro = env.rollout(30, break_when_any_done=False, tensordict=env.reset(levels=levels, level_ids=ids))
    assert (ro["level_id"] == ids.unsqueeze(1)).all()
    # InitTracker marks the first step and every restart after a done
    done = ro["next", "done"].squeeze(-1)
    assert int(ro["is_init"].sum()) == 4 + int(done[:, :-1].sum())
    assert int(ro["step_count"].max()) <= 11  # truncation at 12 steps restarts the counter
    assert done.sum(1).min() >= 2
    assert (env.base_env.levels.to_tensordict() == levels.to_tensordict()).all()
