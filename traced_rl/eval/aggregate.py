"""Aggregate zero-shot results across seeds and tasks with ``rliable`` (Agarwal et al., 2021).

The paper reports median, IQM, mean and optimality gap of the per-task solved rates with
stratified-bootstrap 95% confidence intervals, and the probability of improvement of one
algorithm over another. This module only shapes the data and calls ``rliable``; it does
not re-implement any statistic.

    matrix = score_matrix(rows)                       # {algo: float[runs, tasks]}
    table = aggregate(matrix, reps=2000, seed=0)      # {algo: {metric: (point, low, high)}}
    p = probability_of_improvement(matrix["traced"], matrix["accel"], seed=0)

``rliable`` is the ``eval`` extra (``pip install -e ".[eval]"``; ``dev`` includes it).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping
from contextlib import contextmanager

import numpy as np

__all__ = ["METRICS", "score_matrix", "aggregate", "probability_of_improvement"]

#: the four aggregates of the paper, in its order
METRICS = ("median", "iqm", "mean", "optimality_gap")


@contextmanager
def _numpy_seed(seed: int):
    """rliable's bootstrap (through ``arch`` 7) ignores a ``RandomState`` argument but draws
    from numpy's global generator: seed that, and put it back afterwards."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _rliable():
    try:
        from rliable import library, metrics
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("aggregates need rliable: pip install -e '.[eval]'") from err
    return library, metrics


def score_matrix(rows: Iterable[Mapping], value: str = "solved") -> dict[str, np.ndarray]:
    """Per algorithm, the mean of ``value`` per (seed, env): ``{algo: float64[seeds, envs]}``.

    ``rows`` are tidy records with ``algo``, ``seed``, ``env`` and ``value`` (e.g. one per
    episode, as ``python -m traced_rl.eval`` writes). Every algorithm must have the same
    envs and every (seed, env) cell at least one row.
    """
    cells: dict[str, dict[tuple, list[float]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        cells[str(row["algo"])][(int(row["seed"]), str(row["env"]))].append(float(row[value]))
    if not cells:
        raise ValueError("no rows to aggregate")
    envs = sorted({env for per_algo in cells.values() for _, env in per_algo})
    out = {}
    for algo, per_algo in sorted(cells.items()):
        seeds = sorted({seed for seed, _ in per_algo})
        missing = [(s, e) for s in seeds for e in envs if (s, e) not in per_algo]
        if missing:
            raise ValueError(f"algo {algo!r} has no results for (seed, env) {missing[:5]}")
        out[algo] = np.array([[np.mean(per_algo[s, e]) for e in envs] for s in seeds])
    return out


def aggregate(scores: Mapping[str, np.ndarray], *, reps: int = 2000, confidence: float = 0.95,
              seed: int = 0) -> dict[str, dict[str, tuple[float, float, float]]]:
    """Median, IQM, mean and optimality gap of ``scores[algo]`` (``[runs, tasks]``, higher is
    better, 1 = solved) with stratified-bootstrap confidence intervals.

    Returns ``{algo: {metric: (point estimate, CI low, CI high)}}``; deterministic given ``seed``.
    """
    library, metrics = _rliable()
    for algo, s in scores.items():
        if np.ndim(s) != 2 or 0 in np.shape(s):
            raise ValueError(f"scores[{algo!r}] must be a non-empty [runs, tasks] array, got shape {np.shape(s)}")

    def four(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_median(x), metrics.aggregate_iqm(x), metrics.aggregate_mean(x),
                         metrics.aggregate_optimality_gap(x)])

    with _numpy_seed(seed):
        point, ci = library.get_interval_estimates(dict(scores), four, reps=reps, confidence_interval_size=confidence)
    return {algo: {m: (float(point[algo][i]), float(ci[algo][0, i]), float(ci[algo][1, i]))
                   for i, m in enumerate(METRICS)} for algo in scores}


def probability_of_improvement(x: np.ndarray, y: np.ndarray, *, reps: int = 2000, confidence: float = 0.95,
                               seed: int = 0) -> tuple[float, float, float]:
    """P(X > Y): the probability that algorithm X beats Y on a random task (ties count
    half), with a stratified-bootstrap CI: ``(point, low, high)``. ``x, y: [runs, tasks]``
    with the same tasks (the run counts may differ)."""
    library, metrics = _rliable()
    if np.shape(x)[1:] != np.shape(y)[1:]:
        raise ValueError(f"x and y must have the same tasks, got shapes {np.shape(x)} and {np.shape(y)}")
    with _numpy_seed(seed):
        point, ci = library.get_interval_estimates(
            {"x,y": (np.asarray(x), np.asarray(y))}, metrics.probability_of_improvement, reps=reps,
            confidence_interval_size=confidence)
    low, high = np.ravel(ci["x,y"])
    return float(np.ravel(point["x,y"])[0]), float(low), float(high)
