"""Zero-shot evaluation on held-out mazes."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from traced_rl.agents import MazeAgentConfig, make_maze_agent
from traced_rl.envs.maze import MazeEnv, get_maze
from traced_rl.envs.maze.generators import EmptyRoomGenerator
from traced_rl.eval import evaluate_suite, first_episode_stats
from traced_rl.eval.heldout import _first_episodes


def test_first_episode_stats_hand_built():
    done = torch.tensor([[0, 0, 1, 0, 1], [0, 0, 0, 0, 0], [1, 0, 0, 0, 0]], dtype=torch.bool)
    reward = torch.tensor([[0, 0, 0.7, 0, 0.9], [0, 0, 0, 0, 0], [0.2, 0, 0, 0, 0]])
    batch = TensorDict({("next", "done"): done.unsqueeze(-1), ("next", "reward"): reward.unsqueeze(-1)}, [3, 5])
    stats = first_episode_stats(batch)
    assert stats["return"].tolist() == pytest.approx([0.7, 0.0, 0.2])
    assert stats["length"].tolist() == [3.0, 5.0, 1.0]
    assert stats["ended"].tolist() == [True, False, True]


def test_evaluate_suite_keys_ranges_and_leaves_the_rng_alone():
    agent = make_maze_agent(MazeAgentConfig(hidden_size=16, heads=(8,)))
    suite = {"SimpleCrossing": get_maze("SimpleCrossing"), "FourRooms": get_maze("FourRooms")}
    state = torch.get_rng_state()
    out = evaluate_suite(agent.actor, suite, episodes=3, env_transforms=lambda: [agent.primer()])
    assert torch.equal(state, torch.get_rng_state())
    assert set(out) == {f"{m}/{k}" for m in [*suite, "mean"] for k in ("solved_rate", "mean_return", "mean_length")}
    for key, value in out.items():
        if key.endswith("solved_rate"):
            assert 0.0 <= value <= 1.0
    assert out["FourRooms/mean_length"] <= 100  # FourRooms' episode limit
    again = evaluate_suite(agent.actor, suite, episodes=3, env_transforms=lambda: [agent.primer()])
    assert again == out  # deterministic given the seed
    with pytest.raises(ValueError, match="episodes"):
        evaluate_suite(agent.actor, suite, episodes=0)


def test_evaluate_suite_on_bipedal_terrains_gymnasium_and_ours():
    from traced_rl.agents.bipedal import make_bipedal_agent
    from traced_rl.envs.bipedal import get_terrain

    torch.manual_seed(0)
    agent = make_bipedal_agent()
    suite = {"BipedalWalker-v3": get_terrain("BipedalWalker-v3"), "Stump": get_terrain("Stump")}
    state, threads = torch.get_rng_state(), torch.get_num_threads()
    out = evaluate_suite(agent.actor, suite, episodes=2, seed=1)
    assert torch.equal(state, torch.get_rng_state()) and torch.get_num_threads() == threads
    assert set(out) == {f"{m}/{k}" for m in [*suite, "mean"] for k in ("solved_rate", "mean_return", "mean_length")}
    # an untrained walker: nothing solved (return > 230), raw returns (a fall costs -100)
    assert out["BipedalWalker-v3/solved_rate"] == 0.0 and out["Stump/solved_rate"] == 0.0
    assert -200 < out["Stump/mean_return"] < 50 and out["Stump/mean_length"] <= 2000
    assert out["BipedalWalker-v3/mean_length"] <= 1600
    assert evaluate_suite(agent.actor, suite, episodes=2, seed=1) == out  # deterministic given the seed


def _rollout_oracle(actor, entry, episodes: int, seed: int, env_transforms=None) -> dict:
    """What the "slots" protocol returned before it stopped keeping the rollout: one
    ``env.rollout`` to the first end of every slot, then :func:`first_episode_stats`."""
    from traced_rl.eval.heldout import held_out_env

    with held_out_env(entry, episodes, seed, env_transforms=env_transforms) as (env, td), \
            torch.random.fork_rng(devices=[]), torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(seed)
        batch = env.rollout(entry.max_steps, actor, tensordict=td, auto_reset=False,
                            break_when_any_done=False, break_when_all_done=True)
    return first_episode_stats(batch)


@dataclass(frozen=True)
class SmallRoom:
    """A held-out entry of empty 3 x 3 rooms (random goal, start, direction) with a 20-step
    limit: an untrained student solves some and times out on others."""

    name: str = "SmallRoom"
    max_steps: int = 20

    def levels(self, n: int, seed: int = 0):
        return EmptyRoomGenerator(5, seed=seed).sample(n)

    def make_env(self, num_envs: int, *, device="cpu", seed: int | None = None) -> MazeEnv:
        return MazeEnv(num_envs, 5, device=device, seed=seed, max_steps=self.max_steps, view_size=5)


@pytest.mark.parametrize("policy", ["actor", "actor_step"])
@pytest.mark.parametrize("maze", ["SmallRoom", "FourRooms"])
def test_slots_protocol_equals_the_full_rollout_on_mazes(maze, policy, monkeypatch):
    """The "slots" protocol steps without keeping the rollout (the XL perfect maze's would not
    fit in memory); what it returns is what a kept rollout gives: an untrained LSTM student
    (recurrent state through the primer), slots that end at different steps or not at all.
    ``agent.actor`` goes through TorchRL's step loop, the fused ``agent.actor_step`` (what the
    recipe and the eval CLI pass) through ``MazeRollout.first_episodes``."""
    from traced_rl.eval import heldout, run_episodes

    torch.manual_seed(0)
    agent = make_maze_agent(MazeAgentConfig(hidden_size=16, heads=(8,)))
    actor = getattr(agent, policy)
    entry = SmallRoom() if maze == "SmallRoom" else get_maze(maze)
    primer = lambda: [agent.primer()]  # noqa: E731
    generic = []
    monkeypatch.setattr(heldout, "_first_episodes", lambda *a: generic.append(1) or _first_episodes(*a))
    out = run_episodes(actor, entry, 16, seed=3, env_transforms=primer)
    assert len(generic) == (policy == "actor")  # which loop ran
    expect = _rollout_oracle(actor, entry, 16, 3, env_transforms=primer)
    assert torch.equal(out["return"], expect["return"]) and torch.equal(out["length"], expect["length"])
    assert torch.equal(out["solved"], expect["ended"] & (expect["return"] > 0))
    if maze == "SmallRoom":  # the case that tells: solved at several different steps, and timed out
        solved_at = out["length"][out["solved"]]
        assert solved_at.unique().numel() >= 3 and (~out["solved"]).any()
        assert torch.equal(out["length"][~out["solved"]], torch.full_like(out["length"][~out["solved"]], 20.0))


@dataclass(frozen=True)
class AskingRoom(SmallRoom):
    """:class:`SmallRoom` that records every ``levels(n, seed)`` it is asked for."""

    asked: list = field(default_factory=list)

    def levels(self, n: int, seed: int = 0):
        self.asked.append((n, seed))
        return super().levels(n, seed)


@pytest.mark.parametrize("workers", [1, 3])
def test_official_protocol_fused_equals_torchrl_loop(workers, monkeypatch):
    """The "official" protocol plays the maze student through ``MazeRollout.play``: the same
    episodes (returns, lengths, finishing slots) and the same fresh levels asked for as
    TorchRL's step-and-reset loop (``fused=False``), with episodes that end at different
    steps (solved or timed out) and slots restarting with fresh levels and a zero LSTM state."""
    from traced_rl.eval import heldout, run_episodes

    torch.manual_seed(0)
    agent = make_maze_agent(MazeAgentConfig(hidden_size=16, heads=(8,)))
    generic = []
    real = heldout._torchrl_steps
    monkeypatch.setattr(heldout, "_torchrl_steps", lambda *a: generic.append(1) or real(*a))
    results = []
    for fused in (False, True):
        entry = AskingRoom()
        out = run_episodes(agent.actor_step, entry, 40, seed=2, protocol="official", workers=workers,
                           env_transforms=lambda: [agent.primer()], fused=fused)
        results.append((out, entry.asked))
    assert len(generic) == 1  # only fused=False took TorchRL's loop
    (ref, ref_asked), (got, got_asked) = results
    for key in ("return", "length", "solved", "slot"):
        assert torch.equal(ref[key], got[key]), key
    assert got_asked == ref_asked and len(ref_asked) > 5  # the first levels, then one draw per reset step
    assert ref["solved"].any() and (~ref["solved"]).any() and ref["length"][ref["solved"]].unique().numel() >= 2
    if workers == 3:
        assert set(ref["slot"].tolist()) == {0, 1, 2}


def test_slots_protocol_equals_the_full_rollout_on_a_terrain():
    """The same on a BipedalWalker terrain (dense rewards: returns equal to float32 rounding,
    the oracle sums in float32 and the stepper in float64)."""
    from traced_rl.agents.bipedal import make_bipedal_agent
    from traced_rl.envs.bipedal import get_terrain
    from traced_rl.eval import run_episodes

    torch.manual_seed(0)
    agent = make_bipedal_agent()
    entry = get_terrain("Stump")
    out = run_episodes(agent.actor, entry, 2, seed=1)
    expect = _rollout_oracle(agent.actor, entry, 2, 1)
    assert torch.equal(out["length"], expect["length"])
    assert out["return"].tolist() == pytest.approx(expect["return"].tolist(), rel=1e-5, abs=1e-4)


def test_held_out_env_resets_on_the_entrys_levels_and_closes_even_on_an_error():
    from traced_rl.eval.heldout import held_out_env

    entry = get_maze("FourRooms")  # procedural: each seed gives other start states
    want = entry.levels(3, seed=5)
    threads = torch.get_num_threads()
    with held_out_env(entry, 3, seed=5) as (env, td):
        got = env.base_env.levels
        assert td.batch_size == torch.Size([3]) and td["is_init"].all()
        assert torch.equal(got.walls, want.walls) and torch.equal(got.agent_pos, want.agent_pos)
        assert torch.equal(got.goal_pos, want.goal_pos)
    assert env.is_closed and torch.get_num_threads() == threads
    with pytest.raises(KeyError, match="boom"), held_out_env(entry, 2, seed=0) as (env, _):
        raise KeyError("boom")
    assert env.is_closed
