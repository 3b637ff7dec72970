"""MazeRollout (issue 14) against TorchRL's env.rollout: the same batch, bit for bit, the same
random draws and the same env state afterwards."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, InitTracker, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tests.rollouts import PoolSource, assert_same
from traced_rl.agents.maze import MazeAgentConfig, make_maze_agent
from traced_rl.envs.level_source import use_level_source
from traced_rl.envs.maze import ClutterGenerator, MazeEnv
from traced_rl.envs.maze.rollout import MazeRollout


def make(num_envs: int, max_steps: int, randomize: bool, seed: int = 0):
    torch.manual_seed(seed)
    agent = make_maze_agent(MazeAgentConfig(heads=(32,)))
    env = TransformedEnv(MazeEnv(num_envs, 9, max_steps=max_steps, randomize_start_dir=randomize, seed=seed),
                         Compose(InitTracker(), agent.primer()))
    return agent, env


def env_state(env):
    s = env.base_env._s
    return {k: getattr(s, k).clone() for k in s.__slots__} | {"rng": env.base_env._rng.get_state()}


def both(num_envs=6, max_steps=7, steps=40, randomize=False, source_seed=None, mode=ExplorationType.RANDOM):
    """(TorchRL's batch, MazeRollout's batch, env states after each, global RNG states after each,
    source draws of each), from the same start."""
    results = []
    for fused in (False, True):
        agent, env = make(num_envs, max_steps, randomize)
        gen = ClutterGenerator(9, max_walls=12, seed=3)
        source = None if source_seed is None else PoolSource(gen.sample(10), source_seed)
        td = env.reset(levels=gen.sample(num_envs), level_ids=torch.arange(num_envs))
        torch.manual_seed(11)
        with torch.no_grad(), set_exploration_type(mode), use_level_source(env, source):
            if fused:
                batch = MazeRollout(env, agent.actor_step)(steps, td)
            else:
                batch = env.rollout(steps, agent.actor_step, tensordict=td, break_when_any_done=False,
                                    auto_reset=False)
        results.append((batch, env_state(env), torch.get_rng_state(), source.draws if source else 0))
    return results


@pytest.mark.parametrize("randomize", [False, True])
@pytest.mark.parametrize("source_seed", [None, 5])
def test_fused_rollout_equals_torchrl_rollout(randomize, source_seed):
    (ref, ref_env, ref_rng, ref_draws), (got, got_env, got_rng, got_draws) = both(randomize=randomize,
                                                                               source_seed=source_seed)
    assert ref["next", "done"].sum() >= 10  # episodes end and slots restart within the rollout
    if source_seed is not None:
        assert ref_draws > 0 and (ref["level_id"] >= 100).any()  # drawn levels were played
    assert_same(ref, got)
    assert got_draws == ref_draws
    assert all(torch.equal(ref_env[k], got_env[k]) for k in ref_env)  # the env left in the same state
    assert torch.equal(ref_rng, got_rng)  # the same number of draws from the global generator


def test_fused_rollout_greedy_and_goal_rewards():
    (ref, *_), (got, *_) = both(max_steps=30, steps=60, mode=ExplorationType.DETERMINISTIC)
    assert_same(ref, got)


def test_fused_rollout_reaches_goals_like_torchrl():
    # an open 5x5 room with a short step limit and many slots: some random walks reach the goal
    (ref, *_), (got, *_) = both(num_envs=32, max_steps=20, steps=50)
    assert (ref["next", "reward"] > 0).any()
    assert_same(ref, got)


def test_fused_rollout_refuses_other_envs_and_bad_starts():
    agent, env = make(2, 5, False)
    with pytest.raises(ValueError, match="TransformedEnv around a MazeEnv"):
        MazeRollout(env.base_env, agent.actor_step)
    other = TransformedEnv(MazeEnv(2, 9), Compose(InitTracker(), agent.primer(), StepCounter()))
    with pytest.raises(ValueError, match="InitTracker, TensorDictPrimer, StepCounter"):
        MazeRollout(other, agent.actor_step)
    with pytest.raises(ValueError, match="needs a policy with act"):
        MazeRollout(env, agent.actor)
    from torchrl.modules import set_recurrent_mode

    assert MazeRollout.mismatch(env, agent.actor_step) is None
    with set_recurrent_mode(True):  # PPO's sequence mode: the step-by-step loop would be wrong
        assert "out of recurrent mode" in MazeRollout.mismatch(env, agent.actor_step)
    rollout = MazeRollout(env, agent.actor_step)
    td = env.reset()
    td["done"][1] = True
    with pytest.raises(ValueError, match=r"no slot done\); got done slots \[1\]"):
        rollout(4, td)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        rollout(0, env.reset())
    with pytest.raises(ValueError, match="max_steps must be >= 1"):
        rollout.first_episodes(0, env.reset())
    with pytest.raises(ValueError, match=r"got done slots \[1\]"):
        rollout.first_episodes(4, td)


def assert_same_state(x, y, where="state"):
    if isinstance(x, dict):
        assert x.keys() == y.keys(), where
        for k in x:
            assert_same_state(x[k], y[k], f"{where}.{k}")
    elif isinstance(x, torch.Tensor):
        assert torch.equal(x, y), where
    elif isinstance(x, TensorDictBase):
        assert_same_state(x.to_dict(), y.to_dict(), where)
    elif isinstance(x, (list, tuple)):
        assert len(x) == len(y), where
        for i, (u, v) in enumerate(zip(x, y, strict=True)):
            assert_same_state(u, v, f"{where}[{i}]")
    else:
        assert x == y, where


@pytest.mark.parametrize("algo,preset", [("accel", "reference"), ("plr", "paper")])
def test_recipe_trains_the_same_with_and_without_the_fused_rollout(algo, preset):
    """collector.fused only changes how the batches are collected: the same buffer, the same
    student after a few PPO updates (replay with per-episode draws, children, new levels)."""
    from tests.recipes import recipe_config
    from traced_rl.train.maze import build_maze_run

    runs = {}
    for fused in (False, True):
        cfg = recipe_config("traced_maze", f"algo={algo}", f"preset={preset}", "collector.num_envs=4",
                            "collector.rollout_length=32", "level_buffer.capacity=8", f"collector.fused={fused}")
        run = build_maze_run(cfg)
        assert (run.loop._rollout is not None) == fused
        while run.ppo.num_updates < 3:
            run.loop.cycle()
        runs[fused] = run
    a, b = runs[False], runs[True]
    assert a.loop.counters.env_steps == b.loop.counters.env_steps
    for (name, p), q in zip(a.agent.operator.named_parameters(), b.agent.operator.parameters(), strict=True):
        assert torch.equal(p, q), name
    assert a.buffer.stats() == b.buffer.stats() and len(a.buffer) == len(b.buffer) > 0
    filled = torch.arange(len(a.buffer))
    assert_same_state(a.buffer.levels(filled).to_dict(), b.buffer.levels(filled).to_dict())
    state_a, state_b = a.buffer.state_dict(), b.buffer.state_dict()
    state_a.pop("storage"), state_b.pop("storage")  # its unfilled rows are uninitialised memory
    assert_same_state(state_a, state_b)
    for run in runs.values():
        run.close()
