"""``python -m traced_rl.report``: paper-style tables and figures from evaluation results.

    python -m traced_rl.report results.csv --out report/

reads the table of ``python -m traced_rl.eval`` (``.csv`` / ``.parquet``, one row per
episode) and, through its ``run`` column, the run dirs' training logs and snapshots, and
writes ``report/README.md`` with:

* the suite-mean solved rate of every seed at every checkpoint, and its mean ± s.e.;
* per suite entry, the zero-shot solved rate (mean ± s.e. over seeds) of every algorithm
  at every evaluated checkpoint, best in bold and second underlined (BipedalWalker: also
  the mean return);
* with ``--paper``, the paper's published numbers (:mod:`traced_rl.eval.paper`) beside
  ours at the checkpoints it reports (5k, 10k, 20k PPO updates), with ours − paper;
* the rliable aggregates (median, IQM, mean, optimality gap with 95% stratified-bootstrap
  CIs) of the solved rates (BipedalWalker: of the returns / 300), as a table and as
  ``aggregates.png``, and the probability of improvement between algorithms;
* ``heldout_vs_updates.png`` (the held-out solved rate logged while training),
  ``complexity.png`` (buffer-weighted level metrics vs updates: walls and shortest path,
  or the eight terrain parameters), the difficulty-band table (BipedalWalker),
  ``gallery_<algo>_<N>.png`` (the highest-priority buffer levels) and
  ``episode_<algo>_<env>.gif`` (the agent on held-out levels).

A figure with nothing to draw (e.g. ``heldout_vs_updates.png`` of runs shorter than
``eval.interval``, which logged no ``eval/`` metrics) is not written; the README's "Notes"
section says which and why.

No W&B run by default (``--wandb off``). With ``--wandb offline`` or ``online`` the same
tables, aggregates and figures go to the report's W&B run (``job_type="report"``, files
under ``report/wandb``, nothing printed on the console); writing the report again into the
same folder replaces that run instead of adding one (see docs/dashboards.md).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections import defaultdict
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import NamedTuple

import numpy as np

from traced_rl.eval import figures
from traced_rl.eval.aggregate import METRICS, aggregate, probability_of_improvement, score_matrix
from traced_rl.eval.figures import algo_order
from traced_rl.eval.runs import (
    DOMAINS,
    Domain,
    RunDir,
    load_run,
    load_student,
    read_scalar,
    top_buffer_levels,
)
from traced_rl.eval.tables import (
    METRIC_NAMES,
    aggregate_markdown,
    bin_width,
    binned_means,
    load_results,
    md_table,
    paper_markdown,
    per_env_markdown,
    per_env_table,
    seed_markdown,
    seed_means,
)

__all__ = ["make_report", "main"]

class _LevelMetric(NamedTuple):
    """A replay-weighted level metric of the buffer: a panel of ``complexity.png`` and, with
    ``digits``, a table of "Level buffer over training" (its numbers, seed by seed)."""

    key: str
    title: str
    unit: str
    digits: int | None = None
    note: str = ""


_LEVEL_METRICS = {
    "maze": [_LevelMetric("level_buffer/weighted_num_blocks", "walls", "walls per level", 1),
             _LevelMetric("level_buffer/weighted_shortest_path_length", "shortest path to the goal", "steps", 1,
                          "unsolvable levels count as the number of interior cells + 1, as the reference code "
                          "logs it"),
             _LevelMetric("level_buffer/weighted_solvable", "replay weight on solvable levels", "fraction", 2)],
    "bipedal": [_LevelMetric(f"level_buffer/weighted_{m}", m.replace("_", " "), "") for m in (
        "ground_roughness", "pit_gap_low", "pit_gap_high", "stump_height_low", "stump_height_high",
        "stair_height_low", "stair_height_high", "stair_steps")],
}
_BANDS = ("band_easy", "band_moderate", "band_challenging")


def _runs_of(rows: Sequence[dict], base: Path) -> dict[str, dict[int, Path | None]]:
    """``{algo: {seed: run dir or None when it is not found}}`` from the ``run`` column."""
    out: dict[str, dict[int, Path | None]] = defaultdict(dict)
    for r in rows:
        if r["seed"] in out[r["algo"]]:
            continue
        found = next((p for p in (Path(r["run"]), base / r["run"]) if p.is_dir()), None)
        out[r["algo"]][r["seed"]] = found
    return {a: out[a] for a in algo_order(out)}


class _Report:
    """The README being written, the figures made and what goes to W&B."""

    def __init__(self, out: Path) -> None:
        self.out, self.lines, self.images, self.gifs, self.tables, self.summary = out, [], {}, {}, {}, {}
        self.notes: list[str] = []

    def add(self, *lines: str) -> None:
        self.lines.extend(lines)

    def figure(self, key: str, path: Path | None, caption: str) -> None:
        if path is not None:
            self.images[key] = path
            self.add(f"![{caption}]({path.name})", "")


def make_report(results: Sequence[str | Path], out: str | Path, *, reps: int = 2000, seed: int = 0,
                wandb: str = "off", project: str = "traced-rl", gallery_checkpoints: Sequence[int] | None = None,
                gif_envs: Sequence[str] | None = None, gif_steps: int | None = None, gif_tries: int = 3,
                gallery_size: int = 16, note: str | None = None, command: str | None = None,
                paper: bool = False) -> Path:
    """Write the report (README.md and figures) to ``out``; returns the README's path.
    ``paper``: put the paper's numbers (:mod:`traced_rl.eval.paper`) beside ours at every
    checkpoint it has them for."""
    rows = load_results(results)
    if wandb not in ("off", "offline", "online"):
        raise ValueError(f"--wandb must be off, offline or online, got {wandb!r}")
    suite = rows[0]["suite"]
    domain = next((d for d in DOMAINS.values() if suite in d.suites), None)
    if domain is None:
        raise ValueError(f"suite {suite!r} belongs to no known domain")
    from traced_rl.envs.suites import load_suite

    unknown = [e for e in gif_envs or () if e not in load_suite(suite)]
    if unknown:  # before any file is written
        raise ValueError(f"--gif-envs {unknown} are not in suite {suite!r}: {list(load_suite(suite))}")
    for n in (reps, gif_tries, gallery_size):
        if n < 1:
            raise ValueError(f"--reps, --gif-tries and --gallery-size must be >= 1, got {n}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = _runs_of(rows, Path(results[0]).parent)
    rep = _Report(out)
    checkpoints = sorted({r["checkpoint"] for r in rows})
    episodes = max(r["episode"] for r in rows) + 1
    rep.add(f"# Zero-shot results on the `{suite}` suite ({domain.name})", "",
            f"{len(rows)} episodes: " + ", ".join(f"{figures.algo_style(a)[0]} (seeds {sorted(s)})" for a, s in runs.items())
            + f"; checkpoints {checkpoints} (PPO updates); {episodes} episodes per env.",
            f"Made {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC" + (f" by `{command}`." if command else "."), "")
    if note:
        rep.add(note, "")
    _tables(rep, rows, domain, paper=paper)
    _aggregates(rep, rows, domain, reps=reps, seed=seed)
    _training_curves(rep, runs, domain)
    _galleries(rep, runs, domain, rows, gallery_checkpoints, gallery_size)
    _episodes(rep, runs, domain, rows, gif_envs, gif_steps, gif_tries)
    if rep.notes:
        rep.add("## Notes", "", *(f"- {n}" for n in rep.notes), "")
    readme = out / "README.md"
    readme.write_text("\n".join(rep.lines).rstrip() + "\n")
    if wandb != "off":
        from traced_rl.eval.report_wandb import log_report

        log_report(rep, mode=wandb, project=project, config={"suite": suite, "domain": domain.name,
                                                              "checkpoints": checkpoints, "episodes": episodes,
                                                              "algos": list(runs), "results": [str(p) for p in results]})
    return readme


def _tables(rep: _Report, rows: Sequence[dict], domain: Domain, *, paper: bool) -> None:
    suite = rows[0]["suite"]
    for value, what, digits in [("solved", "solved rate", 3)] + [("return", "mean return", 1)] * (
            domain.name == "bipedal"):
        rep.add(f"## Suite mean {what}, seed by seed", "",
                f"Each seed's {what} averaged over the suite's envs (mean over episodes, then over envs) at every "
                "evaluated checkpoint (PPO updates); the algorithm's mean ± s.e. over seeds is the `mean` row of the "
                "per-env tables below; \"(n seeds)\": only n of its seeds were evaluated at that checkpoint.", "",
                seed_markdown(seed_means(rows, value), digits), "")
    solved = per_env_table(rows, "solved")
    rep.tables["solved_rate"] = solved
    matched = []
    for ckpt, table in solved.items():
        rep.add(f"## Solved rate per env at {ckpt} PPO updates", "",
                "Fraction of episodes solved (mean ± s.e. over seeds); best in bold, second underlined.", "",
                per_env_markdown(table, 2), "")
        if paper:
            matched += _beside_paper(rep, table, suite, "solved", ckpt, 2)
    if domain.name == "bipedal":
        returns = per_env_table(rows, "return")
        rep.tables["mean_return"] = returns
        for ckpt, table in returns.items():
            rep.add(f"## Mean return per terrain at {ckpt} PPO updates", "", per_env_markdown(table, 1), "")
            if paper:
                matched += _beside_paper(rep, table, suite, "return", ckpt, 1)
    if paper and not matched:
        algos = algo_order({a for t in solved.values() for a in t["mean"]})
        rep.notes.append(f"--paper: the paper has no `{suite}` numbers for {', '.join(algos)} "
                         f"at {', '.join(map(str, solved))} PPO updates")


def _beside_paper(rep: _Report, table: dict, suite: str, value: str, ckpt: int, digits: int) -> list[int]:
    """The paper's numbers beside ours at one checkpoint; ``[ckpt]`` when it has some."""
    markdown, sources = paper_markdown(table, suite, value, ckpt, digits)
    if markdown is None:
        return []
    what = "solved rate" if value == "solved" else "mean return"
    rep.add(f"### Beside the paper at {ckpt} PPO updates ({what})", "",
            "Ours: mean ± s.e. over seeds, as above. The paper's runs used its protocol (the recipes' defaults); "
            "a comparison with runs of other settings says little.", "", markdown, "",
            *(f"- {s}" for s in sources), "")
    return [ckpt]


def _aggregates(rep: _Report, rows: Sequence[dict], domain: Domain, *, reps: int, seed: int) -> None:
    what = "solved rates" if domain.aggregate_value == "solved" else f"returns / {domain.return_scale:g}"
    for ckpt in sorted({r["checkpoint"] for r in rows}):
        at = [r for r in rows if r["checkpoint"] == ckpt]
        scores = score_matrix(at, value=domain.aggregate_value)
        if len(scores) < 1:
            continue
        table = aggregate(scores, reps=reps, seed=seed)
        rep.tables[f"aggregates_{ckpt}"] = table
        for algo, metrics in table.items():
            for m, (pt, lo, hi) in metrics.items():
                rep.summary[f"aggregate/{ckpt}/{algo}/{m}"] = pt
                rep.summary[f"aggregate/{ckpt}/{algo}/{m}_ci_low"] = lo
                rep.summary[f"aggregate/{ckpt}/{algo}/{m}_ci_high"] = hi
        rep.add(f"## Aggregates at {ckpt} PPO updates", "",
                f"rliable aggregates of the per-env {what} over seeds x envs, 95% stratified-bootstrap CIs "
                f"({reps} resamples); optimality gap: lower is better.", "")
        algos = algo_order(scores)
        single = [figures.algo_style(a)[0] for a in algos if len(scores[a]) == 1]
        if single:  # the bootstrap resamples seeds within each env: one seed has nothing to resample
            rep.add(f"**One seed** ({', '.join(single)}): the bootstrap resamples seeds within each env, "
                    "so these intervals are single points, not a measure of certainty; they widen once "
                    "more seeds are evaluated.", "")
        rep.add(aggregate_markdown(table), "")
        rep.figure(f"aggregates_{ckpt}", figures.plot_intervals(
            table, rep.out / f"aggregates_{ckpt}.png", metrics=METRICS, names=[METRIC_NAMES[m] for m in METRICS],
            xlabel="solved rate" if domain.aggregate_value == "solved" else what), "aggregate intervals")
        pairs = [(a, b) for i, a in enumerate(algos) for b in algos[i + 1:]]
        if pairs:
            body = []
            for a, b in pairs:
                p, lo, hi = probability_of_improvement(scores[a], scores[b], reps=reps, seed=seed)
                rep.summary[f"probability_of_improvement/{ckpt}/{a}_vs_{b}"] = p
                body.append([f"P({figures.algo_style(a)[0]} > {figures.algo_style(b)[0]})", f"{p:.3f} [{lo:.3f}, {hi:.3f}]"])
            rep.add("Probability of improvement (on a random env, ties count half):", "",
                    md_table(["comparison", "P [95% CI]"], body), "")


def _curves(runs: dict[str, dict[int, Path | None]], name: str) -> dict[str, list]:
    return {a: [read_scalar(d, name) for d in seeds.values() if d is not None] for a, seeds in runs.items()}


def _skip_figure(rep: _Report, name: str, why: str) -> None:
    """A figure with nothing to draw: no file (a stale one of an earlier report in this folder
    goes) and a note saying why."""
    (rep.out / name).unlink(missing_ok=True)
    rep.notes.append(f"`{name}` is not drawn: {why}")


def _curve_figure(rep: _Report, runs, key: str, heading: str, text: str, metrics: dict[str, tuple[str, str]],
                  why_empty: str, **plot: object) -> None:
    """A section with one panel per metric (``{name: (title, y label)}``) some run logged a
    value of; none: no figure, and a note with ``why_empty``."""
    curves = {n: _curves(runs, n) for n in metrics}
    curves = {n: per for n, per in curves.items() if any(c for seeds in per.values() for c in seeds)}
    if not any(d is not None for seeds in runs.values() for d in seeds.values()):
        why_empty = "none of the run dirs was found"
    if not curves:
        _skip_figure(rep, f"{key}.png", why_empty)
        return
    rep.add(f"## {heading}", "", text, "")
    rep.figure(key, figures.plot_curves(curves, rep.out / f"{key}.png", titles={n: metrics[n][0] for n in curves},
                                        ylabels={n: metrics[n][1] for n in curves}, **plot), heading)


def _training_curves(rep: _Report, runs: dict[str, dict[int, Path | None]], domain: Domain) -> None:
    missing = [f"{a} seed {s}" for a, seeds in runs.items() for s, d in seeds.items() if d is None]
    if missing:
        rep.notes.append(f"run dirs not found for {missing}: their training curves, galleries and GIFs are left out")
    evals = {"eval/mean/solved_rate": ("held-out solved rate (suite mean)", "solved rate")}
    if domain.name == "bipedal":
        evals["eval/mean/mean_return"] = ("held-out mean return (suite mean)", "return")
    _curve_figure(rep, runs, "heldout_vs_updates", "Held-out solved rate during training",
                  "Logged by the recipe every `eval.interval` updates (`eval.episodes` episodes per env); mean ± s.e. "
                  "over seeds.", evals,
                  "no `eval/` metrics in the runs' metrics: runs shorter than `eval.interval` updates (or with "
                  "`eval.interval=0`) log none", markers=True, from_zero=domain.name == "maze")
    bufferless = [figures.algo_style(a)[0] for a in runs if not _keeps_buffer(a)]
    _curve_figure(rep, runs, "complexity", "Emergent complexity",
                  "Level metrics of the buffer weighted by replay probability, per update (25-update moving average); "
                  "mean ± s.e. over seeds. DR keeps no buffer.",
                  {m.key: (m.title, m.unit) for m in _LEVEL_METRICS[domain.name]},
                  "no `level_buffer/weighted_*` metrics in the runs' metrics" + (
                      f": {' and '.join(bufferless)} keep{'s' * (len(bufferless) == 1)} no level buffer"
                      if len(bufferless) == len(runs) else ""),
                  ncols=4 if domain.name == "bipedal" else 3, smooth=25)
    _buffer_tables(rep, runs, domain)
    if domain.name == "bipedal":
        _band_table(rep, runs)


def _buffer_tables(rep: _Report, runs: dict[str, dict[int, Path | None]], domain: Domain) -> None:
    """Per run, the buffer's replay-weighted level metrics averaged over bins of updates: the
    numbers behind ``complexity.png``, seed by seed (a mean over seeds hides a seed whose
    curriculum went elsewhere)."""
    found = [(a, s, d) for a, seeds in runs.items() for s, d in sorted(seeds.items()) if d is not None]
    tables = [(m, {(a, s): read_scalar(d, m.key) for a, s, d in found}) for m in _LEVEL_METRICS[domain.name]
              if m.digits is not None]
    tables = [t for t in tables if any(t[1].values())]
    if not tables:
        return
    last = max(c[-1][0] for _, curves in tables for c in curves.values() if c)
    width = bin_width(last)
    ends = list(range(width, -(-last // width) * width + 1, width))
    rep.add("## Level buffer over training", "",
            f"Replay-weighted level metrics of each run's buffer, mean over the updates of each {width}-update bin "
            "(column: the bin's updates); blank: the run had not reached the bin.", "")
    for m, curves in tables:
        body = []
        for (algo, seed), curve in curves.items():
            if curve:
                means = binned_means(curve, width)
                body.append([f"{figures.algo_style(algo)[0]} seed {seed}",
                             *(f"{means[e]:.{m.digits}f}" if e in means else "" for e in ends)])
        note = f"; {m.note}" if m.note else ""
        rep.add(f"`{m.key}`: {m.title} ({m.unit}){note}.", "", md_table(["run", *(f"{e - width + 1}-{e}" for e in ends)], body), "")


def _keeps_buffer(algo: str) -> bool:
    """Whether the algorithm keeps a level buffer (DR does not); unknown names: assumed to."""
    from traced_rl.train.common import ALGORITHMS

    spec = ALGORITHMS.get(algo)
    return spec is None or bool(spec.buffer)


def _band_table(rep: _Report, runs: dict[str, dict[int, Path | None]]) -> None:
    body = []
    for algo, seeds in runs.items():
        finals = [[read_scalar(d, f"level_buffer/{b}") for b in _BANDS] for d in seeds.values() if d is not None]
        finals = [[c[-1][1] for c in per] for per in finals if all(per)]
        if finals:
            mean = np.mean(finals, axis=0)
            body.append([figures.algo_style(algo)[0], *(f"{v:.2f}" for v in mean)])
    if body:
        rep.add("## Curriculum difficulty bands", "", "Fraction of the level buffer in each band at the end of training "
                "(mean over seeds).", "", md_table(["algorithm", "easy", "moderate", "challenging"], body), "")


def _first_runs(rep: _Report, runs: dict[str, dict[int, Path | None]]) -> dict[str, tuple[int, RunDir]]:
    """Each algorithm's run with the smallest seed among those found on disk with snapshots."""
    out = {}
    for algo, seeds in runs.items():
        for seed, path in sorted((s, d) for s, d in seeds.items() if d is not None):
            try:
                out[algo] = (seed, load_run(path))
                break
            except FileNotFoundError as err:
                if str(err) not in rep.notes:
                    rep.notes.append(str(err))
    return out


def _galleries(rep: _Report, runs, domain: Domain, rows, checkpoints: Sequence[int] | None, n: int) -> None:
    made = []
    for algo, (seed, run) in _first_runs(rep, runs).items():
        for ckpt in checkpoints or [max(r["checkpoint"] for r in rows if r["algo"] == algo)]:
            if ckpt not in run.snapshots:
                rep.notes.append(f"{algo} seed {seed} has no snapshot at {ckpt} updates: no gallery")
                continue
            top = top_buffer_levels(run, ckpt, n)
            if top is None:
                label = figures.algo_style(algo)[0]
                _skip_figure(rep, f"gallery_{algo}_{ckpt}.png", f"{label} keeps no level buffer" if not
                             _keeps_buffer(algo) else f"{label} seed {seed} has no level with replay weight in its "
                             f"buffer at {ckpt} updates")
                continue
            title = f"{figures.algo_style(algo)[0]} seed {seed}, {ckpt} updates: top {len(top[1])} buffer levels"
            plot = figures.plot_maze_gallery if domain.name == "maze" else figures.plot_terrain_gallery
            made.append((f"gallery_{algo}_{ckpt}", plot(*top, rep.out / f"gallery_{algo}_{ckpt}.png", title=title),
                         title))
    if made:
        rep.add("## Highest-priority levels of the buffer", "", "P: replay probability.", "")
        for key, path, title in made:
            rep.figure(key, path, title)


def _episodes(rep: _Report, runs, domain: Domain, rows, envs: Sequence[str] | None, steps: int | None,
              tries: int) -> None:
    from traced_rl.envs.suites import load_suite

    suite = load_suite(rows[0]["suite"])
    last = max(r["checkpoint"] for r in rows)
    if envs is None:  # the two envs solved most often at the last checkpoint
        rate = defaultdict(list)
        for r in rows:
            if r["checkpoint"] == last:
                rate[r["env"]].append(r["solved"])
        envs = sorted(rate, key=lambda e: -np.mean(rate[e]))[:2]
    made = []
    for algo, (seed, run) in _first_runs(rep, runs).items():
        ckpt = max((r["checkpoint"] for r in rows if r["algo"] == algo and r["checkpoint"] in run.snapshots),
                   default=None)
        if ckpt is None:
            rep.notes.append(f"{run.path} has none of the evaluated checkpoints as a snapshot: no GIF of {algo}")
            continue
        student = load_student(run, ckpt)
        for env in envs:
            gif = rep.out / f"episode_{algo}_{env}.gif"
            threshold = getattr(suite[env], "solved_threshold", 0.0)
            for attempt in range(tries):  # the first of `tries` seeded episodes that reaches the goal
                if domain.name == "maze":
                    gif, ret = figures.maze_episode_gif(student, suite[env], gif, seed=attempt, max_steps=steps or 150)
                else:
                    gif, ret = figures.bipedal_episode_gif(student, suite[env], gif, seed=attempt,
                                                           max_steps=steps or 600)
                if ret > threshold:
                    break
            outcome = f"solved at try {attempt + 1} of {tries}" if ret > threshold else \
                f"unsolved in {tries} tries, the last shown"
            made.append((f"episode_{algo}_{env}", gif, f"{figures.algo_style(algo)[0]} seed {seed} @ {ckpt}: "
                         f"{env}, return {ret:.2f} ({outcome})"))
    if made:
        rep.add("## The agent on held-out levels", "", f"Stochastic episodes (capped at "
                f"{steps or (150 if domain.name == 'maze' else 600)} steps): of up to {tries} seeded tries, the first "
                "that solves the level is shown.", "")
        for key, gif, caption in made:
            rep.gifs[key] = gif
            rep.add(f"![{caption}]({gif.name})", f"*{caption}*", "")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m traced_rl.report",
                                     description="Paper-style tables, aggregates and figures (report/README.md) "
                                                 "from python -m traced_rl.eval results.")
    parser.add_argument("results", nargs="+", type=Path, help="tables written by python -m traced_rl.eval")
    parser.add_argument("--out", type=Path, required=True, help="report folder (README.md and figures)")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples (default 2000)")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    parser.add_argument("--wandb", choices=("off", "offline", "online"), default="off",
                        help="also log the report to its W&B run: offline (files under OUT/wandb, for wandb "
                             "sync) or online; a report written again into OUT replaces that run (default off)")
    parser.add_argument("--project", default="traced-rl", help="W&B project (default traced-rl)")
    parser.add_argument("--gallery-checkpoints", type=int, nargs="+", default=None, metavar="N",
                        help="PPO updates of the buffer galleries (default: the latest evaluated)")
    parser.add_argument("--gallery-size", type=int, default=16, help="levels per gallery (default 16)")
    parser.add_argument("--gif-envs", nargs="+", default=None,
                        help="held-out envs of the GIFs (default: the two solved most often)")
    parser.add_argument("--gif-steps", type=int, default=None, help="step cap of a GIF (maze 150, bipedal 600)")
    parser.add_argument("--gif-tries", type=int, default=3,
                        help="seeded episodes per GIF; the first that solves the level is shown (default 3)")
    parser.add_argument("--note", default=None, help="a paragraph put under the report's title")
    parser.add_argument("--paper", action="store_true",
                        help="put the paper's published numbers beside ours at the checkpoints it reports (5k, 10k, 20k)")
    args = parser.parse_args(argv)
    words = list(sys.argv[1:] if argv is None else argv)
    if "--note" in words:  # the note is printed under the title already
        i = words.index("--note")
        del words[i:i + 2]
    command = shlex.join(["python", "-m", "traced_rl.report", *words])
    try:
        readme = make_report(args.results, args.out, reps=args.reps, seed=args.seed, wandb=args.wandb,
                             project=args.project, gallery_checkpoints=args.gallery_checkpoints, gif_envs=args.gif_envs,
                             gif_steps=args.gif_steps, gif_tries=args.gif_tries, gallery_size=args.gallery_size,
                             note=args.note, command=command, paper=args.paper)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {readme}")
    return 0


