"""The resume checkpoint's files: the previous one is kept, and a truncated or corrupt one
is named with what is still there (issue 13)."""

from __future__ import annotations

import pytest
import torch

from traced_rl.train.checkpoint import load_checkpoint, previous_checkpoint, save_checkpoint
from traced_rl.train.maze import build_maze_run

from .test_recipe import tiny_config


@pytest.fixture
def saved_twice(tmp_path):
    cfg = tiny_config("algo=accel")
    run = build_maze_run(cfg)
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, run, cfg)
    run.loop.cycle()
    save_checkpoint(path, run, cfg)
    run.close()
    return cfg, path


def test_the_previous_checkpoint_is_kept(saved_twice):
    cfg, path = saved_twice
    prev = previous_checkpoint(path)
    assert prev.name == "checkpoint.prev.pt"
    first, second = load_checkpoint(prev, cfg), load_checkpoint(path, cfg)
    assert first["loop"]["cycles"] == 0 and second["loop"]["cycles"] == 1


def test_a_truncated_checkpoint_names_the_previous_one(saved_twice):
    cfg, path = saved_twice
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"truncated or corrupt .*checkpoint.prev.pt is there: resume from it"):
        load_checkpoint(path, cfg)
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="truncated or corrupt"):
        load_checkpoint(path, cfg)
    torch.save({"something": 1}, path)
    with pytest.raises(ValueError, match="not a run checkpoint"):
        load_checkpoint(path, cfg)
    path.unlink()
    with pytest.raises(FileNotFoundError, match="checkpoint.prev.pt is there"):
        load_checkpoint(path, cfg)
    path.write_bytes(previous_checkpoint(path).read_bytes())  # the offered way out works
    assert load_checkpoint(path, cfg)["loop"]["cycles"] == 0


def test_the_eval_reader_names_a_corrupt_snapshot(tmp_path):
    from traced_rl.eval.runs import load_run

    snaps = tmp_path / "run" / "checkpoints"
    snaps.mkdir(parents=True)
    (snaps / "update_000250.pt").write_bytes(b"\x50\x4b\x03\x04 cut short")
    with pytest.raises(ValueError, match=r"update_000250.pt is truncated or corrupt"):
        load_run(tmp_path / "run")
