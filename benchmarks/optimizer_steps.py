"""Multi-tensor ("foreach") optimizer steps against torch's CPU default (a Python loop over
the parameters), in the same run, on the two optimizers of a TRACED maze cycle:

* ATPL's transition model with the official per-episode schedule (``train_steps="episode"``:
  one AdamW step per complete episode) on [16, 256] maze batches of a random policy, with
  episode limits of 40 steps (~100 episodes per batch, like a trained student's short
  episodes) and 250 (~16);
* one PPO update of the paper's maze student (5 epochs, one minibatch: 5 Adam steps).

Both variants start from the same weights and see the same batches, interleaved (who goes
first alternates); the table gives the median seconds per call and checks that the two
ended with the same weights bit for bit. On the 2-vCPU EPYC VM the two were within 5% of
each other (docs/benchmarks.md), so the library keeps torch's default.

    python benchmarks/optimizer_steps.py [--threads 1] [--repeats 7]
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import statistics
import time

import torch
from torchrl.envs import Compose, InitTracker, TransformedEnv

from traced_rl.agents import make_maze_agent
from traced_rl.agents.ppo import PPO, PPOConfig
from traced_rl.envs.maze import ClutterGenerator, MazeEnv
from traced_rl.scoring import ImageTransitionModel, TransitionPredictionLoss

VARIANTS = ("for-loop", "foreach")


def _set_foreach(optimizer: torch.optim.Optimizer, variant: str) -> None:
    for group in optimizer.param_groups:
        group["foreach"] = variant == "foreach"


def _same(a, b) -> bool:
    return all(torch.equal(p, q) for p, q in zip(a, b, strict=True))


def _timed_pair(calls: dict, repeats: int) -> dict[str, float]:
    """Median seconds of each variant's call, interleaved; ``calls[variant](k)`` runs call k
    (call 0, untimed, meets the shapes first: oneDNN builds its kernels on first use)."""
    for v in VARIANTS:
        calls[v](0)
    secs = {v: [] for v in calls}
    for k in range(1, repeats + 1):
        for v in (VARIANTS if k % 2 == 0 else VARIANTS[::-1]):
            start = time.perf_counter()
            calls[v](k)
            secs[v].append(time.perf_counter() - start)
    return {v: statistics.median(s) for v, s in secs.items()}


def atpl_rows(args) -> list[str]:
    rows = []
    for max_steps in (40, 250):
        env = MazeEnv(16, 15, max_steps=max_steps, seed=1)
        gen = ClutterGenerator(15, seed=1)
        g = torch.Generator().manual_seed(0)
        batches = []
        for _ in range(args.repeats + 1):
            env.reset(levels=gen.sample(16))
            td, frames = env.reset(), []
            for _ in range(256):
                td["action"] = torch.randint(0, 7, (16,), generator=g)
                out, td = env.step_and_maybe_reset(td)
                frames.append(out)
            batches.append(torch.stack(frames, 1))
        torch.manual_seed(0)
        init = ImageTransitionModel()
        models = {v: TransitionPredictionLoss(copy.deepcopy(init), train_steps="episode") for v in VARIANTS}
        for v, m in models.items():
            _set_foreach(m.optimizer, v)
        episodes = models["foreach"].episodes(batches[0])
        n = int((episodes.complete & (episodes.length >= 2)).sum())
        t = _timed_pair({v: (lambda k, m=m, b=batches: m(b[k].clone())) for v, m in models.items()}, args.repeats)
        same = _same(models["foreach"].model.parameters(), models["for-loop"].model.parameters())
        rows.append(f"| ATPL per-episode job, episode limit {max_steps} | ~{n} | {t['for-loop']:.3f} "
                    f"| {t['foreach']:.3f} | {t['foreach'] / t['for-loop']:.2f}x | {same} |")
    return rows


def ppo_row(args) -> str:
    agent = make_maze_agent()
    env = TransformedEnv(MazeEnv(16, 15, max_steps=250, seed=0), Compose(InitTracker(), agent.primer()))
    env.reset(levels=ClutterGenerator(15, seed=0).sample(16))
    torch.manual_seed(0)
    with torch.no_grad():
        batch = env.rollout(256, agent.actor, break_when_any_done=False)
    ppos = {}
    for v in VARIANTS:
        twin = copy.deepcopy(agent)
        ppos[v] = PPO(twin.actor, twin.critic, PPOConfig(), trunk=twin.trunk, heads=(twin.actor_head, twin.critic_head))
        _set_foreach(ppos[v].optimizer, v)
    data = ppos["foreach"].advantages(batch.clone())

    def update(k: int, ppo: PPO) -> None:
        torch.manual_seed(k)
        ppo.update(data)

    t = _timed_pair({v: (lambda k, p=p: update(k, p)) for v, p in ppos.items()}, args.repeats)
    same = _same(ppos["foreach"].params, ppos["for-loop"].params)
    return (f"| PPO update, maze student | {PPOConfig().epochs} | {t['for-loop']:.3f} | {t['foreach']:.3f} "
            f"| {t['foreach'] / t['for-loop']:.2f}x | {same} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=7, help="timed calls per variant")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, {torch.get_num_threads()} torch thread(s), "
          f"torch {torch.__version__}; load average before: {os.getloadavg()[0]:.2f}")
    print("| call | optimizer steps per call | for-loop s (median) | foreach s (median) | foreach / for-loop "
          "| same weights |")
    print("|---|---:|---:|---:|---:|---|")
    for row in [*atpl_rows(args), ppo_row(args)]:
        print(row, flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
