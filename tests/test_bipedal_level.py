"""BipedalLevel (validation, metrics, difficulty bands), the generators and the ACCEL editor."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torchrl.data import LazyTensorStorage

pytest.importorskip("Box2D")  # a dependency below Python 3.14 only (pyproject)

from traced_rl.envs.bipedal import (
    EASY_HIGH,
    EASY_LOW,
    FULL_HIGH,
    FULL_LOW,
    METRIC_NAMES,
    PARAM_NAMES,
    BipedalEditor,
    BipedalLevel,
    EasyGenerator,
    FullGenerator,
    band_names,
    make_generator,
)
from traced_rl.envs.bipedal.generators import SEED_HIGH


@st.composite
def bipedal_levels(draw, max_batch: int = 8) -> BipedalLevel:
    """Valid level batches: each parameter anywhere in its FULL range (the bounds and the
    activation thresholds are drawn often), ``stair_steps`` integral, any int64 seed."""
    n = draw(st.integers(1, max_batch))
    rows = []
    for _ in range(n):
        row = []
        for i in range(len(PARAM_NAMES)):
            lo, hi = float(FULL_LOW[i]), float(FULL_HIGH[i])
            if i == 7:
                row.append(float(draw(st.integers(int(lo), int(hi)))))
            else:
                special = st.sampled_from([lo, hi, 0.2, 0.8, 2.4, 4.5, 6.0])
                value = draw(st.one_of(special, st.floats(lo, hi, width=32)))
                row.append(min(max(value, lo), hi))
        rows.append(row)
    seeds = draw(st.lists(st.integers(-(2**63), 2**63 - 1), min_size=n, max_size=n))
    return BipedalLevel.from_params(torch.tensor(rows), torch.tensor(seeds, dtype=torch.int64))


def _level(*params: float, seed: int = 0) -> BipedalLevel:
    return BipedalLevel.from_params(list(params), seed)


# ---------------------------------------------------------------------------- the level
def test_level_is_a_batchable_tensorclass():
    a = _level(1, 0, 0.8, 0, 0.4, 0, 0.4, 1, seed=3)
    b = _level(9, 10, 2, 5, 0, 1, 4, 9, seed=-4)
    batch = torch.stack([a, b])
    assert batch.shape == (2,) and batch.params.shape == (2, 8) and batch.seed.tolist() == [3, -4]
    assert torch.equal(batch[1].params, b.params)
    storage = LazyTensorStorage(10)
    storage.set(torch.arange(2), batch)
    assert torch.equal(storage[torch.tensor([1, 0])].seed, torch.tensor([-4, 3]))
    # a scalar seed is broadcast over a batch
    assert BipedalLevel.from_params(torch.zeros(3, 8) + FULL_LOW, 7).seed.tolist() == [7, 7, 7]


@pytest.mark.parametrize(
    ("index", "value", "needle"),
    [
        (1, float("nan"), "pit_gap_a is NaN or infinite"),
        (6, float("inf"), "stair_height_b is NaN or infinite"),
        (0, 10.5, "ground_roughness is outside its FULL range [0, 10]"),
        (3, -0.1, "stump_height_a is outside its FULL range [0, 5]"),
        (7, 0.0, "stair_steps is outside its FULL range [1, 9]"),
        (4, 5.01, "stump_height_b is outside its FULL range [0, 5]"),
    ],
)
def test_bad_params_name_the_parameter_and_the_index(index, value, needle):
    params = torch.tensor([[0.0, 0, 0, 0, 0, 0, 0, 1]] * 3)
    params[2, index] = value
    with pytest.raises(ValueError, match="invalid BipedalLevel") as err:
        BipedalLevel(params=params, seed=torch.zeros(3, dtype=torch.int64), batch_size=[3]).validate()
    assert needle in str(err.value) and "[[2]]" in str(err.value)


def test_wrong_lengths_and_dtypes_are_rejected():
    with pytest.raises(ValueError, match=r"8 values \(ground_roughness, pit_gap_a"):
        BipedalLevel.from_params([0.0] * 7)
    with pytest.raises(ValueError, match="params must have shape"):
        BipedalLevel(params=torch.zeros(2, 9), seed=torch.zeros(2, dtype=torch.int64), batch_size=[2]).validate()
    with pytest.raises(ValueError, match="params must be float32"):
        BipedalLevel(params=torch.ones(8, dtype=torch.float64), seed=torch.tensor(0), batch_size=[]).validate()
    with pytest.raises(ValueError, match="seed must be int64"):
        BipedalLevel(params=torch.ones(8), seed=torch.tensor(0.5), batch_size=[]).validate()


def test_metrics_sort_pairs_and_round_steps():
    levels = torch.stack([
        _level(0.3, 7, 2, 0.1, 4, 3, 1, 4.4),
        _level(0, 0, 0.8, 0, 0.4, 0, 0.4, 1),
    ])
    m = levels.metrics()
    assert tuple(m) == METRIC_NAMES
    assert m["pit_gap_low"].tolist() == [2.0, 0.0] and m["pit_gap_high"].tolist() == pytest.approx([7.0, 0.8])
    assert m["stump_height_low"].tolist() == pytest.approx([0.1, 0.0])
    assert m["stump_height_high"].tolist() == pytest.approx([4.0, 0.4])
    assert m["stair_height_low"].tolist() == [1.0, 0.0]
    assert m["stair_height_high"].tolist() == pytest.approx([3.0, 0.4])
    assert m["stair_steps"].tolist() == [4.0, 1.0]
    assert m["ground_roughness"].dtype == torch.float32
    # level 0: pit high 7 >= 6 and stump high 4 >= 2.4 -> 2 thresholds -> Challenging
    assert m["difficulty_band"].tolist() == [2, 0]
    assert {k: v.tolist() for k, v in levels.enabled().items()} == {
        "stump": [True, True], "stairs": [True, True], "pit": [True, True]}
    assert {k: bool(v) for k, v in _level(0, 0.79, 0, 0.19, 0, 0, 0.19, 9).enabled().items()} == {
        "stump": False, "stairs": False, "pit": False}


@pytest.mark.parametrize(
    ("params", "band"),
    [
        ((4.49, 0, 5.99, 0, 2.39, 0, 4.99, 9), 0),  # every value just below its threshold
        ((4.5, 0, 0, 0, 0, 0, 0, 1), 1),  # roughness met exactly (>=)
        ((0, 6, 0, 0, 0, 0, 0, 1), 1),  # pit gap a = 6 is the pair's max
        ((0, 0, 0, 2.4, 0, 0, 0, 1), 1),
        ((0, 0, 0, 0, 0, 0, 5, 1), 1),  # stairs: only the FULL maximum 5 meets it
        ((4.5, 0, 0, 0, 0, 5, 0, 1), 2),
        ((10, 10, 10, 5, 5, 5, 5, 9), 2),  # all four: still Challenging
    ],
)
def test_difficulty_bands(params, band):
    level = _level(*params)
    assert int(level.difficulty_band()) == band
    assert band_names(level.difficulty_band().unsqueeze(0)) == [("Easy", "Moderate", "Challenging")[band]]


def test_band_names_rejects_unknown_ids():
    assert band_names(torch.tensor([0, 2, 1])) == ["Easy", "Challenging", "Moderate"]
    with pytest.raises(ValueError, match="0, 1 or 2"):
        band_names([3])


# ---------------------------------------------------------------------------- generators
def test_easy_generator_matches_the_easy_ranges():
    levels = EasyGenerator(seed=0).sample(5000)
    levels.validate()
    p = levels.params
    assert torch.equal(p[:, 1:], EASY_LOW[1:].expand(5000, 7))  # all but roughness fixed
    rough = p[:, 0]
    assert 0 <= rough.min() and rough.max() <= 0.6
    assert abs(rough.mean().item() - 0.3) < 0.01 and abs(rough.std().item() - 0.6 / math.sqrt(12)) < 0.01
    assert torch.equal(EASY_HIGH[1:], EASY_LOW[1:])
    assert (levels.seed >= 0).all() and (levels.seed < SEED_HIGH).all() and levels.seed.unique().numel() > 4990
    # every EASY level generates pits, stumps and (step-less) stairs, and is Easy
    assert all(bool(v.all()) for v in levels.enabled().values())
    assert (levels.difficulty_band() == 0).all()


def test_full_generator_is_uniform_over_full_ranges():
    levels = FullGenerator(seed=1).sample(20000)
    levels.validate()
    p = levels.params
    mid = (FULL_LOW + FULL_HIGH) / 2
    assert torch.allclose(p[:, :7].mean(0), mid[:7], atol=0.08)
    steps = p[:, 7]
    assert torch.equal(steps, steps.round())
    counts = torch.bincount(steps.long(), minlength=10)[1:].float() / 20000
    # round(U[1, 9]): 1 and 9 have half the mass of 2..8 (1/16 vs 1/8)
    assert torch.allclose(counts, torch.tensor([1 / 16] + [1 / 8] * 7 + [1 / 16]), atol=0.01)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 50), kind=st.sampled_from(["easy", "full"]))
def test_generators_sample_valid_levels_in_their_ranges(seed, n, kind):
    levels = make_generator(kind, seed=seed).sample(n)
    low, high = (EASY_LOW, EASY_HIGH) if kind == "easy" else (FULL_LOW, FULL_HIGH)
    assert levels.shape == (n,) and levels.params.dtype == torch.float32 and levels.seed.dtype == torch.int64
    levels.validate()
    assert ((levels.params >= low) & (levels.params <= high)).all()
    assert torch.equal(levels.params[:, 7], levels.params[:, 7].round())
    assert ((levels.seed >= 0) & (levels.seed < SEED_HIGH)).all()
    again = make_generator(kind, seed=seed).sample(n)
    assert torch.equal(again.params, levels.params) and torch.equal(again.seed, levels.seed)


def test_generators_are_reproducible_and_checkpointable():
    a, b = EasyGenerator(seed=5), EasyGenerator(seed=5)
    assert torch.equal(a.sample(4).params, b.sample(4).params)
    state = a.rng.get_state()
    first = a.sample(3)
    a.rng.set_state(state)
    again = a.sample(3)
    assert torch.equal(first.params, again.params) and torch.equal(first.seed, again.seed)
    assert isinstance(make_generator("full", seed=0), FullGenerator)
    assert isinstance(make_generator("easy"), EasyGenerator)
    with pytest.raises(ValueError, match="unknown BipedalWalker level generator"):
        make_generator("clutter")
    with pytest.raises(ValueError, match="n must be >= 0"):
        EasyGenerator(seed=0).sample(-1)


# ---------------------------------------------------------------------------- editor
@settings(max_examples=60, deadline=None)
@given(levels=bipedal_levels(), seed=st.integers(0, 2**31 - 1), num_edits=st.integers(1, 4))
def test_editor_stays_in_range_and_edits_at_most_num_edits(levels, seed, num_edits):
    child = BipedalEditor(num_edits, seed=seed).mutate(levels)
    child.validate()
    assert child.shape == levels.shape
    assert (child.params >= FULL_LOW).all() and (child.params <= FULL_HIGH).all()
    changed = (child.params != levels.params).sum(-1)
    assert (changed <= num_edits).all()
    assert torch.equal(child.params[:, 7], child.params[:, 7].round())
    assert (child.seed != levels.seed).all()
    assert ((child.seed >= 0) & (child.seed < SEED_HIGH)).all()
    # non-roughness edits move by multiples of the §3.3 step, unless a bound was in reach
    steps = torch.tensor([0.4, 0.4, 0.2, 0.2, 0.2, 0.2, 1.0])
    parent = levels.params[:, 1:]
    delta = child.params[:, 1:] - parent
    multiple = (delta / steps - (delta / steps).round()).abs() < 1e-3
    reach = num_edits * steps
    near_bound = (parent - FULL_LOW[1:] < reach) | (FULL_HIGH[1:] - parent < reach)
    assert (multiple | near_bound).all()
    assert ((child.params[:, 0] - levels.params[:, 0]).abs() <= 0.6 * num_edits + 1e-5).all()


def test_editor_draws_match_spec_probabilities():
    n = 30000
    parents = BipedalLevel.from_params(torch.tensor([5.0, 5, 5, 2.5, 2.5, 2.5, 2.5, 5]).expand(n, 8), 1)
    child = BipedalEditor(1, seed=0).mutate(parents)
    delta = child.params - parents.params
    changed = delta != 0
    assert (changed.sum(-1) <= 1).all()
    # direction 0 is one of three: a third of the single edits are no-ops
    assert abs((changed.sum(-1) == 0).float().mean().item() - 1 / 3) < 0.015
    # the index is uniform over the 8 parameters: 2/3 * 1/8 of the children change each
    assert torch.allclose(changed.float().mean(0), torch.full((8,), 2 / 3 / 8), atol=0.01)
    # fixed steps: exactly +-0.4 / +-0.2 / +-1; roughness: +-U(0, 0.6)
    for i, step in [(1, 0.4), (2, 0.4), (3, 0.2), (6, 0.2), (7, 1.0)]:
        assert torch.allclose(delta[changed[:, i], i].abs(), torch.tensor(step), atol=1e-5)
    rough = delta[changed[:, 0], 0]
    assert rough.abs().max() <= 0.6 and abs(rough.abs().mean().item() - 0.3) < 0.02
    assert abs((rough > 0).float().mean().item() - 0.5) < 0.05


def test_editor_clips_and_rejects_bad_input():
    top = _level(10, 10, 10, 5, 5, 5, 5, 9)
    children = BipedalEditor(3, seed=0).mutate(top.expand(500).clone())
    assert (children.params <= FULL_HIGH).all() and (children.params >= FULL_LOW).all()
    assert (children.params < FULL_HIGH).any()  # some moved down
    with pytest.raises(ValueError, match="1-D batch"):
        BipedalEditor(seed=0).mutate(top)
    bad = top.expand(2).clone()
    bad.params[1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"pit_gap_b is NaN or infinite at batch indices \[\[1\]\]"):
        BipedalEditor(seed=0).mutate(bad)
    with pytest.raises(ValueError, match="num_edits"):
        BipedalEditor(0)
