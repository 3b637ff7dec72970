"""The code the README shows runs as written."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_snippets_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python example"
    for block in blocks:
        namespace: dict = {}
        exec(compile(block, str(README), "exec"), namespace)
    assert namespace["rollout"].shape == (16, 256)
    assert namespace["children"].shape == (16,)


def test_readme_first_lines_are_the_setup_commands():
    lines = README.read_text().splitlines()
    head = "\n".join(lines[:8])
    assert 'pip install -e ".[dev]"' in head
    assert "pytest -q" in head
    assert "python recipes/traced_maze.py updates=20" in head


def test_scores_doc_snippet_runs_in_a_plain_torchrl_pipeline(capsys):
    doc = Path(__file__).resolve().parents[1] / "docs" / "scores.md"
    blocks = re.findall(r"```python\n(.*?)```", doc.read_text(), flags=re.S)
    assert len(blocks) == 1
    namespace: dict = {}
    exec(compile(blocks[0], str(doc), "exec"), namespace)
    scores = namespace["scores"]
    assert set(scores.keys()) >= {"level_id", "score", "num_episodes", "value_score", "atpl"}
    assert (scores["num_episodes"] > 0).all() and (scores["atpl"] > 0).all()
    assert len(capsys.readouterr().out.strip().splitlines()) == 2  # one line per batch
