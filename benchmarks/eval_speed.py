"""Zero-shot evaluation speed: what ``python -m traced_rl.eval`` spends per checkpoint on the maze.

A trained snapshot (``--run``, e.g. ``results/maze/traced_seed0``, ``--updates`` picks the
snapshot) or, without one, a fresh paper-config student (its episodes mostly run to the step
limit: the slow case) plays ``--episodes`` episodes of each maze of ``--suite`` through the
CLI's own :func:`~traced_rl.eval.heldout.run_episodes`, once with the fused maze loop
(``MazeRollout.first_episodes``, the default) and once with TorchRL's step loop
(``fused=False``, the baseline), at 1 and 2 torch threads, interleaved round by round;
the median of ``--rounds``. Both loops must return the same numbers: the benchmark checks it.

    python benchmarks/eval_speed.py [--run results/maze/traced_seed0 --updates 10000]
                                    [--suite minigrid] [--episodes 100] [--rounds 3] [--threads 1 2]
                                    [--protocol official --workers 2]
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


def one_pass(student: Student, suite: str, episodes: int, fused: bool, protocol: str,
             workers: int) -> tuple[float, int, list]:
    """Seconds for every maze of the suite, the steps of the evaluated episodes (the sum of
    their lengths; slots whose episode ended early keep stepping until the batch is done) and
    each maze's returns (to check the loops agree)."""
    steps, returns = 0, []
    start = time.perf_counter()
    for entry in load_suite(suite).values():
        stats = run_episodes(student.actor, entry, episodes, env_transforms=student.env_transforms, fused=fused,
                             protocol=protocol, workers=workers)
        steps += int(stats["length"].sum())
        returns.append(stats["return"])
    return time.perf_counter() - start, steps, returns


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, default=None, help="a maze run dir (default: a fresh student)")
    parser.add_argument("--updates", type=int, default=None, help="the run's snapshot (default: its latest)")
    parser.add_argument("--suite", default="minigrid")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--protocol", choices=["slots", "official"], default="slots")
    parser.add_argument("--workers", type=int, default=2, help="env slots of --protocol official")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to time")
    args = parser.parse_args()
    student = load_student(load_run(args.run), args.updates) if args.run else fresh_student()
    what = f"{args.run} @ {student.updates} updates" if args.run else "a fresh paper-config student"
    cases = [(threads, fused) for threads in args.threads for fused in (False, True)]
    times: dict[tuple[int, bool], list[float]] = {case: [] for case in cases}
    steps, reference = 0, None
    for _ in range(args.rounds):
        for threads, fused in cases:
            torch.set_num_threads(threads)
            seconds, steps, returns = one_pass(student, args.suite, args.episodes, fused, args.protocol, args.workers)
            if reference is None:
                reference = returns
            elif not all(torch.equal(a, b) for a, b in zip(reference, returns, strict=True)):
                raise SystemExit(f"threads={threads} fused={fused} returned other numbers than the first pass")
            times[(threads, fused)].append(seconds)
    protocol = args.protocol + (f" ({args.workers} slots)" if args.protocol == "official" else "")
    print(f"maze eval of {what}: {args.suite} x {args.episodes} episodes, {protocol}, {steps:,} episode steps per pass; "
          f"{platform.processor() or platform.machine()}, median of {args.rounds}")
    print("| threads | loop | s per checkpoint | episode steps/s | vs TorchRL's loop |")
    print("|---:|---|---:|---:|---:|")
    for threads, fused in cases:
        med = statistics.median(times[(threads, fused)])
        base = statistics.median(times[(threads, False)])
        print(f"| {threads} | {'fused' if fused else 'TorchRL'} | {med:.1f} | {steps / med:,.0f} | {base / med:.2f}x |")


if __name__ == "__main__":
    main()
