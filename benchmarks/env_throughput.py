"""Env steps/s of MazeEnv (batched) against gymnasium's `minigrid` (one env), same run.

Random actions over all 7 actions, auto-resets included (TorchRL's
``step_and_maybe_reset``), on 15x15 clutter levels with the paper's training settings
(view 5, see-through walls, max_steps 250). Runs on one thread unless ``--threads``.

    python benchmarks/env_throughput.py [--seconds 2] [--repeats 3] [--threads 1] [--occlusion]
        [--device cpu] [--num-envs 1 16 256 1024]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from traced_rl.envs.maze import ClutterGenerator, MazeEnv, MazeLevel


def maze_steps_per_s(num_envs: int, seconds: float, device: str, occlusion: bool = False) -> float:
    env = MazeEnv(num_envs, 15, max_steps=250, occlusion=occlusion, device=device, seed=0)
    td = env.reset(levels=ClutterGenerator(15, seed=0, device=device).sample(num_envs))
    g = torch.Generator(device=device).manual_seed(0)
    actions = torch.randint(0, 7, (1024, num_envs), generator=g, device=device)
    for t in range(20):  # warm-up
        td["action"] = actions[t]
        _, td = env.step_and_maybe_reset(td)
    steps, start = 0, time.perf_counter()
    while True:
        for t in range(50):
            td["action"] = actions[(steps + t) % 1024]
            _, td = env.step_and_maybe_reset(td)
        steps += 50
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize()
        elapsed = time.perf_counter() - start
        if elapsed > seconds:
            return steps * num_envs / elapsed


def minigrid_steps_per_s(level: MazeLevel, seconds: float) -> float:
    from minigrid.core.grid import Grid
    from minigrid.core.mission import MissionSpace
    from minigrid.core.world_object import Goal, Wall
    from minigrid.minigrid_env import MiniGridEnv

    class Layout(MiniGridEnv):
        def __init__(self):
            super().__init__(mission_space=MissionSpace(mission_func=lambda: "goal"), grid_size=15,
                             max_steps=250, see_through_walls=True, agent_view_size=5)

        def _gen_grid(self, width, height):
            self.grid = Grid(width, height)
            for y, x in level.walls.nonzero().tolist():
                self.grid.set(x, y, Wall())
            self.put_obj(Goal(), *level.goal_pos.tolist())
            self.agent_pos = tuple(level.agent_pos.tolist())
            self.agent_dir = int(level.agent_dir)
            self.mission = "goal"

    env = Layout()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 7, size=4096)
    steps, start = 0, time.perf_counter()
    while True:
        for _ in range(200):
            _, _, term, trunc, _ = env.step(int(actions[steps % 4096]))
            if term or trunc:
                env.reset()
            steps += 1
        elapsed = time.perf_counter() - start
        if elapsed > seconds:
            return steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    parser.add_argument("--repeats", type=int, default=3, help="rounds; the table shows medians")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--device", default="cpu", help="MazeEnv's device (cpu, cuda, cuda:1); minigrid stays on CPU")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1, 16, 256, 1024], help="MazeEnv batch sizes")
    parser.add_argument("--occlusion", action="store_true", help="also time occlusion=True")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    level = ClutterGenerator(15, seed=0).sample(1)[0]
    rows = [("MazeEnv" + (" occlusion" if occ else ""), occ, n)
            for occ in ([False, True] if args.occlusion else [False]) for n in args.num_envs]
    base, sps = [], {r: [] for r in rows}
    # interleave baseline and ours in every round, so machine noise hits both alike
    for _ in range(args.repeats):
        base.append(minigrid_steps_per_s(level, args.seconds))
        for r in rows:
            sps[r].append(maze_steps_per_s(r[2], args.seconds, args.device, r[1]))
    b = float(np.median(base))
    print(f"machine: {platform.machine()}, {torch.get_num_threads()} thread(s), torch {torch.__version__}, "
          f"device {args.device}, median of {args.repeats} rounds of {args.seconds:g}s")
    print(f"| {'env':<22} | {'num_envs':>8} | {'steps/s':>11} | {'x minigrid':>10} |")
    print(f"|{'-' * 24}|{'-' * 10}:|{'-' * 12}:|{'-' * 11}:|")
    print(f"| {'minigrid (gymnasium)':<22} | {1:>8} | {b:>11,.0f} | {1.0:>10.1f} |")
    for r in rows:
        m = float(np.median(sps[r]))
        print(f"| {r[0]:<22} | {r[2]:>8} | {m:>11,.0f} | {m / b:>10.1f} |")


if __name__ == "__main__":
    main()
