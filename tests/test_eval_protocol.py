"""The two held-out evaluation protocols (docs/evaluation.md): ``"slots"`` (default, one
episode per env slot) and ``"official"`` (``workers`` slots play until ``episodes`` episodes
finished, as the official ``eval.py``), on a scripted env with known episode lengths, on
BipedalWalker terrains and on a maze; the switch in the CLI and the recipe."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TensorDictPrimer

from traced_rl.eval import PROTOCOLS, check_protocol, evaluate_suite, run_episodes

from .recipes import assert_fails_before_any_work, recipe_config


# ------------------------------------------------------------------ a scripted env
class CountdownEnv(EnvBase):
    """``num_envs`` slots; every episode of slot ``i`` lasts exactly ``lengths[i % len(lengths)]``
    steps, reward 1 per step (so an episode's return is its length). ``observation`` is the
    step count in the episode, ``float32[N, 1]``. Ignores the action."""

    def __init__(self, num_envs: int, lengths: tuple[int, ...]):
        super().__init__(batch_size=torch.Size([num_envs]))
        self.lengths = torch.tensor([lengths[i % len(lengths)] for i in range(num_envs)])
        self.t = torch.zeros(num_envs, dtype=torch.int64)
        self.observation_spec = Composite(observation=Unbounded(shape=(num_envs, 1)), shape=(num_envs,))
        self.action_spec = Bounded(-1.0, 1.0, shape=(num_envs, 1))
        self.reward_spec = Unbounded(shape=(num_envs, 1))
        self.done_spec = Composite(done=Categorical(2, shape=(num_envs, 1), dtype=torch.bool),
                                   terminated=Categorical(2, shape=(num_envs, 1), dtype=torch.bool),
                                   truncated=Categorical(2, shape=(num_envs, 1), dtype=torch.bool),
                                   shape=(num_envs,))

    def _out(self, done: torch.Tensor) -> dict:
        return {"observation": self.t.float().unsqueeze(-1), "done": done.clone(), "terminated": done.clone(),
                "truncated": torch.zeros_like(done)}

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        reset = torch.ones(self.batch_size, dtype=torch.bool) if mask is None else mask.reshape(-1)
        self.t[reset] = 0
        return TensorDict(self._out(torch.zeros(*self.batch_size, 1, dtype=torch.bool)), self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.t += 1
        done = (self.t >= self.lengths).unsqueeze(-1)
        return TensorDict({**self._out(done), "reward": torch.ones(*self.batch_size, 1)}, self.batch_size)

    def _set_seed(self, seed: int | None) -> None:
        pass


@dataclass(frozen=True)
class CountdownEntry:
    """A held-out entry (no levels) whose slots' episodes last ``lengths`` steps."""

    lengths: tuple[int, ...]
    max_steps: int = 10
    solved_threshold: float = 3.0
    name: str = "Countdown"

    def make_env(self, num_envs: int, *, device="cpu", seed: int | None = None) -> CountdownEnv:
        return CountdownEnv(num_envs, self.lengths)


def zero_actor() -> TensorDictModule:
    """Action 0 whatever the observation."""
    return TensorDictModule(lambda obs: torch.zeros_like(obs), in_keys=["observation"], out_keys=["action"])


# ------------------------------------------------------------------ the official protocol, by hand
def test_official_short_episodes_are_over_represented():
    """Slot 0's episodes last 2 steps, slot 1's 5: episodes end at steps 2, 4, 6, 8, 10 (slot 0)
    and 5, 10 (slot 1); in finishing order (slot order within a step) the first 7 are
    slots 0, 0, 1, 0, 0, 0, 1."""
    entry = CountdownEntry((2, 5))
    out = run_episodes(zero_actor(), entry, 7, protocol="official", workers=2)
    assert out["slot"].tolist() == [0, 0, 1, 0, 0, 0, 1]
    assert out["length"].tolist() == [2, 2, 5, 2, 2, 2, 5]
    assert out["return"].tolist() == [2, 2, 5, 2, 2, 2, 5]  # reward 1 per step
    assert out["solved"].tolist() == [False, False, True, False, False, False, True]  # return > 3
    # exactly N rows: 6 stops at step 10 after slot 0's fifth episode, before slot 1's second
    six = run_episodes(zero_actor(), entry, 6, protocol="official")  # workers default: 2
    assert six["slot"].tolist() == [0, 0, 1, 0, 0, 0] and len(six["return"]) == 6
    # the slots protocol counts each slot's first episode once: 3 slots -> lengths 2, 5, 2
    slots = run_episodes(zero_actor(), entry, 3)
    assert slots["slot"].tolist() == [0, 1, 2] and slots["length"].tolist() == [2, 5, 2]
    # ... so the mean length differs: (2 + 5 + 2) / 3 = 3 vs (5 x 2 + 2 x 5) / 7 = 20 / 7
    means = {p: evaluate_suite(zero_actor(), {"C": entry}, 7 if p == "official" else 3, protocol=p)["C/mean_length"]
             for p in PROTOCOLS}
    assert means["official"] == pytest.approx(20 / 7) and means["slots"] == pytest.approx(3.0)


def test_slots_a_first_episode_that_does_not_end_is_unsolved_with_the_rollout_length():
    """Slot 1's episode (50 steps) outlasts max_steps=10: return 0, length 10, unsolved; slot 0
    ended at step 2 (return 2, not above the threshold 3); slot 2 at step 4 (return 4: solved)."""
    out = run_episodes(zero_actor(), CountdownEntry((2, 50, 4), max_steps=10), 3)
    assert out["length"].tolist() == [2, 10, 4]
    assert out["return"].tolist() == [2, 0, 4]
    assert out["solved"].tolist() == [False, False, True]


def test_official_with_one_and_three_workers():
    """One slot of 2-step episodes: 4 episodes take 8 steps. Three slots of lengths 3, 1, 2:
    ends at step 1 (slot 1), 2 (slots 1, 2), 3 (slots 0, 1) -> the first 4: 1, 1, 2, 0."""
    one = run_episodes(zero_actor(), CountdownEntry((2,)), 4, protocol="official", workers=1)
    assert one["slot"].tolist() == [0, 0, 0, 0] and one["length"].tolist() == [2, 2, 2, 2]
    three = run_episodes(zero_actor(), CountdownEntry((3, 1, 2)), 4, protocol="official", workers=3)
    assert three["slot"].tolist() == [1, 1, 2, 0] and three["length"].tolist() == [1, 1, 2, 3]


def test_official_zeroes_the_recurrent_state_at_every_episode_start():
    """A stub recurrent actor counts steps in its state ``count`` (the primer's zero at a reset);
    what it reads in slot 0 (2-step episodes) and slot 1 (3-step episodes) restarts from 0 at
    every episode, while ``is_init`` marks exactly the first step of each."""
    seen: list[tuple[list[float], list[bool]]] = []

    def act(obs: torch.Tensor, count: torch.Tensor, is_init: torch.Tensor):
        seen.append((count.reshape(-1).tolist(), is_init.reshape(-1).tolist()))
        return torch.zeros_like(obs), count + 1

    actor = TensorDictModule(act, in_keys=["observation", "count", "is_init"], out_keys=["action", ("next", "count")])
    primer = lambda: [TensorDictPrimer(count=Unbounded(shape=(1,)))]  # noqa: E731
    out = run_episodes(actor, CountdownEntry((2, 3)), 5, protocol="official", env_transforms=primer)
    # ends: slot 0 at 2, 4, 6; slot 1 at 3, 6 -> 5 episodes by step 6
    assert out["slot"].tolist() == [0, 1, 0, 0, 1]
    counts = [c for c, _ in seen]
    assert counts == [[0, 0], [1, 1], [0, 2], [1, 0], [0, 1], [1, 2]]
    assert [i for _, i in seen] == [[c == 0 for c in row] for row in counts]


def test_bad_protocol_or_workers_name_the_value():
    entry = CountdownEntry((2,))
    with pytest.raises(ValueError, match="protocol must be one of 'slots', 'official'; got 'oficial'"):
        run_episodes(zero_actor(), entry, 2, protocol="oficial")
    with pytest.raises(ValueError, match="'Official'"):
        evaluate_suite(zero_actor(), {"C": entry}, 2, protocol="Official")
    with pytest.raises(ValueError, match="workers .* must be an int >= 1; got 0"):
        run_episodes(zero_actor(), entry, 2, protocol="official", workers=0)
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        run_episodes(zero_actor(), entry, 0, protocol="official")
    check_protocol("official", 2)  # fine


def test_an_env_that_never_ends_is_an_error_not_a_hang():
    entry = CountdownEntry((50,), max_steps=4)  # claims a 4-step limit, episodes last 50
    with pytest.raises(RuntimeError, match="finished only 0 of 3 episodes in 8 steps"):
        run_episodes(zero_actor(), entry, 3, protocol="official", workers=2)


# ------------------------------------------------------------------ BipedalWalker terrains
def _short(name: str, max_steps: int):
    from traced_rl.envs.bipedal import get_terrain

    return dataclasses.replace(get_terrain(name), max_steps=max_steps)


@dataclass(frozen=True)
class _Spy:
    """A terrain entry that keeps the env it makes, so a test can read its episodes' seeds."""

    inner: object
    made: list

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def make_env(self, num_envs: int, **kwargs):
        env = self.inner.make_env(num_envs, **kwargs)
        self.made.append(env)
        return env


def test_official_bipedal_fresh_terrain_seed_every_episode():
    """Stump terrain, 12-step limit, 2 slots, 5 episodes: the terrain seed each slot plays, read
    at every step, changes exactly at the slot's episode boundaries; no seed comes twice."""
    made: list = []
    entry = _Spy(_short("Stump", 12), made)
    per_step: list[list[int]] = []

    def act(obs: torch.Tensor) -> torch.Tensor:
        per_step.append(made[-1].levels.seed.tolist())
        return torch.zeros(obs.shape[0], 4)

    actor = TensorDictModule(act, in_keys=["observation"], out_keys=["action"])
    out = run_episodes(actor, entry, 5, seed=3, protocol="official")
    assert len(out["return"]) == 5 and (out["length"] <= 12).all()
    seeds = []
    for slot in (0, 1):
        played = [row[slot] for row in per_step]
        runs = [1]  # run lengths of equal consecutive seeds
        for a, b in zip(played[:-1], played[1:], strict=True):
            if a == b:
                runs[-1] += 1
            else:
                runs.append(1)
        mine = out["length"][out["slot"] == slot].int().tolist()
        assert runs[:len(mine)] == mine  # one seed per episode, a new one at every episode start
        seeds += list(dict.fromkeys(played))
    assert len(seeds) == len(set(seeds))


def test_official_bipedal_is_deterministic_given_the_seed():
    from traced_rl.agents.bipedal import make_bipedal_agent

    torch.manual_seed(0)
    agent = make_bipedal_agent()
    entry = _short("Roughness", 30)
    state = torch.get_rng_state()
    one = run_episodes(agent.actor, entry, 5, seed=7, protocol="official")
    assert torch.equal(state, torch.get_rng_state())
    again = run_episodes(agent.actor, entry, 5, seed=7, protocol="official")
    assert all(torch.equal(one[k], again[k]) for k in one)
    other = run_episodes(agent.actor, entry, 5, seed=8, protocol="official")
    assert not torch.equal(one["return"], other["return"])
    assert len(one["return"]) == 5 and ((one["length"] >= 1) & (one["length"] <= 30)).all()


def test_official_gymnasium_env_new_terrain_every_reset(monkeypatch):
    """gymnasium's own BipedalWalker-v3 (no levels): a constant action falls in ~60 steps; 2
    slots, 4 episodes; every reset of each slot builds a different terrain."""
    from gymnasium.envs.box2d.bipedal_walker import BipedalWalker

    from traced_rl.envs.bipedal import get_terrain

    terrains: dict[int, list[float]] = {}
    reset = BipedalWalker.reset

    def spy(self, *args, **kwargs):
        out = reset(self, *args, **kwargs)
        terrains.setdefault(id(self), []).append(round(float(sum(self.terrain_y)), 4))
        return out

    monkeypatch.setattr(BipedalWalker, "reset", spy)
    actor = TensorDictModule(lambda obs: torch.tensor([1.0, 0.0, 1.0, 0.0]).expand(obs.shape[0], 4),
                             in_keys=["observation"], out_keys=["action"])
    out = run_episodes(actor, get_terrain("BipedalWalker-v3"), 4, seed=0, protocol="official")
    assert len(out["return"]) == 4 and sorted(out["slot"].tolist()) == [0, 0, 1, 1]
    assert ((out["length"] < 1600) & (out["return"] < -90)).all()  # falls: -100 and done
    assert len(terrains) == 2 and all(len(t) >= 3 for t in terrains.values())  # seeding + 2 episodes each
    every = [y for t in terrains.values() for y in t]
    assert len(set(every)) == len(every)


# ------------------------------------------------------------------ maze
@dataclass(frozen=True)
class _ShortMaze:
    """A held-out maze with a 3-step limit that records the levels it hands out."""

    inner: object
    asked: list
    max_steps: int = 3

    @property
    def solved_threshold(self) -> float:
        return 0.0

    def levels(self, n: int, seed: int = 0):
        levels = self.inner.levels(n, seed=seed)
        self.asked.append((n, seed, levels))
        return levels

    def make_env(self, num_envs: int, **kwargs):
        return self.inner.make_env(num_envs, max_steps=self.max_steps, **kwargs)


def test_official_maze_draws_a_fresh_level_for_every_episode():
    """SimpleCrossing's goal is 12 moves away, so every 3-step episode times out: 2 slots x 3
    rounds, the env asks for 2 levels (seed = the eval seed), then 2 fresh ones twice."""
    from traced_rl.agents import MazeAgentConfig, make_maze_agent
    from traced_rl.envs.maze import get_maze

    agent = make_maze_agent(MazeAgentConfig(hidden_size=16, heads=(8,)))
    asked: list = []
    entry = _ShortMaze(get_maze("SimpleCrossing"), asked)
    out = run_episodes(agent.actor, entry, 6, seed=4, protocol="official", env_transforms=lambda: [agent.primer()])
    assert out["slot"].tolist() == [0, 1, 0, 1, 0, 1] and out["length"].tolist() == [3] * 6
    assert out["return"].tolist() == [0.0] * 6 and not out["solved"].any()
    assert [n for n, _, _ in asked] == [2, 2, 2] and asked[0][1] == 4
    assert len({s for _, s, _ in asked}) == 3
    walls = torch.cat([lv.walls for _, _, lv in asked]).flatten(1)  # 6 episodes' layouts
    assert len({tuple(w.tolist()) for w in walls}) > 1


# ------------------------------------------------------------------ the recipe's switch
def test_recipe_config_has_the_protocol_switch():
    cfg = recipe_config("traced_bipedal")
    assert (cfg["eval"]["protocol"], cfg["eval"]["workers"]) == ("slots", 2)  # the default stays "slots"
    check_protocol(cfg["eval"]["protocol"], cfg["eval"]["workers"])


def test_recipe_bad_protocol_fails_before_any_work(tmp_path):
    assert_fails_before_any_work("traced_bipedal", "eval.protocol=oficial", "eval.interval=0",
                                 "logger.backend=none", message="eval.protocol='oficial': must be one of 'slots', 'official'",
                                 run_dir=tmp_path / "bad")
