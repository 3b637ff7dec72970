"""How much of the buffer a replay rollout covers: one draw per slot vs one per episode.

Loads a maze run's snapshot (student + level buffer, ``checkpoints/update_<N>.pt``) and
plays ``--rollouts`` replay rollouts of the recipe's size (16 x 256) from it with each
``replay_draws`` mode, starting every mode from the same buffer state and seed (no
training, no score writes: only the draws). Prints, per mode, the mean per rollout of the
buffer draws, the distinct levels played, the complete episodes and their mean length.

    python benchmarks/replay_draws.py runs/learning_maze_reference/accel_seed0 --checkpoint 1000
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from traced_rl.curriculum.replay import BufferLevelSource
from traced_rl.eval.runs import load_run
from traced_rl.scoring.episodes import find_episodes
from traced_rl.train.maze import build_maze_run


def measure(run_dir: Path, checkpoint: int | None, mode: str, rollouts: int, seed: int) -> dict[str, float]:
    rd = load_run(run_dir)
    updates, path = rd.snapshot(checkpoint)
    saved = torch.load(path, weights_only=False)
    cfg = {**saved["config"], "seed": seed, "scores": {**saved["config"]["scores"], "atpl_background": False}}
    run = build_maze_run(cfg)
    try:
        run.policy_module.load_state_dict(saved["agent"])
        run.buffer.load_state_dict(saved["buffer"])
        run.buffer.rng.manual_seed(seed)
        loop, buf, n = run.loop, run.buffer, run.loop.num_envs
        draws = distinct = episodes = length = 0.0
        for _ in range(rollouts):
            if mode == "episode":
                source = BufferLevelSource(buf)
                _, levels, ids = source.start(n)
                batch = loop.rollout(levels, ids, source)
                draws += source.num_draws
            else:
                idx, levels = buf.sample_replay_levels(n)
                batch = loop.rollout(levels, buf.level_ids(idx))
                draws += n
            distinct += batch["level_id"].unique().numel()
            ep = find_episodes(batch)
            episodes += float(ep.complete.sum())
            length += float(ep.length[ep.complete].float().mean()) if bool(ep.complete.any()) else 0.0
        k = float(rollouts)
        return {"updates": updates, "draws": draws / k, "distinct": distinct / k, "episodes": episodes / k,
                "length": length / k, "buffer": len(buf)}
    finally:
        run.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, nargs="+", help="maze run dirs")
    parser.add_argument("--checkpoint", type=int, default=None, help="snapshot (PPO updates); default the latest")
    parser.add_argument("--rollouts", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print("| run | updates | replay_draws | draws / rollout | distinct levels | complete episodes | mean length |")
    print("|---|---:|---|---:|---:|---:|---:|")
    for run_dir in args.run:
        for mode in ("rollout", "episode"):
            m = measure(run_dir, args.checkpoint, mode, args.rollouts, args.seed)
            print(f"| {run_dir.name} | {m['updates']} | {mode} | {m['draws']:.1f} | {m['distinct']:.1f} | "
                  f"{m['episodes']:.1f} | {m['length']:.1f} |")


if __name__ == "__main__":
    main()
