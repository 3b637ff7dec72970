"""One curriculum cycle of the level buffer at the paper's maze capacity (4000), one thread.

A cycle: replay decision, sample 16 levels, update their 16 scores, Co-Learnability,
insert 16 new levels (into a full buffer: eviction), and buffer statistics. Level
metrics (BFS) for the 16 newcomers are timed separately: they are computed once per
level at insertion (``level_metrics``) and cached per slot.

    python benchmarks/curriculum_cycle.py [--capacity 4000] [--batch 16] [--cycles 200]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from traced_rl.curriculum import LevelBuffer
from traced_rl.envs.maze import ClutterGenerator, MazeEditor


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--capacity", type=int, default=4000)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--cycles", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    # fresh newcomers every cycle (repeated ones would exercise the duplicate path instead)
    pool = MazeEditor(seed=1).mutate(ClutterGenerator(15, seed=0).sample(args.capacity + args.batch * (args.cycles + 5)))

    print(f"machine: {platform.machine()}, {torch.get_num_threads()} thread(s), torch {torch.__version__}; "
          f"capacity {args.capacity}, batch {args.batch}, medians of {args.cycles} cycles (ms)")
    print("| preset | sample | update | CL | insert | stats | cycle | level metrics of the newcomers |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for preset in ("paper", "reference"):
        buf = LevelBuffer(capacity=args.capacity, preset=preset, seed=0, level_metrics=None)
        buf.insert_batch(pool[: args.capacity], torch.rand(args.capacity, generator=g))
        times: dict[str, list[float]] = {k: [] for k in ("sample", "update", "cl", "insert", "stats", "metrics")}
        for c in range(args.cycles + 5):
            t = [time.perf_counter()]
            buf.sample_replay_decision()
            idx, _ = buf.sample_replay_levels(args.batch)
            t.append(time.perf_counter())
            uniq = idx.unique()
            buf.update_batch(uniq, torch.rand(uniq.numel(), generator=g))
            t.append(time.perf_counter())
            buf.end_replay_cycle()
            t.append(time.perf_counter())
            start = args.capacity + c * args.batch
            new = pool[start: start + args.batch]
            buf.insert_batch(new, torch.rand(args.batch, generator=g) + 0.5)
            t.append(time.perf_counter())
            buf.stats()
            t.append(time.perf_counter())
            new.metrics()
            t.append(time.perf_counter())
            if c >= 5:
                for k, a, b in zip(times, t[:-1], t[1:], strict=True):
                    times[k].append((b - a) * 1e3)
        med = {k: statistics.median(v) for k, v in times.items()}
        cycle = sum(med[k] for k in ("sample", "update", "cl", "insert", "stats"))
        print(f"| {preset} | {med['sample']:.3f} | {med['update']:.3f} | {med['cl']:.3f} | {med['insert']:.3f} | "
              f"{med['stats']:.3f} | **{cycle:.3f}** | {med['metrics']:.3f} |")


if __name__ == "__main__":
    main()
