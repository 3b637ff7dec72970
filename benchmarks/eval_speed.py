"""Zero-shot evaluation speed: what ``python -m traced_rl.eval`` spends per checkpoint on the maze.

A trained snapshot (``--run``, e.g. ``runs/learning_maze/traced_seed0``) or, without one, a
fresh paper-config student (its episodes mostly run to the step limit: the slow case) plays
``--episodes`` episodes of each ``minigrid`` maze through the CLI's own
:func:`~traced_rl.eval.cli.evaluate_runs` path (:func:`~traced_rl.eval.heldout.run_episodes`).
Rows: 1 and 2 torch threads, interleaved round by round; the median of ``--rounds``.

    python benchmarks/eval_speed.py [--run runs/learning_maze/traced_seed0] [--episodes 100] [--rounds 3]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

from traced_rl.envs.suites import load_suite
from traced_rl.eval.heldout import run_episodes
from traced_rl.eval.runs import Student, load_run, load_student
from traced_rl.train.maze import build_maze_agent

CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "config" / "traced_maze.yaml"


def fresh_student() -> Student:
    cfg = OmegaConf.to_container(OmegaConf.load(CONFIG), resolve=False)
    torch.manual_seed(0)
    agent = build_maze_agent(cfg)
    return Student(0, agent.actor_step, lambda: [agent.primer()], agent)


def one_pass(student: Student, episodes: int) -> tuple[float, int]:
    """Seconds for every maze of the suite and the steps of the evaluated episodes (the sum of
    their lengths; slots whose episode ended early keep stepping until the batch is done)."""
    steps = 0
    start = time.perf_counter()
    for entry in load_suite("minigrid").values():
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            stats = run_episodes(student.actor, entry, episodes, env_transforms=student.env_transforms)
        steps += int(stats["length"].sum())
    return time.perf_counter() - start, steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, default=None, help="a maze run dir (default: a fresh student)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    student = load_student(load_run(args.run)) if args.run else fresh_student()
    what = f"{args.run} @ {student.updates} updates" if args.run else "a fresh paper-config student"
    times: dict[int, list[float]] = {1: [], 2: []}
    steps = 0
    for _ in range(args.rounds):
        for threads in times:
            torch.set_num_threads(threads)
            seconds, steps = one_pass(student, args.episodes)
            times[threads].append(seconds)
    print(f"maze eval of {what}: 12 minigrid mazes x {args.episodes} episodes, {steps} episode steps per pass; "
          f"{platform.processor() or platform.machine()}, median of {args.rounds}")
    print("| threads | s per checkpoint | episode steps/s |")
    print("|---:|---:|---:|")
    for threads, ts in times.items():
        med = statistics.median(ts)
        print(f"| {threads} | {med:.1f} | {steps / med:,.0f} |")


if __name__ == "__main__":
    main()
