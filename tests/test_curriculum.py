"""Level buffer, Task Priority sampler, Co-Learnability and edit selection: closed forms."""

from __future__ import annotations

import math

import pytest
import torch

from traced_rl.curriculum import (
    CurriculumConfig,
    LevelBuffer,
    TaskPrioritySampler,
    select_for_editing,
)
from traced_rl.curriculum.editing import reference_edit_statistic
from traced_rl.envs.maze import EmptyRoomGenerator, MazeLevel


def levels(n: int, seed: int = 0):
    return EmptyRoomGenerator(9, seed=seed).sample(n)


def buffer(scores, capacity=None, **kwargs) -> LevelBuffer:
    kwargs.setdefault("temperature", 1.0)
    kwargs.setdefault("staleness_coef", 0.0)
    buf = LevelBuffer(capacity=capacity or len(scores), seed=0, **kwargs)
    buf.insert_batch(levels(len(scores)), torch.tensor(scores, dtype=torch.float32))
    return buf


def normalized(x):
    x = torch.tensor(x, dtype=torch.float64)
    return (x / x.sum()).float()


# ---------------------------------------------------------------------- sampling distribution
def test_rank_weights_closed_form_with_ties_empty_slots_and_temperature():
    buf = buffer([1.0, 3.0, 2.0, 3.0], capacity=5, temperature=0.5)
    # ranks by score, ties by slot: slot1 -> 1, slot3 -> 2, slot2 -> 3, slot0 -> 4; slot4 empty
    assert buf.sampler.ranks()[:4].tolist() == [4, 1, 3, 2]
    h = normalized([4 ** -2, 1, 3 ** -2, 2 ** -2])
    assert torch.allclose(buf.level_weights(), torch.cat([h, torch.zeros(1)]), atol=1e-6)


def test_staleness_mix_closed_form():
    buf = buffer([1.0, 3.0, 2.0, 3.0], capacity=5, temperature=0.5, staleness_coef=0.25)
    buf.sampler.staleness[:4] = torch.tensor([2.0, 0.0, 1.0, 1.0])
    h = normalized([4 ** -2, 1, 3 ** -2, 2 ** -2])
    c = torch.tensor([0.5, 0.0, 0.25, 0.25])
    assert torch.allclose(buf.level_weights()[:4], 0.75 * h + 0.25 * c, atol=1e-6)
    buf.sampler.staleness.zero_()  # all fresh: the staleness part is uniform over occupied
    assert torch.allclose(buf.level_weights()[:4], 0.75 * h + 0.25 * torch.full((4,), 0.25), atol=1e-6)


def test_beta_times_colearnability_changes_the_ranking():
    buf = buffer([1.0, 3.0, 2.0], beta=0.5)
    assert buf.sampler.ranks().tolist() == [3, 1, 2]
    buf.sampler.co_learnability[0] = 5.0  # S0 = 1 + 0.5 * 5 = 3.5 > 3
    assert buf.sampler.ranks().tolist() == [1, 2, 3]
    assert torch.allclose(buf.level_weights(), normalized([1, 1 / 2, 1 / 3]), atol=1e-6)


def test_rank_over_all_slots_matters_only_for_negative_scores():
    occupied = buffer([-1.0, -2.0], capacity=3)
    every = buffer([-1.0, -2.0], capacity=3, rank_over="all")
    assert torch.allclose(occupied.level_weights()[:2], normalized([1, 1 / 2]), atol=1e-6)
    # the empty slot (score 0) takes rank 1, pushing the occupied ones to ranks 2 and 3
    assert torch.allclose(every.level_weights()[:2], normalized([1 / 2, 1 / 3]), atol=1e-6)
    assert every.level_weights()[2] == 0


def test_empirical_sampling_frequencies_match_the_weights():
    buf = buffer([0.5, 2.0, 1.0, 4.0, 3.0], temperature=0.7)
    expected = buf.level_weights()
    idx, _ = buf.sample_replay_levels(20000)
    freq = torch.bincount(idx, minlength=5).float() / 20000
    assert torch.allclose(freq, expected, atol=0.012)


def test_staleness_bookkeeping_per_draw():
    buf = buffer([1.0, 2.0, 3.0, 4.0], staleness_coef=0.5)
    buf.sampler.staleness[:] = torch.tensor([5.0, 0.0, 2.0, 7.0])
    idx, _ = buf.sample_replay_levels(6)
    expected = torch.tensor([5.0, 0.0, 2.0, 7.0]) + 6
    for m, i in enumerate(idx.tolist()):
        expected[i] = 6 - 1 - m  # reset at its draw, +1 for each later draw
    assert torch.equal(buf.sampler.staleness, expected)


def test_draws_use_the_staleness_of_the_moment():
    # rho = 1: pure staleness; a drawn slot has staleness 0 and cannot be drawn right again
    buf = buffer([1.0, 1.0, 1.0], staleness_coef=1.0)
    buf.sampler.staleness[:] = torch.tensor([1.0, 1.0, 1.0])
    idx, _ = buf.sample_replay_levels(30)
    assert (idx[1:] != idx[:-1]).all()


# ---------------------------------------------------------------------- replay decision
@pytest.mark.parametrize("schedule,size,rate", [("fixed", 4, 0.0), ("fixed", 5, 0.8), ("fixed", 9, 0.8),
                                                ("proportionate", 4, 0.0), ("proportionate", 5, 0.5),
                                                ("proportionate", 7, 0.7), ("proportionate", 10, 0.8)])
def test_replay_decision_schedules(schedule, size, rate):
    buf = buffer([1.0] * size, capacity=10, replay_schedule=schedule, replay_prob=0.8, min_fill=0.5)
    decisions = torch.tensor([buf.sample_replay_decision() for _ in range(4000)], dtype=torch.float32)
    assert abs(float(decisions.mean()) - rate) < 0.03


def test_empty_buffer_never_replays():
    buf = LevelBuffer(capacity=4, min_fill=0.0, seed=0)
    assert not buf.sample_replay_decision()
    with pytest.raises(RuntimeError, match="empty level buffer"):
        buf.sample_replay_levels(1)


# ---------------------------------------------------------------------- insert / evict
def test_paper_eviction_removes_the_lowest_priority_and_always_inserts():
    buf = buffer([2.0, 1.0, 3.0], eviction="paper")
    assert buf.insert_batch(levels(1, 1), torch.tensor([0.5])).tolist() == [1]
    assert buf.sampler.difficulty.tolist() == [2.0, 0.5, 3.0]
    # the newcomer is now the lowest: the next one replaces it
    assert buf.insert_batch(levels(1, 2), torch.tensor([0.7])).tolist() == [1]
    assert len(buf) == 3 and len(buf._rb.storage) == 3


def test_reference_eviction_uses_replay_probability_and_can_reject():
    buf = buffer([2.0, 1.0, 3.0], eviction="reference", temperature=1.0, staleness_coef=0.5)
    buf.sampler.staleness[:] = torch.tensor([0.0, 10.0, 0.0])
    # h = [1/2, 1/3, 1] / (11/6), c = [0, 1, 0]: P = [0.136, 0.591, 0.273] -> victim slot 0
    assert int(buf.level_weights().argmin()) == 0
    assert buf.insert_batch(levels(1, 1), torch.tensor([1.5])).tolist() == [-1]  # 1.5 < 2: rejected
    assert buf.counters["rejected"] == 1
    assert buf.insert_batch(levels(1, 2), torch.tensor([2.5])).tolist() == [0]
    assert buf.sampler.difficulty.tolist() == [2.5, 1.0, 3.0]


def test_overwrites_do_not_corrupt_len_and_ids_are_fresh():
    buf = LevelBuffer(capacity=3, seed=0)
    slots = buf.insert_batch(levels(10), torch.arange(10, dtype=torch.float32))
    assert len(buf) == 3 and len(buf._rb.storage) == 3
    # paper eviction: each newcomer takes the lowest-scored slot (0, 1, 2, 0, 1, 2, 0, 1, 2, 0),
    # so only the last three survive the batch
    assert slots.tolist() == [-1] * 7 + [1, 2, 0]
    assert buf.level_ids(torch.arange(3)).tolist() == [9, 7, 8]
    assert buf.slots_of(torch.tensor([0, 9])).tolist()[0] == -1  # the first level was evicted


def test_dedup_updates_the_buffered_level():
    lv = levels(3)
    buf = LevelBuffer(capacity=4, preset="reference", seed=0)
    first = buf.insert_batch(lv, torch.tensor([1.0, 2.0, 3.0]))
    again = buf.insert_batch(lv[1:2], torch.tensor([5.0]))
    assert again.tolist() == [int(first[1])]
    assert len(buf) == 3 and buf.counters["duplicates"] == 1
    assert float(buf.sampler.difficulty[first[1]]) == 5.0
    no_dedup = LevelBuffer(capacity=4, preset="paper", seed=0)
    no_dedup.insert_batch(lv, torch.tensor([1.0, 2.0, 3.0]))
    assert no_dedup.insert_batch(lv[1:2], torch.tensor([5.0])).tolist() == [3]


def test_dedup_index_stays_bounded_by_the_capacity():
    """Issue 13: the fingerprint -> slots index kept an empty set for every level that ever
    left the buffer (it grew by every insertion of a long run)."""
    buf = LevelBuffer(capacity=4, preset="reference", seed=0)
    for k in range(50):
        lv = levels(4, seed=k + 1)
        buf.insert_batch(lv, torch.arange(4, dtype=torch.float32) + 10.0 * (k + 1))
        parents = torch.arange(2)
        buf.replace_batch(parents, levels(2, seed=1000 + k), torch.tensor([1e4 + k, 1e4 + k]))
    assert buf.counters["inserted"] + buf.counters["replaced"] > 4 * 20
    held = {slot for slots in buf._slots_by_hash.values() for slot in slots}
    assert len(buf._slots_by_hash) <= buf.capacity and all(buf._slots_by_hash.values())
    assert held == set(buf.sampler.valid.nonzero().squeeze(-1).tolist())
    assert all(int(buf._hash[s]) in buf._slots_by_hash for s in held)


def test_children_replace_parents():
    buf = buffer([1.0, 2.0, 3.0])
    old_ids = buf.level_ids(torch.tensor([0, 2]))
    children = levels(2, seed=7)
    buf.replace_batch(torch.tensor([2, 0]), children, torch.tensor([9.0, 8.0]))
    assert buf.sampler.difficulty.tolist() == [8.0, 2.0, 9.0]
    assert (buf.slots_of(old_ids) == -1).all()
    assert (buf.levels(torch.tensor([2])).to_tensordict() == children[0:1].to_tensordict()).all()
    with pytest.raises(ValueError, match="distinct"):
        buf.replace_batch(torch.tensor([1, 1]), children, torch.tensor([1.0, 1.0]))


def test_update_batch_and_extras():
    buf = buffer([1.0, 2.0])
    buf.update_batch(torch.tensor([1]), torch.tensor([0.5]), extras={"max_return": torch.tensor([0.7])})
    buf.update_batch(torch.tensor([1]), torch.tensor([0.4]), extras={"max_return": torch.tensor([0.2])})
    assert buf.sampler.difficulty.tolist() == pytest.approx([1.0, 0.4])
    assert buf.sampler.extras["max_return"][1] == pytest.approx(0.7)  # a running max
    with pytest.raises(IndexError, match="empty"):
        LevelBuffer(capacity=3, seed=0).update_batch(torch.tensor([0]), torch.tensor([1.0]))
    with pytest.raises(ValueError, match="finite"):
        buf.update_batch(torch.tensor([0]), torch.tensor([float("nan")]))
    with pytest.raises(ValueError, match="2 scores for 1 levels"):
        buf.update_batch(torch.tensor([0]), torch.tensor([1.0, 2.0]))


def test_stats_weight_level_metrics_by_replay_probability():
    buf = buffer([1.0, 3.0])
    w = buf.level_weights()
    blocks = buf.sampler.extras["num_blocks"]
    stats = buf.stats()
    assert stats["size"] == 2 and stats["difficulty_max"] == 3.0
    assert stats["weighted_num_blocks"] == pytest.approx(float((w * blocks).sum()))
    assert stats["weighted_solvable"] == pytest.approx(1.0)


def test_census_splits_the_buffer_by_solvability():
    open_room = MazeLevel.from_text("#####\n#A..#\n#...#\n#..G#\n#####")
    walled_in = MazeLevel.from_text("#####\n#A..#\n#..##\n#.#G#\n#####")
    lv = torch.stack([open_room, walled_in, open_room])
    buf = LevelBuffer(capacity=4, seed=0, temperature=1.0, staleness_coef=0.0)
    buf.insert_batch(lv, torch.tensor([1.0, 3.0, 2.0]))
    c = buf.census("solvable")
    # ranks: slot 1 (3.0) -> 1, slot 2 -> 2, slot 0 -> 3; weights 1/r over 1 + 1/2 + 1/3 = 11/6
    assert c[False]["levels"] == 1 and c[False]["replay_weight"] == pytest.approx(6 / 11)
    assert c[True]["levels"] == 2 and c[True]["replay_weight"] == pytest.approx((1 / 2 + 1 / 3) * 6 / 11)
    assert c[True]["difficulty"] == pytest.approx(1.5) and c[False]["difficulty"] == pytest.approx(3.0)
    # the level metrics too, unweighted: the open room has no inner walls and a 4-move path
    assert c[True]["num_blocks"] == 0 and c[False]["num_blocks"] == 2
    assert c[True]["shortest_path_length"] == 4 and "solvable" not in c[True]
    empty = LevelBuffer(capacity=2, seed=0)
    empty.insert_batch(torch.stack([open_room]), torch.tensor([1.0]))
    assert empty.census()[False]["levels"] == 0 and math.isnan(empty.census()[False]["difficulty"])
    with pytest.raises(KeyError, match="no level metric 'walls'; it keeps .*'solvable'"):
        buf.census("walls")


# ---------------------------------------------------------------------- Co-Learnability
def _scripted_cycles(buf: LevelBuffer) -> list[dict]:
    """Four replay cycles on slots A..D (0..3) with difficulties [4, 3, 2, 1]."""
    script = [([0, 1], [3.0, 3.0]), ([2], [1.0]), ([0, 3], [4.0, 0.0]), ([1], [1.0])]
    out = []
    for slots, scores in script:
        buf.update_batch(torch.tensor(slots), torch.tensor(scores))
        out.append(buf.end_replay_cycle())
    return out


def test_paper_colearnability_on_a_scripted_sequence():
    buf = buffer([4.0, 3.0, 2.0, 1.0], colearnability="paper", beta=0.5)
    stats = _scripted_cycles(buf)
    # CL_1 = mean(4-3, 3-3) = 0.5 (nothing replayed before: no credit); CL_2 = 2-1 = 1 -> A, B;
    # CL_3 = mean(3-4, 1-0) = 0 -> C; CL_4 = 3-1 = 2 -> A, D
    assert [s["cl"] for s in stats] == pytest.approx([0.5, 1.0, 0.0, 2.0])
    assert buf.sampler.co_learnability.tolist() == pytest.approx([2.0, 1.0, 0.0, 2.0])
    assert buf.sampler.priority_scores().tolist() == pytest.approx([5.0, 1.5, 1.0, 1.0])


def test_reference_colearnability_on_a_scripted_sequence():
    buf = buffer([4.0, 3.0, 2.0, 1.0], colearnability="reference", beta=0.5)
    stats = _scripted_cycles(buf)
    # cycle 1: every slot changed since insertion, all fresh -> d = 0, CL 0
    # cycle 2: C 2 -> 1, d = 1 -> +1 to A, B, C, D (C was reset by its re-score, then credited)
    # cycle 3: A 3 -> 4 (reset), D 1 -> 0 (reset): d = -1, 1 -> CL 0 added to C
    # cycle 4: B 3 -> 1 (reset): d = 2 -> +2 to A and D
    assert [s["cl"] for s in stats] == pytest.approx([0.0, 1.0, 0.0, 2.0])
    assert buf.sampler.co_learnability.tolist() == pytest.approx([2.0, 0.0, 1.0, 2.0])
    assert buf.sampler.priority_scores().tolist() == pytest.approx([5.0, 1.0, 1.5, 1.0])


def test_reference_colearnability_keeps_slot_history_across_eviction():
    buf = buffer([4.0, 3.0, 2.0, 1.0], colearnability="reference", eviction="paper")
    _scripted_cycles(buf)
    # priorities S = difficulty + CL = [4+2, 1+0, 1+1, 0+2]: B (slot 1) is the lowest
    slot = int(buf.insert_batch(levels(1, 9), torch.tensor([5.0]))[0])
    assert slot == 1
    stats = buf.end_replay_cycle()
    # the new level inherits the slot's history (B's last score, 1.0): d = 1 - 5
    assert stats["cl"] == pytest.approx(-4.0) and stats["num_diffs"] == 1


def test_paper_colearnability_skips_evicted_levels():
    buf = buffer([4.0, 3.0], colearnability="paper", eviction="paper")
    buf.update_batch(torch.tensor([1]), torch.tensor([2.0]))
    buf.end_replay_cycle()  # T_1 = {B}
    buf.insert_batch(levels(1, 5), torch.tensor([9.0]))  # evicts B (lowest: 2.0)
    buf.update_batch(torch.tensor([0]), torch.tensor([1.0]))
    stats = buf.end_replay_cycle()
    assert stats["cl"] == pytest.approx(3.0) and stats["num_credited"] == 0
    assert buf.sampler.co_learnability.tolist() == [0.0, 0.0]


# ---------------------------------------------------------------------- edit selection
def test_select_for_editing_paper_rule_unique_levels():
    chosen = select_for_editing(torch.tensor([5, 2, 5, 7]), torch.tensor([0.3, 0.1, 0.05, 0.9]), 2)
    assert chosen.tolist() == [5, 2]


def test_select_for_editing_flattens_2d_input_dcd_issue_11():
    indices = torch.tensor([[0, 1, 2], [3, 4, 5]])
    values = torch.tensor([[0.5, 0.4, 0.3], [0.2, 0.9, 0.1]])
    assert select_for_editing(indices, values, 2).tolist() == [5, 3]
    assert select_for_editing(indices, values, 2, unique=False).tolist() == [5, 3]


def test_select_for_editing_reference_rule_per_env():
    stat = reference_edit_statistic(torch.tensor([1.0, 0.5, 0.0, 0.2]), torch.tensor([0.5, 3.0, 0.1, -2.0]))
    assert stat.tolist() == pytest.approx([0.5, -0.5, -0.1, 1.2])
    first_levels = torch.tensor([10, 11, 11, 12])  # envs 1 and 2 started on the same level
    assert select_for_editing(first_levels, stat, 2, unique=False).tolist() == [11, 11]
    with pytest.raises(ValueError, match="same number"):
        select_for_editing(torch.tensor([1, 2]), torch.tensor([1.0]), 1)


# ---------------------------------------------------------------------- checkpoints
def test_state_dict_and_dumps_round_trip_restore_identical_sampling(tmp_path):
    buf = buffer([1.0, 2.0, 3.0, 0.5, 2.5], capacity=8, staleness_coef=0.3, colearnability="paper")
    buf.sample_replay_levels(3)
    buf.update_batch(torch.tensor([0]), torch.tensor([2.2]))
    buf.end_replay_cycle()
    state = buf.state_dict()
    buf.dumps(tmp_path / "buf")

    a = LevelBuffer(capacity=8, temperature=1.0, staleness_coef=0.3, colearnability="paper", seed=123)
    a.load_state_dict(state)
    b = LevelBuffer(capacity=8, temperature=1.0, staleness_coef=0.3, colearnability="paper", seed=456)
    b.loads(tmp_path / "buf")
    ref_idx, ref_levels = buf.sample_replay_levels(10)
    for other in (a, b):
        idx, lv = other.sample_replay_levels(10)
        assert torch.equal(idx, ref_idx)
        assert (lv.to_tensordict() == ref_levels.to_tensordict()).all()
        assert torch.equal(other.sampler.staleness, buf.sampler.staleness)
        assert len(other) == len(buf) == 5


def test_storage_rows_no_level_was_written_to_are_zero_in_checkpoints(monkeypatch, tmp_path):
    # LazyTensorStorage allocates with empty_like: make that memory junk on purpose
    real = torch.empty_like

    def junk(x, *args, **kwargs):
        out = real(x, *args, **kwargs)
        return out.apply_(lambda t: t.fill_(1)) if hasattr(out, "apply_") else out.fill_(1)

    monkeypatch.setattr(torch, "empty_like", junk)
    buf = buffer([1.0, 2.0, 3.0], capacity=8)
    monkeypatch.setattr(torch, "empty_like", real)
    stored = buf._rb.storage._storage  # what state_dict() and dumps() write
    assert stored.walls.shape == (8, 9, 9)
    for key, value in stored.items(True, True):
        assert not value[3:].any(), f"rows 3-7 of {key} hold junk"
    assert (stored[:3].to_tensordict() == levels(3).to_tensordict()).all()

    # a checkpoint written before the rows were zeroed is cleaned on load, both ways
    buf._rb.storage._storage[3:].apply_(lambda t: t.fill_(1))
    buf.dumps(tmp_path / "buf")
    state = buf.state_dict()
    for load in (lambda b: b.load_state_dict(state), lambda b: b.loads(tmp_path / "buf")):
        other = LevelBuffer(capacity=8, temperature=1.0, staleness_coef=0.0, seed=0)
        load(other)
        rows = other._rb.storage._storage
        assert not any(v[3:].any() for v in rows.values(True, True))
        assert (other.levels(torch.arange(3)).to_tensordict() == levels(3).to_tensordict()).all()


def test_loading_state_from_another_config_is_refused(tmp_path):
    buf = buffer([1.0, 2.0], capacity=4)
    buf.dumps(tmp_path / "buf")
    other = LevelBuffer(capacity=4, temperature=0.5, staleness_coef=0.0, seed=0)
    with pytest.raises(ValueError, match="mismatched keys: \\['temperature'\\]"):
        other.load_state_dict(buf.state_dict())
    with pytest.raises(ValueError, match="temperature"):
        other.loads(tmp_path / "buf")


# ---------------------------------------------------------------------- configs
@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(temperature=0.0), "temperature must be > 0"),
        (dict(temperature=-1.0), "temperature must be > 0"),
        (dict(staleness_coef=1.5), r"staleness_coef must be in \[0, 1\]"),
        (dict(staleness_coef=-0.1), r"staleness_coef must be in \[0, 1\]"),
        (dict(capacity=0), "capacity must be a positive int"),
        (dict(preset="accel"), "unknown preset 'accel'"),
        (dict(eviction="fifo"), "eviction must be one of"),
        (dict(replay_prob=2.0), r"replay_prob must be in \[0, 1\]"),
        (dict(buffer_size=10), r"unknown curriculum config keys \['buffer_size'\]"),
    ],
)
def test_invalid_configs_raise_at_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LevelBuffer(**kwargs)


def test_presets_set_switches_and_overrides_win():
    paper, ref = CurriculumConfig(preset="paper"), CurriculumConfig(preset="reference")
    assert (paper.colearnability, paper.replay_schedule, paper.eviction, paper.children) == (
        "paper", "fixed", "paper", "replace")
    assert (ref.colearnability, ref.replay_schedule, ref.eviction, ref.children, ref.dedup) == (
        "reference", "proportionate", "reference", "compete", True)
    mixed = CurriculumConfig(preset="reference", eviction="paper")
    assert mixed.eviction == "paper" and mixed.colearnability == "reference"


def test_sampler_is_a_torchrl_sampler_with_the_full_contract(tmp_path):
    from torchrl.data.replay_buffers.samplers import Sampler

    s = TaskPrioritySampler(4, temperature=0.5)
    assert isinstance(s, Sampler)
    s.extend(torch.tensor([0, 1]))
    s.update_priority(torch.tensor([0, 1]), torch.tensor([1.0, 2.0]))
    assert s.ranks()[:2].tolist() == [2, 1]
    s.dumps(tmp_path / "s")
    t = TaskPrioritySampler(4, temperature=0.5)
    t.loads(tmp_path / "s")
    assert torch.equal(t.weights(), s.weights())
    t._empty()
    assert len(t) == 0


def test_a_newcomer_evicted_by_a_later_one_in_the_same_batch_is_reported_rejected():
    buf = buffer([2.0, 1.0, 3.0], eviction="paper")
    out = buf.insert_batch(levels(2, 3), torch.tensor([0.5, 0.7]))
    assert out.tolist() == [-1, 1]  # 0.5 went into slot 1, then 0.7 replaced it
    assert (buf.levels(torch.tensor([1])).to_tensordict() == levels(2, 3)[1:2].to_tensordict()).all()


def test_incremental_rank_cache_matches_a_fresh_sort():
    buf = buffer(torch.rand(50, generator=torch.Generator().manual_seed(0)).tolist(), eviction="reference",
                 staleness_coef=0.3, temperature=0.5, rank_over="all")
    g = torch.Generator().manual_seed(1)
    for _ in range(20):
        buf.insert_batch(levels(3, 5), torch.rand(3, generator=g) * 2)
        cached = buf.sampler.ranks().clone()
        buf.sampler._sorted = None
        assert torch.equal(cached, buf.sampler.ranks())
        assert buf.sampler.lowest_weight_slot() == int(torch.where(
            buf.sampler.valid, buf.level_weights(), float("inf")).argmin())


def test_dedup_within_one_batch():
    lv = levels(2)
    both = torch.stack([lv[0], lv[1], lv[0]])
    buf = LevelBuffer(capacity=5, preset="reference", seed=0)
    out = buf.insert_batch(both, torch.tensor([1.0, 2.0, 3.0]))
    assert out.tolist() == [0, 1, 0] and len(buf) == 2
    assert buf.sampler.difficulty[0] == 3.0


def test_levels_keep_their_type_after_a_checkpoint_round_trip(tmp_path):
    from traced_rl.envs.maze import MazeLevel

    buf = buffer([1.0, 2.0])
    other = LevelBuffer(capacity=2, temperature=1.0, staleness_coef=0.0, seed=0)
    other.load_state_dict(buf.state_dict())
    _, lv = other.sample_replay_levels(2)
    assert isinstance(lv, MazeLevel) and isinstance(other.levels(torch.tensor([0])), MazeLevel)
    buf.dumps(tmp_path / "b")
    third = LevelBuffer(capacity=2, temperature=1.0, staleness_coef=0.0, seed=0)
    third.loads(tmp_path / "b")
    assert isinstance(third.sample_replay_levels(1)[1], MazeLevel)
    with pytest.raises(ValueError, match="holds MazeLevel levels"):
        buf.insert_batch(levels(1).to_tensordict(), torch.tensor([1.0]))
