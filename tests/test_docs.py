"""The code the README shows runs as written, and the docs link to files that exist."""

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


def _relative_links(text: str) -> list[str]:
    """Targets of ``[text](target)`` links that are paths in this repository."""
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # code blocks hold no links
    targets = re.findall(r"\]\(([^)\s]+)\)", text)
    return [t.split("#")[0] for t in targets
            if not re.match(r"[a-z]+:", t) and not t.startswith("#") and t.split("#")[0]]


def test_relative_links_resolve():
    # the project's own pages only; links into results/ are left out, so that the suite
    # does not depend on what results/ holds
    root = README.parent
    pages = [README, root / "CONTRIBUTING.md", *sorted((root / "docs").glob("*.md"))]
    broken = []
    for page in pages:
        for target in _relative_links(page.read_text()):
            path = (page.parent / target).resolve()
            if (root / "results") in path.parents:
                continue
            if not path.exists():
                broken.append(f"{page.relative_to(root)} -> {target}")
    assert not broken, "links to missing files:\n" + "\n".join(broken)


def test_relative_links_finds_what_it_should():
    text = "see [a](docs/a.md#x), [b](https://x.org/y), [c](#anchor), `[d](e.md)`\n```\n[f](g.md)\n```"
    assert _relative_links(text) == ["docs/a.md", "e.md"]
