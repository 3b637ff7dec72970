"""What ADD's regret guidance does to the levels, with a trained run's critic and student.

Loads an ``algo=add`` maze run's resume state (``checkpoint.pt``: the teacher's critic and
the student at the run's last stop), samples levels from its generator at each guidance
weight ω (0 = the pre-trained distribution, the run's own ω = what it trained on) and from the
DR generator, and prints for each: the repaired and solvable shares, walls and shortest paths,
the critic's predicted regret (CVaR, the quantity guidance climbs), and the student's solved
rate on those levels (``--episodes`` stochastic episodes per level, in the training env), and
the seconds each row took (sampling and play).

    python recipes/add_levels.py results/maze/add_seed0 --samples 256 --weights 0 5 20

Every row uses the same sampling seed, so rows differ only by ω (and DR by its generator).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from traced_rl.curriculum.add import sample_levels
from traced_rl.curriculum.add_teacher import level_statistics, mean_p10_p90
from traced_rl.curriculum.level_codec import encode_levels
from traced_rl.envs.maze.generators import ClutterGenerator
from traced_rl.train.maze import build_add_teacher, build_maze_agent, maze_learnability_evaluator


def load(run: Path):
    """(config, updates, teacher, agent) of the run's ``checkpoint.pt``."""
    path = run / "checkpoint.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{run}: no checkpoint.pt (the resume state of a run dir)")
    saved = torch.load(path, map_location="cpu", weights_only=False)
    cfg = saved["config"]
    if saved.get("domain") != "maze" or cfg.get("algo") != "add":
        raise ValueError(f"{path}: a {saved.get('domain')} run of algo={cfg.get('algo')}, not a maze run of algo=add")
    with torch.random.fork_rng(devices=[]):  # building the nets draws initial weights
        teacher = build_add_teacher(cfg, seed=0)
        agent = build_maze_agent({**cfg, "device": "cpu"})
    teacher.load_state_dict(saved["state"]["teacher"])
    agent.operator.load_state_dict(saved["state"]["agent"])
    return cfg, int(saved["updates"]), teacher, agent


def summary(name: str, levels, x0: torch.Tensor, repaired: torch.Tensor | None, teacher, solved: torch.Tensor) -> str:
    s = level_statistics(levels)
    w, p = s["walls"].float(), s["path"][s["solvable"]].float()
    with torch.no_grad():
        regret = teacher.guidance.regret(x0, torch.zeros(x0.shape[0], dtype=torch.int64))
    sol = s["solvable"]
    return (f"| {name} | {'-' if repaired is None else f'{repaired.float().mean():.3f}'} | {sol.float().mean():.3f} | "
            f"{mean_p10_p90(w)} | {mean_p10_p90(p)} | {regret.mean():.3f} | {solved.mean():.3f} | "
            f"{solved[sol].mean() if sol.any() else float('nan'):.3f} |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python recipes/add_levels.py", description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="an algo=add maze run dir")
    p.add_argument("--samples", type=int, default=256, help="levels per row (default 256)")
    p.add_argument("--weights", type=float, nargs="+", default=None,
                   help="guidance weights ω (default: 0 and the run's add.guidance_weight)")
    p.add_argument("--episodes", type=int, default=4, help="student episodes per level (default 4)")
    p.add_argument("--seed", type=int, default=0, help="sampling and episode seed (default 0)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = p.parse_args(argv)
    if args.samples < 1 or args.episodes < 1 or (args.weights and min(args.weights) < 0):
        p.error("--samples and --episodes must be >= 1 and --weights >= 0")
    torch.set_num_threads(args.threads)
    try:
        cfg, updates, teacher, agent = load(args.run)
    except (FileNotFoundError, ValueError) as err:
        p.error(str(err))
    weights = args.weights if args.weights is not None else sorted({0.0, float(cfg["add"]["guidance_weight"])})
    evaluate = maze_learnability_evaluator({**cfg, "device": "cpu",
                                            "sfl": {**cfg["sfl"], "episodes": args.episodes}}, agent)
    print(f"{args.run}: algo=add at {updates} PPO updates, {args.samples} levels per row, "
          f"{args.episodes} student episodes per level, seed {args.seed}")
    print("| levels | repaired | solvable | walls mean (p10-p90) | path mean, solvable (p10-p90) | "
          "predicted regret | student solved | solved, solvable only | s |")
    print("|---|---:|---:|---|---|---:|---:|---:|---:|")
    for w in weights:
        start = time.perf_counter()
        g = torch.Generator().manual_seed(args.seed)
        levels, repaired, x0 = sample_levels(teacher.diffusion, args.samples, generator=g,
                                             guidance=teacher.guidance if w else None, weight=w,
                                             codec=teacher.codec)
        solved, _ = evaluate(levels, args.seed)
        print(summary(f"ADD, ω = {w:g}", levels, x0, repaired, teacher, solved) +
              f" {time.perf_counter() - start:.0f} |", flush=True)
    start = time.perf_counter()
    dr = ClutterGenerator(cfg["env"]["size"], max_walls=cfg["env"]["max_walls"], seed=args.seed).sample(args.samples)
    solved, _ = evaluate(dr, args.seed)
    print(summary("DR", dr, encode_levels(dr), None, teacher, solved) + f" {time.perf_counter() - start:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
