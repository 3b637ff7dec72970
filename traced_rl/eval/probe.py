"""``python -m traced_rl.eval.probe``: does a maze student's action depend on what it sees?

    python -m traced_rl.eval.probe results/maze/dr_seed0 results/maze/accel_seed0 \\
        --checkpoint 2500 5000 --envs SimpleCrossing SixteenRooms2 FourRooms

A policy-gradient student can sit for thousands of updates in a *state-independent* policy:
the same action distribution in every state (e.g. forward 77%, left 23%, never right), a
random walk that solves the easy levels by luck and learns nothing from them. Solved rates
do not tell that apart from a weak but seeing policy; this probe does. Over the states the
stochastic student visits in the first episode of each of ``--episodes`` env slots of an entry,
with ``pi_s = softmax(logits(s))``, it reports

* ``entropy``: ``mean_s H(pi_s)`` (nats), how random the policy is in a state;
* ``mutual_information``: ``I(S; A) = H(mean_s pi_s) - mean_s H(pi_s)`` (nats, >= 0): how
  much the action depends on the state. 0 exactly when every state gets the same
  distribution; at most ``log(num actions)``;
* ``mean_probs``: ``mean_s pi_s``, the average action mix.

Deterministic given ``--seed`` (levels, env and the policy's samples, as the held-out
evaluation's; the global torch RNG is restored). Discrete-action students only (the maze's):
an actor that writes no ``logits`` is refused with a message naming it.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from traced_rl.agents.ppo import action_information
from traced_rl.envs.suites import suite_subset
from traced_rl.eval.heldout import held_out_env
from traced_rl.eval.runs import DOMAINS, expand_runs, load_run, load_student

__all__ = ["MAZE_ACTIONS", "dependence", "visited_action_probs", "probe_runs", "main"]

#: the maze's action names, in action-index order (MiniGrid's enum)
MAZE_ACTIONS: tuple[str, ...] = ("left", "right", "forward", "pickup", "drop", "toggle", "done")


def dependence(probs: torch.Tensor) -> dict[str, Any]:
    """``probs``: ``float[N, A]``, one action distribution per visited state (rows sum to 1).

    Returns ``entropy`` (float, nats: ``mean_s H(pi_s)``), ``mutual_information`` (float,
    nats: ``H(mean_s pi_s) - mean_s H(pi_s)``, clipped at 0 against rounding) and
    ``mean_probs`` (``float[A]``)."""
    if probs.ndim != 2 or probs.shape[0] < 1:
        raise ValueError(f"probs must be float[N, A] with N >= 1, got shape {tuple(probs.shape)}")
    entropy, information = action_information(probs)  # what training logs as train/action_*
    return {"entropy": entropy, "mutual_information": information, "mean_probs": probs.double().mean(0).float()}


def visited_action_probs(actor: Callable, entry: Any, episodes: int = 32, *, seed: int = 0,
                         env_transforms: Callable[[], list] | None = None) -> torch.Tensor:
    """``float[N, A]``: the stochastic ``actor``'s action distribution in every state of the
    first episode of each of ``episodes`` env slots of held-out ``entry`` (``N`` = the steps
    of those episodes, at most ``episodes * entry.max_steps``). ``actor`` must write
    ``"logits"``."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    with held_out_env(entry, episodes, seed, env_transforms=env_transforms) as (env, td), \
            torch.random.fork_rng(devices=[]), torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(seed)
        rollout: TensorDictBase = env.rollout(int(entry.max_steps), actor, tensordict=td, auto_reset=False,
                                              break_when_any_done=False, break_when_all_done=True)
    if "logits" not in rollout.keys():
        raise ValueError(f"the actor wrote no 'logits' (it wrote {sorted(map(str, rollout.keys()))}): "
                         "the probe is for discrete-action students (the maze's)")
    done = rollout["next", "done"].squeeze(-1)  # [episodes, T]
    # a step is in the first episode when no earlier step of its slot ended one
    in_first = (done.long().cumsum(1) - done.long()) == 0
    return torch.softmax(rollout["logits"][in_first].float(), -1)


def probe_runs(paths: Sequence[Path], checkpoints: Sequence[int] | None, suite: str, envs: Sequence[str] | None,
               episodes: int, seed: int) -> list[dict[str, Any]]:
    """One row per run x checkpoint x entry: ``run``, ``algo``, ``seed``, ``checkpoint``, ``env``,
    ``states`` and :func:`dependence`'s keys. Every run, checkpoint and entry is checked first."""
    runs = [load_run(run) for p in paths for run in expand_runs(p)]
    for run in runs:
        if run.domain != "maze":
            raise ValueError(f"{run.path} is a {run.domain} run: the probe is for the maze's discrete actions")
        for n in checkpoints or [None]:
            run.snapshot(n)  # names the snapshots it has when n is not one
    if suite not in DOMAINS["maze"].suites:
        raise ValueError(f"suite {suite!r} is not a maze suite; the probe takes {list(DOMAINS['maze'].suites)}")
    entries = suite_subset(suite, list(envs) if envs is not None else None, key="--envs")
    rows = []
    for run in runs:
        for n in checkpoints or [None]:
            student = load_student(run, n)
            for name, entry in entries.items():
                probs = visited_action_probs(student.actor, entry, episodes, seed=seed,
                                             env_transforms=student.env_transforms)
                rows.append({"run": str(run.path), "algo": run.algo, "seed": run.seed, "checkpoint": student.updates,
                             "env": name, "states": probs.shape[0], **dependence(probs)})
                print(f"  {run.path.name} @ {student.updates} {name}: I(S;A) {rows[-1]['mutual_information']:.3f}",
                      file=sys.stderr, flush=True)  # one line per entry: the probe never runs silently
    return rows


def rows_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The probe's table: one line per row, the action mix as left / right / forward / the rest."""
    lines = ["| run | checkpoint | env | states | entropy (nats) | I(S;A) (nats) | P(left / right / forward / other) |",
             "|---|---:|---|---:|---:|---:|---|"]
    for r in rows:
        p = r["mean_probs"].tolist()
        mix = " / ".join(f"{x:.2f}" for x in (*p[:3], sum(p[3:])))
        lines.append(f"| {Path(r['run']).name} | {r['checkpoint']} | {r['env']} | {r['states']} | {r['entropy']:.3f} "
                     f"| {r['mutual_information']:.3f} | {mix} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m traced_rl.eval.probe",
                                     description="How much a maze student's action depends on the state: entropy "
                                                 "and I(S;A) of its policy over the states it visits.")
    parser.add_argument("runs", nargs="+", type=Path, help="maze run dirs, or dirs holding them")
    parser.add_argument("--checkpoint", type=int, nargs="+", default=None, metavar="N",
                        help="PPO update counts (default: each run's latest snapshot)")
    parser.add_argument("--suite", default="minigrid", help="held-out suite (default minigrid)")
    parser.add_argument("--envs", nargs="+", default=None, help="only these entries of the suite")
    parser.add_argument("--episodes", type=int, default=32, help="env slots per entry, one episode each (default 32)")
    parser.add_argument("--seed", type=int, default=0, help="level and action seed (default 0)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        rows = probe_runs(args.runs, args.checkpoint, args.suite, args.envs, args.episodes, args.seed)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(rows_markdown(rows))
    print(f"\nI(S;A) is at most log({len(MAZE_ACTIONS)}) = {math.log(len(MAZE_ACTIONS)):.3f} nats; 0: the same "
          "action distribution in every state.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
