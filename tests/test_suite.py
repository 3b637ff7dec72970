"""Held-out maze suites (spec §5): layouts, generators, determinism and env wiring."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

from traced_rl.envs.maze import MazeEnv, MazeLevel, parse_layout
from traced_rl.envs.maze.suite import (
    SUITES,
    HeldOutMaze,
    corridor,
    four_rooms,
    get_maze,
    load_suite,
    perfect_maze,
    simple_crossing,
)

DATA = Path(__file__).resolve().parents[1] / "traced_rl" / "envs" / "maze" / "data"

MINIGRID_ORDER = [
    "SixteenRooms", "SixteenRooms2", "SimpleCrossing", "FourRooms", "SmallCorridor", "LargeCorridor",
    "Labyrinth", "Labyrinth2", "Maze", "Maze2", "Maze3", "PerfectMazeMedium",
]

# spec §5.1 table: name -> (file, size, start, goal, max_steps, BFS moves)
FIXED = {
    "SixteenRooms": ("SixteenRooms.txt", 15, (2, 2), (12, 12), 450, 20),
    "SixteenRooms2": ("SixteenRoomsFewerDoors.txt", 15, (2, 2), (12, 12), 450, 22),
    "Labyrinth": ("Labyrinth.txt", 15, (1, 13), (7, 7), 450, 96),
    "Labyrinth2": ("Labyrinth2.txt", 15, (1, 1), (7, 7), 450, 96),
    "Maze": ("Maze.txt", 15, (7, 1), (7, 13), 450, 40),
    "Maze2": ("Maze2.txt", 15, (1, 7), (13, 5), 450, 56),
    "Maze3": ("Maze3.txt", 15, (4, 1), (13, 7), 450, 39),
}
# name -> (file, size, start, number of candidate goals, max_steps, BFS min, BFS max)
CORRIDOR = {
    "SmallCorridor": ("SmallCorridor.txt", 15, (1, 7), 10, 450, 13, 21),
    "LargeCorridor": ("LargeCorridor.txt", 21, (1, 10), 16, 882, 19, 33),
}
# name -> (size, max_steps, occlusion, env id)
PROCEDURAL = {
    "SimpleCrossing": (9, 324, True, "MiniGrid-SimpleCrossingS9N1-v0"),
    "FourRooms": (19, 100, True, "MiniGrid-FourRooms-v0"),
    "PerfectMazeMedium": (21, 882, False, "MultiGrid-PerfectMazeMedium-v0"),
    "PerfectMazeLarge": (51, 5202, False, "MultiGrid-PerfectMazeLarge-v0"),
    "PerfectMazeXL": (101, 20402, False, "MultiGrid-PerfectMazeXL-v0"),
}
ALL = list(load_suite("minigrid").values()) + list(load_suite("perfect_maze").values())


def _n(entry: HeldOutMaze) -> int:
    """Episodes to draw per test: few for the big perfect mazes."""
    return {"PerfectMazeXL": 2, "PerfectMazeLarge": 8}.get(entry.name, 64)


def _header(file: str) -> dict:
    """Facts stated in a data file's ``;`` comment lines."""
    text = " ".join(line for line in (DATA / file).read_text().splitlines() if line.startswith(";"))
    out = {
        "size": tuple(int(v) for v in re.search(r"size (\d+)x(\d+)", text).groups()),
        "env_id": re.search(r"env id ([\w-]+)", text).group(1),
        "start": tuple(int(v) for v in re.search(r"agent start \(x=(\d+),y=(\d+)\)", text).groups()),
        "max_steps": int(re.search(r"max_steps = 2\*size\*size = (\d+)", text).group(1)),
    }
    if goal := re.search(r"goal fixed at \(x=(\d+),y=(\d+)\)", text):
        out["goal"] = tuple(int(v) for v in goal.groups())
        out["bfs"] = int(re.search(r"ignores turning cost\) = (\d+)", text).group(1))
    else:
        out["candidates"] = int(re.search(r"'g' marks the (\d+) candidate", text).group(1))
        out["bfs_range"] = tuple(int(v) for v in re.search(r"min (\d+) / max (\d+)", text).groups())
    return out


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ---------------------------------------------------------------------------- suites
def test_suite_names_and_order():
    assert SUITES == ("minigrid", "perfect_maze")
    assert list(load_suite("minigrid")) == MINIGRID_ORDER
    assert list(load_suite("perfect_maze")) == ["PerfectMazeLarge", "PerfectMazeXL"]
    for entry in ALL:
        assert get_maze(entry.name) is entry


def test_unknown_suite_raises():
    with pytest.raises(ValueError, match="minigrid.*perfect_maze"):
        load_suite("procgen")
    with pytest.raises(ValueError, match="unknown held-out maze"):
        get_maze("Nope")


def test_load_suite_returns_fresh_dict():
    suite = load_suite("minigrid")
    suite.clear()
    assert len(load_suite("minigrid")) == 12


# ---------------------------------------------------------------------------- fixed bitmaps
@pytest.mark.parametrize("name", list(FIXED))
def test_fixed_layouts(name):
    file, size, start, goal, max_steps, bfs = FIXED[name]
    head = _header(file)
    entry = get_maze(name)
    assert (entry.size, entry.max_steps, entry.occlusion, entry.env_id) == (size, max_steps, False, head["env_id"])
    assert head["size"] == (size, size) and head["max_steps"] == max_steps == 2 * size**2
    assert head["start"] == start and head["goal"] == goal and head["bfs"] == bfs
    assert not entry.procedural
    levels = entry.levels(3).validate(expected_shape=(size, size))
    assert levels.batch_size == torch.Size([3])
    assert levels.agent_pos.tolist() == [list(start)] * 3
    assert levels.goal_pos.tolist() == [list(goal)] * 3
    assert levels.agent_dir.tolist() == [0, 0, 0]
    assert levels.shortest_path_length().tolist() == [bfs] * 3
    # the walls are the file's, and every copy is the same
    walls, _, _, _ = parse_layout((DATA / file).read_text())
    assert torch.equal(levels.walls, walls.expand(3, size, size))
    assert torch.equal(entry.levels(3, seed=5).walls, levels.walls)


def test_fixed_levels_are_independent_copies():
    entry = get_maze("Maze")
    levels = entry.levels(2)
    levels.walls[:, 1:-1, 1:-1] = True
    levels.goal_pos[:] = 0
    fresh = entry.levels(2)
    assert fresh.shortest_path_length().tolist() == [40, 40]
    assert fresh.goal_pos.tolist() == [[7, 13], [7, 13]]


# ---------------------------------------------------------------------------- corridors
@pytest.mark.parametrize("name", list(CORRIDOR))
def test_corridors(name):
    file, size, start, num_cand, max_steps, bfs_min, bfs_max = CORRIDOR[name]
    head = _header(file)
    assert head["size"] == (size, size) and head["start"] == start
    assert head["max_steps"] == max_steps and head["candidates"] == num_cand
    assert head["bfs_range"] == (bfs_min, bfs_max)
    entry = get_maze(name)
    assert (entry.size, entry.max_steps, entry.occlusion, entry.env_id) == (size, max_steps, False, head["env_id"])
    assert entry.procedural

    walls, agents, goals, cands = parse_layout((DATA / file).read_text())
    assert agents == [start] and goals == [] and len(cands) == num_cand
    # the reference's independent column/row draw is uniform over the candidates iff
    # they form a full column x row grid
    cols, rows = {x for x, _ in cands}, {y for _, y in cands}
    assert set(cands) == {(x, y) for x in cols for y in rows}

    levels = entry.levels(400).validate(expected_shape=(size, size))
    assert torch.equal(levels.walls, walls.expand(400, size, size))
    assert (levels.agent_pos == torch.tensor(start)).all() and (levels.agent_dir == 0).all()
    drawn = {tuple(g) for g in levels.goal_pos.tolist()}
    assert drawn == set(cands)  # 400 draws over <= 16 cells: all seen (fails with prob < 1e-9)
    assert levels.is_solvable().all()

    # BFS over all candidates spans exactly the range the file states
    one = levels[:1].expand(num_cand).clone()
    one.goal_pos = torch.tensor(cands)
    lengths = one.shortest_path_length()
    assert (int(lengths.min()), int(lengths.max())) == (bfs_min, bfs_max)


def test_corridor_unknown_name():
    with pytest.raises(ValueError, match="unknown corridor"):
        corridor("MediumCorridor", 2, _gen())


# ---------------------------------------------------------------------------- procedural
@pytest.mark.parametrize("name", list(PROCEDURAL))
def test_procedural_entries(name):
    size, max_steps, occlusion, env_id = PROCEDURAL[name]
    entry = get_maze(name)
    assert (entry.size, entry.max_steps, entry.occlusion, entry.env_id) == (size, max_steps, occlusion, env_id)
    assert entry.procedural


@pytest.mark.parametrize("entry", ALL, ids=lambda e: e.name)
def test_levels_valid_solvable_deterministic(entry):
    n = _n(entry)
    levels = entry.levels(n, seed=3)
    assert isinstance(levels, MazeLevel) and levels.batch_size == torch.Size([n])
    levels.validate(expected_shape=(entry.size, entry.size))
    assert levels.is_solvable().all()
    again = entry.levels(n, seed=3)
    assert (levels == again).all()
    if entry.procedural:
        assert not (levels == entry.levels(n, seed=4)).all()
        assert not (levels == entry.levels(n)).all()  # default seed 0


def test_simple_crossing_one_river_one_gap():
    n = 600
    levels = simple_crossing(n, _gen(1)).validate(expected_shape=(9, 9))
    assert (levels.agent_pos == torch.tensor([1, 1])).all() and (levels.goal_pos == torch.tensor([7, 7])).all()
    assert (levels.agent_dir == 0).all()
    inner = levels.walls[:, 1:-1, 1:-1]  # [n, 7, 7], index = coordinate - 1
    assert (inner.sum((-1, -2)) == 6).all()  # a 7-cell river minus one gap
    lines = set()
    for walls in inner:
        cols = walls.any(0).nonzero().squeeze(-1) + 1  # x of wall cells
        rows = walls.any(1).nonzero().squeeze(-1) + 1  # y of wall cells
        if cols.numel() == 1:  # vertical river x = c, 6 distinct rows
            assert int(cols) in (2, 4, 6) and rows.numel() == 6
            lines.add(("x", int(cols)))
        else:
            assert rows.numel() == 1 and int(rows) in (2, 4, 6) and cols.numel() == 6
            lines.add(("y", int(rows)))
    assert lines == {(a, v) for a in "xy" for v in (2, 4, 6)}  # all 6 rivers occur
    # the gap is uniform over the 7 cells of the river: every position occurs
    vertical = inner.any(1).sum(-1) == 1
    gap_y = (~inner[vertical].any(-1)).float().argmax(-1)
    assert set(gap_y.tolist()) == set(range(7))
    assert levels.shortest_path_length().eq(12).all()


def test_four_rooms_doorways():
    n = 300
    levels = four_rooms(n, _gen(2)).validate(expected_shape=(19, 19))
    walls = levels.walls
    assert walls[:, 9, 9].all()  # the crossing stays wall
    upper, lower = ~walls[:, 1:9, 9], ~walls[:, 10:18, 9]
    left, right = ~walls[:, 9, 1:9], ~walls[:, 9, 10:18]
    for door in (upper, lower, left, right):
        assert (door.sum(-1) == 1).all()  # exactly one doorway per wall segment
        assert set(door.float().argmax(-1).tolist()) == set(range(8))  # uniform along it
    assert (levels.num_blocks() == 2 * 17 - 1 - 4).all()  # no walls besides the two lines
    assert set(levels.agent_dir.tolist()) == {0, 1, 2, 3}
    assert not (levels.agent_pos == levels.goal_pos).all(-1).any()
    assert levels.is_solvable().all()
    # the agent may start on any free cell: all 256 room cells occur, and doorways too
    many = four_rooms(4000, _gen(3))
    starts = {tuple(p) for p in many.agent_pos.tolist()}
    assert len({p for p in starts if 9 not in p}) == 256
    assert any(9 in p for p in starts)


@pytest.mark.parametrize("size,n", [(5, 16), (21, 32), (51, 4), (101, 1)])
def test_perfect_mazes_are_perfect(size, n):
    levels = perfect_maze(size, n, _gen(size)).validate(expected_shape=(size, size))
    c = ((size - 1) // 2) ** 2
    interior = levels.walls[:, 1:-1, 1:-1]
    open_cells = (~interior).sum((-1, -2))
    assert (open_cells == 2 * c - 1).all()  # c cells + (c - 1) tree edges
    assert not levels.walls[:, 1::2, 1::2].any()  # every cell open
    assert levels.walls[:, 2:-1:2, 2:-1:2].all()  # lattice posts stay wall
    dist = levels.distance_map()
    assert torch.equal(dist >= 0, ~levels.walls)  # all open cells connected => spanning tree
    corners = {(1, 1), (size - 2, 1), (1, size - 2), (size - 2, size - 2)}
    for a, g in zip(levels.agent_pos.tolist(), levels.goal_pos.tolist(), strict=True):
        assert tuple(a) in corners and tuple(g) in corners and a != g
    assert (levels.agent_dir == 0).all()


def test_perfect_maze_corner_pairs_uniform():
    levels = perfect_maze(7, 1200, _gen(7))
    pairs = {}
    for a, g in zip(levels.agent_pos.tolist(), levels.goal_pos.tolist(), strict=True):
        pairs[(tuple(a), tuple(g))] = pairs.get((tuple(a), tuple(g)), 0) + 1
    assert len(pairs) == 12  # all ordered pairs of distinct corners
    assert min(pairs.values()) > 50  # expected 100 each
    # 3x3 cells have 192 spanning trees: many distinct mazes occur
    assert len({bytes(w.flatten().tolist()) for w in levels.walls}) > 10


def test_perfect_maze_rejects_even_size():
    with pytest.raises(ValueError, match="odd"):
        perfect_maze(20, 1, _gen())


def test_negative_n_rejected():
    with pytest.raises(ValueError, match="n must be"):
        get_maze("Maze").levels(-1)
    with pytest.raises(ValueError, match="n must be"):
        four_rooms(-1, _gen())


# ---------------------------------------------------------------------------- envs
@pytest.mark.parametrize("entry", ALL, ids=lambda e: e.name)
def test_make_env_reset(entry):
    env = entry.make_env(2, seed=0)
    assert isinstance(env, MazeEnv)
    assert (env.height, env.width, env.max_steps, env.occlusion) == (entry.size, entry.size, entry.max_steps,
                                                                     entry.occlusion)
    assert env.view_size == 5 and not env.randomize_start_dir
    levels = entry.levels(2, seed=1)
    td = env.reset(levels=levels)
    assert td["image"].shape == (2, 5, 5, 3)
    assert (env.levels == levels).all()
    assert torch.equal(td["direction"], levels.agent_dir)
    td = env.rand_step(td)
    assert td["next", "image"].shape == (2, 5, 5, 3)


def test_make_env_kwargs_override():
    env = get_maze("FourRooms").make_env(3, view_size=7, max_steps=10)
    assert (env.view_size, env.max_steps, env.occlusion, env.num_envs) == (7, 10, True, 3)


def test_occlusion_hides_cells_in_four_rooms():
    entry = get_maze("FourRooms")
    env = entry.make_env(64)
    td = env.reset(levels=entry.levels(64))
    assert (td["image"][..., 0] == 0).any()  # some cell unseen behind a wall
    env = get_maze("Maze").make_env(4)
    assert not (env.reset(levels=get_maze("Maze").levels(4))["image"][..., 0] == 0).any()
