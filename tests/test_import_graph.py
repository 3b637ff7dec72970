"""The package's import graph has no cycle (CONTRIBUTING: modules with one job each, and
an acyclic import graph): every ``traced_rl`` import, at module level or inside a function,
is an edge; ``from traced_rl.a import b`` points at the module ``a.b`` when it is one and
at the package ``a`` otherwise."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "traced_rl"


def _graph() -> dict[str, set[str]]:
    modules = {}
    for path in ROOT.rglob("*.py"):
        parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("traced_rl"):
                deps |= {f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                         for a in node.names}
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name in modules}
        graph[name] = deps - {name}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every back edge of a depth-first walk, as the cycle it closes."""
    found, on_path, done = [], [], set()

    def visit(node: str) -> None:
        on_path.append(node)
        for dep in sorted(graph[node]):
            if dep in on_path:
                found.append([*on_path[on_path.index(dep):], dep])
            elif dep not in done:
                visit(dep)
        on_path.pop()
        done.add(node)

    for node in sorted(graph):
        if node not in done:
            visit(node)
    return found


def test_cycle_finder_on_a_hand_made_graph():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e2"}, "e2": set()}
    assert _cycles(graph) == [["a", "b", "c", "a"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_package_import_graph_is_acyclic():
    graph = _graph()
    assert len(graph) > 50 and "traced_rl.scoring.atpl" in graph  # the walk found the package
    # the two circles that once were: eval.cli <-> report <-> tables (COLUMNS) and
    # scoring.atpl <-> worker; their edges stay one way
    assert graph["traced_rl.eval.columns"] == set() and "traced_rl.eval.cli" not in graph["traced_rl.eval.tables"]
    assert not {n for n in graph["traced_rl.scoring.worker"] if n.startswith("traced_rl.scoring")}
    assert "traced_rl.scoring.transition" in graph["traced_rl.scoring.atpl"]
    assert _cycles(graph) == []
