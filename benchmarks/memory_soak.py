"""Memory soak: RSS of every process of a training run, sampled while it runs.

Starts ``recipes/traced_maze.py`` (TRACED, with its transition-model worker process) on a
small config so that cycles are short, samples the resident set size of the main process
and of each child (``/proc``, Linux) every ``--interval`` seconds, and stops the run with
SIGTERM after ``--cycles`` curriculum cycles (read from its CSV log) or ``--seconds``. Prints
the samples and, per process, the RSS slope over the second half of the run (MB per 100
cycles) next to the sampling noise, and draws ``--figure``.

    python benchmarks/memory_soak.py --cycles 600                       # reference preset (default)
    python benchmarks/memory_soak.py --cycles 600 preset=paper          # any recipe override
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cycles", type=int, default=600)
    parser.add_argument("--seconds", type=float, default=1800)
    parser.add_argument("--interval", type=float, default=10.0)
    parser.add_argument("--figure", type=Path, default=None)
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
    half = samples[len(samples) // 2:]
    print(f"\nsecond half: {half[0][1]}..{half[-1][1]} cycles")
    print("| process | RSS first | RSS last | slope, 2nd half (MB / 100 cycles) | noise (sd of residuals, MB) |")
    print("|---|---:|---:|---:|---:|")
    for name in names:
        pts = [(c, row[name]) for _, c, row in half if name in row and np.isfinite(row[name])]
        if len(pts) < 3:
            continue
        x, y = np.array(pts, dtype=float).T
        slope, icept = np.polyfit(x, y, 1)
        noise = float(np.std(y - (slope * x + icept)))
        first = next(row[name] for _, _, row in samples if name in row)
        print(f"| {name} | {first:.1f} | {y[-1]:.1f} | {slope * 100:+.2f} | {noise:.2f} |")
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
