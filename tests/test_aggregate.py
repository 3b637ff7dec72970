"""rliable aggregates: our wrapper agrees with rliable called directly; shaping by hand."""

from __future__ import annotations

import numpy as np
import pytest

from traced_rl.eval.aggregate import METRICS, aggregate, probability_of_improvement, score_matrix

rliable = pytest.importorskip("rliable")  # the eval extra; dev installs it


def synthetic() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"accel": rng.random((5, 12)) * 0.6, "traced": rng.random((5, 12)) * 0.6 + 0.2}


def test_aggregate_equals_rliable_called_directly():
    from rliable import library as rly
    from rliable import metrics

    scores = synthetic()
    ours = aggregate(scores, reps=500, seed=3)

    def four(x):
        return np.array([metrics.aggregate_median(x), metrics.aggregate_iqm(x), metrics.aggregate_mean(x),
                         metrics.aggregate_optimality_gap(x)])

    np.random.seed(3)  # rliable (arch 7) draws from numpy's global generator
    point, ci = rly.get_interval_estimates(scores, four, reps=500)
    for algo in scores:
        for i, m in enumerate(METRICS):
            assert ours[algo][m] == pytest.approx((point[algo][i], ci[algo][0, i], ci[algo][1, i]))
            low, high = ours[algo][m][1:]
            assert low <= ours[algo][m][0] <= high
    # closed forms of the point estimates
    flat = scores["traced"].ravel()
    assert ours["traced"]["mean"][0] == pytest.approx(flat.mean())
    assert ours["traced"]["optimality_gap"][0] == pytest.approx(1 - flat.mean())  # all scores < 1
    before = np.random.get_state()[1].copy()
    assert aggregate(scores, reps=500, seed=3) == ours  # deterministic given the seed
    assert np.array_equal(np.random.get_state()[1], before)  # numpy's global generator is left alone


def test_probability_of_improvement_equals_rliable_and_orders_the_algorithms():
    from rliable import library as rly
    from rliable import metrics

    s = synthetic()
    ours = probability_of_improvement(s["traced"], s["accel"], reps=100, seed=1)  # rliable is slow: 100 resamples check equality as well
    np.random.seed(1)
    point, ci = rly.get_interval_estimates({"p": (s["traced"], s["accel"])}, metrics.probability_of_improvement,
                                           reps=100)
    assert ours == pytest.approx((float(np.ravel(point["p"])[0]), *map(float, np.ravel(ci["p"]))))
    assert ours[0] > 0.5  # traced's synthetic scores are shifted up
    equal = probability_of_improvement(s["accel"], s["accel"], reps=200)
    assert equal[0] == pytest.approx(0.5)  # ties count half
    with pytest.raises(ValueError, match="same tasks"):
        probability_of_improvement(s["accel"], s["accel"][:, :3])


def test_score_matrix_by_hand():
    rows = [
        {"algo": "a", "seed": 0, "env": "Maze", "solved": 1}, {"algo": "a", "seed": 0, "env": "Maze", "solved": 0},
        {"algo": "a", "seed": 0, "env": "FourRooms", "solved": 1},
        {"algo": "a", "seed": 1, "env": "Maze", "solved": 0}, {"algo": "a", "seed": 1, "env": "FourRooms", "solved": 0},
        {"algo": "b", "seed": 7, "env": "Maze", "solved": 1}, {"algo": "b", "seed": 7, "env": "FourRooms", "solved": 1},
    ]
    m = score_matrix(rows)
    # envs sorted: FourRooms, Maze; seeds sorted
    assert np.array_equal(m["a"], [[1.0, 0.5], [0.0, 0.0]]) and np.array_equal(m["b"], [[1.0, 1.0]])
    with pytest.raises(ValueError, match=r"\(seed, env\)"):
        score_matrix(rows[:-1])  # b has no FourRooms result
    with pytest.raises(ValueError, match="no rows"):
        score_matrix([])
    with pytest.raises(ValueError, match="runs, tasks"):
        aggregate({"a": np.zeros(3)})
