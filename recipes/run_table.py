"""A markdown table of logged metrics of several run dirs at a few PPO-update marks.

Each cell is the mean of the rows a metric logged at steps ``mark - window < step <= mark``
(:func:`traced_rl.eval.runs.window_mean`; a per-cycle metric weighs each cycle), so per-update metrics are smoothed and a
metric logged every 250 updates (the in-run ``eval/``) reads its value at the mark; "–"
where a run logged nothing in that window.

    python recipes/run_table.py results/maze/traced_seed0 results/ablations/traced_defer_seed0 \
        --marks 250 500 750 1000 --metrics eval/mean/solved_rate train/solved_rate

Runs are labelled by their dir name; a metric a run never logged is an error naming the
metrics it has (``--metrics`` defaults to a set every maze curriculum run logs).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from traced_rl.eval.runs import read_scalar, scalar_names, window_mean

DEFAULT_METRICS = ("eval/mean/solved_rate", "train/solved_rate", "train/episode_length", "train/explained_variance",
                   "time/cycle_s")


def table(runs: list[Path], metrics: list[str], marks: list[int], window: int, digits: int) -> str:
    """The markdown table: one row per metric x run, one column per mark."""
    lines = ["| metric | run | " + " | ".join(str(m) for m in marks) + " |",
             "|---|---|" + "---:|" * len(marks)]
    for metric in metrics:
        for run in runs:
            rows = read_scalar(run, metric)
            vals = [window_mean(rows, m, window) for m in marks]
            lines.append(f"| `{metric}` | {run.name} | "
                         + " | ".join("–" if v is None else f"{v:.{digits}f}" for v in vals) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python recipes/run_table.py", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run dirs (each with metrics/scalars/)")
    p.add_argument("--metrics", nargs="+", default=list(DEFAULT_METRICS), help="metric names, e.g. train/solved_rate")
    p.add_argument("--marks", nargs="+", type=int, default=[250, 500, 750, 1000], help="PPO-update marks")
    p.add_argument("--window", type=int, default=50, help="the window of updates up to each mark (default 50)")
    p.add_argument("--digits", type=int, default=3, help="decimals (default 3)")
    args = p.parse_args(argv)
    if args.window < 1 or any(m < 1 for m in args.marks):
        p.error("--window and --marks must be positive")
    for run in args.runs:
        if not (run / "metrics" / "scalars").is_dir():
            p.error(f"{run}: not a run dir (no metrics/scalars/)")
        have = set(scalar_names(run))
        missing = [m for m in args.metrics if m not in have]
        if missing:
            p.error(f"{run}: no metric {', '.join(missing)}; it has: {', '.join(sorted(have))}")
    print(table(args.runs, args.metrics, args.marks, args.window, args.digits))
    return 0


if __name__ == "__main__":
    sys.exit(main())
