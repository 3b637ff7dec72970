"""Can an ADD critic learn which mazes the student solves? An offline check of ``add.critic``.

Trains each critic of :data:`~traced_rl.curriculum.add.CRITICS` the way ``ADDTeacher`` does
(a ring of ``--capacity`` rows, ``--iterations`` AdamW steps of ``--batch`` rows on noised
levels per cycle of ``--levels`` new rows) and scores it on held-out clean levels:

* the cross-entropy of its return distribution against the targets, beside the training
  rows' marginal distribution's (a critic that learned nothing matches the marginal);
* the Spearman rank correlation between its predicted mean return and the levels' actual one
  (and, as a yardstick, minus the shortest-path length's);
* the spread (std) of its CVaR regret over the levels: what guidance has to climb.

Two sources of labelled levels:

* ``--data synthetic`` (default): a stream of DR levels (``ClutterGenerator``) and a stand-in
  student whose success probability is ``exp(-path / --tau)`` on solvable levels (0 on the
  others), ``--episodes`` Bernoulli episodes per level, a success's return
  ``1 - 0.9 * min(1, 2 * path / 250)``. The truth is known, so a critic that cannot reach it
  is too weak, whatever the run.
* ``--data <run dir>``: the rows of an ``algo=add`` run's critic ring (``checkpoint.pt``): its
  generated levels and the real student's returns; the last ``--held-out`` rows are the test.

    python recipes/add_critic_check.py --cycles 400
    python recipes/add_critic_check.py --data results/ablations/add_conv_seed0 --cycles 300
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from traced_rl.curriculum.add import (
    CRITICS,
    CriticTrainer,
    bins_mean,
    cvar_regret,
    make_critic,
    spearman,
    two_hot_returns,
)
from traced_rl.curriculum.add_teacher import level_statistics, load_generator
from traced_rl.curriculum.level_codec import NUM_CHANNELS, decode_levels, encode_levels
from traced_rl.envs.maze.generators import ClutterGenerator

GENERATOR = Path(__file__).parent / "generators" / "maze15.pt"


class SyntheticStudent:
    """DR levels with known success probabilities and sampled returns (module docstring)."""

    def __init__(self, tau: float, episodes: int, seed: int):
        self.levels = ClutterGenerator(15, max_walls=60, seed=seed)
        self.tau, self.episodes = tau, episodes
        self.rng = torch.Generator().manual_seed(seed + 1)

    def batch(self, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(x0 float[n, 5, 13, 13], targets float[n, 100], mean return float[n], path float[n])``."""
        levels = self.levels.sample(n)
        s = level_statistics(levels)
        path = torch.where(s["solvable"], s["path"], 10_000).double()
        p = torch.exp(-path / self.tau)
        r = 1 - 0.9 * torch.clamp(2 * path / 250, max=1.0)
        wins = torch.rand(n, self.episodes, generator=self.rng, dtype=torch.float64) < p[:, None]
        returns = torch.where(wins, r[:, None], 0.0)
        mask = torch.ones_like(wins)
        return (encode_levels(levels), two_hot_returns(returns, mask, 100), (p * r).float(),
                torch.where(s["solvable"], s["path"], 1000).float())


def ring_rows(run: Path) -> tuple[torch.Tensor, torch.Tensor]:
    """The critic ring of an ``algo=add`` run's ``checkpoint.pt``: ``(x0 [R, 5, 13, 13], targets [R, N])``."""
    saved = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False)
    if saved.get("config", {}).get("algo") != "add":
        raise ValueError(f"{run}/checkpoint.pt is not an algo=add run")
    t = saved["state"]["teacher"]
    rows = int(t["rows"])
    return t["levels"][:rows], t["targets"][:rows]


def check(name: str, args, diffusion, train_stream, test) -> str:
    torch.manual_seed(args.seed)
    critic = make_critic(name, NUM_CHANNELS, 100)
    trainer = CriticTrainer(critic, diffusion, capacity=args.capacity, batch_size=args.batch,
                            iterations=args.iterations, lr=args.lr)
    gen = torch.Generator().manual_seed(args.seed)
    marginal = torch.zeros(100)
    start, steps = time.perf_counter(), 0
    for cycle in range(args.cycles):
        x0, targets = train_stream(cycle)
        if x0 is not None:
            trainer.add(x0, targets)
            marginal += targets.sum(0)
        if trainer.update(gen) is not None:
            steps += args.iterations
        if (cycle + 1) % max(1, args.cycles // 4) == 0:
            print(f"  {name}: cycle {cycle + 1}/{args.cycles}, {time.perf_counter() - start:.0f} s", file=sys.stderr)
    secs = (time.perf_counter() - start) / max(steps, 1)
    x, targets, mean_return, path = test
    with torch.no_grad():
        probs = torch.softmax(critic(x, torch.zeros(x.shape[0], dtype=torch.int64)), -1)
    marginal = (marginal / marginal.sum()).clamp_min(1e-8)
    ce = float(-(targets * probs.clamp_min(1e-8).log()).sum(-1).mean())
    ce_marginal = float(-(targets * marginal.log()).sum(-1).mean())
    regret = cvar_regret(probs, args.alpha)
    params = sum(p.numel() for p in critic.parameters())
    return (f"| {name} | {params} | {steps} | {secs:.3f} | {ce:.3f} | {ce_marginal:.3f} | "
            f"{spearman(bins_mean(probs), mean_return):.3f} | {spearman(-path, mean_return):.3f} | {regret.std():.4f} |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python recipes/add_critic_check.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="synthetic", help="'synthetic' (default) or an algo=add run dir")
    p.add_argument("--critics", nargs="+", default=sorted(CRITICS), choices=sorted(CRITICS))
    p.add_argument("--cycles", type=int, default=400, help="cycles of new rows + updates (default 400)")
    p.add_argument("--levels", type=int, default=32, help="new rows per cycle, synthetic (default 32)")
    p.add_argument("--capacity", type=int, default=1600, help="ring rows (default 1600, official)")
    p.add_argument("--batch", type=int, default=128, help="rows per step (default 128, official)")
    p.add_argument("--iterations", type=int, default=5, help="steps per cycle (default 5, official)")
    p.add_argument("--lr", type=float, default=3e-4, help="AdamW's (default 3e-4, official)")
    p.add_argument("--held-out", type=int, default=200, help="test levels (run: the ring's last rows; default 200)")
    p.add_argument("--tau", type=float, default=8.0, help="synthetic student's path scale (default 8)")
    p.add_argument("--episodes", type=int, default=4, help="synthetic episodes per level (default 4)")
    p.add_argument("--alpha", type=float, default=0.15, help="CVaR tail (default 0.15, official)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    diffusion = load_generator(GENERATOR, domain="maze", size=15)
    if args.data == "synthetic":
        student = SyntheticStudent(args.tau, args.episodes, args.seed + 100)
        test_x, test_t, test_mean, test_path = student.batch(args.held_out)

        def stream(cycle: int):
            x0, targets, _, _ = student.batch(args.levels)
            return x0, targets
        source = f"synthetic student (tau {args.tau}, {args.episodes} episodes per level)"
    else:
        x0, targets = ring_rows(Path(args.data))
        if x0.shape[0] <= args.held_out + args.batch:
            p.error(f"{args.data}: the ring holds {x0.shape[0]} rows, too few for --held-out {args.held_out}")
        n = x0.shape[0] - args.held_out
        test_x, test_t = x0[n:], targets[n:]
        test_mean = bins_mean(test_t)
        s = level_statistics(decode_levels(test_x, max_walls=59)[0])
        test_path = torch.where(s["solvable"], s["path"], 1000).float()
        train_x, train_t = x0[:n], targets[:n]

        def stream(cycle: int):
            return (train_x, train_t) if cycle == 0 else (None, None)
        args.capacity = n
        source = f"{args.data}'s critic ring ({n} training rows, {args.held_out} held out)"
    print(f"{source}; {args.cycles} cycles of {args.iterations} steps of {args.batch} rows, lr {args.lr}, "
          f"seed {args.seed}\n")
    print("| critic | parameters | steps | s per step | CE held out | CE marginal | Spearman (predicted, actual mean) "
          "| Spearman (-path, actual) | regret std |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name in args.critics:
        print(check(name, args, diffusion, stream, (test_x, test_t, test_mean, test_path)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
