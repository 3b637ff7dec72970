"""Does it learn? ACCEL and TRACED on the maze for 1000 PPO updates (recipe defaults, seed 0).

Runs the recipe itself (``recipes/traced_maze.py``, CSV logger) once per algorithm, then
reads its logs and prints:

* held-out zero-shot solved rates (the 12 ``minigrid`` mazes) at the evaluation points;
* the emergent-complexity curves: buffer-weighted number of walls and shortest-path length
  (paper Fig. 5), as a table and as ``docs/figures/learning_maze_complexity.png``.

    python benchmarks/learning_maze.py                       # both runs, one after the other
    python benchmarks/learning_maze.py --parallel            # both at once (2+ cores)
    python benchmarks/learning_maze.py --report-only         # re-read finished runs

One seed: a smoke test of learning, not a result with error bars (see docs/results.md).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from traced_rl.eval.runs import read_scalar, window_mean

ROOT = Path(__file__).resolve().parents[1]
COMPLEXITY = ("level_buffer/weighted_num_blocks", "level_buffer/weighted_shortest_path_length")


def run_dir(out: Path, algo: str, seed: int) -> Path:
    return out / f"{algo}_seed{seed}"


def launch(algo: str, args: argparse.Namespace) -> subprocess.Popen:
    d = run_dir(args.out, algo, args.seed)
    d.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(ROOT / "recipes" / "traced_maze.py"), f"algo={algo}", f"updates={args.updates}",
           f"seed={args.seed}", f"eval.interval={args.eval_every}", f"eval.episodes={args.eval_episodes}",
           "logger.backend=csv", f"checkpoint.interval={args.eval_every}", f"hydra.run.dir={d}", *args.overrides]
    log = open(d / "stdout.log", "w")  # noqa: SIM115 - closed when the process ends
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)


def at(rows: list[tuple[int, float]], update: int) -> float | None:
    """Value at the last logged update <= ``update``."""
    before = [v for s, v in rows if s <= update]
    return before[-1] if before else None


def fmt(v: float | None, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def report(args: argparse.Namespace) -> None:
    evals = list(range(args.eval_every, args.updates + 1, args.eval_every))
    dirs = {a: run_dir(args.out, a, args.seed) for a in args.algos}
    print(f"\nheld-out solved rate (minigrid suite, {args.eval_episodes} episodes per maze, stochastic policy)")
    print("| algo | " + " | ".join(f"{u} updates" for u in evals) + " |")
    print("|---|" + "---:|" * len(evals))
    for algo, d in dirs.items():
        rows = read_scalar(d, "eval/mean/solved_rate")
        print(f"| {algo} | " + " | ".join(fmt(at(rows, u)) for u in evals) + " |")
    mazes = sorted(p.parent.name for p in (dirs[args.algos[0]] / "metrics" / "scalars" / "eval").glob("*/solved_rate.csv")
                   if p.parent.name != "mean")
    if mazes:
        print(f"\nper maze at {evals[-1]} updates")
        print("| maze | " + " | ".join(args.algos) + " |")
        print("|---|" + "---:|" * len(args.algos))
        for maze in mazes:
            vals = [fmt(at(read_scalar(dirs[a], f"eval/{maze}/solved_rate"), evals[-1])) for a in args.algos]
            print(f"| {maze} | " + " | ".join(vals) + " |")
    marks = sorted({0, *range(0, args.updates + 1, max(args.updates // 10, 1))})
    for name in COMPLEXITY:
        print(f"\n{name} (replay-probability weighted; mean over the 25 updates up to each mark)")
        print("| algo | " + " | ".join(str(u) for u in marks) + " |")
        print("|---|" + "---:|" * len(marks))
        for algo, d in dirs.items():
            rows = read_scalar(d, name)
            print(f"| {algo} | " + " | ".join(fmt(window_mean(rows, u, 25), 1) for u in marks) + " |")
    for algo, d in dirs.items():
        cycle = read_scalar(d, "time/cycle_s")
        steps = read_scalar(d, "time/env_steps_per_s")
        if steps:
            print(f"\n{algo}: {fmt(steps[-1][1], 0)} env steps/s over the run, {len(cycle)} updates logged")
    plot(dirs, args)


def plot(dirs: dict[str, Path], args: argparse.Namespace) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib missing: no figure)")
        return
    import numpy as np

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    titles = ("buffer-weighted walls", "buffer-weighted shortest path", "held-out solved rate (mean of 12)")
    ylabels = ("walls per level", "steps", "solved rate")
    names = (*COMPLEXITY, "eval/mean/solved_rate")
    window = 25  # the weighted metrics follow the few top-ranked levels: smooth over 25 updates
    for ax, title, ylabel, name in zip(axes, titles, ylabels, names, strict=True):
        for i, (algo, d) in enumerate(dirs.items()):
            rows = read_scalar(d, name)
            if not rows:
                continue
            x, y = np.array([s for s, _ in rows]), np.array([v for _, v in rows])
            colour = f"C{i}"
            if "eval" in name:
                ax.plot(x, y, label=algo, marker="o", color=colour)
                continue
            ax.plot(x, y, color=colour, alpha=0.15, linewidth=0.6)
            if len(y) >= window:
                smooth = np.convolve(y, np.ones(window) / window, mode="valid")
                ax.plot(x[window - 1:], smooth, color=colour, label=f"{algo} ({window}-update mean)")
        ax.set_title(title)
        ax.set_xlabel("PPO updates")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[2].legend(fontsize=8)
    fig.suptitle(f"maze, seed {args.seed}" + (f" ({' '.join(args.overrides)})" if args.overrides else ""))
    fig.tight_layout()
    path = args.figure
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"\nfigure: {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--algos", nargs="+", default=["accel", "traced"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "learning_maze")
    parser.add_argument("--parallel", action="store_true", help="run the algorithms at the same time")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--figure", type=Path, default=ROOT / "docs" / "figures" / "learning_maze_complexity.png")
    parser.add_argument("overrides", nargs="*", help="more recipe overrides (key=value)")
    args = parser.parse_args()
    if not args.report_only:
        start = time.perf_counter()
        procs = {}
        for algo in args.algos:
            procs[algo] = launch(algo, args)
            if not args.parallel:
                procs[algo].wait()
        for algo, proc in procs.items():
            if proc.wait() != 0:
                sys.exit(f"{algo} failed: see {run_dir(args.out, algo, args.seed) / 'stdout.log'}")
        print(f"wall time: {(time.perf_counter() - start) / 60:.1f} min ({'parallel' if args.parallel else 'sequential'})")
    report(args)


if __name__ == "__main__":
    main()
