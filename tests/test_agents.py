"""The maze student: layer sizes, initialisation, recurrent state handling, PPO gradients."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from traced_rl.agents import MazeAgentConfig, make_maze_agent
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
