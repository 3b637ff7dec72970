"""Zero-shot evaluation on held-out mazes."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from traced_rl.agents import MazeAgentConfig, make_maze_agent
from traced_rl.envs.maze import get_maze
from traced_rl.eval import evaluate_suite, first_episode_stats


def test_first_episode_stats_hand_built():
    done = torch.tensor([[0, 0, 1, 0, 1], [0, 0, 0, 0, 0], [1, 0, 0, 0, 0]], dtype=torch.bool)
    reward = torch.tensor([[0, 0, 0.7, 0, 0.9], [0, 0, 0, 0, 0], [0.2, 0, 0, 0, 0]])
    batch = TensorDict({("next", "done"): done.unsqueeze(-1), ("next", "reward"): reward.unsqueeze(-1)}, [3, 5])
    stats = first_episode_stats(batch)
    assert stats["return"].tolist() == pytest.approx([0.7, 0.0, 0.2])
    assert stats["length"].tolist() == [3.0, 5.0, 1.0]
    assert stats["ended"].tolist() == [True, False, True]


def test_evaluate_suite_keys_ranges_and_leaves_the_rng_alone():
    agent = make_maze_agent(MazeAgentConfig(hidden_size=16, heads=(8,)))
    suite = {"SimpleCrossing": get_maze("SimpleCrossing"), "FourRooms": get_maze("FourRooms")}
    state = torch.get_rng_state()
    out = evaluate_suite(agent.actor, suite, episodes=3, env_transforms=lambda: [agent.primer()])
    assert torch.equal(state, torch.get_rng_state())
    assert set(out) == {f"{m}/{k}" for m in [*suite, "mean"] for k in ("solved_rate", "mean_return", "mean_length")}
    for key, value in out.items():
        if key.endswith("solved_rate"):
            assert 0.0 <= value <= 1.0
    assert out["FourRooms/mean_length"] <= 100  # FourRooms' episode limit
    again = evaluate_suite(agent.actor, suite, episodes=3, env_transforms=lambda: [agent.primer()])
    assert again == out  # deterministic given the seed
    with pytest.raises(ValueError, match="episodes"):
        evaluate_suite(agent.actor, suite, episodes=0)


def test_evaluate_suite_on_bipedal_terrains_gymnasium_and_ours():
    from traced_rl.agents.bipedal import make_bipedal_agent
    from traced_rl.envs.bipedal import get_terrain

    torch.manual_seed(0)
    agent = make_bipedal_agent()
    suite = {"BipedalWalker-v3": get_terrain("BipedalWalker-v3"), "Stump": get_terrain("Stump")}
    state, threads = torch.get_rng_state(), torch.get_num_threads()
    out = evaluate_suite(agent.actor, suite, episodes=2, seed=1)
    assert torch.equal(state, torch.get_rng_state()) and torch.get_num_threads() == threads
    assert set(out) == {f"{m}/{k}" for m in [*suite, "mean"] for k in ("solved_rate", "mean_return", "mean_length")}
    # an untrained walker: nothing solved (return > 230), raw returns (a fall costs -100)
    assert out["BipedalWalker-v3/solved_rate"] == 0.0 and out["Stump/solved_rate"] == 0.0
    assert -200 < out["Stump/mean_return"] < 50 and out["Stump/mean_length"] <= 2000
    assert out["BipedalWalker-v3/mean_length"] <= 1600
    assert evaluate_suite(agent.actor, suite, episodes=2, seed=1) == out  # deterministic given the seed


def test_eval_package_import_graph_is_acyclic():
    """Every ``traced_rl.eval.*`` import inside the package, module-level or inside a function,
    drawn as a graph: no cycle (the results table's ``COLUMNS`` live in ``columns.py``)."""
    pkg = Path(__file__).resolve().parents[1] / "traced_rl" / "eval"
    modules = {p.stem: p for p in pkg.glob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("traced_rl.eval"):
                parts = node.module.split(".")[2:]
                deps |= {parts[0]} if parts else {a.name for a in node.names if a.name in modules}
            elif isinstance(node, ast.Import):
                deps |= {a.name.split(".")[2] for a in node.names if a.name.startswith("traced_rl.eval.")}
        graph[name] = deps & set(modules) - {name}
    assert "cli" not in graph["tables"] and graph["columns"] == set()
    done: set[str] = set()

    def visit(node: str, path: tuple[str, ...]) -> None:
        for dep in graph[node]:
            assert dep not in path, f"import cycle: {' -> '.join((*path, dep))}"
            if dep not in done:
                visit(dep, (*path, dep))
        done.add(node)

    for name in graph:
        visit(name, (name,))
