"""recipes/run_table.py: window means of logged metrics at update marks, on hand-written logs."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.recipes import load_recipe


def write_metric(run: Path, name: str, rows: list[tuple[int, float]]) -> None:
    path = run / "metrics" / "scalars" / f"{name}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{s},{v}\n" for s, v in rows))


@pytest.fixture
def two_runs(tmp_path):
    a, b = tmp_path / "a_seed0", tmp_path / "b_seed0"
    write_metric(a, "train/solved_rate", [(s, float(s)) for s in range(1, 11)])  # value = step
    write_metric(a, "eval/mean/solved_rate", [(5, 0.25), (10, 0.5)])            # sparse: every 5 updates
    write_metric(b, "train/solved_rate", [(s, 1.0) for s in range(1, 6)])       # stopped at 5
    write_metric(b, "eval/mean/solved_rate", [(5, 0.75)])
    return a, b


def test_cells_are_window_means_up_to_each_mark_and_a_dash_where_nothing_was_logged(two_runs, capsys):
    a, b = two_runs
    main = load_recipe("run_table").main
    assert main([str(a), str(b), "--metrics", "train/solved_rate", "eval/mean/solved_rate",
                 "--marks", "5", "10", "--window", "2", "--digits", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "| metric | run | 5 | 10 |"
    # steps (3, 5] of a: 4 and 5 -> 4.5; (8, 10]: 9.5; b logged nothing after 5
    assert lines[2] == "| `train/solved_rate` | a_seed0 | 4.50 | 9.50 |"
    assert lines[3] == "| `train/solved_rate` | b_seed0 | 1.00 | – |"
    assert lines[4] == "| `eval/mean/solved_rate` | a_seed0 | 0.25 | 0.50 |"
    assert lines[5] == "| `eval/mean/solved_rate` | b_seed0 | 0.75 | – |"


def test_a_missing_metric_or_a_dir_that_is_no_run_is_named(two_runs, tmp_path, capsys):
    a, _ = two_runs
    main = load_recipe("run_table").main
    with pytest.raises(SystemExit):
        main([str(a), "--metrics", "train/nope"])
    err = capsys.readouterr().err
    assert "no metric train/nope" in err and "eval/mean/solved_rate, train/solved_rate" in err
    with pytest.raises(SystemExit):
        main([str(tmp_path / "empty")])
    assert "not a run dir" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(a), "--window", "0", "--metrics", "train/solved_rate"])
    assert "must be positive" in capsys.readouterr().err
