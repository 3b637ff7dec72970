"""The paper's numbers (:mod:`traced_rl.eval.paper`): checked against themselves and our
suites, and put beside ours in the report (``--paper``) with hand-computed differences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from traced_rl.envs.suites import load_suite
from traced_rl.eval.paper import PAPER_TABLES, paper_cells
from traced_rl.eval.tables import paper_markdown

# the one Mean row the paper prints that is not the mean of its envs (94.05 / 6 = 15.68)
_PAPER_MISPRINTS = {("bipedal_returns", "add", 10000)}


@pytest.mark.parametrize("key", list(PAPER_TABLES))
def test_paper_tables_cover_our_suites_and_their_means_add_up(key):
    table = PAPER_TABLES[key]
    assert list(table.envs) == list(load_suite(table.suite))  # our names, in our suites' order
    for (algo, updates), cells in table.cells.items():
        assert list(cells)[:len(table.envs)] == list(table.envs)
        for env, (mean, se) in cells.items():
            assert math.isnan(se) or se >= 0, (key, algo, env)
            if table.value == "solved":
                assert 0 <= mean <= 1, (key, algo, env)
        if "mean" in cells and (key, algo, updates) not in _PAPER_MISPRINTS:
            envs_mean = np.mean([cells[e][0] for e in table.envs])
            # two-digit rounding of 12 (or 6) numbers and of their mean: at most 0.005 apart, +float slack
            tol = 0.0051 if table.value == "solved" else 0.0101
            assert abs(envs_mean - cells["mean"][0]) <= tol, (key, algo, updates, envs_mean)


def test_paper_cells_main_tables_first():
    found = paper_cells("minigrid", "solved", 10000, "accel")
    assert [t.key for t, _ in found] == ["minigrid", "minigrid_ablation", "minigrid_32_workers"]
    assert [c["mean"][0] for _, c in found] == [0.54, 0.49, 0.54]
    assert paper_cells("minigrid", "solved", 5000, "traced")[0][1]["Maze"] == (0.95, 0.04)
    assert paper_cells("minigrid", "solved", 2500, "traced") == []
    assert paper_cells("minigrid", "return", 10000, "traced") == []
    assert paper_cells("bipedal", "return", 10000, "traced")[0][1]["mean"] == (89.95, 12.95)


def _ours(envs, cells):
    """A per-env table of one checkpoint as per_env_table makes it: {env | "mean": {algo: (mean, se, seeds)}}."""
    return {env: dict(cells[env]) for env in [*envs, "mean"]}


def test_paper_markdown_puts_ours_beside_the_main_table_with_differences():
    envs = list(load_suite("minigrid"))
    cells = {e: {"traced": (0.5, 0.1, 2), "accel": (0.25, math.nan, 1)} for e in envs}
    cells["mean"] = {"traced": (0.5, 0.05, 2), "accel": (0.25, math.nan, 1)}
    markdown, sources = paper_markdown(_ours(envs, cells), "minigrid", "solved", 10000, 2)
    lines = markdown.splitlines()
    assert lines[0] == ("| env | TRACED ours (2 seeds) | TRACED paper | ours − paper "
                        "| ACCEL ours (1 seed) | ACCEL paper | ours − paper |")
    # SixteenRooms: paper TRACED 0.53 ± 0.14, ACCEL 0.76 ± 0.12
    assert lines[2] == "| SixteenRooms | 0.50 ± 0.10 | 0.53 ± 0.14 | -0.03 | 0.25 | 0.76 ± 0.12 | -0.51 |"
    assert lines[-1] == ("| **mean** | **0.50 ± 0.05** | **0.66 ± 0.03** | **-0.16** "
                         "| **0.25** | **0.54 ± 0.03** | **-0.29** |")
    assert sources[0] == ("TRACED and ACCEL: the paper's Table tab:minigrid_performance, MiniGrid zero-shot "
                          "solved rates (16 workers, 10 seeds).")
    # the other tables' means, so a reader sees the paper's own spread between its tables
    assert "ACCEL in the paper's Table tab:minigrid_ablation, MiniGrid ablations (16 workers, 10 seeds): mean 0.49 ± 0.04." in sources
    assert any(s.startswith("TRACED in the paper's Table tab:ablation_study_num_workers") and "mean 0.72 ± 0.09" in s
               for s in sources)


def test_paper_markdown_at_5k_uses_the_32_worker_table_and_none_where_the_paper_has_nothing():
    envs = list(load_suite("minigrid"))
    cells = {e: {"accel": (0.0, 0.0, 3), "dr": (0.1, 0.0, 3)} for e in [*envs, "mean"]}
    markdown, sources = paper_markdown(_ours(envs, cells), "minigrid", "solved", 5000, 2)
    assert "DR" not in markdown.splitlines()[0]  # the paper has no DR at 5k
    assert "| **mean** | **0.00 ± 0.00** | **0.28 ± 0.10** | **-0.28** |" in markdown
    assert sources == ["ACCEL: the paper's Table tab:ablation_study_num_workers, MiniGrid with 32 workers "
                       "(32 workers, seeds not stated)."]
    assert paper_markdown(_ours(envs, cells), "minigrid", "solved", 7500, 2) == (None, [])
    cells["FourRooms"]["accel"] = (0.3333, 0.0, 3)  # paper 0.33: rounds to no difference, printed unsigned
    assert "| FourRooms | 0.33 ± 0.00 | 0.33 ± 0.08 | 0.00 |" in paper_markdown(_ours(envs, cells), "minigrid",
                                                                              "solved", 5000, 2)[0]


def test_paper_markdown_leaves_a_missing_se_blank():
    envs = list(load_suite("bipedal"))
    cells = {e: {"accel_cenie": (60.0, 5.0, 2)} for e in [*envs, "mean"]}
    markdown, _ = paper_markdown(_ours(envs, cells), "bipedal", "return", 10000, 1)
    assert markdown.splitlines()[-1] == "| **mean** | **60.0 ± 5.0** | **64.2** | **-4.2** |"
