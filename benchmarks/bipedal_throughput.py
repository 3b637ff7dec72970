"""BipedalWalker env throughput: our TorchRL env against gymnasium's, serial against parallel.

Random actions, episodes restarted when done (gymnasium: ``reset()``; ours: ``reset()``
in the step loop, AutoReplay in ``step_and_maybe_reset``). Every row is the median of
``--rounds`` rounds, the rows interleaved round by round so that a busy machine slows
them alike; ``torch.set_num_threads(--threads)``.

Table 1, one env: gymnasium's ``BipedalWalkerHardcore-v3`` (``gymnasium.make``, a plain
``step`` loop) is the baseline; then TorchRL's ``GymEnv`` of it, and ``BipedalLevelEnv``
on EASY training levels, in a step loop and with ``step_and_maybe_reset``.
Table 2: ``BipedalLevelEnv(W * E)`` in this process against
``make_parallel_bipedal_env(W, E)`` (``step_and_maybe_reset``; worker start not timed).

    python benchmarks/bipedal_throughput.py [--steps 2000] [--rounds 3] [--workers 2] [--envs-per-worker 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs import GymEnv

from traced_rl.envs.bipedal import BipedalLevelEnv, EasyGenerator, make_parallel_bipedal_env


def gym_loop(env: gym.Env, actions: np.ndarray) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - start)


def torchrl_step_loop(env, actions: torch.Tensor) -> float:
    """``step`` + ``["next"]``, ``reset()`` when done: the TorchRL twin of :func:`gym_loop`."""
    td = env.reset()
    start = time.perf_counter()
    for a in actions:
        td["action"] = a
        td = env.step(td)["next"]
        if td["done"].any():
            td = env.reset()
    return len(actions) / (time.perf_counter() - start)


def torchrl_auto_loop(env, actions: torch.Tensor) -> float:
    """``step_and_maybe_reset``, what rollouts and collectors run; env steps per second."""
    td = env.reset()
    start = time.perf_counter()
    for a in actions:
        td["action"] = a
        _, td = env.step_and_maybe_reset(td)
    return len(actions) * env.batch_size.numel() / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="env steps per round (per slot in table 2)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--envs-per-worker", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores (load {load:.1f}), {torch.get_num_threads()} "
          f"thread(s), torch {torch.__version__}, gymnasium {gym.__version__}; {args.steps} steps per round, "
          f"medians of {args.rounds} rounds (env steps / s)\n")

    one = torch.rand(args.steps, 1, 4, generator=g) * 2 - 1
    hardcore = gym.make("BipedalWalkerHardcore-v3")
    gym_env = GymEnv("BipedalWalkerHardcore-v3")
    ours = BipedalLevelEnv(1, seed=0)
    easy = EasyGenerator(seed=0)
    rows: dict[str, list[float]] = {k: [] for k in ("gym", "gymenv", "ours_step", "ours_auto")}
    for _ in range(args.rounds):
        rows["gym"].append(gym_loop(hardcore, one[:, 0].numpy()))
        rows["gymenv"].append(torchrl_step_loop(gym_env, one[:, 0]))
        ours.reset(levels=easy.sample(1))
        rows["ours_step"].append(torchrl_step_loop(ours, one))
        rows["ours_auto"].append(torchrl_auto_loop(ours, one))
    base = statistics.median(rows["gym"])
    labels = {
        "gym": "gymnasium `BipedalWalkerHardcore-v3`, plain step loop (baseline)",
        "gymenv": "TorchRL `GymEnv(\"BipedalWalkerHardcore-v3\")`, step loop",
        "ours_step": "`BipedalLevelEnv(1)`, EASY levels, step loop",
        "ours_auto": "`BipedalLevelEnv(1)`, EASY levels, `step_and_maybe_reset` (AutoReplay)",
    }
    print("| one env | steps/s | vs gymnasium |")
    print("|---|---:|---:|")
    for key, label in labels.items():
        med = statistics.median(rows[key])
        print(f"| {label} | {med:,.0f} | {med / base:.2f}x |")

    w, e = args.workers, args.envs_per_worker
    n = w * e
    many = torch.rand(args.steps, n, 4, generator=g) * 2 - 1
    levels = easy.sample(n)
    serial = BipedalLevelEnv(n, seed=0)
    serial.reset(levels=levels)
    parallel = make_parallel_bipedal_env(w, e, seed=0)
    parallel.reset(levels=levels)  # starts the workers (not timed)
    par_actions = many.view(args.steps, w, e, 4)
    times: dict[str, list[float]] = {"serial": [], "parallel": []}
    for _ in range(args.rounds):
        times["serial"].append(torchrl_auto_loop(serial, many))
        times["parallel"].append(torchrl_auto_loop(parallel, par_actions))
    parallel.close()
    s, p = statistics.median(times["serial"]), statistics.median(times["parallel"])
    print(f"\n| {n} envs, `step_and_maybe_reset` | env steps/s | vs serial |")
    print("|---|---:|---:|")
    print(f"| `BipedalLevelEnv({n})`, one process | {s:,.0f} | 1.00x |")
    print(f"| `make_parallel_bipedal_env({w}, {e})`, {w} worker processes | {p:,.0f} | {p / s:.2f}x |")


if __name__ == "__main__":
    main()
