"""Memory soak: RSS of every process of a training run, sampled while it runs.

Starts ``recipes/traced_maze.py`` (TRACED, with its transition-model worker process) on a
small config so that cycles are short, samples the resident set size of the main process
and of each child (``/proc``, Linux) every ``--interval`` seconds, and stops the run with
SIGTERM after ``--cycles`` curriculum cycles (read from its CSV log) or ``--seconds``. Prints
the samples and, per process, the RSS slope (MB per 100 cycles, least squares) over the first
and over the second half of the samples, each next to its noise (the sd of the fit's
residuals): warm-up growth that saturates shows in the first half only. A sample taken while
a process works on a large batch sits above its baseline (the worker's padded transition-model
batches: tens of MB for a moment), so the second half is also fitted on its floor, the lowest
sample of every ``--floor-window`` samples: a leak raises the floor, a transient peak does not.
``--samples`` saves the samples as CSV, ``--figure`` draws them.

    python benchmarks/memory_soak.py --cycles 2000                      # reference preset (default)
    python benchmarks/memory_soak.py --cycles 2000 preset=paper         # any recipe override
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from traced_rl.eval.runs import read_scalar

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["algo=traced", "collector.num_envs=8", "collector.rollout_length=64", "level_buffer.capacity=64",
         "updates=1000000", "eval.interval=0", "logger.backend=csv", "checkpoint.interval=0"]


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def children(pid: int) -> list[int]:
    kids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if ppid == pid:
                kids.append(int(entry.name))
    return sorted(kids)


def name_of(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return str(pid)
    text = b" ".join(cmd).decode(errors="replace")
    return "resource_tracker" if "resource_tracker" in text else "worker" if "spawn_main" in text else str(pid)


def cycles_so_far(run_dir: Path) -> int:
    rows = read_scalar(run_dir, "loop/cycles")
    return int(rows[-1][1]) if rows else 0


def fit(pts: list[tuple[int, float]]) -> tuple[float, float] | None:
    """Least-squares slope (MB per cycle) of ``(cycles, MB)`` points and the sd of its residuals."""
    if len(pts) < 3:
        return None
    x, y = np.array(pts, dtype=float).T
    slope, icept = np.polyfit(x, y, 1)
    return float(slope), float(np.std(y - (slope * x + icept)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cycles", type=int, default=600)
    parser.add_argument("--seconds", type=float, default=1800)
    parser.add_argument("--interval", type=float, default=10.0)
    parser.add_argument("--figure", type=Path, default=None)
    parser.add_argument("--samples", type=Path, default=None, help="write the samples here (CSV)")
    parser.add_argument("--floor-window", type=int, default=6, help="samples per floor point (6: one a minute)")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    run_dir = Path(tempfile.mkdtemp(prefix="memory_soak_"))
    cmd = [sys.executable, str(ROOT / "recipes" / "traced_maze.py"), *SMALL, *args.overrides, f"hydra.run.dir={run_dir}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    samples: list[tuple[float, int, dict[str, float]]] = []  # (seconds, cycles, name -> MB)
    start = time.monotonic()
    try:
        while proc.poll() is None and time.monotonic() - start < args.seconds:
            time.sleep(args.interval)
            row = {"main": rss_mb(proc.pid) or float("nan")}
            for kid in children(proc.pid):
                mb = rss_mb(kid)
                if mb is not None:
                    row[name_of(kid)] = mb
            cycles = cycles_so_far(run_dir)
            samples.append((time.monotonic() - start, cycles, row))
            print(f"{samples[-1][0]:7.0f} s  {cycles:6d} cycles  " + "  ".join(f"{k} {v:7.1f} MB" for k, v in row.items()),
                  flush=True)
            if cycles >= args.cycles:
                break
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGTERM)
            proc.wait(timeout=120)
    names = sorted({k for _, _, row in samples for k in row})
    if args.samples is not None:
        args.samples.parent.mkdir(parents=True, exist_ok=True)
        with open(args.samples, "w") as out:
            out.write(",".join(["seconds", "cycles", *names]) + "\n")
            for t, c, row in samples:
                out.write(",".join([f"{t:.1f}", str(c), *(f"{row.get(n, float('nan')):.2f}" for n in names)]) + "\n")
    mid = len(samples) // 2
    halves = samples[:mid], samples[mid:]
    print(f"\nfirst half: {halves[0][0][1]}..{halves[0][-1][1]} cycles, "
          f"second half: {halves[1][0][1]}..{halves[1][-1][1]} cycles")
    print("| process | RSS first | RSS last | slope, 1st half | slope, 2nd half | slope of the floor, 2nd half |")
    print("|---|---:|---:|---:|---:|---:|")
    for name in names:
        pts = [[(c, row[name]) for _, c, row in half if name in row and np.isfinite(row[name])] for half in halves]
        w = max(1, args.floor_window)
        floor = [min(pts[1][i:i + w], key=lambda p: p[1]) for i in range(0, len(pts[1]), w)]
        fits = [fit(pts[0]), fit(pts[1]), fit(floor)]
        if fits[1] is None:
            continue
        first = next(row[name] for _, _, row in samples if name in row)
        last = next(row[name] for _, _, row in reversed(samples) if name in row)
        cells = [f"{f[0] * 100:+.2f} ± {f[1]:.2f}" if f is not None else "–" for f in fits]
        print(f"| {name} | {first:.1f} | {last:.1f} | {' | '.join(cells)} |")
    print("(slopes in MB / 100 cycles ± the sd of the fit's residuals in MB)")
    if args.figure is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 3.6))
        for name in names:
            pts = [(c, row[name]) for _, c, row in samples if name in row]
            ax.plot(*zip(*pts, strict=True), marker=".", label=name)
        ax.set_xlabel("curriculum cycles")
        ax.set_ylabel("RSS (MB)")
        ax.set_title("memory soak: " + " ".join(args.overrides or ["defaults"]))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.figure, dpi=110)
        print(f"figure: {args.figure}")


if __name__ == "__main__":
    main()
