"""Every public mutator of the level buffer checks its whole input first: on a bad input it
raises a ``ValueError`` / ``IndexError`` naming the problem and the buffer's full state is
exactly what it was (issue 13: a wrong-size level used to grow ``len`` and leave a junk slot)."""

from __future__ import annotations

import pytest
import torch

from traced_rl.curriculum import LevelBuffer
from traced_rl.envs.bipedal import BipedalLevel, EasyGenerator
from traced_rl.envs.maze import EmptyRoomGenerator, MazeLevel


def same(a, b) -> bool:
    """Deep equality of nested state dicts (tensors exactly, NaN == NaN)."""
    if isinstance(a, type) or a is None:
        return a is b
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(map(same, a, b))
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.shape == b.shape and a.dtype == b.dtype and bool(
            (a == b).all() or (a.is_floating_point() and torch.equal(a.isnan(), b.isnan())
                               and bool((a[~a.isnan()] == b[~b.isnan()]).all())))
    if hasattr(a, "state_dict"):
        return same(a.state_dict(), b.state_dict())
    if hasattr(a, "to_dict"):
        return same(a.to_dict(), b.to_dict())
    return a == b


def maze_buffer(preset: str = "reference") -> LevelBuffer:
    buf = LevelBuffer(capacity=8, preset=preset, seed=0)
    buf.insert_batch(EmptyRoomGenerator(15, seed=0).sample(3), torch.tensor([1.0, 2.0, 3.0]),
                     {"max_return": torch.tensor([0.1, 0.2, 0.3])}, observed=buf.observe(3))
    return buf


def rooms(n: int, size: int = 15, seed: int = 1) -> MazeLevel:
    return EmptyRoomGenerator(size, seed=seed).sample(n)


def nan_walker() -> BipedalLevel:
    level = EasyGenerator(seed=0).sample(1)
    level.params[0, 0] = float("nan")
    return level


BAD_INSERTS = {
    "a 9x9 level into a 15x15 buffer": (lambda: (rooms(1, 9), torch.ones(1)), "shape \\(9, 9\\) per level"),
    "a tensor instead of levels": (lambda: (torch.zeros(1, 15, 15), torch.ones(1)), "tensorclass or tensordict"),
    "another level type": (lambda: (EasyGenerator(seed=0).sample(1), torch.ones(1)), "holds MazeLevel levels"),
    "a 2-D batch": (lambda: (rooms(4).reshape(2, 2), torch.ones(4)), "1-D batch"),
    "too few scores": (lambda: (rooms(2), torch.ones(1)), "1 scores for 2 levels"),
    "a NaN score": (lambda: (rooms(2), torch.tensor([1.0, float("nan")])), "scores must be finite"),
    "an infinite extra": (lambda: (rooms(1), torch.ones(1), {"max_return": torch.tensor([float("inf")])}),
                          "extra 'max_return' must be finite"),
    "a short extra": (lambda: (rooms(2), torch.ones(2), {"max_return": torch.ones(1)}), "1 values for 2"),
    "an agent on a wall": (lambda: (_agent_on_wall(), torch.ones(1)), "agent"),
}


def _agent_on_wall() -> MazeLevel:
    level = rooms(1)
    level.agent_pos[0] = torch.tensor([0, 0])  # the border
    return level


@pytest.mark.parametrize("case", list(BAD_INSERTS))
def test_a_bad_insert_changes_nothing(case):
    buf = maze_buffer()
    before = buf.state_dict()
    make, message = BAD_INSERTS[case]
    args = make()
    with pytest.raises(ValueError, match=message):
        buf.insert_batch(*args)
    assert same(buf.state_dict(), before) and len(buf) == 3
    # the buffer still works, and the bad level was never drawn
    idx, levels = buf.sample_replay_levels(8)
    assert bool((idx < 3).all()) and levels.walls.shape == (8, 15, 15)


def test_bad_observation_stamps_change_nothing():
    buf = maze_buffer()
    before = buf.state_dict()
    for stamps, message in ((torch.tensor([1.5]), "must be integers"), (torch.tensor([99]), "come from observe"),
                            (torch.tensor([1, 2]), "2 observation stamps for 1 levels")):
        with pytest.raises(ValueError, match=message):
            buf.insert_batch(rooms(1), torch.ones(1), observed=stamps)
        assert same(buf.state_dict(), before)


def test_a_nan_bipedal_level_changes_nothing():
    buf = LevelBuffer(capacity=4, preset="reference", seed=0)
    buf.insert_batch(EasyGenerator(seed=1).sample(2), torch.ones(2))
    before = buf.state_dict()
    with pytest.raises(ValueError, match="params"):
        buf.insert_batch(nan_walker(), torch.ones(1))
    assert same(buf.state_dict(), before)


@pytest.mark.parametrize("indices,scores,error,message", [
    (torch.tensor([0, 5]), torch.ones(2), IndexError, "empty"),        # slot 5 holds nothing
    (torch.tensor([0, 9]), torch.ones(2), IndexError, "in \\[0, 8\\)"),  # outside the buffer
    (torch.tensor([0.0, 1.0]), torch.ones(2), ValueError, "must be integers"),
    (torch.tensor([0, 1]), torch.tensor([1.0, float("inf")]), ValueError, "finite"),
    (torch.tensor([0, 1]), torch.ones(3), ValueError, "3 scores for 2 levels"),
])
def test_a_bad_update_changes_nothing(indices, scores, error, message):
    buf = maze_buffer()
    before = buf.state_dict()
    with pytest.raises(error, match=message):
        buf.update_batch(indices, scores)
    assert same(buf.state_dict(), before)


@pytest.mark.parametrize("indices,levels,message", [
    (torch.tensor([0, 0]), lambda: rooms(2), "distinct"),
    (torch.tensor([0]), lambda: rooms(2), "1 parent slots for 2 children"),
    (torch.tensor([0]), lambda: rooms(1, 9), "shape \\(9, 9\\) per level"),
    (torch.tensor([6]), lambda: rooms(1), "empty"),
])
def test_a_bad_replace_changes_nothing(indices, levels, message):
    buf = maze_buffer("paper")
    before = buf.state_dict()
    with pytest.raises((ValueError, IndexError), match=message):
        buf.replace_batch(indices, levels(), torch.ones(levels().shape[0]))
    assert same(buf.state_dict(), before)


def test_bad_draw_counts_and_states_change_nothing():
    buf = maze_buffer()
    before = buf.state_dict()
    for n in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="n must be an int"):
            buf.sample_replay_levels(n)
        with pytest.raises(ValueError, match="n must be an int"):
            buf.observe(n if n != 0 else -1)
    assert same(buf.state_dict(), before)
    with pytest.raises(ValueError, match="missing"):
        buf.load_state_dict({"config": before["config"]})
    broken = {**before, "storage": {"junk": 1}}
    with pytest.raises(ValueError, match="unchanged"):
        buf.load_state_dict(broken)
    assert same(buf.state_dict(), before)
    other = LevelBuffer(capacity=8, preset="reference", temperature=0.5, seed=0)
    with pytest.raises(ValueError, match="mismatched keys: \\['temperature'\\]"):
        buf.load_state_dict(other.state_dict())
    assert same(buf.state_dict(), before)


def test_the_first_insert_fixes_the_level_type_only_when_it_succeeds():
    buf = LevelBuffer(capacity=4, seed=0)
    with pytest.raises(ValueError, match="scores"):
        buf.insert_batch(EasyGenerator(seed=0).sample(1), torch.tensor([float("nan")]))
    buf.insert_batch(rooms(1), torch.ones(1))  # a failed first insert did not decide the type
    assert len(buf) == 1 and isinstance(buf.levels(torch.tensor([0])), MazeLevel)
