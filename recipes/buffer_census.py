"""The level buffers of a results tree's snapshots, split into solvable and unsolvable mazes.

    python recipes/buffer_census.py results/maze
    python recipes/buffer_census.py results/maze/traced_seed1 --checkpoints 5000 7500

For each run (a run dir, or the run dirs one level below the path, as
``recipes/eval_snapshots.py`` finds them) and each of its snapshots, one Markdown row: how
many levels the buffer holds, how many of them are unsolvable, the replay probability they
carry, and the mean score (difficulty), Co-Learnability and staleness of the solvable and of
the unsolvable levels ("–": no level of that kind). The training logs give the replay weight over time
(``level_buffer/weighted_solvable``, the report's "Level buffer over training" tables); this
says why: the scores the curriculum gave the two kinds of level.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import torch

from traced_rl.eval.runs import load_buffer
from traced_rl.eval.tables import md_table

sys.path.insert(0, str(Path(__file__).parent))
from eval_snapshots import find_runs  # noqa: E402

HEADER = ["run", "updates", "levels", "unsolvable", "their replay weight", "score: solvable", "score: unsolvable",
          "CL: solvable", "CL: unsolvable", "staleness: solvable", "staleness: unsolvable"]


def census_rows(tree: Path, checkpoints: Sequence[int] | None = None) -> list[list[str]]:
    """One row of :data:`HEADER` per run x snapshot (runs without a level buffer: none)."""
    rows = []
    for run in find_runs(tree):
        for updates in sorted(run.snapshots):
            if checkpoints and updates not in checkpoints:
                continue
            buffer = load_buffer(run, updates)
            if buffer is None:
                break  # DR: no buffer at any snapshot
            c = buffer.census("solvable")
            yes, no = c[True], c[False]
            rows.append([run.path.name, str(updates), f"{yes['levels'] + no['levels']:.0f}", f"{no['levels']:.0f}",
                         f"{no['replay_weight']:.2f}",
                         *("–" if math.isnan(side[k]) else f"{side[k]:.{d}f}"
                           for k, d in (("difficulty", 2), ("co_learnability", 2), ("staleness", 0))
                           for side in (yes, no))])
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("tree", type=Path, help="a run dir, or a dir of run dirs (results/maze)")
    parser.add_argument("--checkpoints", type=int, nargs="+", default=None, metavar="N",
                        help="only these snapshots (PPO updates; default: all)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        rows = census_rows(args.tree, args.checkpoints)
    except (FileNotFoundError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if not rows:
        print(f"error: no level buffer in the snapshots of {args.tree}", file=sys.stderr)
        return 2
    print(md_table(HEADER, rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
