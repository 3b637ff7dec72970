"""The maze student: layer sizes, initialisation, recurrent state handling, PPO gradients."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from traced_rl.agents import MazeAgentConfig, make_maze_agent
from traced_rl.agents.lstm import ResetLSTMFunction, ResetLSTMModule, reset_lstm
from traced_rl.agents.maze import MazeEncoder
from traced_rl.agents.ppo import PPO, PPOConfig
from traced_rl.envs.maze import ClutterGenerator, MazeEnv


def n_params(module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("heads,expected", [((32, 32), 436065), ((32,), 433953)])
def test_parameter_count_matches_the_paper_architecture(heads, expected):
    # conv 3->16 (448) + direction 4->5 (25) + LSTM 149->256 (416768) + actor and critic heads
    agent = make_maze_agent(MazeAgentConfig(heads=heads))
    assert n_params(agent.operator) == expected
    assert agent.lstm.lstm.input_size == 16 * 3 * 3 + 5 == 149


@torch.no_grad()
def test_initialisation_follows_the_official_code():
    torch.manual_seed(0)
    agent = make_maze_agent()
    actor_linears = [m for m in agent.actor.modules() if isinstance(m, torch.nn.Linear)]
    critic_linears = [m for m in agent.critic.modules() if isinstance(m, torch.nn.Linear)]
    # [direction 4->5, hidden 256->32, hidden 32->32, output]
    assert [tuple(m.weight.shape) for m in actor_linears] == [(5, 4), (32, 256), (32, 32), (7, 32)]
    assert [tuple(m.weight.shape) for m in critic_linears] == [(5, 4), (32, 256), (32, 32), (1, 32)]
    hidden, out = actor_linears[1].weight, actor_linears[-1].weight
    # orthogonal rows: W W^T = gain^2 I
    assert torch.allclose(hidden @ hidden.T, 2.0 * torch.eye(32), atol=1e-4)
    assert torch.allclose(out @ out.T, 0.01 ** 2 * torch.eye(7), atol=1e-7)
    critic_out = critic_linears[-1].weight
    assert torch.allclose(critic_out @ critic_out.T, torch.eye(1), atol=1e-5)
    assert all(float(m.bias.abs().max()) == 0 for m in actor_linears[1:] + critic_linears[1:])
    for name, p in agent.lstm.lstm.named_parameters():
        if "bias" in name:
            assert float(p.abs().max()) == 0
    w = agent.lstm.lstm.weight_hh_l0  # [4*256, 256], orthogonal columns
    assert torch.allclose(w.T @ w, torch.eye(256), atol=1e-4)


def _rollout(agent, num_envs=4, steps=64):
    env = TransformedEnv(MazeEnv(num_envs, 15, max_steps=30, seed=0), Compose(InitTracker(), agent.primer()))
    env.reset(levels=ClutterGenerator(15, seed=0).sample(num_envs))
    torch.manual_seed(0)
    with torch.no_grad():
        return env.rollout(steps, agent.actor, break_when_any_done=False)


def test_recurrent_mode_reproduces_the_step_by_step_rollout():
    agent = make_maze_agent()
    ro = _rollout(agent)
    assert ro["next", "done"].sum() >= 4  # episodes end inside the rollout: states must reset
    td = ro.select("image", "direction", "is_init", "recurrent_state_h", "recurrent_state_c").clone()
    with set_recurrent_mode(True), torch.no_grad():
        agent.actor(td)
    assert torch.allclose(td["logits"], ro["logits"], atol=1e-5)


def test_gae_and_clip_ppo_loss_give_finite_gradients_everywhere():
    agent = make_maze_agent(MazeAgentConfig(heads=(32,)))
    ro = _rollout(agent)
    gae = GAE(gamma=0.995, lmbda=0.95, value_network=agent.critic, deactivate_vmap=True)
    with set_recurrent_mode(True), torch.no_grad():
        gae(ro)
    assert ro["advantage"].shape == (4, 64, 1)
    loss = ClipPPOLoss(agent.actor, agent.critic, clip_epsilon=0.2, clip_value=0.2, entropy_coeff=0.0,
                       critic_coeff=0.5, normalize_advantage=True)
    with set_recurrent_mode(True):
        out = loss(ro)
    (out["loss_objective"] + out["loss_critic"]).backward()
    grads = [p.grad for p in agent.operator.parameters()]
    assert all(g is not None and bool(torch.isfinite(g).all()) for g in grads)
    assert float(out["mean_ratio"]) == pytest.approx(1.0, abs=1e-5)  # same policy: ratio 1


@pytest.mark.parametrize("kwargs", [dict(view_size=2), dict(hidden_size=0), dict(heads=(32, 0))])
def test_bad_agent_config(kwargs):
    with pytest.raises(ValueError):
        MazeAgentConfig(**kwargs)


# ---------------------------------------------------------------------------- reset LSTM
def _episode_by_episode(lstm, x, h0, c0, reset):
    """Oracle: nn.LSTM stepped through every episode piece of every row on its own."""
    reset = reset.clone()
    reset[:, 0] = True
    ys, cs, state = {}, {}, None
    for b in range(x.shape[0]):
        for t in range(x.shape[1]):
            state = (h0[b, t][None, None], c0[b, t][None, None]) if reset[b, t] else state
            out, state = lstm(x[b:b + 1, t:t + 1], state)
            ys[b, t], cs[b, t] = out[0, 0], state[1][0, 0].detach()
    def stack(d):
        return torch.stack([torch.stack([d[b, t] for t in range(x.shape[1])]) for b in range(x.shape[0])])
    return stack(ys), stack(cs)


def test_reset_lstm_matches_nn_lstm_episode_by_episode_values_and_gradients():
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(7, 16, batch_first=True).double()
    x = torch.randn(5, 30, 7, dtype=torch.double, requires_grad=True)
    reset = torch.rand(5, 30) < 0.15
    reset[2] = False  # a row with one episode only
    reset[3, 1:] = True  # a row of one-step episodes
    h0, c0 = torch.randn(5, 30, 16, dtype=torch.double), torch.randn(5, 30, 16, dtype=torch.double)
    y, c = reset_lstm(lstm, x, h0, c0, reset)
    y_ref, c_ref = _episode_by_episode(lstm, x, h0, c0, reset)
    assert torch.allclose(y, y_ref, atol=1e-12) and torch.allclose(c, c_ref, atol=1e-12)
    weight = torch.randn_like(y)
    params = [x, *lstm.parameters()]
    grads = torch.autograd.grad((y * weight).sum(), params)
    grads_ref = torch.autograd.grad((y_ref * weight).sum(), params)
    for g, g_ref in zip(grads, grads_ref, strict=True):
        assert torch.allclose(g, g_ref, atol=1e-10)


def test_reset_lstm_with_bfloat16_matmuls_stays_close_to_float32():
    """precision=bf16 (issue 14): the matmuls over all steps in bfloat16, the recurrence in
    float32; outputs and gradients float32 and within ~1% of the float32 ones."""
    torch.manual_seed(1)
    lstm = torch.nn.LSTM(149, 64, batch_first=True)
    x = torch.randn(4, 48, 149, requires_grad=True)
    reset = torch.rand(4, 48) < 0.05
    h0, c0 = torch.zeros(4, 48, 64), torch.zeros(4, 48, 64)
    weight = torch.randn(4, 48, 64)
    out = {}
    for low in (None, torch.bfloat16):
        y, c = reset_lstm(lstm, x, h0, c0, reset, low)
        out[low] = (y.detach(), c, torch.autograd.grad((y * weight).sum(), [x, *lstm.parameters()]))
    (y32, c32, g32), (y16, c16, g16) = out[None], out[torch.bfloat16]
    assert y16.dtype == c16.dtype == torch.float32 and all(g.dtype == torch.float32 for g in g16)
    assert torch.allclose(c16, c32, atol=2e-2 * float(c32.abs().max()))
    assert not torch.equal(y16, y32)  # bfloat16 was really used
    assert torch.allclose(y16, y32, atol=2e-2 * float(y32.abs().max()))
    for a, b in zip(g16, g32, strict=True):
        assert float((a - b).norm() / b.norm()) < 2e-2
    with pytest.raises(ValueError, match="low must be None or torch.bfloat16"):
        reset_lstm(lstm, x, h0, c0, reset, torch.float16)


def test_bfloat16_recurrent_steps_stay_close_to_float32_and_leave_the_default_path_alone():
    """``low_recurrent`` (measured by benchmarks/lstm_precision.py): the per-step matmuls in
    bfloat16 too; the state and the results stay float32, within ~2% of float32 over 96
    steps, and ``low_recurrent`` without ``low`` is the float32 pass bit for bit."""
    torch.manual_seed(2)
    steps, batch, inp, hidden = 96, 4, 149, 64
    x = torch.randn(steps, batch, inp, requires_grad=True)
    h0, c0 = torch.zeros(steps, batch, hidden), torch.zeros(steps, batch, hidden)
    reset = torch.rand(steps, batch) < 0.03
    reset[0] = True
    weights = [torch.randn(s).mul_(0.1).requires_grad_() for s in ((4 * hidden, inp), (4 * hidden, hidden),
                                                                  (4 * hidden,), (4 * hidden,))]
    grad_y = torch.randn(steps, batch, hidden)
    out = {}
    for key, low, recurrent in (("fp32", None, False), ("fp32+flag", None, True), ("bf16", torch.bfloat16, False),
                                ("bf16+steps", torch.bfloat16, True)):
        y, c = ResetLSTMFunction.apply(x, h0, c0, reset, *weights, low, recurrent)
        out[key] = (y.detach(), c, torch.autograd.grad((y * grad_y).sum(), [x, *weights]))
    y32, c32, g32 = out["fp32"]
    assert torch.equal(out["fp32+flag"][0], y32)
    assert all(torch.equal(a, b) for a, b in zip(out["fp32+flag"][2], g32, strict=True))
    y16, c16, g16 = out["bf16+steps"]
    assert y16.dtype == c16.dtype == torch.float32 and all(g.dtype == torch.float32 for g in g16)
    assert not torch.equal(y16, out["bf16"][0])  # the steps really ran in bfloat16
    assert torch.allclose(y16, y32, atol=2e-2 * float(y32.abs().max()))
    assert torch.allclose(c16, c32, atol=2e-2 * float(c32.abs().max()))
    for a, b in zip(g16, g32, strict=True):
        assert float((a - b).norm() / b.norm()) < 3e-2


def test_reset_lstm_module_agrees_with_torchrl_lstm_module_in_both_modes():
    from tensordict import TensorDict
    from torchrl.modules import LSTMModule

    torch.manual_seed(0)
    ours = ResetLSTMModule(input_size=7, hidden_size=16, in_key="x", out_key="y")
    theirs = LSTMModule(input_size=7, hidden_size=16, in_key="x", out_key="y")
    theirs.load_state_dict(ours.state_dict())
    step = TensorDict({"x": torch.randn(5, 7), "recurrent_state_h": torch.randn(5, 1, 16),
                       "recurrent_state_c": torch.randn(5, 1, 16),
                       "is_init": torch.tensor([[True], [False], [False], [True], [False]])}, [5])
    a, b = ours(step.clone()), theirs(step.clone())
    for key in ("y", ("next", "recurrent_state_h"), ("next", "recurrent_state_c")):
        assert torch.allclose(a[key], b[key], atol=1e-6)
    seq = TensorDict({"x": torch.randn(3, 20, 7), "recurrent_state_h": torch.zeros(3, 20, 1, 16),
                      "recurrent_state_c": torch.zeros(3, 20, 1, 16), "is_init": torch.rand(3, 20, 1) < 0.2}, [3, 20])
    with set_recurrent_mode(True):
        a, b = ours(seq.clone()), theirs(seq.clone())
    assert torch.allclose(a["y"], b["y"], atol=1e-6)
    with pytest.raises(ValueError, match="one-layer"):
        ResetLSTMModule(input_size=7, hidden_size=16, num_layers=2, in_key="x", out_key="y")


def test_shared_trunk_ppo_gives_the_same_gradients_as_separate_actor_and_critic():
    agent = make_maze_agent(MazeAgentConfig(hidden_size=32, heads=(16,)))
    batch = _rollout(agent)
    separate = PPO(agent.actor, agent.critic, PPOConfig(epochs=1))
    shared = PPO(agent.actor, agent.critic, PPOConfig(epochs=1), trunk=agent.trunk,
                 heads=(agent.actor_head, agent.critic_head))
    assert {id(p) for p in shared.params} == {id(p) for p in agent.operator.parameters()}
    separate.advantages(batch)
    grads = []
    for ppo in (separate, shared):
        mb = batch.clone()
        with set_recurrent_mode(True):
            if ppo.trunk is not None:
                mb = ppo.trunk(mb)
            out = ppo.loss(mb)
        agent.operator.zero_grad(set_to_none=True)
        (out["loss_objective"] + out["loss_critic"]).backward()
        grads.append([p.grad.clone() for p in agent.operator.parameters()])
    for g, g_ref in zip(*grads, strict=True):
        assert torch.allclose(g, g_ref, atol=1e-6)
    assert max(float(g.abs().max()) for g in grads[0]) > 1e-3  # not trivially zero
    with pytest.raises(ValueError, match="both trunk and heads"):
        PPO(agent.actor, agent.critic, trunk=agent.trunk)


@pytest.mark.parametrize("shared", [False, True])
def test_gae_bootstraps_from_the_state_after_each_step(shared):
    # V(next_t) must be the value of the next observation from the state after step t; inside
    # an episode that is the value the rollout itself gives step t+1.
    agent = make_maze_agent(MazeAgentConfig(hidden_size=32, heads=(16,)))
    batch = _rollout(agent)
    assert int(batch["is_init"].sum()) > batch.shape[0]  # several episodes per row
    extra = dict(trunk=agent.trunk, heads=(agent.actor_head, agent.critic_head)) if shared else {}
    ppo = PPO(agent.actor, agent.critic, PPOConfig(), **extra)
    with torch.no_grad():
        rollout_values = agent.critic_head(batch.clone())["state_value"].squeeze(-1)
        ppo.advantages(batch)
        next_values = agent.critic(batch["next"].clone())["state_value"].squeeze(-1)
    assert torch.allclose(batch["state_value"].squeeze(-1), rollout_values, atol=1e-6)
    assert torch.allclose(batch["next", "state_value"].squeeze(-1), next_values, atol=1e-6)
    goes_on = ~batch["next", "done"].squeeze(-1)[:, :-1]
    assert torch.allclose(next_values[:, :-1][goes_on], rollout_values[:, 1:][goes_on], atol=1e-6)
    # GAE's own bootstrap: advantage at the last step = r + γ V(next) − V (when not done)
    g = ppo.cfg.gamma
    last_adv = batch["advantage"][:, -1, 0]
    expect = batch["next", "reward"][:, -1, 0] + g * next_values[:, -1] * (~batch["next", "terminated"][:, -1, 0]) \
        - rollout_values[:, -1]
    assert torch.allclose(last_adv, expect, atol=1e-5)


def test_shared_trunk_advantages_equal_the_full_critic_ones():
    agent = make_maze_agent(MazeAgentConfig(hidden_size=32, heads=(16,)))
    batch = _rollout(agent)
    generic = PPO(agent.actor, agent.critic, PPOConfig()).advantages(batch.clone())
    shared = PPO(agent.actor, agent.critic, PPOConfig(), trunk=agent.trunk,
                 heads=(agent.actor_head, agent.critic_head)).advantages(batch.clone())
    for key in ("advantage", "value_target", "state_value"):
        assert torch.allclose(shared[key], generic[key], atol=1e-5), key


@pytest.mark.parametrize("mode", ["random", "deterministic"])
def test_fused_actor_step_draws_the_same_actions_as_the_actor(mode):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    agent = make_maze_agent(MazeAgentConfig(hidden_size=32, heads=(16,)))
    env = TransformedEnv(MazeEnv(6, 15, max_steps=10, seed=0), Compose(InitTracker(), agent.primer()))
    levels = ClutterGenerator(15, seed=0).sample(6)
    out = []
    for policy in (agent.actor, agent.actor_step):
        torch.manual_seed(1)
        td = env.reset(levels=levels)
        with torch.no_grad(), set_exploration_type(ExplorationType(mode)):
            out.append(env.rollout(25, policy, tensordict=td, auto_reset=False, break_when_any_done=False))
    ref, fused = out
    assert set(ref.keys(True, True)) == set(fused.keys(True, True))
    assert torch.equal(ref["action"], fused["action"])
    for key in ("logits", "action_log_prob", "features", ("next", "recurrent_state_c")):
        assert torch.allclose(ref[key], fused[key], atol=1e-5), key
    greedy = (ref["action"] == ref["logits"].argmax(-1)).float().mean()
    assert (greedy == 1) == (mode == "deterministic")  # near-uniform init: sampling is not greedy


@pytest.mark.parametrize("shared", [False, True])
def test_reference_ppo_treats_time_limits_and_rollout_ends_as_terminal(shared):
    agent = make_maze_agent(MazeAgentConfig(hidden_size=32, heads=(16,)))
    batch = _rollout(agent)  # max_steps 30: truncations inside the rollout
    truncated = batch["next", "truncated"].squeeze(-1)
    assert truncated.any() and not batch["next", "terminated"].any()
    extra = dict(trunk=agent.trunk, heads=(agent.actor_head, agent.critic_head)) if shared else {}
    ppo = PPO(agent.actor, agent.critic, PPOConfig(bootstrap=False, lmbda=0.0), **extra)  # λ=0: one-step TD
    ppo.advantages(batch)
    r, v = batch["next", "reward"].squeeze(-1), batch["state_value"].squeeze(-1)
    cut = truncated.clone()
    cut[:, -1] = True
    adv = batch["advantage"].squeeze(-1)
    assert torch.allclose(adv[cut], (r - v)[cut], atol=1e-6)  # no bootstrap at cuts
    nv = batch["next", "state_value"].squeeze(-1)
    assert torch.allclose(adv[~cut], (r + ppo.cfg.gamma * nv - v)[~cut], atol=1e-6)
    assert torch.equal(batch["next", "truncated"].squeeze(-1), truncated)  # the env's keys are untouched
    # the default bootstraps at the cuts
    boot = PPO(agent.actor, agent.critic, PPOConfig(lmbda=0.0), **extra).advantages(batch.clone())
    assert not torch.allclose(boot["advantage"].squeeze(-1)[cut], (r - v)[cut], atol=1e-4)


def test_l2_value_loss_is_half_the_squared_error_times_value_coef():
    # the official code: value_coef · ½ · max((V − R)², (V_clip − R)²); at the rollout's own
    # parameters V = V_old, so the clipped and unclipped terms agree
    agent = make_maze_agent(MazeAgentConfig(hidden_size=32, heads=(16,)))
    batch = _rollout(agent)
    ppo = PPO(agent.actor, agent.critic, PPOConfig(), trunk=agent.trunk, heads=(agent.actor_head, agent.critic_head))
    ppo.advantages(batch)
    with set_recurrent_mode(True):
        out = ppo.loss(ppo.trunk(batch.clone()))
    expect = 0.5 * 0.5 * ((batch["state_value"] - batch["value_target"]) ** 2).mean()
    assert float(out["loss_critic"]) == pytest.approx(float(expect), rel=1e-5)


@pytest.mark.parametrize("view_size,channels", [(5, 16), (7, 4)])
def test_encoder_dense_conv_is_the_convolution(view_size, channels):
    """The encoder's matmul form against torch's conv2d and one-hot Linear (issue 14)."""
    torch.manual_seed(view_size)
    enc = MazeEncoder(MazeAgentConfig(view_size=view_size, conv_channels=channels))
    nn.init.normal_(enc.conv.bias)  # a non-zero bias, so its placement is checked too
    image = torch.randint(0, 11, (2, 32, view_size, view_size, 3), dtype=torch.uint8)
    direction = torch.randint(0, 4, (2, 32))
    out = enc(image, direction)
    x = image.reshape(-1, view_size, view_size, 3).movedim(-1, 1).float() / 10.0
    ref = torch.cat([torch.relu(enc.conv(x).flatten(1)),
                     enc.direction(nn.functional.one_hot(direction.reshape(-1), 4).float())], -1)
    assert out.shape == (2, 32, enc.cfg.embed_size)
    assert torch.allclose(out.reshape(64, -1), ref, atol=1e-6)
    grads = torch.autograd.grad(out.square().sum(), list(enc.parameters()))
    refs = torch.autograd.grad(ref.square().sum(), list(enc.parameters()))
    for g, r in zip(grads, refs, strict=True):
        assert torch.allclose(g, r, rtol=1e-5, atol=1e-5 * float(r.abs().max()))
