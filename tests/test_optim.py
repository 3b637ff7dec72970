"""Multi-tensor ("foreach") optimizer steps: the for-loop's numbers bit for bit, and the
choice survives a checkpoint written without it."""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict
from torchrl.envs import Compose, InitTracker, TransformedEnv

from traced_rl.agents import MazeAgentConfig, make_maze_agent
from traced_rl.agents.ppo import PPO, PPOConfig
from traced_rl.envs.maze import ClutterGenerator, MazeEnv
from traced_rl.optim import load_optimizer_state
from traced_rl.scoring.atpl import TransitionPredictionLoss
from traced_rl.scoring.transition import ImageTransitionModel


def _maze_batch(seed: int, n: int = 4, t: int = 48) -> TensorDict:
    """Random maze views; episodes of 5-16 steps ending at random places in each row."""
    g = torch.Generator().manual_seed(seed)
    done = torch.zeros(n, t, 1, dtype=torch.bool)
    for row in range(n):
        end = -1
        while (end := end + int(torch.randint(5, 17, (1,), generator=g))) < t:
            done[row, end] = True
    episode = torch.cat([torch.zeros(n, 1, dtype=torch.long), done.squeeze(-1).long().cumsum(1)[:, :-1]], 1)
    is_init = torch.zeros(n, t, 1, dtype=torch.bool)
    is_init[:, 0] = True
    return TensorDict({
        "image": torch.randint(0, 4, (n, t, 5, 5, 3), dtype=torch.uint8, generator=g),
        "action": torch.randint(0, 7, (n, t), generator=g),
        "level_id": episode + 100 * torch.arange(n)[:, None],
        "is_init": is_init,
        ("next", "done"): done,
    }, [n, t])


def _for_loop(optimizer: torch.optim.Optimizer) -> None:
    for group in optimizer.param_groups:
        group["foreach"] = False


def test_transition_model_foreach_steps_equal_the_for_loop_bit_for_bit():
    torch.manual_seed(0)
    init = ImageTransitionModel()
    fast = TransitionPredictionLoss(copy.deepcopy(init), train_steps="episode")
    slow = TransitionPredictionLoss(copy.deepcopy(init), train_steps="episode")
    assert all(group["foreach"] is True for group in fast.optimizer.param_groups)
    _for_loop(slow.optimizer)
    for seed in range(3):
        batch = _maze_batch(seed)
        # per-episode schedule: each episode is scored by the model after the steps before it
        assert torch.equal(fast(batch.clone())["score"], slow(batch.clone())["score"])
    assert all(torch.equal(p, q) for p, q in zip(fast.model.parameters(), slow.model.parameters(), strict=True))
    assert any(not torch.equal(p, p0) for p, p0 in zip(fast.model.parameters(), init.parameters(), strict=True))


def test_ppo_foreach_steps_equal_the_for_loop_bit_for_bit():
    agent = make_maze_agent(MazeAgentConfig(hidden_size=32, heads=(16,)))
    env = TransformedEnv(MazeEnv(4, 15, max_steps=30, seed=0), Compose(InitTracker(), agent.primer()))
    env.reset(levels=ClutterGenerator(15, seed=0).sample(4))
    torch.manual_seed(0)
    with torch.no_grad():
        batch = env.rollout(32, agent.actor, break_when_any_done=False)
    params, before = [], None
    for foreach in (True, False):
        twin = copy.deepcopy(agent)
        ppo = PPO(twin.actor, twin.critic, PPOConfig(epochs=3, minibatches=2), trunk=twin.trunk,
                  heads=(twin.actor_head, twin.critic_head))
        if not foreach:
            _for_loop(ppo.optimizer)
        before = before or [p.detach().clone() for p in ppo.params]
        ppo.advantages(data := batch.clone())
        torch.manual_seed(1)  # the minibatch permutations
        ppo.update(data)
        params.append([p.detach().clone() for p in ppo.params])
    assert all(torch.equal(p, q) for p, q in zip(*params, strict=True))
    assert any(not torch.equal(p, q) for p, q in zip(params[0], before, strict=True))  # it did step


def test_loading_a_state_saved_without_foreach_keeps_foreach():
    model = torch.nn.Linear(3, 2)
    old = torch.optim.AdamW(model.parameters(), lr=3e-4)  # torch's CPU default: foreach=None
    model(torch.ones(1, 3)).sum().backward()
    old.step()
    saved = old.state_dict()
    plain = torch.optim.AdamW(model.parameters(), lr=1.0, foreach=True)
    plain.load_state_dict(saved)
    assert plain.param_groups[0]["foreach"] is None  # why the helper exists
    new = torch.optim.AdamW(model.parameters(), lr=1.0, foreach=True)
    load_optimizer_state(new, saved)
    group = new.param_groups[0]
    assert group["foreach"] is True and group["lr"] == 3e-4  # the saved settings, our implementation
    assert torch.equal(new.state[group["params"][0]]["exp_avg"], old.state[model.weight]["exp_avg"])


def test_transition_trainer_and_ppo_restore_keep_foreach():
    loss = TransitionPredictionLoss(ImageTransitionModel(), train_steps="episode")
    state = loss.training_state()
    for group in state["optimizer"]["param_groups"]:
        group["foreach"] = None  # as a checkpoint written before foreach=True
    loss.load_training_state(state)
    assert all(group["foreach"] is True for group in loss.optimizer.param_groups)
    agent = make_maze_agent(MazeAgentConfig(hidden_size=32, heads=(16,)))
    ppo = PPO(agent.actor, agent.critic, PPOConfig())
    state = ppo.state_dict()
    state["optimizer"]["param_groups"][0]["foreach"] = None
    ppo.load_state_dict(state)
    assert ppo.optimizer.param_groups[0]["foreach"] is True
