"""Seconds per PPO update of a recipe (paper config), ACCEL vs TRACED (or any ``algo``), same run.

``--domain maze`` (default): the maze recipe, 16 envs x 256 steps; ``--domain bipedal``:
the BipedalWalker recipe, 4 envs x 2048 steps (``--workers`` as its ``env.workers``).
The buffer (where the algorithm has one) is pre-filled with random-scored new levels, so
the timing is the steady state of the curriculum (replay + PPO update + children, and the
exploration cycles between updates) rather than the warm-up, which has no PPO updates at
all. Env steps/s counts every student step (replay, children and exploration rollouts);
SFL's pool refresh (every ``sfl.interval`` updates) falls in the timed updates only if one
is due there.

    python benchmarks/train_speed.py [--updates 20] [--algos accel traced] [--threads 1] [--device cpu]
    python benchmarks/train_speed.py --domain bipedal --updates 3 --warmup 1 [--override collector.fused=false]
    python benchmarks/train_speed.py --algos accel --precisions fp32 bf16
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import torch
import yaml
from omegaconf import OmegaConf

from traced_rl.train.bipedal import build_bipedal_run
from traced_rl.train.maze import build_maze_run

CONFIGS = Path(__file__).resolve().parents[1] / "recipes" / "config"
DOMAINS = {"maze": ("traced_maze.yaml", build_maze_run, "paper maze config (16 envs x 256 steps)"),
           "bipedal": ("traced_bipedal.yaml", build_bipedal_run, "paper BipedalWalker config (4 envs x 2048 steps)")}


def seconds_per_update(algo: str, updates: int, warmup: int, overrides: dict,
                       domain: str = "maze", device: str | None = None) -> tuple[float, float, dict[str, float]]:
    """Seconds per PPO update, env steps/s, and the loop's ``time/`` phases in seconds per
    update (rollout, advantages, score, update); ``overrides``: ``{group: {key: value}}``, or
    ``{key: value}`` for a top-level key;
    ``device``: the config's top-level ``device`` (``None``: the recipe's, cpu)."""
    config, build, _ = DOMAINS[domain]
    cfg = OmegaConf.to_container(OmegaConf.load(CONFIGS / config), resolve=False)
    cfg.pop("hydra")
    cfg.update(algo=algo)
    if device is not None:
        cfg.update(device=device)
    for group, values in overrides.items():
        if isinstance(values, dict):
            cfg[group].update(values)
        else:  # a top-level key (precision=bf16)
            cfg[group] = values
    run = build(cfg)
    buf = run.buffer
    if buf is not None:  # SFL and PAIRED have no level buffer: their teacher is timed as it runs
        gen = torch.Generator().manual_seed(0)
        n = buf.capacity
        # CENIE's buffer ranks novelty too (a per-slot extra beside the score)
        extras = {"novelty": torch.rand(n, generator=gen)} if buf.config.novelty_weight > 0 else None
        buf.insert_batch(run.generator.sample(n), torch.rand(n, generator=gen), extras)
    cuda = torch.device(cfg["device"]).type == "cuda"
    while run.ppo.num_updates < warmup:
        run.loop.cycle()
    if cuda:
        torch.cuda.synchronize()
    steps0, start, done0 = run.loop.counters.env_steps, time.perf_counter(), run.ppo.num_updates
    phases: dict[str, float] = {}
    while run.ppo.num_updates < done0 + updates:
        for key, value in run.loop.cycle().items():
            if key.startswith("time/") and key.endswith("_s"):
                phases[key[5:-2]] = phases.get(key[5:-2], 0.0) + value
    if cuda:
        torch.cuda.synchronize()
    elapsed = time.perf_counter() - start
    sps = (run.loop.counters.env_steps - steps0) / elapsed
    run.close()
    return elapsed / updates, sps, {k: v / updates for k, v in phases.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--algos", nargs="+", default=["accel", "traced"])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--domain", choices=sorted(DOMAINS), default="maze")
    parser.add_argument("--workers", type=int, default=0, help="bipedal: env.workers (0: one process)")
    parser.add_argument("--device", default=None,
                        help="the config's top-level device (cpu, cuda, cuda:1); default: the recipe's (cpu)")
    parser.add_argument("--override", action="append", default=[], metavar="GROUP.KEY=VALUE",
                        help="a config value of the recipe (YAML), e.g. collector.fused=false or precision=bf16; "
                             "repeatable")
    parser.add_argument("--precisions", nargs="+", choices=["fp32", "bf16"], default=[None],
                        help="time each algo in each of these precisions (bf16: CPUs with AVX-512 BF16 / AMX); "
                             "default: the recipe's")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    overrides = {"env": {"workers": args.workers}} if args.domain == "bipedal" else {}
    for item in args.override:
        key, sep, value = item.partition("=")
        group, dot, name = key.partition(".")
        if not (sep and group) or (dot and not name) or "." in name:
            parser.error(f"--override takes GROUP.KEY=VALUE or KEY=VALUE, got {item!r}")
        if dot:
            overrides.setdefault(group, {})[name] = yaml.safe_load(value)
        else:
            overrides[group] = yaml.safe_load(value)
    print(f"machine: {platform.machine()}, {torch.get_num_threads()} thread(s), torch {torch.__version__}; "
          f"{DOMAINS[args.domain][2]}, {args.updates} timed PPO updates after {args.warmup}"
          + (f", device {args.device}" if args.device is not None else "")
          + (f", overrides {' '.join(args.override)}" if args.override else ""))
    print("| algo | s per PPO update | env steps/s |")
    print("|---|---:|---:|")
    base, breakdown = None, {}
    for algo in args.algos:
        for precision in args.precisions:
            row = algo if args.precisions == [None] else f"{algo}, {precision}"
            extra = {} if precision is None else {"precision": precision}
            spu, sps, breakdown[row] = seconds_per_update(algo, args.updates, args.warmup, {**overrides, **extra},
                                                          args.domain, args.device)
            base = base or spu
            print(f"| {row} | {spu:.2f} ({spu / base:.2f}x) | {sps:,.0f} |")
    names = sorted({name for phases in breakdown.values() for name in phases})
    print("\nwhere the time goes, s per PPO update (the loop's time/ phases; the rest is the loop's own work)")
    print("| algo | " + " | ".join(names) + " |")
    print("|---|" + "---:|" * len(names))
    for algo, phases in breakdown.items():
        print(f"| {algo} | " + " | ".join(f"{phases.get(n, 0.0):.2f}" for n in names) + " |")


if __name__ == "__main__":
    main()
