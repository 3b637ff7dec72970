"""Generators and the ACCEL editor: distributions, seeding and (property-tested) validity."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from traced_rl.envs.maze import (
    ClutterGenerator,
    EmptyRoomGenerator,
    MazeEditor,
    MazeLevel,
    make_generator,
)

from .strategies import maze_levels


def _same(a: MazeLevel, b: MazeLevel) -> bool:
    return bool((a.to_tensordict() == b.to_tensordict()).all())


def test_empty_room_generator_is_uniform_and_valid():
    levels = EmptyRoomGenerator(15, seed=0).sample(20000)
    levels.validate(expected_shape=(15, 15))
    assert (levels.num_blocks() == 0).all()
    # goal and agent uniform over the 169 interior cells, directions uniform over 4
    goal = levels.goal_pos[:, 1] * 15 + levels.goal_pos[:, 0]
    counts = torch.bincount(goal, minlength=225).float()
    interior = counts.view(15, 15)[1:-1, 1:-1]
    assert counts.sum() == interior.sum()
    assert interior.min() > 20000 / 169 * 0.6 and interior.max() < 20000 / 169 * 1.4
    dirs = torch.bincount(levels.agent_dir, minlength=4).float() / 20000
    assert torch.allclose(dirs, torch.full((4,), 0.25), atol=0.02)
    assert (levels.agent_pos != levels.goal_pos).any(-1).all()


def test_clutter_generator_wall_count_uniform_below_max():
    gen = ClutterGenerator(15, max_walls=60, seed=1)
    levels = gen.sample(6000)
    levels.validate()
    blocks = levels.num_blocks()
    assert blocks.min() == 0 and blocks.max() == 59
    hist = torch.bincount(blocks, minlength=60).float()
    assert hist.min() > 6000 / 60 * 0.5
    assert abs(blocks.float().mean().item() - 29.5) < 1.0


def _cell(x: int, y: int) -> int:
    """The official adversary's action for interior cell (x, y) of a 15x15 maze."""
    return (y - 1) * 13 + (x - 1)


def test_adversary_draw_builds_the_official_adversarys_level_from_its_actions():
    gen = ClutterGenerator(15, max_walls=60, draw="adversary", seed=0)
    rest = [_cell(13, 13)] * 61
    # 1. the first action 20 sets the budget int(20 / 169 * 60) = 7: walls on actions 0..6, where
    # (3, 1) comes twice (one wall) and (5, 5) is later taken by the goal (cleared), so 5 walls;
    # the goal on action 7, the agent on action 8; actions 9.. are not used
    walls = [20, _cell(3, 1), _cell(3, 1), _cell(5, 5), _cell(9, 2), _cell(2, 9), _cell(11, 11)]
    first = walls + [_cell(5, 5), _cell(7, 8)] + rest[:52]
    # 2. a first action below 3 (int(2 / 169 * 60) = 0): no wall, the goal on that very cell
    second = [2, _cell(6, 6)] + rest[:59]
    # 3. the agent drawn onto the goal goes to a random free cell instead
    third = [_cell(4, 1), _cell(8, 8), _cell(8, 8)] + rest[:58]  # action 3: budget 1, the wall (4, 1)
    levels = gen.from_actions(torch.tensor([first, second, third]), torch.tensor([0, 1, 2]))
    levels.validate(expected_shape=(15, 15))
    assert levels.num_blocks().tolist() == [5, 0, 1]  # the third's only wall is its first action, (4, 1)
    assert {(x, y) for y, x in (levels.walls[0, 1:-1, 1:-1].nonzero() + 1).tolist()} == {
        (8, 2), (3, 1), (9, 2), (2, 9), (11, 11)}  # action 20 is interior cell (8, 2)
    assert levels.goal_pos.tolist() == [[5, 5], [3, 1], [8, 8]]
    assert levels.agent_pos[:2].tolist() == [[7, 8], [6, 6]]
    assert levels.agent_pos[2].tolist() != [8, 8] and levels.agent_dir.tolist() == [0, 1, 2]
    # budget 1 with the first action (4, 1) = 3: int(3 / 169 * 60) = 1, that cell a wall
    assert _cell(4, 1) == 3 and bool(levels.walls[2, 1, 4])
    with pytest.raises(ValueError, match=r"actions must be \[n, 61\]"):
        gen.from_actions(torch.zeros(1, 60, dtype=torch.long), torch.zeros(1, dtype=torch.long))
    with pytest.raises(ValueError, match=r"interior cells in \[0, 169\)"):
        gen.from_actions(torch.full((1, 61), 169), torch.zeros(1, dtype=torch.long))


def test_adversary_draw_wall_count_matches_its_closed_form():
    # E[walls] = mean over the first action a of C (1 - (1 - 1/C)^k(a)) (1 - 1/C)^2, k(a) = int(a / C * 60):
    # a cell is a wall if one of the k placements hit it and neither goal nor agent was drawn there
    c = 169
    expected = sum(c * (1 - (1 - 1 / c) ** (a * 60 // c)) * (1 - 1 / c) ** 2 for a in range(c)) / c
    levels = ClutterGenerator(15, max_walls=60, draw="adversary", seed=3).sample(20000)
    levels.validate()
    blocks = levels.num_blocks().float()
    assert abs(expected - 25.94) < 0.01  # against 29.5 for the distinct draw
    assert abs(blocks.mean().item() - expected) < 0.4  # s.e. ~0.12
    assert (blocks == 0).float().mean().item() > 3 / 169 * 0.7  # the budget-0 first actions 0, 1, 2
    assert blocks.max() <= 59
    with pytest.raises(ValueError, match="draw must be one of"):
        ClutterGenerator(15, draw="uniform")


def test_reject_unsolvable_gives_only_solvable_levels():
    gen = ClutterGenerator(9, max_walls=40, reject_unsolvable=True, seed=2)
    assert gen.sample(300).is_solvable().all()
    plain = ClutterGenerator(9, max_walls=40, seed=2).sample(300)
    assert not plain.is_solvable().all()  # so the rejection above did something


def test_generators_are_seeded():
    for cls in (EmptyRoomGenerator, ClutterGenerator, partial(ClutterGenerator, draw="adversary")):
        assert _same(cls(15, seed=3).sample(50), cls(15, seed=3).sample(50))
        assert not _same(cls(15, seed=3).sample(50), cls(15, seed=4).sample(50))
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    assert _same(EmptyRoomGenerator(generator=g1).sample(5), EmptyRoomGenerator(generator=g2).sample(5))


def test_make_generator_by_name():
    assert isinstance(make_generator("empty", 11, seed=0), EmptyRoomGenerator)
    assert make_generator("clutter", 11, max_walls=10, seed=0).max_walls == 10
    with pytest.raises(ValueError, match="unknown level generator 'maze'"):
        make_generator("maze")


@pytest.mark.parametrize("kwargs", [dict(max_walls=0), dict(max_walls=169), dict(size=2)])
def test_bad_generator_arguments(kwargs):
    with pytest.raises(ValueError):
        ClutterGenerator(**kwargs)


def test_editor_changes_at_most_num_edits_cells():
    parents = ClutterGenerator(15, seed=5).sample(2000)
    children = MazeEditor(num_edits=5, seed=6).mutate(parents)
    children.validate()
    changed_walls = (children.walls != parents.walls).flatten(1).sum(1)
    # an edit location changes at most one wall cell; re-placing a missing goal/agent on a
    # wall cell (only when no free cell is left) never happens on these sparse levels
    assert changed_walls.max() <= 5
    assert (changed_walls > 0).float().mean() > 0.5
    assert (children.agent_dir == parents.agent_dir).all()
    # edits add walls on average (2 of 3 ops on an empty cell keep or add nothing)
    moved_goal = (children.goal_pos != parents.goal_pos).any(-1).float().mean()
    assert 0.5 < moved_goal < 0.95


def test_editor_ops_are_uniform():
    # on an empty room, the expected number of new walls = (distinct cells) * 1/3
    parents = EmptyRoomGenerator(15, seed=0).sample(20000)
    children = MazeEditor(num_edits=1, seed=1).mutate(parents)
    new_walls = children.num_blocks().float().mean().item()
    assert abs(new_walls - 1 / 3) < 0.02
    moved = (children.goal_pos != parents.goal_pos).any(-1).float().mean().item()
    # goal moves: op "goal" (1/3) on a cell other than the goal, or any op on the goal cell
    assert abs(moved - (1 / 3 * 168 / 169 + 2 / 3 * 1 / 169)) < 0.02


def test_editor_is_seeded_and_does_not_modify_parents():
    parents = ClutterGenerator(15, seed=8).sample(100)
    copy = parents.clone()
    a = MazeEditor(seed=1).mutate(parents)
    b = MazeEditor(seed=1).mutate(parents)
    assert _same(a, b) and _same(parents, copy)


def test_editor_reject_unsolvable():
    parents = ClutterGenerator(9, max_walls=40, reject_unsolvable=True, seed=3).sample(400)
    children = MazeEditor(num_edits=5, reject_unsolvable=True, seed=4).mutate(parents)
    assert children.is_solvable().all()


def test_editor_rejects_invalid_parents():
    bad = MazeLevel.empty(9, batch_size=[2])
    bad.agent_pos[1] = bad.goal_pos[1]
    with pytest.raises(ValueError, match=r"on the goal\) at batch indices \[\[1\]\]"):
        MazeEditor(seed=0).mutate(bad)


@settings(max_examples=150, deadline=None)
# levels from empty to fully walled, on small grids where edits often collide
@given(maze_levels(heights=(4, 9), widths=(4, 9), max_batch=8, densities=[0.0, 0.3, 0.8, 1.0]), st.integers(1, 12), st.integers(0, 2**31 - 1))
def test_editor_never_produces_an_invalid_level(parents, num_edits, seed):
    children = MazeEditor(num_edits=num_edits, seed=seed).mutate(parents)
    children.validate(expected_shape=parents.grid_shape)  # border, in-grid, not in wall, agent != goal
    assert children.shape == parents.shape
    # edits only touch interior cells
    assert torch.equal(children.walls[:, 0], parents.walls[:, 0])
    assert torch.equal(children.walls[:, :, -1], parents.walls[:, :, -1])
    # at most num_edits edited cells plus one cleared cell each for a re-placed goal and agent
    changed = (children.walls != parents.walls).flatten(1).sum(1)
    assert (changed <= num_edits + 2).all()


@settings(max_examples=60, deadline=None)
@given(st.integers(4, 20), st.integers(1, 200), st.integers(0, 2**31 - 1))
def test_generators_always_valid(size, max_walls, seed):
    max_walls = min(max_walls, (size - 2) ** 2 - 1)
    ClutterGenerator(size, max_walls=max_walls, seed=seed).sample(16).validate(expected_shape=(size, size))
    EmptyRoomGenerator(size, seed=seed).sample(16).validate(expected_shape=(size, size))
