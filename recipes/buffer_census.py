"""The level buffers of a results tree's snapshots, split into solvable and unsolvable mazes.

    python recipes/buffer_census.py results/maze
    python recipes/buffer_census.py results/maze/traced_seed1 --checkpoints 5000 7500
    python recipes/buffer_census.py results/maze --rescore
    python recipes/buffer_census.py results/maze --complexity

For each run (a run dir, or the run dirs one level below the path, as
``recipes/eval_snapshots.py`` finds them) and each of its snapshots, one Markdown row: how
many levels the buffer holds, how many of them are unsolvable, the replay probability they
carry, and the mean score (difficulty), Co-Learnability and staleness of the solvable and of
the unsolvable levels ("–": no level of that kind). The training logs give the replay weight over time
(``level_buffer/weighted_solvable``, the report's "Level buffer over training" tables); this
says why: the scores the curriculum gave the two kinds of level.

``--rescore`` takes each run's resume state (``checkpoint.pt``: student, transition model and
buffer) instead, plays its ``collector.num_envs`` solvable and as many unsolvable levels of
highest replay weight once more (one rollout each, the run's own RNG state, the transition
model not trained) and splits their new scores into the per-step value score (PVL) and ATPL
and the length of the complete episodes, the factor the reference preset's episode-sum
scores multiply them by (spec §9.1). Nothing in the run dir changes.

``--complexity`` gives each snapshot's level complexity split the same way: the mean walls of
the solvable and of the unsolvable levels and the mean shortest path of the solvable ones,
unweighted means over the buffer's levels. The logged ``level_buffer/weighted_*`` curves (the
paper's Fig. 5 quantities) weight by replay probability and count an unsolvable level's path
as the interior cells + 1, so they cannot tell a longer solvable path from more unsolvable
levels; this can.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import torch

from traced_rl.curriculum.buffer import LevelBuffer
from traced_rl.eval.runs import RunDir, load_buffer
from traced_rl.eval.tables import md_table
from traced_rl.train.checkpoint import load_run_state
from traced_rl.train.launch import prepare
from traced_rl.train.maze import MAZE_SCHEMA, build_maze_run

sys.path.insert(0, str(Path(__file__).parent))
from eval_snapshots import find_runs  # noqa: E402

HEADER = ["run", "updates", "levels", "unsolvable", "their replay weight", "score: solvable", "score: unsolvable",
          "CL: solvable", "CL: unsolvable", "staleness: solvable", "staleness: unsolvable"]


def _snapshot_buffers(tree: Path, checkpoints: Sequence[int] | None) -> Iterator[tuple[RunDir, int, LevelBuffer]]:
    """Each run's snapshots with their level buffers, in update order (a run without a
    buffer, DR: none); ``checkpoints``: only these updates."""
    for run in find_runs(tree):
        for updates in sorted(run.snapshots):
            if checkpoints and updates not in checkpoints:
                continue
            buffer = load_buffer(run, updates)
            if buffer is None:
                break  # DR: no buffer at any snapshot
            yield run, updates, buffer


def census_rows(tree: Path, checkpoints: Sequence[int] | None = None) -> list[list[str]]:
    """One row of :data:`HEADER` per run x snapshot (runs without a level buffer: none)."""
    rows = []
    for run, updates, buffer in _snapshot_buffers(tree, checkpoints):
        c = buffer.census("solvable")
        yes, no = c[True], c[False]
        rows.append([run.path.name, str(updates), f"{yes['levels'] + no['levels']:.0f}", f"{no['levels']:.0f}",
                     f"{no['replay_weight']:.2f}",
                     *(_fmt(side, k, d) for k, d in (("difficulty", 2), ("co_learnability", 2), ("staleness", 0))
                       for side in (yes, no))])
    return rows


COMPLEXITY_HEADER = ["run", "updates", "solvable levels", "walls: solvable", "walls: unsolvable",
                     "shortest path: solvable"]


def complexity_rows(tree: Path, checkpoints: Sequence[int] | None = None) -> list[list[str]]:
    """One row of :data:`COMPLEXITY_HEADER` per run x snapshot with a maze buffer ("–": no
    level of that kind). ``KeyError`` when the buffer keeps no maze metrics."""
    rows = []
    for run, updates, buffer in _snapshot_buffers(tree, checkpoints):
        yes, no = (c := buffer.census("solvable"))[True], c[False]
        missing = {"num_blocks", "shortest_path_length"} - set(yes)
        if missing:
            raise KeyError(f"the level buffer of {run.path.name} keeps no level metric {sorted(missing)}")
        rows.append([run.path.name, str(updates), f"{yes['levels']:.0f} of {yes['levels'] + no['levels']:.0f}",
                     *(_fmt(side, k) for side, k in ((yes, "num_blocks"), (no, "num_blocks"),
                                                     (yes, "shortest_path_length")))])
    return rows


def _fmt(side: dict[str, float], key: str, digits: int = 1) -> str:
    """``side[key]`` to ``digits`` decimals, "–" for NaN (no level of that kind)."""
    return "–" if math.isnan(side[key]) else f"{side[key]:.{digits}f}"


RESCORE_HEADER = ["run", "updates", "kind of level", "their replay weight", "stored score", "new score",
                  "PVL per step", "ATPL per step", "episode length", "goal reached"]


def _resume_state(run_dir: Path) -> tuple[dict, dict, int]:
    """The config, state and update count a ``resume=auto`` start of ``run_dir`` would take."""
    from omegaconf import OmegaConf

    composed = OmegaConf.to_container(OmegaConf.load(Path(__file__).parent / "config" / "traced_maze.yaml"))
    composed.pop("hydra", None)
    composed["resume"] = "auto"
    launch = prepare(composed, ["resume=auto"], run_dir, MAZE_SCHEMA)
    if not launch.resumed:
        raise FileNotFoundError(f"{run_dir} has no checkpoint.pt to rescore")
    return launch.config, launch.state, launch.updates_done


def rescore_rows(tree: Path) -> list[list[str]]:
    """One row of :data:`RESCORE_HEADER` per run with a buffer and per kind of level
    (solvable, unsolvable) of which the buffer holds at least ``collector.num_envs``."""
    rows = []
    for found in find_runs(tree):
        cfg, state, updates = _resume_state(found.path)
        if state.get("buffer") is None:
            continue
        cfg["scores"]["atpl_background"] = False  # one process: the numbers do not wait on a thread
        run = build_maze_run(cfg)
        load_run_state(run, state)
        if run.transition is not None:
            run.transition.train_default = False
        try:
            rows += _rescore(run, found.path.name, updates, cfg["collector"]["num_envs"])
        finally:
            run.close()
    return rows


def _rescore(run, name: str, updates: int, n: int) -> list[list[str]]:
    rows = []
    buf = run.buffer
    weights, solvable = buf.level_weights(), buf.sampler.extras["solvable"].bool()
    for side in (True, False):
        slots = torch.nonzero(buf.sampler.valid & (solvable == side)).flatten()
        if slots.numel() < n:
            continue
        top = slots[torch.argsort(weights[slots], descending=True, stable=True)[:n]]
        batch = run.loop.rollout(buf.levels(top), buf.level_ids(top))
        run.loop.ppo.advantages(batch)
        scores = run.regret(batch, rollout_kind=None)
        episodes = run.regret.value_score.episodes(batch)
        length = episodes.length[episodes.complete].float().mean()
        goal = (batch["next", "reward"].reshape(n, -1) > 0).any(-1).float().mean()
        rows.append([name, str(updates), "solvable" if side else "unsolvable",
                     f"{float(weights[top].sum()):.3f}", f"{float(buf.sampler.difficulty[top].mean()):.2f}",
                     f"{float(scores['score'].mean()):.2f}", f"{float(scores['value_score'].mean()):.4f}",
                     f"{float(scores['atpl'].mean()):.4f}", f"{float(length):.0f}", f"{float(goal):.2f}"])
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("tree", type=Path, help="a run dir, or a dir of run dirs (results/maze)")
    parser.add_argument("--checkpoints", type=int, nargs="+", default=None, metavar="N",
                        help="only these snapshots (PPO updates; default: all)")
    parser.add_argument("--rescore", action="store_true",
                        help="play each run's top solvable and unsolvable levels again from its checkpoint.pt "
                             "and split their scores (see above)")
    parser.add_argument("--complexity", action="store_true",
                        help="walls and shortest path of the solvable and unsolvable levels per snapshot (see above)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        if args.rescore and args.complexity:
            raise ValueError("--rescore and --complexity are two different tables: pass one of them")
        if args.rescore:
            header, rows = RESCORE_HEADER, rescore_rows(args.tree)
        elif args.complexity:
            header, rows = COMPLEXITY_HEADER, complexity_rows(args.tree, args.checkpoints)
        else:
            header, rows = HEADER, census_rows(args.tree, args.checkpoints)
    except (FileNotFoundError, KeyError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if not rows:
        print(f"error: no level buffer in the snapshots of {args.tree}", file=sys.stderr)
        return 2
    print(md_table(header, rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
