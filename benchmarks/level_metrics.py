"""Batched level metrics over a level buffer vs a per-level Python BFS, same run.

The curriculum logs buffer-wide num_blocks / shortest-path / solvability every cycle
(4000 levels in the paper's maze buffer), so the batched BFS must stay cheap.

    python benchmarks/level_metrics.py [--levels 4000] [--threads 1]
"""

from __future__ import annotations

import argparse
import platform
import time
from collections import deque

import torch

from traced_rl.envs.maze import ClutterGenerator, MazeEditor, MazeLevel


def python_bfs(walls, start, goal) -> int:
    h, w = len(walls), len(walls[0])
    dist = {start: 0}
    queue = deque([start])
    while queue:
        x, y = queue.popleft()
        if (x, y) == goal:
            return dist[(x, y)]
        for nx, ny in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if 0 <= nx < w and 0 <= ny < h and not walls[ny][nx] and (nx, ny) not in dist:
                dist[(nx, ny)] = dist[(x, y)] + 1
                queue.append((nx, ny))
    return -1


def median_time(fn, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--levels", type=int, default=4000)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    # clutter levels after a few edit generations: the kind of mix an ACCEL buffer holds
    levels: MazeLevel = ClutterGenerator(15, seed=0).sample(args.levels)
    editor = MazeEditor(seed=1)
    for _ in range(3):
        levels = editor.mutate(levels)

    batched = median_time(levels.metrics)
    walls = levels.walls.tolist()
    starts = [tuple(p) for p in levels.agent_pos.tolist()]
    goals = [tuple(p) for p in levels.goal_pos.tolist()]
    loop = median_time(lambda: [python_bfs(w, s, g) for w, s, g in zip(walls, starts, goals, strict=True)], repeats=3)
    print(f"machine: {platform.machine()}, {torch.get_num_threads()} thread(s), torch {torch.__version__}, "
          f"{args.levels} levels 15x15")
    print("| metric pass | ms |")
    print("|---|---:|")
    print(f"| MazeLevel.metrics(): num_blocks, shortest_path_length, solvable (batched) | {batched * 1e3:.1f} |")
    print(f"| Python BFS per level (path length only) | {loop * 1e3:.1f} |")


if __name__ == "__main__":
    main()
