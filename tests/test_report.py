"""``python -m traced_rl.eval`` and ``python -m traced_rl.report`` end to end on two tiny runs
made by the maze recipe; the tables by hand; bad inputs."""

from __future__ import annotations

import csv
import itertools
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from traced_rl.envs.suites import load_suite
from traced_rl.eval.cli import COLUMNS, check_runs, evaluate_runs
from traced_rl.eval.cli import main as eval_main
from traced_rl.eval.figures import ALGO_LABELS
from traced_rl.eval.report import main as report_main
from traced_rl.eval.report import make_report
from traced_rl.eval.runs import load_buffer, load_run, load_student, read_scalar, top_buffer_levels
from traced_rl.eval.tables import (
    bin_width,
    binned_means,
    emphasise,
    load_results,
    per_env_table,
    run_summary_markdown,
    seed_markdown,
    seed_means,
)

from .recipes import load_recipe, run_recipe, run_recipe_here

pytest.importorskip("rliable")
iio = pytest.importorskip("imageio.v3")

TINY = ["collector.num_envs=4", "collector.rollout_length=16", "level_buffer.capacity=8", "env.size=9",
        "env.max_steps=12", "env.max_walls=10", "agent.hidden_size=32", "agent.heads=[16]", "loss.epochs=1",
        "level_buffer.num_parents=2", "scores.atpl_background=false", "updates=4", "eval.interval=2",
        "eval.episodes=2", "eval.envs=[SimpleCrossing,FourRooms]", "checkpoint.interval=2", "logger.backend=csv"]
ENVS = ["SimpleCrossing", "FourRooms"]  # the recipe's eval.envs


def module(name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", name, *args], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Two runs of the recipe: ACCEL and DR, seed 0, 4 updates, snapshots at 2 and 4."""
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for algo in ("accel", "dr"):
        run_recipe_here("traced_maze", *TINY, f"algo={algo}", f"hydra.run.dir={root / algo}")
        out[algo] = root / algo
    return out


@pytest.fixture(scope="module")
def results(runs, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("eval") / "results.csv"
    done = module("traced_rl.eval", str(runs["accel"]), str(runs["dr"]), "--envs", *ENVS, "--episodes", "3",
                  "--checkpoint", "2", "4", "--out", str(path), "--report", str(path.parent / "report"))
    assert done.returncode == 0, done.stderr[-3000:]
    (path.parent / "stdout.txt").write_text(done.stdout)  # what the CLI printed, for the tests below
    return path


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


_TITLE = re.compile(r"^(\S+) seed (\d+) at (\d+) PPO updates on (\S+) \((.*)\):$")


def printed_tables(text: str) -> dict[tuple, list[list[str]]]:
    """The summary tables the eval CLI printed: ``{(algo label, seed, checkpoint, suite, run):
    [[env, solved rate, mean return, episodes] per body row]}``, the header and rule checked."""
    tables: dict[tuple, list[list[str]]] = {}
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if m := _TITLE.match(line):
            header = [c.strip() for c in lines[i + 1].strip("|").split("|")]
            assert header == ["env", "solved rate", "mean return", "episodes"] and lines[i + 2].startswith("|--")
            body = list(itertools.takewhile(lambda x: x.startswith("| "), lines[i + 3:]))
            widths = {len(x) for x in lines[i + 1:i + 3 + len(body)]}
            assert len(widths) == 1, lines[i:i + 3 + len(body)]  # padded: every line as wide
            tables[m.groups()] = [[c.strip() for c in x.strip("|").split("|")] for x in body]
    return tables


def tables_from_csv(rows: list[dict], return_digits: int) -> dict[tuple, list[list[str]]]:
    """The oracle of :func:`printed_tables`, in plain Python from the CSV's text: per run and
    checkpoint, each env's means over its episodes, then the mean over envs."""
    cells: dict[tuple, dict[str, list[dict]]] = {}
    for r in rows:
        key = (ALGO_LABELS[r["algo"]], str(r["seed"]), str(r["checkpoint"]), r["suite"], r["run"])
        cells.setdefault(key, {}).setdefault(r["env"], []).append(r)
    out = {}
    for key, envs in cells.items():
        solved = {e: sum(float(r["solved"]) for r in rs) / len(rs) for e, rs in envs.items()}
        ret = {e: sum(float(r["return"]) for r in rs) / len(rs) for e, rs in envs.items()}
        out[key] = [[e, f"{solved[e]:.3f}", f"{ret[e]:.{return_digits}f}", str(len(rs))] for e, rs in envs.items()]
        out[key].append(["mean", f"{sum(solved.values()) / len(envs):.3f}",
                         f"{sum(ret.values()) / len(envs):.{return_digits}f}", str(sum(map(len, envs.values())))])
    return out


# ------------------------------------------------------------------ the run dirs
def test_runs_archive_snapshots_with_student_and_buffer(runs):
    run = load_run(runs["accel"])
    assert (run.domain, run.algo, run.seed, run.suite) == ("maze", "accel", 0, "minigrid")
    assert sorted(run.snapshots) == [2, 4]
    student = load_student(run, 4)
    saved = torch.load(runs["accel"] / "checkpoint.pt", weights_only=False)["state"]["agent"]
    for name, value in student.agent.operator.state_dict().items():  # the latest snapshot = the resume checkpoint
        torch.testing.assert_close(value, saved[name])
    levels, weights = top_buffer_levels(run, 4, n=16)
    assert len(weights) <= 8 and torch.all(weights[:-1] >= weights[1:])  # capacity 8, descending
    assert top_buffer_levels(load_run(runs["dr"]), 4) is None  # DR keeps no buffer
    mean = read_scalar(runs["accel"], "eval/mean/solved_rate")
    assert [s for s, _ in mean] == [2, 4]
    per_env = [dict(read_scalar(runs["accel"], f"eval/{env}/solved_rate")) for env in ENVS]
    assert [v for _, v in mean] == pytest.approx([np.mean([r[s] for r in per_env]) for s in (2, 4)])  # eval.envs only
    assert not (runs["accel"] / "metrics" / "scalars" / "eval" / "Labyrinth").exists()


# ------------------------------------------------------------------ evaluate
def test_eval_cli_writes_one_tidy_row_per_episode(results, runs):
    rows = read_csv(results)
    assert tuple(rows[0]) == COLUMNS
    assert len(rows) == 2 * 2 * len(ENVS) * 3  # runs x checkpoints x envs x episodes
    assert {(r["algo"], r["checkpoint"]) for r in rows} == {("accel", "2"), ("accel", "4"), ("dr", "2"), ("dr", "4")}
    assert {r["env"] for r in rows} == set(ENVS)
    assert sorted({r["episode"] for r in rows}) == ["0", "1", "2"]
    limit = {name: entry.max_steps for name, entry in load_suite("minigrid").items()}
    for r in rows:
        assert r["solved"] == str(int(float(r["return"]) > 0))  # maze: solved = return > 0
        assert float(r["normalized_return"]) == float(r["return"])  # maze returns are in [0, 1] already
        assert 1 <= int(r["length"]) <= limit[r["env"]] and r["suite"] == "minigrid"


def test_eval_cli_prints_the_table_it_wrote(results):
    """After "wrote ...", one table per run x checkpoint whose rows and suite mean are the
    written CSV's numbers (maze returns: 3 decimals)."""
    out = (results.parent / "stdout.txt").read_text()
    assert out.startswith(f"wrote {results}: 24 episodes of 2 runs on suite 'minigrid'\n\nACCEL seed 0 at 2 PPO")
    printed = printed_tables(out)
    assert [(k[0], k[2]) for k in printed] == [("ACCEL", "2"), ("ACCEL", "4"), ("DR", "2"), ("DR", "4")]
    assert printed == tables_from_csv(read_csv(results), 3)
    assert all([r[0] for r in t] == [*ENVS, "mean"] and t[-1][3] == "6" for t in printed.values())


def test_eval_is_deterministic_and_each_env_independent_of_the_others(results, runs):
    run = [load_run(runs["accel"])]
    one = evaluate_runs(run, "minigrid", 3, checkpoints=[4], envs=["FourRooms"], progress=False)
    again = evaluate_runs(run, "minigrid", 3, checkpoints=[4], envs=["FourRooms"], progress=False)
    assert one == again
    from_cli = [r for r in read_csv(results) if r["algo"] == "accel" and r["checkpoint"] == "4"
                and r["env"] == "FourRooms"]
    assert [float(r["return"]) for r in one] == [float(r["return"]) for r in from_cli]
    assert [r["checkpoint"] for r in evaluate_runs(run, "minigrid", 1, envs=["FourRooms"], progress=False)] == [4]


def test_eval_cli_reproduces_the_recipes_own_evaluation(runs):
    """The recipe evaluated at 2 and 4 updates with eval.episodes=2, seed 0: the CLI on the
    snapshots with the same episodes and seed gives the logged numbers exactly."""
    run = load_run(runs["accel"])
    rows = evaluate_runs([run], "minigrid", 2, checkpoints=[2, 4], envs=ENVS, seed=0, progress=False)
    for ckpt in (2, 4):
        for env in ENVS:
            got = [r for r in rows if r["checkpoint"] == ckpt and r["env"] == env]
            logged = dict(read_scalar(runs["accel"], f"eval/{env}/mean_length"))[ckpt]
            assert np.mean([r["length"] for r in got]) == pytest.approx(logged)
            logged = dict(read_scalar(runs["accel"], f"eval/{env}/solved_rate"))[ckpt]
            assert np.mean([r["solved"] for r in got]) == pytest.approx(logged)


def test_eval_official_protocol_rows(runs, tmp_path, capsys):
    """--protocol official: exactly --episodes rows per entry, numbered in the order they
    finished, the same episodes as run_episodes(protocol="official") on the snapshot."""
    from traced_rl.envs.maze import get_maze
    from traced_rl.eval.heldout import run_episodes

    run = load_run(runs["accel"])
    rows = evaluate_runs([run], "minigrid", 3, checkpoints=[4], envs=["FourRooms"], protocol="official", workers=2,
                         progress=False)
    assert len(rows) == 3 and tuple(rows[0]) == COLUMNS and [r["episode"] for r in rows] == [0, 1, 2]
    student = load_student(run, 4)
    stats = run_episodes(student.actor, get_maze("FourRooms"), 3, protocol="official", workers=2,
                         env_transforms=student.env_transforms)
    assert [r["return"] for r in rows] == stats["return"].tolist()
    assert [r["length"] for r in rows] == stats["length"].int().tolist()
    out = tmp_path / "official.csv"
    assert eval_main([str(runs["accel"]), "--envs", "FourRooms", "--checkpoint", "4", "--episodes", "3",
                      "--protocol", "official", "--workers", "2", "--out", str(out)]) == 0
    assert [float(r["return"]) for r in read_csv(out)] == pytest.approx([r["return"] for r in rows])
    assert eval_main([str(runs["accel"]), "--protocol", "official", "--workers", "0", "--out", str(out)]) == 2
    assert "workers (env slots of the 'official' protocol) must be an int >= 1; got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        eval_main([str(runs["accel"]), "--protocol", "oficial", "--out", str(out)])
    assert "invalid choice: 'oficial'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="protocol must be one of 'slots', 'official'; got 'x'"):
        evaluate_runs([run], "minigrid", 1, protocol="x", progress=False)


def test_eval_bad_inputs_fail_before_any_episode(runs, tmp_path, capsys):
    out = tmp_path / "r.csv"
    cases = [
        ([str(runs["accel"]), "--checkpoint", "3"], "no checkpoint at 3 PPO updates; it has [2, 4]"),
        ([str(tmp_path / "nowhere")], "does not exist"),
        ([str(tmp_path)], "is no run dir"),
        ([str(runs["accel"]), "--suite", "bipedal"], "'bipedal' is not a maze suite"),
        ([str(runs["accel"]), str(runs["accel"])], "are both algo 'accel' seed 0"),
        ([str(runs["accel"]), "--envs", "Atlantis"], "['Atlantis'] are not in suite 'minigrid'"),
    ]
    for args, message in cases:
        assert eval_main([*args, "--episodes", "1", "--out", str(out)]) == 2
        assert message in capsys.readouterr().err, args
        assert not out.exists()
    # a run of another domain beside a maze run (a copy whose snapshots say bipedal)
    other = tmp_path / "bipedal_run"
    shutil.copytree(runs["dr"], other)
    for snap in (other / "checkpoints").glob("*.pt"):
        saved = torch.load(snap, weights_only=False)
        torch.save({**saved, "domain": "bipedal"}, snap)
    with pytest.raises(ValueError, match="different domains"):
        check_runs([load_run(runs["accel"]), load_run(other)], None)


def test_eval_snapshots_recipe_writes_only_the_missing_tables(runs, tmp_path, capsys):
    """recipes/eval_snapshots.py over the dir of both runs: one table per run x snapshot, the
    eval CLI's rows; a second call writes nothing; --checkpoints filters; a bad tree is named."""
    tree, out = runs["accel"].parent, tmp_path / "eval"
    dry = run_recipe("eval_snapshots", str(tree), "--out", str(out), "--suites", "minigrid", "--dry-run")  # as a script
    assert "2 runs in" in dry.stdout and "0 tables exist, 4 to write" in dry.stdout and not out.exists()
    main = load_recipe("eval_snapshots").main  # the rest in this process
    assert main([str(tree), "--out", str(out), "--suites", "minigrid", "--episodes", "1", "--checkpoints", "4"]) == 0
    text = capsys.readouterr().out
    assert "0 tables exist, 2 to write" in text
    assert sorted(p.name for p in out.iterdir()) == ["minigrid_accel_4.csv", "minigrid_dr_4.csv"]
    # each table's summary, as the eval CLI prints it: 12 mazes of 1 episode, then the mean
    assert printed_tables(text) == tables_from_csv(read_csv(out / "minigrid_accel_4.csv") +
                                                   read_csv(out / "minigrid_dr_4.csv"), 3)
    assert [len(t) for t in printed_tables(text).values()] == [len(load_suite("minigrid")) + 1] * 2
    rows = read_csv(out / "minigrid_accel_4.csv")
    assert len(rows) == len(load_suite("minigrid"))  # 1 episode of each maze
    # each maze's episodes do not depend on the others (test above): check two of them
    expected = evaluate_runs([load_run(runs["accel"])], "minigrid", 1, checkpoints=[4], envs=ENVS, progress=False)
    assert [(r["env"], float(r["return"]), int(r["length"])) for r in rows if r["env"] in ENVS] == \
        [(r["env"], r["return"], r["length"]) for r in expected]
    stamp = (out / "minigrid_accel_4.csv").stat().st_mtime_ns
    assert main([str(tree), "--out", str(out), "--suites", "minigrid", "--episodes", "1", "--checkpoints", "2", "4",
                 "--dry-run"]) == 0
    again = capsys.readouterr().out
    assert "2 tables exist, 2 to write" in again and "accel @ 2 on minigrid" in again
    assert (out / "minigrid_accel_4.csv").stat().st_mtime_ns == stamp
    assert main([str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert "holds no run dirs" in capsys.readouterr().err



def test_eval_snapshots_recipe_defaults_to_the_domains_suites_and_passes_the_protocol(runs, tmp_path, capsys):
    """No --suites: the runs' domain's (the maze: minigrid and perfect_maze); --protocol official
    --workers 2 writes what the eval CLI's official protocol gives; a bad --workers is named."""
    tree, out = runs["accel"].parent, tmp_path / "eval"
    main = load_recipe("eval_snapshots").main
    assert main([str(tree), "--out", str(out), "--checkpoints", "4", "--dry-run"]) == 0
    dry = capsys.readouterr().out
    assert "0 tables exist, 4 to write" in dry and "accel @ 4 on minigrid" in dry and "accel @ 4 on perfect_maze" in dry
    assert main([str(runs["accel"]), "--out", str(out), "--suites", "minigrid", "--episodes", "3", "--checkpoints", "4",
                 "--protocol", "official", "--workers", "2"]) == 0
    rows = read_csv(out / "minigrid_accel_4.csv")
    expected = evaluate_runs([load_run(runs["accel"])], "minigrid", 3, checkpoints=[4], envs=ENVS, progress=False,
                             protocol="official", workers=2)
    slots = evaluate_runs([load_run(runs["accel"])], "minigrid", 3, checkpoints=[4], envs=ENVS, progress=False)
    got = [(r["env"], int(r["episode"]), float(r["return"]), int(r["length"])) for r in rows if r["env"] in ENVS]
    assert got == [(r["env"], r["episode"], r["return"], r["length"]) for r in expected]
    assert len(got) == 3 * len(ENVS)
    assert [r["length"] for r in expected] != [r["length"] for r in slots]  # the protocol did change the episodes
    capsys.readouterr()
    assert main([str(tree), "--out", str(out), "--protocol", "official", "--workers", "0"]) == 2
    assert "workers" in capsys.readouterr().err

def test_probe_cli_on_the_runs_and_its_bad_inputs(runs, tmp_path, capsys):
    """``python -m traced_rl.eval.probe``: one table line per run x checkpoint x entry, each
    the probe's numbers for that snapshot's student (recomputed here); bad inputs exit 2 with
    a message naming what is wrong, before any rollout."""
    from traced_rl.eval.probe import dependence, visited_action_probs
    from traced_rl.eval.probe import main as probe_main

    assert probe_main([str(runs["dr"]), "--checkpoint", "2", "4", "--envs", "FourRooms", "--episodes", "4"]) == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("| dr |")]
    assert [x.split("|")[2].strip() for x in lines] == ["2", "4"]
    student = load_student(load_run(runs["dr"]), 4)
    probs = visited_action_probs(student.actor, load_suite("minigrid")["FourRooms"], 4,
                                 env_transforms=student.env_transforms)
    got = [c.strip() for c in lines[1].strip("|").split("|")]
    assert got[3:6] == [str(len(probs)), f"{dependence(probs)['entropy']:.3f}",
                        f"{dependence(probs)['mutual_information']:.3f}"]
    cases = [([str(runs["dr"]), "--checkpoint", "3"], "no checkpoint at 3 PPO updates; it has [2, 4]"),
             ([str(runs["dr"]), "--envs", "Atlantis"], "--envs must be a non-empty list of names"),
             ([str(runs["dr"]), "--episodes", "0"], "--episodes must be >= 1"),
             ([str(runs["dr"]), "--suite", "bipedal"], "'bipedal' is not a maze suite"),
             ([str(tmp_path / "nowhere")], "does not exist")]
    for args, message in cases:
        assert probe_main(args) == 2
        err = capsys.readouterr().err
        assert message in err and "I(S;A)" not in err, args  # refused before any rollout


def test_buffer_census_recipe_counts_what_a_bfs_finds(runs, capsys):
    """recipes/buffer_census.py: one row per run x snapshot (DR, without a buffer: none); its
    counts match a fresh solvability check of the snapshot's levels."""
    main = load_recipe("buffer_census").main
    assert main([str(runs["accel"].parent)]) == 0
    lines = [x.split(" | ") for x in capsys.readouterr().out.splitlines()[2:]]
    assert [(x[0], x[1]) for x in lines] == [("| accel", "2"), ("| accel", "4")]
    buffer = load_buffer(load_run(runs["accel"]), 4)
    slots = torch.nonzero(buffer.sampler.valid).flatten()
    unsolvable = int((~buffer.levels(slots).is_solvable()).sum())
    assert lines[1][2:4] == [str(len(slots)), str(unsolvable)]
    weights = buffer.level_weights()[slots]
    assert float(lines[1][4]) == pytest.approx(float(weights[~buffer.levels(slots).is_solvable()].sum()), abs=0.006)
    assert main([str(runs["dr"])]) == 2 and "no level buffer" in capsys.readouterr().err
    # --complexity: the snapshot's levels measured again (BFS), split by solvability
    assert main([str(runs["accel"].parent), "--complexity", "--checkpoints", "4"]) == 0
    rows = [x.strip("| ").split(" | ") for x in capsys.readouterr().out.splitlines()[2:]]
    assert [r[:2] for r in rows] == [["accel", "4"]]
    levels = buffer.levels(slots)
    ok = levels.is_solvable()
    assert rows[0][2] == f"{int(ok.sum())} of {len(slots)}"
    assert float(rows[0][3]) == pytest.approx(float(levels.num_blocks()[ok].float().mean()), abs=0.05)
    assert float(rows[0][5]) == pytest.approx(float(levels.shortest_path_length()[ok].float().mean()), abs=0.05)
    expect = f"{float(levels.num_blocks()[~ok].float().mean()):.1f}" if (~ok).any() else "–"
    assert rows[0][4] == expect
    assert main([str(runs["accel"]), "--complexity", "--rescore"]) == 2
    assert "two different tables" in capsys.readouterr().err
    # --rescore: the resume state's top levels played again; ACCEL has no ATPL; nothing changes on disk
    before = {p: p.read_bytes() for p in runs["accel"].rglob("*.pt")}
    assert main([str(runs["accel"]), "--rescore"]) == 0
    rows = [x.split(" | ") for x in capsys.readouterr().out.splitlines()[2:]]
    assert [x[2] for x in rows] == ["solvable"]  # a tiny buffer (8 slots): too few unsolvable levels to fill 4 envs
    assert rows[0][1] == "4" and float(rows[0][3]) > 0 and rows[0][7] == "0.0000"
    assert {p: p.read_bytes() for p in runs["accel"].rglob("*.pt")} == before


# ------------------------------------------------------------------ report
def test_report_end_to_end(results, tmp_path):
    """The report the eval CLI's --report wrote (2000 resamples), then the report command itself."""
    assert (results.parent / "report" / "README.md").exists()
    out = tmp_path / "report"
    done = module("traced_rl.report", str(results), "--out", str(out), "--reps", "100", "--wandb", "offline")
    assert done.returncode == 0, done.stderr[-3000:]
    text = (out / "README.md").read_text()
    assert (results.parent / "report" / "README.md").read_text().split("\n")[4:12] == text.split("\n")[4:12]
    for ckpt in (2, 4):
        section = text.split(f"## Solved rate per env at {ckpt} PPO updates")[1].split("##")[0]
        table = [line for line in section.splitlines() if line.startswith("|")]
        assert table[0] == "| env | ACCEL (1 seed) | DR (1 seed) |"
        assert [line.split(" | ")[0] for line in table[2:]] == [f"| {e}" for e in ENVS] + ["| **mean**"]
        agg = text.split(f"## Aggregates at {ckpt} PPO updates")[1].split("##")[0]
        rows = [line for line in agg.splitlines() if line.startswith("| ACCEL") or line.startswith("| DR")]
        assert len(rows) == 2 and all(len(r.split(" | ")) == 5 for r in rows)
        assert "P(ACCEL > DR)" in agg
    pictures = ["aggregates_2.png", "aggregates_4.png", "heldout_vs_updates.png", "complexity.png",
                "gallery_accel_4.png"]
    for name in pictures:
        image = iio.imread(out / name)
        assert image.ndim == 3 and image.shape[0] >= 150 and image.shape[1] >= 300, (name, image.shape)
        assert image.std() > 0  # not a blank canvas
        assert f"]({name})" in text
    assert "- `gallery_dr_4.png` is not drawn: DR keeps no level buffer" in text and not (out / "gallery_dr_4.png").exists()
    gifs = sorted(p.name for p in out.glob("episode_*.gif"))
    assert len(gifs) == 4 and all(g.split("_")[1] in ("accel", "dr") for g in gifs)  # 2 algos x the 2 envs
    frames = iio.imread(out / gifs[0])
    assert frames.ndim == 4 and frames.shape[0] > 1 and frames.shape[3] == 3
    assert "wandb" not in done.stdout + done.stderr  # W&B prints nothing
    [wandb_run] = (out / "wandb").glob("offline-run-*")  # the W&B report run, with the figures as media
    assert list(wandb_run.glob("run-*.wandb"))
    logged = {p.name.split("_")[0] for p in (wandb_run / "files" / "media" / "images" / "report").glob("*.png")}
    assert logged >= {"aggregates", "heldout", "complexity", "gallery"}


def synthetic_rows(solved: dict[tuple[str, int, str], list[int]], suite: str = "minigrid",
                   checkpoint: int = 10) -> list[dict]:
    rows = []
    for (algo, seed, env), values in solved.items():
        for i, v in enumerate(values):
            rows.append({"algo": algo, "seed": seed, "checkpoint": checkpoint, "env": env, "episode": i, "return": 0.5 * v,
                         "solved": v, "length": 10, "normalized_return": 0.5 * v, "suite": suite, "run": "missing"})
    return rows


def write(rows: list[dict], path: Path) -> Path:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return path


def test_seed_means_by_hand():
    """Suite means per seed: episodes, then envs; a seed not evaluated at a checkpoint
    leaves a blank and the mean row names how many seeds it has."""
    rows = [*synthetic_rows({("accel", 0, "A"): [1, 0], ("accel", 0, "B"): [0, 0],       # 0.5, 0.0 -> 0.25
                             ("accel", 1, "A"): [1, 1], ("accel", 1, "B"): [1, 0],       # 1.0, 0.5 -> 0.75
                             ("traced", 0, "A"): [1, 1, 1, 0]}),                           # 0.75
            *synthetic_rows({("accel", 0, "A"): [1, 1], ("accel", 0, "B"): [1, 0]},       # 1.0, 0.5 -> 0.75
                            checkpoint=20)]
    means = seed_means(rows)
    assert means == {"accel": {0: {10: 0.25, 20: 0.75}, 1: {10: 0.75}}, "traced": {0: {10: 0.75}}}
    assert per_env_table(rows)[10]["mean"]["accel"][:1] == (0.5,)  # the same numbers
    lines = seed_markdown(means, 2).splitlines()
    assert lines[0] == "| run | 10 | 20 |"
    assert lines[2:] == ["| TRACED seed 0 | 0.75 |  |",  # the report's algorithm order: TRACED first
                         "| ACCEL seed 0 | 0.25 | 0.75 |",
                         "| ACCEL seed 1 | 0.75 |  |",
                         "| **ACCEL, mean ± s.e.** | 0.50 ± 0.25 | 0.75 (1 seed) |"]  # s.e. of (0.25, 0.75): 0.25


def test_run_summary_by_hand():
    """Per run and checkpoint in the rows' order, envs in theirs; the mean is over envs (an
    env with fewer episodes weighs as much: 0.625, where all 6 episodes would give 0.667)."""
    def rows(algo: str, seed: int, ckpt: int, env: str, returns: list[float]) -> list[dict]:
        return [{"algo": algo, "seed": seed, "checkpoint": ckpt, "env": env, "episode": i, "return": ret,
                 "solved": int(ret > 0), "length": 10, "normalized_return": ret, "suite": "minigrid",
                 "run": f"runs/{algo}"} for i, ret in enumerate(returns)]

    table = [*rows("traced", 1, 500, "FourRooms", [0.9, 0.7, 0.0, 0.6]),   # solved 0.75, return 0.55
             *rows("traced", 1, 500, "Labyrinth", [0.0, 0.8]),             # 0.5, 0.4
             *rows("accel", 0, 500, "FourRooms", [0.0, 0.0, 0.0, 0.4]),    # 0.25, 0.1
             *rows("accel", 0, 500, "Labyrinth", [0.0, 0.0]),              # 0, 0
             *rows("traced", 1, 1000, "FourRooms", [0.9, 0.9, 0.9, 0.9])]  # 1, 0.9; Labyrinth not evaluated
    assert run_summary_markdown(table, return_digits=3) == """\
TRACED seed 1 at 500 PPO updates on minigrid (runs/traced):
| env       | solved rate | mean return | episodes |
|-----------|------------:|------------:|---------:|
| FourRooms |       0.750 |       0.550 |        4 |
| Labyrinth |       0.500 |       0.400 |        2 |
| mean      |       0.625 |       0.475 |        6 |

ACCEL seed 0 at 500 PPO updates on minigrid (runs/accel):
| env       | solved rate | mean return | episodes |
|-----------|------------:|------------:|---------:|
| FourRooms |       0.250 |       0.100 |        4 |
| Labyrinth |       0.000 |       0.000 |        2 |
| mean      |       0.125 |       0.050 |        6 |

TRACED seed 1 at 1000 PPO updates on minigrid (runs/traced):
| env       | solved rate | mean return | episodes |
|-----------|------------:|------------:|---------:|
| FourRooms |       1.000 |       0.900 |        4 |
| mean      |       1.000 |       0.900 |        4 |"""
    assert run_summary_markdown(table).splitlines()[4] == "| Labyrinth |       0.500 |         0.4 |        2 |"  # 1 decimal
    assert printed_tables(run_summary_markdown(table, 3)) == tables_from_csv(table, 3)  # the oracle agrees


def test_eval_cli_prints_bipedal_terrains(tmp_path, monkeypatch, capsys):
    """The CLI on a BipedalWalker run at two checkpoints, the episodes made up (returns chosen
    by hand, solved = return > 230): after "wrote ...", a table per checkpoint, one row per
    terrain, returns to 1 decimal, and the same numbers as the CSV it wrote."""
    from traced_rl.eval import cli

    run = tmp_path / "traced_bipedal"
    (run / "checkpoints").mkdir(parents=True)
    for n in (4, 8):  # what load_run reads of a snapshot
        torch.save({"domain": "bipedal", "config": {"algo": "traced", "seed": 1}}, run / "checkpoints" / f"update_{n}.pt")
    terrains = list(load_suite("bipedal"))
    made_up = {8: {"BipedalWalker-v3": [250.0, 300.0], "BipedalWalkerHardcore-v3": [-100.0, -20.0],
                   "Stairs": [231.0, -99.0], "PitGap": [10.0, 20.4], "Stump": [240.0, 260.0],
                   "Roughness": [229.5, 230.5]},
               4: {t: [-100.0, -100.0] for t in terrains}}
    assert sorted(made_up[8]) == sorted(terrains)

    def evaluate(runs, suite, episodes, *, checkpoints, **_):
        assert [r.path for r in runs] == [run] and (suite, episodes, checkpoints) == ("bipedal", 2, [4, 8])
        return [{"algo": "traced", "seed": 1, "checkpoint": n, "env": t, "episode": i, "return": ret,
                 "solved": int(ret > 230), "length": 100, "normalized_return": ret / 300, "suite": suite,
                 "run": str(run)} for n in checkpoints for t in terrains for i, ret in enumerate(made_up[n][t])]

    monkeypatch.setattr(cli, "evaluate_runs", evaluate)
    out = tmp_path / "bipedal.csv"
    assert eval_main([str(run), "--suite", "bipedal", "--episodes", "2", "--checkpoint", "4", "8",
                      "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"wrote {out}: 24 episodes of 1 runs on suite 'bipedal'\n\nTRACED seed 1 at 4 PPO")
    printed = printed_tables(text)
    assert printed == tables_from_csv(read_csv(out), 1)
    at8 = printed["TRACED", "1", "8", "bipedal", str(run)]
    assert {r[0]: r[1:] for r in at8} == {
        "BipedalWalker-v3": ["1.000", "275.0", "2"], "BipedalWalkerHardcore-v3": ["0.000", "-60.0", "2"],
        "Stairs": ["0.500", "66.0", "2"], "PitGap": ["0.000", "15.2", "2"], "Stump": ["1.000", "250.0", "2"],
        "Roughness": ["0.500", "230.0", "2"],
        "mean": ["0.500", "129.4", "12"]}  # 3 / 6 solved; (275 - 60 + 66 + 15.2 + 250 + 230) / 6 = 129.37
    assert [r[0] for r in at8] == [*terrains, "mean"]  # the suite's order
    assert printed["TRACED", "1", "4", "bipedal", str(run)][-1] == ["mean", "0.000", "-100.0", "12"]
    assert "| BipedalWalkerHardcore-v3 |       0.000 |       -60.0 |        2 |" in text  # sized to the longest name


def test_per_env_table_by_hand():
    rows = synthetic_rows({("accel", 0, "A"): [1, 0], ("accel", 1, "A"): [1, 1],     # seeds 0.5, 1.0
                           ("accel", 0, "B"): [0, 0], ("accel", 1, "B"): [1, 0],     # seeds 0.0, 0.5
                           ("traced", 0, "A"): [1, 1], ("traced", 0, "B"): [0, 1]})  # one seed
    table = per_env_table(rows)[10]
    mean, se, n = table["A"]["accel"]
    assert (mean, n) == (0.75, 2) and se == pytest.approx(np.std([0.5, 1.0], ddof=1) / np.sqrt(2))
    assert table["B"]["accel"][:1] == (0.25,)
    assert table["mean"]["accel"][0] == pytest.approx(0.5)  # per-seed env means 0.25 and 0.75
    assert table["mean"]["accel"][1] == pytest.approx(0.25)  # std([.25, .75], ddof=1) / sqrt(2)
    assert table["A"]["traced"][0] == 1.0 and np.isnan(table["A"]["traced"][1])  # one seed: no s.e.
    assert list(table) == ["A", "B", "mean"] and list(table["A"]) == ["traced", "accel"]  # the paper's order


def test_emphasise_best_and_second_with_ties():
    assert emphasise({"a": 0.5, "b": 0.7, "c": 0.6}) == {"b": "best", "c": "second"}
    assert emphasise({"a": 0.7, "b": 0.7, "c": 0.1, "d": 0.0}) == {"a": "best", "b": "best", "c": "second"}
    assert emphasise({"a": 0.7, "b": 0.7, "c": 0.1}) == {"a": "best", "b": "best"}  # no "second" that is the worst
    assert emphasise({"a": 0.2, "b": 0.2}) == {}
    assert emphasise({"a": 0.2, "b": 0.1, "c": 0.3}, higher_is_better=False) == {"b": "best", "a": "second"}


def test_report_of_a_table_whose_runs_are_gone(tmp_path):
    rows = synthetic_rows({("accel", 0, "SimpleCrossing"): [1, 0], ("accel", 1, "SimpleCrossing"): [1, 1],
                           ("traced", 0, "SimpleCrossing"): [1, 1], ("traced", 1, "SimpleCrossing"): [1, 1],
                           ("dr", 0, "SimpleCrossing"): [0, 0], ("dr", 1, "SimpleCrossing"): [0, 1]})
    readme = make_report([write(rows, tmp_path / "r.csv")], tmp_path / "report", reps=50, wandb="off")
    text = readme.read_text()
    line = next(x for x in text.splitlines() if x.startswith("| SimpleCrossing"))
    assert line == "| SimpleCrossing | **1.00 ± 0.00** | <u>0.75 ± 0.25</u> | 0.25 ± 0.25 |"  # TRACED, ACCEL, DR
    assert "run dirs not found" in text and "aggregates_10.png" in text
    assert "**One seed**" not in text  # two seeds each: the intervals are real


def test_report_paper_columns_are_opt_in_and_say_when_there_are_none(tmp_path):
    solved = {(a, s, e): [1, 0] if a == "accel" else [1, 1] for a in ("accel", "traced") for s in (0, 1)
              for e in ("SimpleCrossing", "FourRooms")}
    path = write(synthetic_rows(solved, checkpoint=10000), tmp_path / "r.csv")
    plain = make_report([path], tmp_path / "plain", reps=50, wandb="off").read_text()
    assert "Beside the paper" not in plain
    text = make_report([path], tmp_path / "paper", reps=50, wandb="off", paper=True).read_text()
    section = text.split("### Beside the paper at 10000 PPO updates (solved rate)")[1].split("##")[0]
    # ours 1.00 and 0.50 on SimpleCrossing; the paper's 10k: TRACED 0.85 ± 0.03, ACCEL 0.81 ± 0.03
    row = next(x for x in section.splitlines() if x.startswith("| SimpleCrossing"))
    assert row == "| SimpleCrossing | 1.00 ± 0.00 | 0.85 ± 0.03 | +0.15 | 0.50 ± 0.00 | 0.81 ± 0.03 | -0.31 |"
    assert "| SixteenRooms |" not in section  # only the envs we evaluated, and so no mean compared:
    assert "| **mean** | **1.00 ± 0.00** | – | – | **0.50 ± 0.00** | – | – |" in section
    assert "Its mean is over its 12 envs and ours over the 2 evaluated here, so the means are not compared." in section
    early = write(synthetic_rows(solved, checkpoint=10), tmp_path / "early.csv")
    text = make_report([early], tmp_path / "early", reps=50, wandb="off", paper=True).read_text()
    assert "Beside the paper" not in text
    assert "--paper: the paper has no `minigrid` numbers for traced, accel at 10 PPO updates" in text


def test_report_says_when_one_seed_makes_the_intervals_points(tmp_path):
    rows = synthetic_rows({("accel", 0, "SimpleCrossing"): [1, 0], ("accel", 0, "FourRooms"): [0, 0],
                           ("traced", 0, "SimpleCrossing"): [1, 1], ("traced", 1, "SimpleCrossing"): [0, 1],
                           ("traced", 0, "FourRooms"): [1, 0], ("traced", 1, "FourRooms"): [0, 0]})
    text = make_report([write(rows, tmp_path / "r.csv")], tmp_path / "report", reps=50, wandb="off").read_text()
    agg = text.split("## Aggregates at 10 PPO updates")[1].split("##")[0]
    assert "**One seed** (ACCEL): the bootstrap resamples seeds within each env" in agg
    accel = next(x for x in agg.splitlines() if x.startswith("| ACCEL"))
    assert "| 0.250 [0.250, 0.250] |" in accel  # mean of (0.5, 0.0): a point, as the note says


def fake_run(path: Path, scalars: dict[str, str]) -> Path:
    """A run dir with only training logs (``{metric: csv text}``): no snapshots."""
    for name, text in scalars.items():
        csv_path = path / "metrics" / "scalars" / f"{name}.csv"
        csv_path.parent.mkdir(parents=True, exist_ok=True)
        csv_path.write_text(text)
    return path


def test_report_draws_no_empty_figure_and_says_why(tmp_path):
    """Runs shorter than eval.interval logged no eval/ metrics: no heldout_vs_updates.png (a
    stale one of an earlier report goes too), no section, a note; DR-only runs: no complexity.png."""
    accel = fake_run(tmp_path / "accel", {"level_buffer/weighted_num_blocks": "1,2.0\n2,3.0\n",
                                           "level_buffer/weighted_shortest_path_length": "1,4.0\n2,5.0\n",
                                           "train/solved_rate": "1,0.0\n2,0.5\n"})
    rows = synthetic_rows({("accel", 0, "SimpleCrossing"): [1, 0]})
    for r in rows:
        r["run"] = str(accel)
    out = tmp_path / "report"
    out.mkdir()
    (out / "heldout_vs_updates.png").write_bytes(b"an earlier report's figure")
    text = make_report([write(rows, tmp_path / "r.csv")], out, reps=20, wandb="off").read_text()
    assert not (out / "heldout_vs_updates.png").exists()
    assert "](heldout_vs_updates.png)" not in text and "## Held-out solved rate during training" not in text
    notes = text.split("## Notes")[1]
    assert ("- `heldout_vs_updates.png` is not drawn: no `eval/` metrics in the runs' metrics: runs shorter than "
            "`eval.interval` updates") in notes
    assert (out / "complexity.png").exists() and "](complexity.png)" in text  # its metrics were logged

    dr = fake_run(tmp_path / "dr", {"eval/mean/solved_rate": "2,0.25\n4,0.5\n"})
    rows = synthetic_rows({("dr", 0, "SimpleCrossing"): [1, 0]})
    for r in rows:
        r["run"] = str(dr)
    text = make_report([write(rows, tmp_path / "dr.csv")], tmp_path / "dr_report", reps=20, wandb="off").read_text()
    assert (tmp_path / "dr_report" / "heldout_vs_updates.png").exists() and "](heldout_vs_updates.png)" in text
    assert not (tmp_path / "dr_report" / "complexity.png").exists() and "## Emergent complexity" not in text
    assert ("- `complexity.png` is not drawn: no `level_buffer/weighted_*` metrics in the runs' metrics: DR keeps "
            "no level buffer") in text

    gone = make_report([write(synthetic_rows({("accel", 0, "SimpleCrossing"): [1]}), tmp_path / "gone.csv")],
                       tmp_path / "gone", reps=20, wandb="off").read_text()
    assert "- `heldout_vs_updates.png` is not drawn: none of the run dirs was found" in gone
    assert not list((tmp_path / "gone").glob("*.png"))[1:]  # only the aggregates figure
    assert [p.name for p in (tmp_path / "gone").glob("*.png")] == ["aggregates_10.png"]


def test_bin_width_and_binned_means_by_hand():
    assert [bin_width(n) for n in (1, 10, 11, 25, 100, 101, 10000, 10001)] == [1, 1, 2, 5, 10, 20, 1000, 2000]
    assert bin_width(7, bins=2) == 5
    # bins (0, 2], (2, 4], (4, 6]: update 2 closes the first, nothing logged in (4, 6] but 7
    assert binned_means([(1, 1.0), (2, 3.0), (3, 10.0), (7, 4.0)], 2) == {2: 2.0, 4: 10.0, 8: 4.0}
    with pytest.raises(ValueError, match="bin width"):
        binned_means([(1, 1.0)], 0)
    with pytest.raises(ValueError, match="last >= 1"):
        bin_width(0)


def test_report_buffer_tables_give_each_seed_its_bins(tmp_path):
    """The level-buffer tables: one row per run, the mean over each bin of updates, a blank
    where a run had not got that far; the solvable-weight panel joins complexity.png."""
    curve = lambda *values: "".join(f"{i + 1},{v}\n" for i, v in enumerate(values))  # noqa: E731
    a0 = fake_run(tmp_path / "a0", {"level_buffer/weighted_num_blocks": curve(*range(1, 21)),       # 20 updates
                                    "level_buffer/weighted_solvable": curve(*[1.0] * 20)})
    a1 = fake_run(tmp_path / "a1", {"level_buffer/weighted_num_blocks": curve(*[5.0] * 12),         # 12 updates
                                    "level_buffer/weighted_solvable": curve(*[0.5] * 6, *[0.25] * 6)})
    rows = synthetic_rows({("accel", 0, "SimpleCrossing"): [1, 0], ("accel", 1, "SimpleCrossing"): [1, 1]})
    for r in rows:
        r["run"] = str(a0 if r["seed"] == 0 else a1)
    text = make_report([write(rows, tmp_path / "r.csv")], tmp_path / "report", reps=20, wandb="off").read_text()
    seeds = text.split("## Suite mean solved rate, seed by seed")[1].split("\n## ")[0]
    assert "| ACCEL seed 1 | 1.000 |" in seeds and "| **ACCEL, mean ± s.e.** | 0.750 ± 0.250 |" in seeds
    section = text.split("## Level buffer over training")[1].split("\n## ")[0]
    assert "each 2-update bin" in section  # 20 updates in at most 10 bins
    walls = section.split("`level_buffer/weighted_num_blocks`")[1].split("`level_buffer/")[0]
    lines = [x for x in walls.splitlines() if x.startswith("| ")]  # the rule line starts "|---"
    assert lines[0] == "| run | 1-2 | 3-4 | 5-6 | 7-8 | 9-10 | 11-12 | 13-14 | 15-16 | 17-18 | 19-20 |"
    assert lines[1] == "| ACCEL seed 0 | 1.5 | 3.5 | 5.5 | 7.5 | 9.5 | 11.5 | 13.5 | 15.5 | 17.5 | 19.5 |"
    assert lines[2] == "| ACCEL seed 1 | 5.0 | 5.0 | 5.0 | 5.0 | 5.0 | 5.0 |  |  |  |  |"
    solvable = section.split("`level_buffer/weighted_solvable`")[1]
    assert "| ACCEL seed 1 | 0.50 | 0.50 | 0.50 | 0.25 | 0.25 | 0.25 |  |  |  |  |" in solvable
    assert "weighted_shortest_path_length" not in section  # logged by neither run: no table
    assert (tmp_path / "report" / "complexity.png").exists()


def test_report_wandb_is_opt_in_quiet_and_replaced_on_a_rerun(tmp_path):
    """Default: no W&B run. --wandb offline: nothing from W&B on the console, and a second
    report into the same folder leaves one W&B run (the same id), not two."""
    pytest.importorskip("wandb")
    from traced_rl.eval.report_wandb import RUN_ID_FILE

    table = write(synthetic_rows({("accel", 0, "SimpleCrossing"): [1, 0], ("dr", 0, "SimpleCrossing"): [0, 0]}),
                  tmp_path / "r.csv")
    out = tmp_path / "report"
    assert report_main([str(table), "--out", str(out), "--reps", "20"]) == 0
    assert (out / "README.md").exists() and not (out / "wandb").exists()
    ids = []
    for _ in range(2):
        done = module("traced_rl.report", str(table), "--out", str(out), "--reps", "20", "--wandb", "offline")
        assert done.returncode == 0, done.stderr[-3000:]
        assert done.stdout == f"wrote {out / 'README.md'}\n" and "wandb" not in done.stderr.lower(), done.stderr
        runs = sorted(p for p in (out / "wandb").glob("*run-*") if p.is_dir())
        assert len(runs) == 1, runs  # one report, one W&B run
        ids.append(runs[0].name.rsplit("-", 1)[1])
        assert (runs[0] / f"run-{ids[-1]}.wandb").exists()
        assert list((runs[0] / "files" / "media" / "images" / "report").glob("aggregates_10_*.png"))
    assert ids[0] == ids[1] == (out / "wandb" / RUN_ID_FILE).read_text().strip()
    assert (out / "wandb" / "latest-run").resolve() == runs[0].resolve()


def test_report_bad_inputs(tmp_path, capsys):
    empty = write([], tmp_path / "empty.csv")
    assert report_main([str(empty), "--out", str(tmp_path / "out"), "--wandb", "off"]) == 2
    assert "has no rows" in capsys.readouterr().err
    (tmp_path / "odd.csv").write_text("algo,seed\naccel,0\n")
    with pytest.raises(ValueError, match=r"lacks the columns \['checkpoint'"):
        load_results([tmp_path / "odd.csv"])
    mixed = synthetic_rows({("accel", 0, "SimpleCrossing"): [1]}) + synthetic_rows({("accel", 0, "Maze"): [1]},
                                                                                    suite="perfect_maze")
    with pytest.raises(ValueError, match="mix suites"):
        load_results([write(mixed, tmp_path / "mixed.csv")])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_results([tmp_path / "nope.csv"])
    good = write(synthetic_rows({("accel", 0, "SimpleCrossing"): [1]}), tmp_path / "good.csv")
    with pytest.raises(ValueError, match=r"--gif-envs \['Atlantis'\] are not in suite"):
        make_report([good], tmp_path / "nothing", wandb="off", gif_envs=["Atlantis"])
    assert not (tmp_path / "nothing").exists()  # checked before anything is written


# ------------------------------------------------------------------ BipedalWalker
def test_bipedal_report_aggregates_returns_over_300(tmp_path):
    rows = []
    for algo, returns in {"accel": [150.0, 300.0], "traced": [240.0, 270.0]}.items():
        for env in ("PitGap", "Stairs"):
            for seed, ret in enumerate(returns):
                rows.append({"algo": algo, "seed": seed, "checkpoint": 5, "env": env, "episode": 0, "return": ret,
                             "solved": int(ret > 230), "length": 900, "normalized_return": ret / 300,
                             "suite": "bipedal", "run": "missing"})
    text = make_report([write(rows, tmp_path / "r.csv")], tmp_path / "report", reps=50, wandb="off").read_text()
    assert "## Mean return per terrain at 5 PPO updates" in text
    assert "| PitGap | **255.0 ± 15.0** | 225.0 ± 75.0 |" in text  # TRACED, ACCEL
    agg = text.split("## Aggregates at 5 PPO updates")[1]
    assert "returns / 300" in agg
    traced_mean = next(x for x in agg.splitlines() if x.startswith("| TRACED")).split(" | ")[3]
    assert traced_mean.strip("*").startswith(f"{(240 + 270) / 2 / 300:.3f}")  # mean of returns / 300


def test_bipedal_gallery_and_episode_gif(tmp_path):
    pytest.importorskip("Box2D")
    from traced_rl.envs.bipedal import BipedalLevel
    from traced_rl.envs.bipedal.suite import get_terrain
    from traced_rl.eval import figures
    from traced_rl.eval.runs import Student
    from traced_rl.train.bipedal import build_bipedal_agent

    levels = BipedalLevel.from_params(torch.tensor([[0.0, 0, 0, 0, 0, 0, 0, 1], [4.0, 2, 4, 1, 2, 1, 2, 5]]),
                                      torch.tensor([1, 2]))
    png = figures.plot_terrain_gallery(levels, torch.tensor([0.7, 0.3]), tmp_path / "g.png", title="top levels")
    assert iio.imread(png).shape[1] >= 500
    agent = build_bipedal_agent({"agent": {"hidden": [8, 8]}, "device": "cpu"})
    student = Student(0, agent.actor, None, agent)
    gif, ret = figures.bipedal_episode_gif(student, get_terrain("PitGap"), tmp_path / "e.gif", max_steps=40, every=10)
    frames = iio.imread(gif)
    assert frames.ndim == 4 and frames.shape[0] >= 2 and np.isfinite(ret)


def test_bipedal_band_table_and_curves_from_the_training_logs(tmp_path):
    """Run dirs with logs but no snapshots: curves and the band table, a note instead of galleries."""
    rows = []
    for algo in ("traced", "accel"):
        for seed in (0, 1):
            run = tmp_path / f"{algo}_{seed}"
            scalars = run / "metrics" / "scalars"
            (scalars / "level_buffer").mkdir(parents=True)
            (scalars / "eval" / "mean").mkdir(parents=True)
            easy = 0.5 if algo == "traced" else 0.8
            for name, value in {"band_easy": easy, "band_moderate": 0.1, "band_challenging": 0.9 - easy,
                                "weighted_ground_roughness": 1.0 + seed}.items():
                (scalars / "level_buffer" / f"{name}.csv").write_text(f"1,0.0\n2,{value}\n")
            (scalars / "eval" / "mean" / "solved_rate.csv").write_text("1,0.0\n2,0.5\n")
            rows.append({"algo": algo, "seed": seed, "checkpoint": 2, "env": "PitGap", "episode": 0, "return": 250.0,
                         "solved": 1, "length": 900, "normalized_return": 250 / 300, "suite": "bipedal",
                         "run": str(run)})
    text = make_report([write(rows, tmp_path / "r.csv")], tmp_path / "report", reps=20, wandb="off").read_text()
    assert "| TRACED | 0.50 | 0.10 | 0.40 |" in text and "| ACCEL | 0.80 | 0.10 | 0.10 |" in text
    assert (tmp_path / "report" / "heldout_vs_updates.png").exists() and (tmp_path / "report" / "complexity.png").exists()
    assert "is no run dir" in text  # no snapshots: no gallery, no GIF, said so


def test_parquet_output_round_trips_or_names_pyarrow(tmp_path):
    from traced_rl.eval.cli import write_rows

    rows = synthetic_rows({("accel", 0, "SimpleCrossing"): [1, 0]})
    path = tmp_path / "r.parquet"
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="pyarrow"):
            write_rows(rows, path)
        assert list(tmp_path.iterdir()) == []  # nothing half-written
        return
    write_rows(rows, path)
    assert load_results([path]) == load_results([write(rows, tmp_path / "r.csv")])


def test_eval_of_a_bipedal_snapshot(tmp_path):
    """A BipedalWalker run dir (its snapshot written as the session does): returns / 300, solved > 230."""
    pytest.importorskip("Box2D")
    from traced_rl.train.bipedal import build_bipedal_agent

    from .recipes import recipe_config

    cfg = recipe_config("traced_bipedal", "seed=3")
    agent = build_bipedal_agent(cfg)
    snap = tmp_path / "run" / "checkpoints" / "update_000007.pt"
    snap.parent.mkdir(parents=True)
    torch.save({"domain": "bipedal", "config": cfg, "updates": 7, "agent": agent.module.state_dict(), "buffer": None},
               snap)
    run = load_run(tmp_path / "run")
    assert (run.domain, run.algo, run.seed, check_runs([run], None)) == ("bipedal", "traced", 3, "bipedal")
    rows = evaluate_runs([run], "bipedal", 2, envs=["Stump"], progress=False)
    assert [(r["checkpoint"], r["env"], r["episode"]) for r in rows] == [(7, "Stump", 0), (7, "Stump", 1)]
    for r in rows:
        assert r["normalized_return"] == pytest.approx(r["return"] / 300)
        assert r["solved"] == int(r["return"] > 230)
