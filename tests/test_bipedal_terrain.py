"""ParamBipedalWalker: POET terrain from a level, gymnasium's physics (gymnasium is the oracle)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("Box2D")  # a dependency below Python 3.14 only (pyproject)

from gymnasium.envs.box2d.bipedal_walker import TERRAIN_HEIGHT, TERRAIN_STEP, BipedalWalker

from traced_rl.envs.bipedal import (
    EasyGenerator,
    FullGenerator,
    ParamBipedalWalker,
    make_walker,
    plan_terrain,
)

from .test_bipedal_level import bipedal_levels

FLAT = [0.0, 0, 0, 0, 0, 0, 0, 1]  # every obstacle off, roughness 0
V3 = [1.0, 0, 0, 0, 0, 0, 0, 1]  # gymnasium's normal terrain: roughness 1, no obstacles
END_X = (200 - 10) * TERRAIN_STEP


def _kinds(params, seed):
    return [o["kind"] for o in plan_terrain(params, np.random.default_rng(seed)).obstacles]


def test_all_grass_level_with_roughness_1_is_gymnasiums_walker():
    """Same seed, same draws, same order: terrain, start and the whole trajectory match."""
    ours, theirs = ParamBipedalWalker(V3, seed=11), BipedalWalker()
    obs_ours, _ = ours.reset()
    obs_theirs, _ = theirs.reset(seed=11)
    assert np.array_equal(ours.terrain_x, theirs.terrain_x) and np.array_equal(ours.terrain_y, theirs.terrain_y)
    assert np.array_equal(obs_ours, obs_theirs)
    rng = np.random.default_rng(0)
    for _ in range(120):
        a = rng.uniform(-1.2, 1.2, 4).astype(np.float32)  # raw, partly outside [-1, 1]
        a_ours, a_theirs = ours.step(a), theirs.step(a)
        assert np.array_equal(a_ours[0], a_theirs[0]) and a_ours[1:3] == a_theirs[1:3]
        if a_ours[2]:
            break


def test_same_level_same_polylines_every_episode():
    params, seed = [3.0, 1, 4, 0.5, 2, 0.3, 2.5, 6], 1234
    a, b = ParamBipedalWalker(params, seed), ParamBipedalWalker(params, seed)
    a.reset()
    b.reset()
    line_a, boxes_a = a.terrain_vertices
    line_b, boxes_b = b.terrain_vertices
    assert line_a.shape == (200, 2) and len(boxes_a) > 0
    assert np.array_equal(line_a, line_b) and all(np.array_equal(p, q) for p, q in zip(boxes_a, boxes_b, strict=True))
    for _ in range(30):
        a.step([1.0, -0.5, 0.3, 0.0])
    a.reset()  # a second episode of the same level rebuilds the same terrain
    line_again, boxes_again = a.terrain_vertices
    assert np.array_equal(line_again, line_a) and len(boxes_again) == len(boxes_a)
    assert all(np.array_equal(p, q) for p, q in zip(boxes_again, boxes_a, strict=True))
    a.reset(seed=seed + 1)  # a new seed is a new terrain
    assert not np.array_equal(a.terrain_vertices[0], line_a)


def _trajectory(walker: ParamBipedalWalker, params, seed: int, steps: int = 40) -> np.ndarray:
    walker.set_level(params, seed)
    out = [walker.reset()[0]]
    rng = np.random.default_rng(1)
    out += [walker.step(rng.uniform(-1, 1, 4).tolist())[0] for _ in range(steps)]
    return np.array(out)


@pytest.mark.parametrize("trial", [3, 10])
def test_a_level_replays_bit_exactly_whatever_the_walker_played_before(trial):
    """Each reset builds a fresh Box2D world; reusing one (gymnasium's way) made trial 10
    diverge: its broad phase remembered the earlier episodes and reordered contacts."""
    rng = np.random.default_rng(trial)
    params, seed = FullGenerator(seed=3).sample(8).params[trial % 8].tolist(), int(rng.integers(1000))
    fresh = _trajectory(ParamBipedalWalker(), params, seed)
    used = ParamBipedalWalker()
    for k in range(int(rng.integers(1, 5))):
        used.set_level(EasyGenerator(seed=trial * 10 + k).sample(1).params[0].tolist(), int(rng.integers(1000)))
        used.reset()
        for _ in range(int(rng.integers(1, 30))):
            used.step(rng.uniform(-1, 1, 4).tolist())
    _trajectory(used, params, seed, steps=15)  # a first, shorter episode of the level
    assert np.array_equal(_trajectory(used, params, seed), fresh)


def test_all_obstacles_disabled_is_flat_grass():
    walker = ParamBipedalWalker(FLAT, seed=5)
    walker.reset()
    line, boxes = walker.terrain_vertices
    assert boxes == [] and walker.plan.obstacles == []
    assert np.allclose(line[:, 1], TERRAIN_HEIGHT) and np.allclose(np.diff(line[:, 0]), TERRAIN_STEP)
    # every Box2D body is a ground edge: 199 segments
    assert len(walker.terrain) == 199


def test_roughness_scales_the_grass_profile():
    """Without obstacles y - H0 = roughness * z, with z independent of the roughness:
    sign(H0 - y) = sign(-z) for roughness > 0."""
    base = np.array(plan_terrain(V3, np.random.default_rng(3)).y) - TERRAIN_HEIGHT
    for r in (0.5, 5.0, 10.0):
        p = list(V3)
        p[0] = r
        y = np.array(plan_terrain(p, np.random.default_rng(3)).y) - TERRAIN_HEIGHT
        assert np.allclose(y, r * base, atol=1e-9)
    assert np.abs(base[:21]).max() == 0  # the start pad is flat
    assert np.abs(base).max() > 0.05


@pytest.mark.parametrize(
    ("params", "enabled"),
    [
        ([0, 0, 0.79, 0, 0.19, 0, 0.19, 9], set()),  # everything just below its threshold
        ([0, 0.8, 0, 0, 0, 0, 0, 1], {"pit"}),  # pair order does not matter: max is 0.8
        ([0, 0, 0, 0.2, 0, 0, 0, 1], {"stump"}),
        ([0, 0, 0, 0, 0, 0, 0.2, 2], {"stairs"}),
        ([0, 0, 1, 0, 1, 0, 1, 2], {"pit", "stump", "stairs"}),
    ],
)
def test_each_obstacle_appears_iff_enabled(params, enabled):
    seen = set()
    for seed in range(6):
        seen |= set(_kinds(params, seed))
    assert seen == enabled


@settings(max_examples=40, deadline=None)
@given(levels=bipedal_levels(max_batch=1), seed=st.integers(0, 2**32 - 1))
def test_terrain_follows_the_level_for_any_params(levels, seed):
    p = levels.params[0].tolist()
    pit, stump, stair = sorted(p[1:3]), sorted(p[3:5]), sorted(p[5:7])
    plan = plan_terrain(p, np.random.default_rng(seed))
    assert len(plan.x) == len(plan.y) == 200 and np.all(np.diff(plan.x) > 0)
    assert np.all(np.isfinite(plan.y))
    enabled = {k for k, on in levels.enabled().items() if bool(on[0])}
    assert {o["kind"] for o in plan.obstacles} <= enabled
    tol = 1e-6
    boxes = 0
    for o in plan.obstacles:
        if o["kind"] == "pit":
            assert 1 + pit[0] - tol <= o["width"] <= 1 + pit[1] + tol
            boxes += 2
        elif o["kind"] == "stump":
            assert stump[0] - tol <= o["height"] <= stump[1] + tol and o["height"] > 0.01
            boxes += 1
        else:
            assert stair[0] - tol <= o["height"] <= stair[1] + tol
            assert 0 <= o["steps"] < round(p[7]) and o["slope"] in (-1, 1)
            boxes += o["steps"]
    assert len(plan.polygons) == boxes
    for poly in map(np.array, plan.polygons):  # axis-aligned boxes of positive size
        assert poly.shape == (4, 2) and np.ptp(poly[:, 0]) > 0 and np.ptp(poly[:, 1]) > 0
    # the walker starts on a flat pad at H0
    assert np.allclose(plan.y[:21], plan.y[0]) and math.isclose(plan.y[0], TERRAIN_HEIGHT)


def test_obstacle_types_are_drawn_uniformly_among_the_enabled():
    kinds = [k for seed in range(40) for k in _kinds([0, 0, 1, 0, 1, 0, 1, 2], seed)]
    counts = {k: kinds.count(k) / len(kinds) for k in ("pit", "stump", "stairs")}
    assert all(abs(c - 1 / 3) < 0.07 for c in counts.values()), counts
    # a segment follows every grass segment: one obstacle every 6..10 + its own length
    assert 10 <= len(kinds) / 40 <= 20


def test_pit_width_follows_the_pit_gap():
    plan = plan_terrain([0, 5, 5, 0, 0, 0, 0, 1], np.random.default_rng(0))
    assert plan.obstacles and all(o["kind"] == "pit" and o["width"] == 6.0 for o in plan.obstacles)
    walls = [np.array(p) for p in plan.polygons]
    for o, (left, right) in zip(plan.obstacles, zip(walls[::2], walls[1::2], strict=True), strict=True):
        x0 = o["index"] * TERRAIN_STEP
        assert left[:, 0].min() == pytest.approx(x0) and right[:, 0].min() == pytest.approx(x0 + 6 * TERRAIN_STEP)
        assert np.ptp(left[:, 1]) == pytest.approx(4 * TERRAIN_STEP)  # 4 steps deep
        # the ground drops 4 steps between the walls and comes back up on the right one
        i = o["index"]
        assert np.allclose(plan.y[i + 1:i + 7], TERRAIN_HEIGHT - 4 * TERRAIN_STEP)
        if i + 7 < len(plan.y):  # the track may end inside the last pit
            assert plan.y[i + 7] == pytest.approx(TERRAIN_HEIGHT)
    # an unsorted pair: widths 1 + U(2, 3.5)
    widths = [o["width"] for s in range(5) for o in plan_terrain([0, 3.5, 2, 0, 0, 0, 0, 1],
                                                                 np.random.default_rng(s)).obstacles]
    assert min(widths) >= 3.0 and max(widths) <= 4.5 and max(widths) - min(widths) > 0.5
    # a fractional width: the rim point sits on the right wall's far edge
    plan = plan_terrain([0, 1.5, 1.5, 0, 0, 0, 0, 1], np.random.default_rng(0))
    i = plan.obstacles[0]["index"]
    assert plan.x[i + 4] == pytest.approx((i + 2.5 + 1) * TERRAIN_STEP)


def test_stumps_and_stairs_sizes():
    plan = plan_terrain([0, 0, 0, 2, 2, 0, 0, 1], np.random.default_rng(0))
    for poly in map(np.array, plan.polygons):
        assert np.ptp(poly[:, 0]) == pytest.approx(TERRAIN_STEP)  # stump width 1
        assert np.ptp(poly[:, 1]) == pytest.approx(2 * TERRAIN_STEP)
    steps, slopes = set(), set()
    for seed in range(30):
        plan = plan_terrain([0, 0, 0, 0, 0, 2, 2, 5], np.random.default_rng(seed))
        for o in plan.obstacles:
            steps.add(o["steps"])
            slopes.add(o["slope"])
        for poly in map(np.array, plan.polygons):
            assert np.ptp(poly[:, 0]) == pytest.approx(4 * TERRAIN_STEP)
            assert np.ptp(poly[:, 1]) == pytest.approx(2 * TERRAIN_STEP)
    assert steps == {0, 1, 2, 3, 4} and slopes == {-1, 1}  # randint(5): 0..4, never 5
    # the EASY stairs (stair_steps 1) have no steps at all
    assert all(o["steps"] == 0 for s in range(5) for o in plan_terrain(
        [0, 0, 0, 0, 0, 0, 0.4, 1], np.random.default_rng(s)).obstacles)


def test_terminal_conditions_are_gymnasiums():
    walker = ParamBipedalWalker(FLAT, seed=0)
    walker.reset()
    for _ in range(200):
        _, reward, terminated, truncated, _ = walker.step([1.0, 1.0, -1.0, -1.0])
        if terminated:
            break
    assert terminated and reward == -100 and not truncated  # fell over
    walker.reset()
    shift = END_X + 0.5 - walker.hull.position[0]
    for body in [walker.hull, *walker.legs]:  # carry the whole walker past the end
        body.position = (body.position[0] + shift, body.position[1])
    _, reward, terminated, _, _ = walker.step([0.0] * 4)
    assert terminated and reward != -100  # past the end of the track: success
    limited = make_walker(FLAT, seed=0, max_episode_steps=7)
    limited.reset()
    flags = [limited.step(np.zeros(4, np.float32))[3] for _ in range(7)]
    assert flags == [False] * 6 + [True]


def test_bad_level_params_raise():
    with pytest.raises(ValueError, match="stump_height_b is outside its FULL range"):
        ParamBipedalWalker([0, 0, 0, 0, 5.5, 0, 0, 1])
    walker = ParamBipedalWalker(FLAT)
    with pytest.raises(ValueError, match="8 values"):
        walker.reset(options={"params": [0.0] * 9})
    with pytest.raises(ValueError, match="ground_roughness is NaN"):
        walker.set_level([float("nan")] + FLAT[1:], 0)
