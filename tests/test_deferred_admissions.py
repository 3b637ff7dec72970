"""``level_buffer.defer_admissions`` (issue 41): what it changes is when levels enter the
buffer, nothing else; and a run with it resumes bit for bit."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import is_tensor_collection

from .recipes import run_recipe_here
from .test_loop import make_loop
from .test_recipe import TINY, params


def _logged_writes(loop) -> list[tuple]:
    """Record every write the loop makes into its buffer: (method, levels, scores)."""
    log: list[tuple] = []
    buf = loop.buffer
    for name in ("insert_batch", "replace_batch", "update_batch"):
        method = getattr(buf, name)

        def logged(*args, _method=method, _name=name, **kwargs):
            log.append((_name, copy.deepcopy(args), copy.deepcopy(kwargs)))
            return _method(*args, **kwargs)

        setattr(buf, name, logged)
    return log


def _same(a, b) -> bool:
    if torch.is_tensor(a):
        return torch.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, tuple | list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, type):
        return a is b
    if is_tensor_collection(a):  # scores (a TensorDict), levels (a tensorclass)
        return type(a) is type(b) and _same(a.to_dict(), b.to_dict())
    return a == b


def _loop(algo: str, defer: bool, capacity: int, preset: str = "paper"):
    loop = make_loop(algo, preset, capacity=capacity)
    loop.defer_admissions = defer
    return loop


def test_while_the_buffer_fills_the_same_levels_go_in_one_cycle_later():
    # 4 envs, capacity 64, min_fill 0.5: 8 new-level cycles before any replay decision
    # depends on the buffer, so both modes play the same levels and make the same writes
    # (one loop after the other: make_loop seeds torch's global generator, which both sample from)
    sync = _loop("traced", False, 64)
    log_s = _logged_writes(sync)
    for cycle in range(6):
        assert "teacher/inserted" in sync.cycle() and len(log_s) == cycle + 1
    deferred = _loop("traced", True, 64)
    log_d = _logged_writes(deferred)
    for cycle in range(6):
        metrics = deferred.cycle()
        assert len(log_d) == cycle and ("teacher/inserted" in metrics) == (cycle > 0)  # the previous cycle's
        assert len(deferred.buffer) == 4 * cycle
    assert deferred.pending_state() is not None
    deferred._admit_deferred()
    assert [w[0] for w in log_s] == [w[0] for w in log_d] == ["insert_batch"] * 6
    assert all(_same(a, b) for a, b in zip(log_s, log_d, strict=True))  # levels, scores, staleness
    assert _same(sync.buffer.state_dict(), deferred.buffer.state_dict())


@pytest.mark.parametrize("preset, children", [("paper", ("replace_batch", None)), ("reference", ("insert_batch", "edit"))])
def test_a_replay_cycle_admits_the_previous_children_before_its_own_score_updates(preset, children):
    per_cycle = {}
    for defer in (False, True):
        loop = _loop("traced", defer, 8, preset)  # min_fill reached after one new-level cycle
        log = _logged_writes(loop)
        writes = []
        for _ in range(10):
            n = len(log)
            loop.cycle()
            writes.append([(w[0], w[2].get("kind")) for w in log[n:]])
        per_cycle[defer] = writes
    sync, deferred = per_cycle[False], per_cycle[True]
    replay_s = [w for w in sync if ("update_batch", None) in w]
    assert replay_s and all(w[-1] == children for w in replay_s)  # children after the update
    replay_d = [i for i, w in enumerate(deferred) if ("update_batch", None) in w]
    assert replay_d
    for i in replay_d:
        assert deferred[i][-1] == ("update_batch", None)  # its own children wait for the next cycle
        if i + 1 < len(deferred):  # ... whose first write they are
            assert deferred[i + 1][0] == children


def test_off_by_default_and_nothing_is_pending():
    loop = make_loop("traced", capacity=8)
    assert loop.defer_admissions is False
    for _ in range(4):
        loop.cycle()
    assert loop.pending_state() is None


def test_a_deferred_run_resumes_bit_for_bit(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    args = (*TINY, "algo=traced", "level_buffer.defer_admissions=true")
    run_recipe_here("traced_maze", *args, "updates=6", f"hydra.run.dir={straight}")
    run_recipe_here("traced_maze", *args, "updates=3", f"hydra.run.dir={split}")
    pending = torch.load(split / "checkpoint.pt", weights_only=False)["state"]["pending_admission"]
    assert pending is not None and pending["kind"] in ("new", "edit")  # a checkpoint keeps them
    run_recipe_here("traced_maze", "updates=6", f"resume={split}")
    a, b = params(straight), params(split)
    assert all(torch.equal(a[k], b[k]) for k in a)
    sa = torch.load(straight / "checkpoint.pt", weights_only=False)["state"]
    sb = torch.load(split / "checkpoint.pt", weights_only=False)["state"]
    assert sa["loop"] == sb["loop"]
    assert _same(sa["pending_admission"], sb["pending_admission"])
    assert torch.equal(sa["buffer"]["sampler"]["difficulty"], sb["buffer"]["sampler"]["difficulty"])
