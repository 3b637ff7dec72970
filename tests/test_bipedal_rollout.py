"""BipedalRollout (issue 14) against TorchRL's env.rollout with gymnasium's own step: the same
batch, bit for bit, the same random draws, the same env and return-scaling state afterwards;
ParamBipedalWalker.step_floats against gymnasium's step; BipedalActorStep against the actor."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tests.rollouts import PoolSource, assert_same
from traced_rl.agents.bipedal import BipedalActorStep, make_bipedal_agent
from traced_rl.envs.bipedal import BipedalLevelEnv, FullGenerator
from traced_rl.envs.bipedal.rollout import BipedalRollout
from traced_rl.envs.bipedal.walker import ParamBipedalWalker
from traced_rl.envs.level_source import use_level_source
from traced_rl.envs.transforms import ReturnScaling


# ----------------------------------------------------------------------------- the walker
def test_step_floats_equals_gymnasium_step():
    levels = FullGenerator(seed=4).sample(3)
    rng = np.random.default_rng(0)
    ends = 0
    for params, seed in zip(levels.params.tolist(), levels.seed.tolist(), strict=True):
        ref, got = ParamBipedalWalker(params, seed), ParamBipedalWalker(params, seed)
        ref.reset(), got.reset()
        actions = rng.uniform(-1.5, 1.5, (300, 4))
        actions[:5] = [[0.0, -0.0, 1.0, -1.0], [0.5, 0.0, -0.0, 2.0], [-2.0, 1.0, 0.0, -1.0],
                       [1e-30, -1e-30, 0.999, -0.999], [0.0, 0.0, 0.0, 0.0]]
        actions[100:160] = [1.0, -1.0, 1.0, 1.0]  # tips it over
        for a in actions.tolist():
            r_obs, r_rew, r_term, r_trunc, _ = ref.step(a)
            g_obs, g_rew, g_term, g_trunc, _ = got.step_floats(a)
            assert g_obs.dtype == r_obs.dtype and np.array_equal(g_obs, r_obs)
            assert float(g_rew) == float(r_rew) and g_term == r_term and g_trunc == r_trunc
            assert tuple(got.hull.position) == tuple(ref.hull.position)
            if r_term:
                ends += 1
                ref.reset(), got.reset()
    assert ends > 0  # falls (reward -100) were compared too


def test_step_floats_passes_other_actions_to_gymnasium():
    w = ParamBipedalWalker()
    w.reset()
    obs, *_ = w.step_floats(np.array([0.1, 0.2, 0.3, 0.4], dtype=np.float32))  # numpy: gymnasium's step
    assert obs.shape == (24,)


# ----------------------------------------------------------------------------- the actor
def test_actor_step_equals_the_probabilistic_actor():
    torch.manual_seed(0)
    agent = make_bipedal_agent()
    with torch.no_grad():
        agent.log_std.copy_(torch.tensor([0.3, -0.5, 0.0, 1.0]))
    obs = torch.randn(5, 24)
    torch.manual_seed(7)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        ref = agent.actor(TensorDict(observation=obs, batch_size=[5]))
    ref_rng = torch.get_rng_state()
    torch.manual_seed(7)
    with torch.no_grad():
        loc, scale, action, log_prob = BipedalActorStep(agent.policy_net)(obs)
    assert torch.equal(torch.get_rng_state(), ref_rng)
    for key, value in (("loc", loc), ("scale", scale), ("action", action), ("action_log_prob", log_prob)):
        assert value.dtype == ref[key].dtype and value.shape == ref[key].shape, key
        assert torch.equal(value, ref[key]), key
    with pytest.raises(ValueError, match="BipedalActorStep needs"):
        BipedalActorStep(agent.value_net)


# ----------------------------------------------------------------------------- the rollout
def make(num_envs: int, max_steps: int, scaling: bool, gymnasium_step: bool, frozen: bool = False):
    torch.manual_seed(0)
    agent = make_bipedal_agent()
    with torch.no_grad():  # a policy that tips the walker over now and then (falls: reward -100)
        agent.policy_net[0][-1].bias.copy_(torch.tensor([2.0, -2.0, 2.0, 2.0]))
    base = BipedalLevelEnv(num_envs, max_steps=max_steps, seed=1)
    base.gymnasium_step = gymnasium_step
    env = TransformedEnv(base)
    if scaling:
        env.append_transform(ReturnScaling(frozen=frozen))
    return agent, env


def env_state(env):
    base = env.base_env
    s = base._s
    state = {k: torch.as_tensor(getattr(s, k)).clone() for k in ("params", "seeds", "level_ids", "steps", "obs",
                                                                     "reward", "terminated")}
    state["next_level_id"] = torch.tensor(s.next_level_id)
    state["hull"] = torch.tensor([tuple(w.hull.position) + (w.hull.angle,) for w in base.walkers], dtype=torch.float64)
    for t in env.transform:
        state.update({f"scaling.{k}": v.clone() for k, v in t.state_dict().items()})
    return state


def both(num_envs=3, max_steps=60, steps=150, scaling=True, source_seed=None, frozen=False,
         mode=ExplorationType.RANDOM, rollouts=2):
    """For TorchRL's env.rollout (gymnasium's step) and BipedalRollout (step_floats), from the
    same start: the batches of ``rollouts`` rollouts, env states, RNG states, source draws."""
    results = []
    for fused in (False, True):
        agent, env = make(num_envs, max_steps, scaling, gymnasium_step=not fused, frozen=frozen)
        gen = FullGenerator(seed=3)
        source = None if source_seed is None else PoolSource(gen.sample(10), source_seed)
        torch.manual_seed(11)
        batches = []
        for _ in range(rollouts):  # the return scaling's state carries over
            td = env.reset(levels=gen.sample(num_envs), level_ids=torch.arange(num_envs))
            with torch.no_grad(), set_exploration_type(mode), use_level_source(env, source):
                if fused:
                    batches.append(BipedalRollout(env, agent)(steps, td))
                else:
                    batches.append(env.rollout(steps, agent.actor, tensordict=td, break_when_any_done=False,
                                               auto_reset=False))
        results.append((batches, env_state(env), torch.get_rng_state(), source.draws if source else 0))
    return results


@pytest.mark.parametrize("scaling", [False, True])
@pytest.mark.parametrize("source_seed", [None, 5])
def test_fused_rollout_equals_torchrl_rollout(scaling, source_seed):
    (refs, ref_env, ref_rng, ref_draws), (gots, got_env, got_rng, got_draws) = both(scaling=scaling,
                                                                                 source_seed=source_seed)
    ref = refs[0]
    assert ref["next", "truncated"].sum() >= 3  # time limits within the rollout
    assert (ref["next", "terminated"] & (ref["next", "reward_raw" if scaling else "reward"] == -100)).any()  # falls
    if source_seed is not None:
        assert ref_draws > 0 and (ref["level_id"] >= 100).any()  # drawn levels were played
    if scaling:
        assert (ref["next", "reward"] != ref["next", "reward_raw"]).any()
    for r, g in zip(refs, gots, strict=True):
        assert_same(r, g)
    assert got_draws == ref_draws
    assert ref_env.keys() == got_env.keys()
    for k in ref_env:
        assert torch.equal(ref_env[k], got_env[k]), k  # the env and the scaling left in the same state
    assert torch.equal(ref_rng, got_rng)  # the same number of draws from the global generator


def test_fused_rollout_with_frozen_scaling_and_long_episodes():
    (refs, ref_env, ref_rng, _), (gots, got_env, got_rng, _) = both(max_steps=2000, steps=50, frozen=True,
                                                                    rollouts=1)
    assert_same(refs[0], gots[0])
    assert all(torch.equal(ref_env[k], got_env[k]) for k in ref_env) and torch.equal(ref_rng, got_rng)


def test_fused_rollout_is_torchrl_under_deterministic_exploration():
    (refs, *_), (gots, *_) = both(steps=40, mode=ExplorationType.DETERMINISTIC, rollouts=1)
    assert_same(refs[0], gots[0])


def test_fused_rollout_refuses_other_envs_and_bad_starts():
    agent, env = make(2, 20, True, False)
    with pytest.raises(ValueError, match="TransformedEnv around a BipedalLevelEnv"):
        BipedalRollout(env.base_env, agent)
    other = TransformedEnv(BipedalLevelEnv(2), StepCounter())
    with pytest.raises(ValueError, match="no transform or one ReturnScaling; got StepCounter"):
        BipedalRollout(other, agent)
    keyed = TransformedEnv(BipedalLevelEnv(2), ReturnScaling(raw_key="raw"))
    with pytest.raises(ValueError, match="default keys"):
        BipedalRollout(keyed, agent)
    rollout = BipedalRollout(env, agent)
    td = env.reset()
    td["done"][1] = True
    with set_exploration_type(ExplorationType.RANDOM), pytest.raises(ValueError, match=r"got done slots \[1\]"):
        rollout(4, td)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        rollout(0, env.reset())


# ----------------------------------------------------------------------------- the recipe
@pytest.mark.parametrize("algo,preset", [("accel", "reference"), ("traced", "paper")])
def test_recipe_trains_the_same_with_and_without_the_fused_rollout(algo, preset):
    """collector.fused only changes how batches are collected: the same student, return
    scaling and level buffer after a few PPO updates (replay with per-episode draws, children)."""
    from tests.recipes import recipe_config
    from traced_rl.train.bipedal import build_bipedal_run

    runs = {}
    for fused in (False, True):
        cfg = recipe_config("traced_bipedal", f"algo={algo}", f"preset={preset}", "collector.num_envs=2",
                            "collector.rollout_length=48", "env.max_steps=40", "level_buffer.capacity=4",
                            "level_buffer.num_parents=2", "scores.atpl_background=false", "eval.interval=0",
                            "logger.backend=none", "checkpoint.interval=0", f"collector.fused={fused}")
        run = build_bipedal_run(cfg)
        assert isinstance(run.loop._rollout, BipedalRollout) == fused
        run.env.base_env.gymnasium_step = not fused  # the reference: TorchRL's path as it was
        while run.ppo.num_updates < 3:
            run.loop.cycle()
        runs[fused] = run
    a, b = runs[False], runs[True]
    assert a.loop.counters.env_steps == b.loop.counters.env_steps
    for (name, p), q in zip(a.agent.module.named_parameters(), b.agent.module.parameters(), strict=True):
        assert torch.equal(p, q), name
    for (name, x), y in zip(a.return_scaling.state_dict().items(), b.return_scaling.state_dict().values(),
                            strict=True):
        assert torch.equal(x, y), name
    assert a.buffer.stats() == b.buffer.stats() and len(a.buffer) == len(b.buffer) > 0
    filled = torch.arange(len(a.buffer))
    la, lb = a.buffer.levels(filled), b.buffer.levels(filled)
    assert torch.equal(la.params, lb.params) and torch.equal(la.seed, lb.seed)
    assert torch.equal(a.buffer.level_ids(filled), b.buffer.level_ids(filled))
    for run in runs.values():
        run.close()


def test_recipe_keeps_torchrl_rollout_for_worker_processes():
    from tests.recipes import recipe_config
    from traced_rl.train.bipedal import build_bipedal_run

    assert recipe_config("traced_bipedal")["collector"]["fused"] is True
    cfg = recipe_config("traced_bipedal", "env.workers=2", "scores.atpl_background=false",
                        "logger.backend=none")
    run = build_bipedal_run(cfg)
    try:
        assert run.loop._rollout is None  # ParallelEnv: TorchRL's env.rollout
    finally:
        run.close()
    with pytest.raises(ValueError, match="collector.fused"):
        build_bipedal_run(recipe_config("traced_bipedal", "collector.fused=3"))
