"""The BipedalWalker student, PPO's feed-forward options and the return normalisation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from traced_rl.agents import MazeAgentConfig, make_maze_agent
from traced_rl.agents.bipedal import BipedalAgentConfig, make_bipedal_agent
from traced_rl.agents.ppo import BIPEDAL_PPO, PPO, PPOConfig
from traced_rl.envs.transforms import ReturnScaling

# tiny MLP matmuls: with another process on the cores, 2 intra-op threads are ~40x slower


class ToyEnv(EnvBase):
    """A batched continuous-control env with scripted rewards and episode ends.

    ``observation [n, obs_dim]`` is random, ``action [n, act_dim]`` unbounded; step ``t``
    (counted over the env's life) returns ``rewards[t] [n]`` and ends the episodes where
    ``dones[t] [n]`` is set (as terminations).
    """

    def __init__(self, rewards: torch.Tensor, dones: torch.Tensor, obs_dim: int = 24, act_dim: int = 4):
        n = rewards.shape[1]
        super().__init__(batch_size=torch.Size([n]))
        self.rewards, self.dones, self.t = rewards, dones, 0
        self.observation_spec = Composite(observation=Unbounded((n, obs_dim)), shape=(n,))
        self.action_spec = Unbounded((n, act_dim))
        self.reward_spec = Unbounded((n, 1))
        bool_spec = Categorical(2, (n, 1), dtype=torch.bool)
        self.done_spec = Composite(done=bool_spec, terminated=bool_spec.clone(), truncated=bool_spec.clone(),
                                   shape=(n,))
        self.obs_dim = obs_dim

    def _obs(self) -> dict:
        n = self.batch_size[0]
        false = torch.zeros(n, 1, dtype=torch.bool)
        return {"observation": torch.randn(n, self.obs_dim), "done": false, "terminated": false.clone(),
                "truncated": false.clone()}

    def _reset(self, tensordict):
        return TensorDict(self._obs(), self.batch_size)

    def _step(self, tensordict):
        out = self._obs()
        done = self.dones[self.t].reshape(-1, 1).clone()
        out.update(reward=self.rewards[self.t].reshape(-1, 1).float(), done=done, terminated=done.clone())
        self.t += 1
        return TensorDict(out, self.batch_size)

    def _set_seed(self, seed):
        return seed


def _linears(module) -> list[torch.nn.Linear]:
    return [m for m in module.modules() if isinstance(m, torch.nn.Linear)]


# ------------------------------------------------------------------------------ the student
def test_parameter_count_and_layer_shapes():
    agent = make_bipedal_agent()
    # actor 24*64+64 + 64*64+64 + 64*4+4 + log-std 4; critic 24*64+64 + 64*64+64 + 64+1
    assert sum(p.numel() for p in agent.module.parameters()) == 6024 + 5825 == 11849
    assert [tuple(m.weight.shape) for m in _linears(agent.actor)] == [(64, 24), (64, 64), (4, 64)]
    assert [tuple(m.weight.shape) for m in _linears(agent.critic)] == [(64, 24), (64, 64), (1, 64)]
    assert {id(p) for p in agent.actor.parameters()}.isdisjoint({id(p) for p in agent.critic.parameters()})
    acts = [type(m) for m in agent.value_net]
    assert acts == [torch.nn.Linear, torch.nn.Tanh, torch.nn.Linear, torch.nn.Tanh, torch.nn.Linear]


@torch.no_grad()
def test_initialisation_follows_the_official_code():
    torch.manual_seed(0)
    agent = make_bipedal_agent()
    for net in (agent.actor, agent.critic):
        first, second, out = _linears(net)
        # orthogonal with gain √2: columns of the tall 64x24 layer, rows and columns of the square one
        assert torch.allclose(first.weight.T @ first.weight, 2.0 * torch.eye(24), atol=1e-5)
        assert torch.allclose(second.weight @ second.weight.T, 2.0 * torch.eye(64), atol=1e-5)
        assert all(float(m.bias.abs().max()) == 0 for m in (first, second, out))
    mean = _linears(agent.actor)[-1].weight
    assert torch.allclose(mean @ mean.T, torch.eye(4), atol=1e-5)  # gain 1
    value = _linears(agent.critic)[-1].weight
    assert float(value.norm()) == pytest.approx(math.sqrt(2), abs=1e-5)  # gain √2, the official critic_linear
    other = make_bipedal_agent(BipedalAgentConfig(critic_out_gain=1.0))
    assert float(_linears(other.critic)[-1].weight.norm()) == pytest.approx(1.0, abs=1e-5)


@torch.no_grad()
def test_log_std_starts_at_zero_and_is_state_independent():
    agent = make_bipedal_agent()
    assert agent.log_std.shape == (4,) and agent.log_std.requires_grad
    assert torch.equal(agent.log_std, torch.zeros(4))
    assert any(p is agent.log_std for p in agent.actor.parameters())
    agent.log_std.copy_(torch.tensor([-1.0, 0.0, 0.5, 0.2]))
    td = agent.actor(TensorDict({"observation": 3 * torch.randn(7, 24)}, [7]))
    assert torch.allclose(td["scale"], torch.tensor([-1.0, 0.0, 0.5, 0.2]).exp().expand(7, 4))
    assert td["loc"].std(0).min() > 0  # the mean does depend on the state


@torch.no_grad()
def test_deterministic_mode_returns_the_mean_and_sampling_has_the_right_std():
    torch.manual_seed(0)
    agent = make_bipedal_agent()
    agent.log_std.copy_(torch.tensor([-1.0, 0.0, 0.5, -2.0]))
    obs = torch.randn(24).expand(40000, 24)  # one state, many draws
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = agent.actor(TensorDict({"observation": obs}, [40000]))
    assert torch.equal(det["action"], det["loc"])
    with set_exploration_type(ExplorationType.RANDOM):
        rnd = agent.actor(TensorDict({"observation": obs}, [40000]))
    noise = rnd["action"] - rnd["loc"]  # raw, unsquashed sample
    assert torch.allclose(noise.std(0), agent.log_std.exp(), rtol=0.03)
    assert noise.mean(0).abs().max() < 0.03
    expect = torch.distributions.Normal(rnd["loc"], rnd["scale"]).log_prob(rnd["action"]).sum(-1)
    assert torch.allclose(rnd["action_log_prob"], expect, atol=1e-5)
    assert rnd["action"].abs().max() > 1  # not squashed, not clipped: the env clips


@pytest.mark.parametrize("mode", ["random", "deterministic"])
def test_actor_drives_env_rollout(mode):
    torch.manual_seed(0)
    agent = make_bipedal_agent()
    env = ToyEnv(torch.randn(20, 3), torch.rand(20, 3) < 0.2)
    with torch.no_grad(), set_exploration_type(ExplorationType(mode)):
        ro = env.rollout(20, agent.actor, break_when_any_done=False)
    assert ro.batch_size == (3, 20)
    assert ro["action"].shape == (3, 20, 4) and ro["action_log_prob"].shape == (3, 20)
    assert torch.equal(ro["action"], ro["loc"]) == (mode == "deterministic")
    values = agent.critic(ro.clone())["state_value"]
    assert values.shape == (3, 20, 1)


# ------------------------------------------------------------------------------ PPO
def _batch(agent, n: int = 4, t: int = 64, seed: int = 0) -> TensorDict:
    """A hand-built ``[n, t]`` batch as a rollout would give it, plus ``step_id``."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, t + 1, 24, generator=g)
    done = torch.rand(n, t, 1, generator=g) < 0.05
    td = TensorDict({"observation": obs[:, :-1], "step_id": torch.arange(n * t).view(n, t),
                     "next": {"observation": obs[:, 1:], "reward": torch.randn(n, t, 1, generator=g),
                              "done": done, "terminated": done.clone(),
                              "truncated": torch.zeros(n, t, 1, dtype=torch.bool)}}, [n, t])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        agent.actor(td)
    return td


def _record(ppo: PPO) -> tuple[list, list]:
    """Count optimizer steps and keep every minibatch the loss sees."""
    steps, seen = [], []
    step, loss = ppo.optimizer.step, ppo.loss

    def counting_step(*args, **kwargs):
        steps.append(1)
        return step(*args, **kwargs)

    class Recorder(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.inner = loss
            self.tensor_keys = loss.tensor_keys

        def forward(self, td):
            seen.append(td.clone())
            return self.inner(td)

    ppo.optimizer.step = counting_step
    ppo.loss = Recorder()
    return steps, seen


def test_ppo_over_steps_takes_epochs_times_minibatches_steps_of_random_steps():
    torch.manual_seed(0)
    agent = make_bipedal_agent()
    cfg = dataclasses.replace(BIPEDAL_PPO, epochs=3, minibatches=8)
    ppo = PPO(agent.actor, agent.critic, cfg)
    batch = _batch(agent)
    ppo.advantages(batch)
    before = [p.detach().clone() for p in ppo.params]
    stored = batch.clone()
    steps, seen = _record(ppo)
    metrics = ppo.update(batch)
    assert len(steps) == 3 * 8 and ppo.num_updates == 1
    assert all(mb.batch_size == (32,) for mb in seen)  # 256 steps / 8
    for epoch in range(3):  # every epoch is a random partition of all the steps
        ids = torch.cat([mb["step_id"] for mb in seen[8 * epoch: 8 * epoch + 8]])
        assert torch.equal(ids.sort().values, torch.arange(256))
        assert not torch.equal(ids, torch.arange(256))
    assert all(not torch.equal(p, q) for p, q in zip(before, ppo.params, strict=True))
    assert set(metrics) == {"loss_objective", "loss_critic", "entropy", "kl_approx", "clip_fraction", "grad_norm",
                            "explained_variance"}
    assert all(math.isfinite(v) for v in metrics.values())
    assert (batch == stored).all()  # the caller's batch is untouched (advantages stay raw)
    # step=False: gradients computed and thrown away, nothing moves
    after = [p.detach().clone() for p in ppo.params]
    steps.clear()
    ppo.update(batch, step=False)
    assert not steps and ppo.num_updates == 1
    assert all(torch.equal(p, q) for p, q in zip(after, ppo.params, strict=True))


def test_bipedal_ppo_minibatches_of_256_steps():
    agent = make_bipedal_agent()
    ppo = PPO(agent.actor, agent.critic, BIPEDAL_PPO)
    batch = _batch(agent, 4, 2048)
    ppo.advantages(batch)
    steps, seen = _record(ppo)
    ppo.update(batch)
    assert len(steps) == 5 * 32 and {tuple(mb.batch_size) for mb in seen} == {(256,)}


def test_batch_advantage_normalisation_is_over_the_whole_batch():
    agent = make_bipedal_agent()
    ppo = PPO(agent.actor, agent.critic, dataclasses.replace(BIPEDAL_PPO, epochs=1, minibatches=4))
    batch = _batch(agent)
    ppo.advantages(batch)
    adv = batch["advantage"].reshape(-1)
    expect = (adv - adv.mean()) / (adv.std() + 1e-5)  # the official rule, unbiased std
    _, seen = _record(ppo)
    ppo.update(batch, step=False)
    for mb in seen:
        assert torch.allclose(mb["advantage"].reshape(-1), expect[mb["step_id"]], atol=1e-6)
    assert not ppo.loss.inner.normalize_advantage  # not normalised a second time per minibatch


def test_gae_runs_on_the_rows_before_flattening():
    agent = make_bipedal_agent()
    cfg = dataclasses.replace(BIPEDAL_PPO, gamma=0.9, lmbda=0.8)
    batch = PPO(agent.actor, agent.critic, cfg).advantages(_batch(agent, 3, 20))
    with torch.no_grad():
        v = agent.critic(batch.select("observation").clone())["state_value"].squeeze(-1)
        nv = agent.critic(batch["next"].select("observation").clone())["state_value"].squeeze(-1)
    r = batch["next", "reward"].squeeze(-1)
    term = batch["next", "terminated"].squeeze(-1).float()
    done = batch["next", "done"].squeeze(-1).float()
    adv = torch.zeros(3, 20)
    for row in range(3):  # oracle: the backward GAE recursion, row by row
        running = 0.0
        for t in reversed(range(20)):
            delta = r[row, t] + 0.9 * nv[row, t] * (1 - term[row, t]) - v[row, t]
            running = delta + 0.9 * 0.8 * (1 - done[row, t]) * running
            adv[row, t] = running
    assert torch.allclose(batch["advantage"].squeeze(-1), adv, atol=1e-5)


@pytest.mark.parametrize("value_loss,expected", [
    # value 0, targets [0.5, -2, 3, 0.1]; value_coef 0.5
    ("smooth_l1", 0.5 * (0.5 * 0.25 + (2 - 0.5) + (3 - 0.5) + 0.5 * 0.01) / 4),  # Huber, β = 1
    ("l2", 0.5 * 0.5 * (0.25 + 4 + 9 + 0.01) / 4),  # ½ (V − R)², as the official code
])
def test_value_loss_on_a_hand_computed_example(value_loss, expected):
    agent = make_bipedal_agent()
    with torch.no_grad():
        _linears(agent.critic)[-1].weight.zero_()  # V ≡ bias = 0
    ppo = PPO(agent.actor, agent.critic, PPOConfig(value_loss=value_loss, clip_value=None, value_coef=0.5))
    td = _batch(agent, 1, 4)
    td["value_target"] = torch.tensor([0.5, -2.0, 3.0, 0.1]).view(1, 4, 1)
    td["advantage"] = torch.randn(1, 4, 1)
    td["state_value"] = torch.full((1, 4, 1), 7.0)  # would matter only with value clipping
    out = ppo.loss(td)
    assert float(out["loss_critic"].detach()) == pytest.approx(expected, rel=1e-6)
    assert "value_clip_fraction" not in out.keys()


def test_entropy_bonus_of_the_diagonal_gaussian():
    agent = make_bipedal_agent()
    cfg = dataclasses.replace(BIPEDAL_PPO, epochs=1, minibatches=1)
    ppo = PPO(agent.actor, agent.critic, cfg)
    batch = ppo.advantages(_batch(agent))
    out = ppo.loss(batch.reshape(-1))
    entropy = 4 * 0.5 * math.log(2 * math.pi * math.e)  # std 1 in 4 dims
    assert float(out["entropy"]) == pytest.approx(entropy, rel=1e-6)
    assert float(out["loss_entropy"].detach()) == pytest.approx(-1e-3 * entropy, rel=1e-6)
    assert ppo.update(batch, step=False)["entropy"] == pytest.approx(entropy, rel=1e-6)
    # the maze default (entropy 0) logs no entropy, as before
    assert "entropy" not in PPO(agent.actor, agent.critic, PPOConfig()).loss(batch.clone()).keys()


def test_steps_minibatches_refuse_recurrent_students_and_bad_splits():
    maze = make_maze_agent(MazeAgentConfig(hidden_size=16, heads=(8,)))
    with pytest.raises(ValueError, match="minibatch_over"):
        PPO(maze.actor, maze.critic, PPOConfig(minibatch_over="steps"))
    agent = make_bipedal_agent()
    ppo = PPO(agent.actor, agent.critic, dataclasses.replace(BIPEDAL_PPO, minibatches=3))
    batch = ppo.advantages(_batch(agent))
    before = [p.detach().clone() for p in ppo.params]
    with pytest.raises(ValueError, match="256 steps cannot be split into 3 minibatches"):
        ppo.update(batch)
    assert all(torch.equal(p, q) for p, q in zip(before, ppo.params, strict=True)) and ppo.num_updates == 0


@pytest.mark.parametrize("kwargs,field", [
    (dict(value_loss="huber"), "value_loss"), (dict(minibatch_over="episodes"), "minibatch_over"),
    (dict(normalize_advantage_over="epoch"), "normalize_advantage_over"), (dict(clip_value=0.0), "clip_value"),
    (dict(entropy_coef=-1e-3), "entropy_coef"), (dict(minibatches=0), "minibatches"),
])
def test_bad_ppo_config(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PPOConfig(**kwargs)


@pytest.mark.parametrize("kwargs,field", [
    (dict(obs_dim=0), "obs_dim"), (dict(action_dim=-1), "action_dim"), (dict(hidden=()), "hidden"),
    (dict(hidden=(64, 0)), "hidden"), (dict(critic_out_gain=0.0), "critic_out_gain"),
    (dict(log_std_init=float("nan")), "log_std_init"),
])
def test_bad_agent_config(kwargs, field):
    with pytest.raises(ValueError, match=field):
        BipedalAgentConfig(**kwargs)


# ------------------------------------------------------------------------------ ReturnScaling
def _scaled_rollout(rewards, dones, transform=None, steps=None):
    transform = transform or ReturnScaling()
    env = TransformedEnv(ToyEnv(rewards, dones, obs_dim=2, act_dim=1), transform)
    ro = env.rollout(steps or rewards.shape[0], break_when_any_done=False)
    return ro, transform


def test_return_scaling_by_hand_three_steps_two_envs():
    rewards = torch.tensor([[1.0, -1.0], [2.0, 0.0], [3.0, 4.0]])  # [T, n]
    dones = torch.tensor([[False, False], [True, False], [False, False]])  # env 0 ends at step 2
    ro, t = _scaled_rollout(rewards, dones)
    g, eps = 0.99, 1e-8
    # step 1: R = [1, -1], batch mean 0, var 1 -> (μ, σ², n) = (0, 1, 2.0001)
    n1, mu1, var1 = 2.0001, 0.0, (1e-4 * 1 + 2 * 1) / 2.0001
    # step 2: R = [0.99 + 2, -0.99] = [2.99, -0.99], batch mean 1, var 1.99² = 3.9601
    n2 = n1 + 2
    mu2 = mu1 + (1 - mu1) * 2 / n2
    var2 = (var1 * n1 + 3.9601 * 2 + (1 - mu1) ** 2 * n1 * 2 / n2) / n2
    # env 0 ended: its return restarts. step 3: R = [3, -0.99·0.99 + 4] = [3, 3.0199]
    r3 = [3.0, -0.99 * g + 4.0]
    bm3, bv3 = sum(r3) / 2, ((r3[0] - r3[1]) / 2) ** 2
    n3 = n2 + 2
    mu3 = mu2 + (bm3 - mu2) * 2 / n3
    var3 = (var2 * n2 + bv3 * 2 + (bm3 - mu2) ** 2 * n2 * 2 / n3) / n3
    expect = torch.tensor([[1 / math.sqrt(var1 + eps), 2 / math.sqrt(var2 + eps), 3 / math.sqrt(var3 + eps)],
                           [-1 / math.sqrt(var1 + eps), 0.0, 4 / math.sqrt(var3 + eps)]])
    assert ro["next", "reward"].shape == (2, 3, 1)  # a no-op shape-wise
    assert torch.allclose(ro["next", "reward"].squeeze(-1), expect, atol=1e-6)
    assert torch.equal(ro["next", "reward_raw"].squeeze(-1), rewards.T)  # the raw reward is kept
    assert float(t.ret_count) == pytest.approx(n3, abs=1e-12)
    assert float(t.ret_mean) == pytest.approx(mu3, abs=1e-12)
    assert float(t.ret_var) == pytest.approx(var3, abs=1e-12)
    assert torch.allclose(t.returns.squeeze(-1), torch.tensor(r3, dtype=torch.float64))
    assert var1 == pytest.approx(1.0) and mu2 == pytest.approx(0.49998750031)  # sanity of the hand sums


def _numpy_reference(rewards: np.ndarray, dones: np.ndarray, gamma=0.99, clip=10.0, eps=1e-8):
    """The official rule written plainly with numpy: ``[T, n]`` -> scaled ``[T, n]``."""
    mean, var, count = 0.0, 1.0, 1e-4
    ret = np.zeros(rewards.shape[1])
    out = np.zeros_like(rewards)
    for t in range(rewards.shape[0]):
        ret = ret * gamma + rewards[t]
        b_mean, b_var, b = ret.mean(), ret.var(), ret.size
        delta, total = b_mean - mean, count + b
        mean = mean + delta * b / total
        var = (var * count + b_var * b + delta ** 2 * count * b / total) / total
        count = total
        out[t] = np.clip(rewards[t] / np.sqrt(var + eps), -clip, clip)
        ret[dones[t]] = 0.0
    return out, (mean, var, count, ret)


def test_return_scaling_matches_a_numpy_reimplementation_and_clips():
    g = torch.Generator().manual_seed(0)
    rewards = torch.randn(300, 3, generator=g) * 0.1
    rewards[150:153] = 300.0  # a jump far beyond the running std: clipped to +10
    dones = torch.rand(300, 3, generator=g) < 0.05
    ro, t = _scaled_rollout(rewards, dones)
    ref, (mean, var, count, ret) = _numpy_reference(rewards.double().numpy(), dones.numpy())
    got = ro["next", "reward"].squeeze(-1).T.double().numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)
    assert got.max() == pytest.approx(10.0) and (got == 10.0).sum() >= 3
    np.testing.assert_allclose([float(t.ret_mean), float(t.ret_var), float(t.ret_count)], [mean, var, count],
                               rtol=1e-12)
    np.testing.assert_allclose(t.returns.squeeze(-1).numpy(), ret, rtol=1e-12)


def test_return_scaling_state_dict_restores_exactly_and_frozen_stops_updates():
    g = torch.Generator().manual_seed(1)
    rewards, dones = torch.randn(40, 2, generator=g), torch.rand(40, 2, generator=g) < 0.1
    full, _ = _scaled_rollout(rewards, dones)
    _, first = _scaled_rollout(rewards[:25], dones[:25])
    resumed = ReturnScaling()
    resumed.load_state_dict(first.state_dict())  # a fresh transform: the lazy returns buffer takes its shape
    assert torch.equal(resumed.returns, first.returns)
    # carry on from step 25 without resetting the running returns (a plain step loop, not rollout)
    env = TransformedEnv(ToyEnv(rewards[25:], dones[25:], obs_dim=2, act_dim=1), resumed)
    td = env.reset()
    resumed.load_state_dict(first.state_dict())  # undo the reset's zeroing: resume mid-episode
    rest = []
    for _ in range(15):
        td = env.rand_step(td)
        rest.append(td["next", "reward"])
        td = step_mdp(td)
    assert torch.equal(torch.stack(rest, 1), full["next", "reward"][:, 25:])
    frozen = ReturnScaling(frozen=True)
    ro, _ = _scaled_rollout(rewards, dones, frozen)
    assert float(frozen.ret_count) == 1e-4 and float(frozen.ret_var) == 1.0
    assert torch.allclose(ro["next", "reward"].squeeze(-1), (rewards.T / math.sqrt(1 + 1e-8)).clamp(-10, 10))


def test_return_scaling_resets_returns_at_env_resets():
    rewards, dones = torch.ones(4, 2), torch.zeros(4, 2, dtype=torch.bool)
    t = ReturnScaling()
    env = TransformedEnv(ToyEnv(rewards, dones, obs_dim=2, act_dim=1), t)
    env.rollout(2, break_when_any_done=False)
    assert torch.allclose(t.returns.squeeze(-1), torch.tensor([1.99, 1.99], dtype=torch.float64))
    td = env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, [2]))
    assert torch.allclose(t.returns.squeeze(-1), torch.tensor([0.0, 1.99], dtype=torch.float64))
    assert torch.equal(td["reward_raw"], torch.zeros(2, 1))
    env.reset()
    assert not t.returns.any()


@pytest.mark.parametrize("kwargs,field", [
    (dict(gamma=1.5), "gamma"), (dict(clip=0.0), "clip"), (dict(eps=-1.0), "eps"),
    (dict(count_init=0.0), "count_init"), (dict(raw_key="reward"), "raw_key"),
])
def test_bad_return_scaling_arguments(kwargs, field):
    with pytest.raises(ValueError, match=field):
        ReturnScaling(**kwargs)
