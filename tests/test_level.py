"""MazeLevel: text format, validation, batching, storage, and the batched BFS metrics."""

from __future__ import annotations

from collections import deque

import pytest
import torch
from hypothesis import given, settings
from torchrl.data import LazyTensorStorage, ReplayBuffer

from traced_rl.envs.maze import MazeLevel, unsolvable_length

from .strategies import maze_levels

ROOM = """
; a comment line
#######
#A..#.#
#.#.#.#
#.#...#
#...#G#
#######
"""


def python_bfs(walls, start, goal) -> int:
    """Plain-Python reference BFS (moves on the 4-connected grid), -1 if unreachable."""
    h, w = walls.shape
    dist = {start: 0}
    queue = deque([start])
    while queue:
        x, y = queue.popleft()
        if (x, y) == goal:
            return dist[(x, y)]
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            nx, ny = x + dx, y + dy
            if 0 <= nx < w and 0 <= ny < h and not walls[ny, nx] and (nx, ny) not in dist:
                dist[(nx, ny)] = dist[(x, y)] + 1
                queue.append((nx, ny))
    return -1


def test_text_round_trip_and_fields():
    level = MazeLevel.from_text(ROOM)
    assert level.grid_shape == (6, 7)
    assert level.agent_pos.tolist() == [1, 1] and level.goal_pos.tolist() == [5, 4]
    assert int(level.agent_dir) == 0
    assert level.walls.dtype == torch.bool and bool(level.walls[1, 4]) and not bool(level.walls[1, 2])
    again = MazeLevel.from_text(level.to_text())
    assert (again.to_tensordict() == level.to_tensordict()).all()


def test_metrics_on_hand_made_level():
    level = MazeLevel.from_text(ROOM)
    assert int(level.num_blocks()) == 5
    # (1,1) -> (3,1) -> (3,3) -> (5,3) -> (5,4): 2 + 2 + 2 + 1 moves
    assert int(level.shortest_path_length()) == 7
    assert bool(level.is_solvable())
    blocked = level.clone()
    blocked.walls[3, 5] = True  # (5, 3): the goal's only open neighbour
    assert not bool(blocked.is_solvable())
    assert int(blocked.shortest_path_length()) == unsolvable_length(6, 7) == 4 * 5 + 1
    assert int(blocked.shortest_path_length(unsolvable=-1)) == -1


def test_unsolvable_sentinel_matches_reference_on_15x15():
    assert unsolvable_length(15, 15) == 170


@settings(max_examples=60, deadline=None)
@given(maze_levels(widths=(4, 70)))  # wider than 62 exercises the unpacked BFS
def test_batched_bfs_equals_python_bfs(levels):
    lengths = levels.shortest_path_length(unsolvable=-1)
    dist_maps = levels.distance_map()
    for i in range(levels.shape[0]):
        walls = levels.walls[i].numpy()
        start = tuple(levels.agent_pos[i].tolist())
        goal = tuple(levels.goal_pos[i].tolist())
        expected = python_bfs(walls, start, goal)
        assert int(lengths[i]) == expected
        assert int(dist_maps[i, goal[1], goal[0]]) == expected
        assert bool(levels.is_solvable()[i]) == (expected >= 0)
    assert torch.equal(levels.num_blocks(), levels.walls[:, 1:-1, 1:-1].sum((1, 2)))
    m = levels.metrics()
    assert torch.equal(m["num_blocks"], levels.num_blocks())
    assert torch.equal(m["shortest_path_length"], levels.shortest_path_length())
    assert torch.equal(m["solvable"], levels.is_solvable())


def test_batching_stack_index_and_nested_batch():
    a, b = MazeLevel.from_text(ROOM), MazeLevel.from_text(ROOM.replace("A..", ".A."))
    batch = torch.stack([a, b, a])
    assert batch.shape == (3,) and batch.walls.shape == (3, 6, 7)
    assert batch[1].agent_pos.tolist() == [2, 1]
    nested = torch.stack([batch, batch])
    assert nested.shape == (2, 3)
    assert nested.shortest_path_length().shape == (2, 3)
    assert nested.shortest_path_length()[1, 1] == batch[1].shortest_path_length()


def test_save_load_and_replay_buffer_storage(tmp_path):
    batch = torch.stack([MazeLevel.from_text(ROOM)] * 4)
    torch.save(batch, tmp_path / "levels.pt")
    loaded = torch.load(tmp_path / "levels.pt", weights_only=False)
    assert isinstance(loaded, MazeLevel)
    assert (loaded.to_tensordict() == batch.to_tensordict()).all()

    rb = ReplayBuffer(storage=LazyTensorStorage(10))
    rb.extend(batch)
    assert len(rb) == 4
    got = rb[torch.tensor([0, 3])]
    assert isinstance(got, MazeLevel) and got.walls.shape == (2, 6, 7)
    got.validate()


@pytest.mark.parametrize(
    "text,match",
    [
        ("#####\n#A.G\n#####", "rows must all have width"),
        ("#####\n#A.X#\n#####", "unknown character 'X'"),
        ("#####\n#..G#\n#####", "exactly one 'A'"),
        ("#####\n#AG.#\n#.G.#\n#####", "exactly one 'G'"),
        ("#####\n#A.g#\n#####", "candidate-goal cells"),
        ("; only comments\n", "no grid rows"),
        ("#####\n.A.G#\n#####", "border must be all walls"),
    ],
)
def test_from_text_errors(text, match):
    with pytest.raises(ValueError, match=match):
        MazeLevel.from_text(text)


def test_validate_names_field_and_batch_index():
    batch = torch.stack([MazeLevel.from_text(ROOM)] * 3)
    batch.goal_pos[2] = torch.tensor([4, 1])  # a wall cell
    with pytest.raises(ValueError, match=r"goal_pos \(inside a wall\) at batch indices \[\[2\]\]"):
        batch.validate()
    with pytest.raises(ValueError, match="expected 15x15"):
        MazeLevel.from_text(ROOM).validate(expected_shape=(15, 15))
    with pytest.raises(ValueError, match="to_text takes one level"):
        batch.to_text()


def test_large_batch_torch_bfs_path_agrees_with_the_small_batch_path():
    from .strategies import random_walled_levels

    levels = random_walled_levels(300, 15, 15, 0.35, torch.Generator().manual_seed(4))  # > 256: torch path
    big = levels.shortest_path_length(unsolvable=-1)
    small = torch.cat([levels[i:i + 50].shortest_path_length(unsolvable=-1) for i in range(0, 300, 50)])
    assert torch.equal(big, small)
    assert (big == -1).any() and (big > 10).any()  # both solvable and unsolvable levels occur
