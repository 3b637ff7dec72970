"""Per-episode replay draws (level sources), start-direction re-draws and the reference
bookkeeping around them, on levels whose episodes end at known steps.

The maze levels here are 7x7 rooms with the agent at (1, 1) facing east and the goal
``L`` cells ahead: a policy that always moves forward ends every episode after exactly
``L`` steps, so which level each slot plays at each step is known in advance.
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import Compose, InitTracker, TransformedEnv

from traced_rl.agents import MazeAgentConfig, make_maze_agent
from traced_rl.agents.ppo import PPO, PPOConfig
from traced_rl.curriculum import LevelBuffer
from traced_rl.curriculum.editing import reference_edit_statistic, select_for_editing
from traced_rl.curriculum.loop import UEDLoop
from traced_rl.curriculum.replay import BufferLevelSource
from traced_rl.envs.level_source import use_level_source
from traced_rl.envs.maze import EmptyRoomGenerator, MazeEditor, MazeEnv, MazeLevel
from traced_rl.scoring import RegretScore

FORWARD = 2


def corridor(length: int, agent_dir: int = 0) -> MazeLevel:
    """7x7 room: agent (1, 1), goal ``length`` cells east of it."""
    level = MazeLevel.empty(7)
    level.goal_pos = torch.tensor([1 + length, 1])
    level.agent_dir = torch.tensor(agent_dir)
    return level


def batch_of(*lengths: int) -> MazeLevel:
    return torch.stack([corridor(n) for n in lengths])


class ScriptedSource:
    """Hands out levels from a fixed queue and records every draw's size."""

    def __init__(self, lengths: list[int], first_id: int = 200):
        self.queue = [(corridor(n), first_id + i) for i, n in enumerate(lengths)]
        self.calls: list[int] = []

    def draw(self, n: int):
        self.calls.append(n)
        taken, self.queue = self.queue[:n], self.queue[n:]
        return torch.stack([lv for lv, _ in taken]), torch.tensor([i for _, i in taken])


def forward(td):
    return td.set("action", torch.full(td.batch_size, FORWARD, dtype=torch.int64))


# slot 0 starts on id 100 (2 steps), slot 1 on id 101 (3 steps); the queue is consumed at
# each step's episode ends in slot order (worked out in the module docstring's terms):
QUEUE = [1, 2, 1, 3, 2, 1, 1]  # ids 200..206
EXPECTED_IDS = [[100, 100, 200, 201, 201, 204, 204, 205],
                [101, 101, 101, 202, 203, 203, 203, 206]]
EXPECTED_CALLS = [1, 2, 1, 1, 2]  # at t = 1, 2, 3, 4, 6; the end at t = 7 (last step) draws nothing


@pytest.mark.parametrize("wrapped", [False, True])
def test_each_episode_end_loads_the_next_drawn_level(wrapped):
    base = MazeEnv(2, 7, max_steps=10, seed=0)
    env = TransformedEnv(base, InitTracker()) if wrapped else base
    source = ScriptedSource(QUEUE)
    td = env.reset(levels=batch_of(2, 3), level_ids=torch.tensor([100, 101]))
    with use_level_source(env, source):
        batch = env.rollout(8, forward, tensordict=td, break_when_any_done=False, auto_reset=False)
    assert batch["level_id"].tolist() == EXPECTED_IDS
    assert source.calls == EXPECTED_CALLS
    assert base.level_source is None  # restored on exit
    # outside the block, done slots replay their level again
    td = env.reset(levels=batch_of(1, 1), level_ids=torch.tensor([7, 8]))
    again = env.rollout(3, forward, tensordict=td, break_when_any_done=False, auto_reset=False)
    assert again["level_id"].tolist() == [[7, 7, 7], [8, 8, 8]]


def test_a_torchrl_collector_draws_the_same_levels():
    env = MazeEnv(2, 7, max_steps=10, seed=0)
    env.reset(levels=batch_of(2, 3), level_ids=torch.tensor([100, 101]))
    source = ScriptedSource([*QUEUE, 1, 1])
    policy = TensorDictModule(lambda image: torch.full(image.shape[:1], FORWARD, dtype=torch.int64),
                              in_keys=["image"], out_keys=["action"])
    with use_level_source(env, source):
        collector = Collector(env, policy, frames_per_batch=16, total_frames=16,
                              auto_register_policy_transforms=False)
        batch = next(iter(collector))
        collector.shutdown()
    assert batch["level_id"].tolist() == EXPECTED_IDS
    # a collector carries on into its next batch, so the ends at the batch's last step draw too
    assert source.calls == [*EXPECTED_CALLS, 2]


def test_a_source_returning_wrong_levels_is_refused_before_any_slot_changes():
    env = MazeEnv(2, 7, max_steps=10, seed=0)
    td = env.reset(levels=batch_of(1, 3), level_ids=torch.tensor([100, 101]))

    class Wrong:
        def draw(self, n):
            return MazeLevel.empty(9, batch_size=[n]), torch.arange(n)

    with use_level_source(env, Wrong()), pytest.raises(ValueError, match="source Wrong .* 9x9, expected 7x7"):
        env.rollout(3, forward, tensordict=td, break_when_any_done=False, auto_reset=False)
    assert env.level_ids.tolist() == [100, 101]
    with pytest.raises(TypeError, match="draw"):
        with use_level_source(env, object()):
            pass


def bipedal_levels(n: int, seed: int = 0):
    from traced_rl.envs.bipedal import EasyGenerator

    return EasyGenerator(seed=seed).sample(n)


class BipedalSource:
    def __init__(self):
        self.calls: list[int] = []
        self.next_id = 500

    def draw(self, n):
        self.calls.append(n)
        ids = torch.arange(self.next_id, self.next_id + n)
        self.next_id += n
        return bipedal_levels(n, seed=int(ids[0])), ids


def still(td):  # zero torques: nobody falls in 3 steps, every episode is cut by the TimeLimit
    return td.set("action", torch.zeros(*td.batch_size, 4))


@pytest.mark.parametrize("workers", [0, 2])
def test_bipedal_serial_and_parallel_envs_draw_at_episode_ends(workers):
    from traced_rl.envs.bipedal import BipedalLevelEnv, make_parallel_bipedal_env

    env = BipedalLevelEnv(2, max_steps=3, seed=0) if workers == 0 else \
        make_parallel_bipedal_env(2, 1, max_steps=3, seed=0)
    try:
        td = env.reset(levels=bipedal_levels(2), level_ids=torch.tensor([10, 11]))
        source = BipedalSource()
        with use_level_source(env, source):
            batch = env.rollout(7, still, tensordict=td, break_when_any_done=False, auto_reset=False)
        ids = batch["level_id"].reshape(2, 7).tolist()
        # episodes end at t = 2 and 5: one draw of both slots each time (slot order)
        assert ids == [[10, 10, 10, 500, 500, 500, 502], [11, 11, 11, 501, 501, 501, 503]]
        assert source.calls == [2, 2]
        if workers:  # the workers really loaded the drawn levels
            assert env.level_ids.reshape(-1).tolist() == [502, 503]
    finally:
        env.close()


def test_buffer_source_counts_draws_staleness_and_attributes_every_episode():
    # staleness 0 and a near-zero temperature: every draw takes the top-ranked slot (1)
    buf = LevelBuffer(capacity=4, temperature=0.01, staleness_coef=0.0, preset="reference", seed=0)
    slots = buf.insert_batch(batch_of(1, 2, 3), torch.tensor([1.0, 5.0, 3.0]))
    assert slots.tolist() == [0, 1, 2]
    env = MazeEnv(2, 7, max_steps=10, seed=0)
    source = BufferLevelSource(buf)
    idx, levels, ids = source.start(2)
    assert idx.tolist() == [1, 1]
    td = env.reset(levels=levels, level_ids=ids)
    with use_level_source(env, source):
        batch = env.rollout(8, forward, tensordict=td, break_when_any_done=False, auto_reset=False)
    # 2-step episodes end at t = 1, 3, 5 (and 7, the last step): 3 draws per slot + 2 first ones
    assert source.num_draws == 8 and source.distinct_levels() == 1
    assert buf.sampler.staleness[:3].tolist() == [8.0, 0.0, 8.0]  # (empty slot 3 is masked out)
    scores = RegretScore("pvl", alpha=0.0)(_with_values(batch))
    assert scores["level_id"].tolist() == [int(buf.level_ids(torch.tensor([1])))]
    assert scores["num_episodes"].tolist() == [8]  # 4 complete episodes per slot


def _with_values(batch):
    batch["state_value"] = torch.zeros(*batch.shape, 1)
    batch["value_target"] = torch.ones(*batch.shape, 1)
    batch["advantage"] = torch.ones(*batch.shape, 1)
    return batch


def test_start_directions_are_redrawn_at_every_load_and_kept_within_a_rollout():
    # explicit loads: 4000 slots load the same east-facing level
    env = MazeEnv(4000, 7, max_steps=1, randomize_start_dir=True, seed=0)
    env.reset(levels=corridor(1).expand(4000).clone())
    counts = torch.bincount(env.agent_dir, minlength=4)
    assert counts.min() > 900 and counts.max() < 1100  # uniform: 1000 ± 3.2 sd
    assert torch.equal(env.levels.agent_dir, env.agent_dir)  # levels report the drawn direction

    # loads from a source: with max_steps = 1 every step after the first is a fresh load
    env = MazeEnv(256, 7, max_steps=1, randomize_start_dir=True, seed=1)

    class Same:
        def draw(self, n):
            return corridor(1).expand(n).clone(), torch.zeros(n, dtype=torch.int64)

    noop = lambda td: td.set("action", torch.full(td.batch_size, 6, dtype=torch.int64))  # noqa: E731
    td = env.reset(levels=corridor(1).expand(256).clone())
    with use_level_source(env, Same()):
        batch = env.rollout(16, noop, tensordict=td, break_when_any_done=False, auto_reset=False)
    counts = torch.bincount(batch["direction"][:, 1:].reshape(-1), minlength=4)  # 3840 loads
    assert counts.min() > 850 and counts.max() < 1070
    # without a source (new-level and child rollouts) a slot keeps the direction it drew
    td = env.reset(levels=corridor(1).expand(256).clone())
    batch = env.rollout(16, noop, tensordict=td, break_when_any_done=False, auto_reset=False)
    assert bool((batch["direction"] == batch["direction"][:, :1]).all())


def test_dedup_key_includes_the_direction():
    buf = LevelBuffer(capacity=8, preset="reference", seed=0)
    east, south = corridor(2, agent_dir=0), corridor(2, agent_dir=1)
    buf.insert_batch(torch.stack([east, south, east]), torch.tensor([1.0, 1.0, 2.0]))
    assert len(buf) == 2 and buf.counters["duplicates"] == 1


def test_newcomer_staleness_is_observed_count_minus_stamp():
    ref = LevelBuffer(capacity=8, preset="reference", seed=0)
    stamps = ref.observe(4)
    assert stamps.tolist() == [1, 2, 3, 4]
    ref.insert_batch(batch_of(1, 2, 3, 4), torch.ones(4), observed=stamps)
    assert ref.sampler.staleness[:4].tolist() == [3.0, 2.0, 1.0, 0.0]
    stamps = ref.observe(4)  # 5..8; only rows 1 and 3 scored (and offered)
    ref.insert_batch(torch.stack([corridor(1, 1), corridor(1, 2)]), torch.ones(2), observed=stamps[[1, 3]])
    assert ref.sampler.staleness[4:6].tolist() == [2.0, 0.0]
    paper = LevelBuffer(capacity=8, preset="paper", seed=0)
    paper.insert_batch(batch_of(1, 2), torch.ones(2), observed=paper.observe(2))
    assert paper.sampler.staleness[:2].tolist() == [0.0, 0.0]


def test_reference_parents_are_the_first_levels_of_the_lowest_statistic_slots():
    # 4 slots x 6 steps; slot w's first level is 10 + w; later levels must not matter
    level_id = torch.tensor([[10, 10, 20, 20, 20, 20], [11] * 6, [12, 12, 12, 30, 30, 30], [13, 13, 40, 40, 40, 40]])
    done = torch.zeros(4, 6, dtype=torch.bool)
    reward = torch.zeros(4, 6)
    done[0, 1], reward[0, 1] = True, 0.5   # slot 0: episodes of return 0.5 and 0 -> mean 0.25
    done[0, 5] = True
    done[2, 2], reward[2, 2] = True, 0.9   # slot 2: one complete episode (0.9), a cut tail
    done[3, 1] = True                      # slot 3: one episode of return 0
    error = torch.tensor([0.2, 3.0, 0.1, 0.5])  # |R - V| per slot; slot 1's clamps to 1
    batch = TensorDict({"level_id": level_id, "next": {"done": done[..., None], "reward": reward[..., None]},
                        "state_value": torch.zeros(4, 6, 1), "value_target": error[:, None, None].expand(4, 6, 1)},
                       [4, 6])
    stats = reference_edit_statistic(*UEDLoop._rollout_stats(SimpleNamespace(return_key=("next", "reward")), batch))
    assert stats.tolist() == pytest.approx([0.25 - 0.2, 0.0 - 1.0, 0.9 - 0.1, 0.0 - 0.5])
    parents = select_for_editing(torch.tensor([10, 11, 12, 13]), stats, 2, unique=False)
    assert parents.tolist() == [11, 13]


def make_reference_loop(seed: int = 0) -> tuple[UEDLoop, list]:
    torch.manual_seed(seed)
    agent = make_maze_agent(MazeAgentConfig(hidden_size=32, heads=(16,)))
    env = TransformedEnv(MazeEnv(4, 9, max_steps=12, randomize_start_dir=True, seed=seed),
                         Compose(InitTracker(), agent.primer()))
    buf = LevelBuffer(capacity=8, beta=0.0, preset="reference", seed=seed + 2)
    loop = UEDLoop(env, agent.actor, PPO(agent.actor, agent.critic, PPOConfig(epochs=1)), algo="accel",
                   generator=EmptyRoomGenerator(9, seed=seed + 1), editor=MazeEditor(seed=seed + 3), buffer=buf,
                   regret=RegretScore("pvl", alpha=0.0), rollout_length=16, num_parents=2,
                   replay_draws=buf.config.replay_draws)
    batches = []
    rollout = loop.rollout

    def recording(*args, **kwargs):
        batches.append(rollout(*args, **kwargs))
        return batches[-1]

    loop.rollout = recording
    return loop, batches


def test_the_loop_draws_once_per_slot_and_episode_end_and_inserts_levels_as_played():
    loop, batches = make_reference_loop()
    first = loop.cycle()  # an empty buffer: new levels
    assert first["level_buffer/newcomers_admitted"] == len(loop.buffer)
    played = loop.env.levels  # what the env loaded: the directions it drew (spec §4.5)
    assert torch.equal(played.agent_dir, batches[0]["direction"][:, 0])
    stored = loop.buffer.levels(torch.arange(len(loop.buffer)))
    for i in range(len(loop.buffer)):  # every stored level is one of the played ones, direction included
        assert any(bool((stored[i].to_tensordict() == played[j].to_tensordict()).all()) for j in range(4))
    replays = []
    for _ in range(30):
        n = len(batches)
        m = loop.cycle()
        if "level_buffer/draws" in m:
            replay = batches[n]
            ends = int(replay["next", "done"][:, :-1].sum())  # episode ends before the last step
            assert m["level_buffer/draws"] == 4 + ends
            assert m["level_buffer/distinct_replayed"] == replay["level_id"].unique().numel()
            assert "level_buffer/children_admitted" in m
            replays.append(m)
    assert replays and max(m["level_buffer/draws"] for m in replays) > 4
