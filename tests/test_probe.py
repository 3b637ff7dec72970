"""The policy probe (:mod:`traced_rl.eval.probe`): entropy and I(S;A) by hand, and on maze
rollouts of policies whose answer is known."""

from __future__ import annotations

import math

import pytest
import torch

from traced_rl.agents import MazeAgentConfig, make_maze_agent
from traced_rl.envs.maze import get_maze
from traced_rl.eval import run_episodes
from traced_rl.eval.probe import dependence, visited_action_probs


def h(*p: float) -> float:
    return -sum(x * math.log(x) for x in p if x > 0)


def test_dependence_by_hand():
    same = dependence(torch.tensor([[0.25, 0.75]] * 3))
    assert same["entropy"] == pytest.approx(h(0.25, 0.75)) and same["mutual_information"] == pytest.approx(0, abs=1e-12)
    assert torch.allclose(same["mean_probs"], torch.tensor([0.25, 0.75]))
    split = dependence(torch.tensor([[1.0, 0.0], [0.0, 1.0]]))  # deterministic, and the state decides
    assert split["entropy"] == 0.0 and split["mutual_information"] == pytest.approx(math.log(2))
    mixed = dependence(torch.tensor([[1.0, 0.0], [0.5, 0.5]]))
    assert mixed["entropy"] == pytest.approx(math.log(2) / 2)
    assert mixed["mutual_information"] == pytest.approx(h(0.75, 0.25) - math.log(2) / 2)  # 0.2158
    for bad in (torch.ones(3), torch.ones(0, 7)):
        with pytest.raises(ValueError, match="float\\[N, A\\]"):
            dependence(bad)


class TablePolicy:
    """A maze policy from a table: ``logits[direction]`` (``float[4, 7]``), samples an action."""

    def __init__(self, logits: torch.Tensor):
        self.logits = logits

    def __call__(self, td):
        logits = self.logits[td["direction"]]
        td.set("logits", logits)
        td.set("action", torch.distributions.Categorical(logits=logits).sample())
        return td


def test_a_state_independent_policy_has_zero_information():
    row = torch.tensor([1.0, -30.0, 2.2, -30.0, -30.0, -30.0, -30.0])  # left / forward only
    probs = visited_action_probs(TablePolicy(row.expand(4, 7)), get_maze("SimpleCrossing"), 8, seed=1)
    expect = torch.softmax(row, -1)
    assert torch.allclose(probs, expect.expand_as(probs))
    out = dependence(probs)
    assert out["mutual_information"] == pytest.approx(0, abs=1e-9)
    assert out["entropy"] == pytest.approx(h(*expect.tolist()), rel=1e-5)


def test_a_policy_that_reads_the_direction_has_the_information_of_its_mix():
    """Deterministic per direction: forward when facing east or south, else left. Entropy 0,
    and I(S;A) = H(action mix) = the binary entropy of the share of forward steps."""
    logits = torch.full((4, 7), -50.0)
    logits[[0, 1], 2] = 50.0
    logits[[2, 3], 0] = 50.0
    probs = visited_action_probs(TablePolicy(logits), get_maze("FourRooms"), 8, seed=0)
    out = dependence(probs)
    share = float((probs[:, 2] > 0.5).double().mean())
    assert 0 < share < 1
    assert out["entropy"] == pytest.approx(0, abs=1e-9)
    assert out["mutual_information"] == pytest.approx(h(share, 1 - share), rel=1e-6)


def test_it_counts_the_states_of_each_slots_first_episode():
    """As many states as the held-out evaluation's first-episode lengths, for the same seed
    (an untrained LSTM student through its primer; some slots end early, some time out)."""
    torch.manual_seed(0)
    agent = make_maze_agent(MazeAgentConfig(hidden_size=16, heads=(8,)))
    entry = get_maze("SimpleCrossing")
    primer = lambda: [agent.primer()]  # noqa: E731
    probs = visited_action_probs(agent.actor_step, entry, 6, seed=2, env_transforms=primer)
    lengths = run_episodes(agent.actor_step, entry, 6, seed=2, env_transforms=primer)["length"]
    assert probs.shape == (int(lengths.sum()), 7)
    assert torch.allclose(probs.sum(-1), torch.ones(len(probs)))
    assert dependence(probs)["mutual_information"] > 0  # an untrained net still varies with what it sees


def test_an_actor_without_logits_is_refused():
    def no_logits(td):
        td.set("action", torch.zeros(td.batch_size, dtype=torch.int64))
        return td

    with pytest.raises(ValueError, match="wrote no 'logits'"):
        visited_action_probs(no_logits, get_maze("FourRooms"), 2)
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        visited_action_probs(no_logits, get_maze("FourRooms"), 0)
