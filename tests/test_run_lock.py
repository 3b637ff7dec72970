"""One training process per run dir: ``run.lock``, the refused second start, no stale lock."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from traced_rl.train import run_lock
from traced_rl.train.launch import Launch
from traced_rl.train.run_lock import LOCK_NAME, RunDirInUse, hold_run_dir, run_dir_holder

from .recipes import recipe_config, recipe_exit_here, run_recipe_here
from .test_launch import TINY

pytestmark = pytest.mark.skipif(run_lock.fcntl is None, reason="no fcntl: run dirs are not locked here")

# the lock module alone (stdlib only), so the holder starts in well under a second
HOLDER = f"""
import importlib.util, sys
spec = importlib.util.spec_from_file_location("run_lock", {str(Path(run_lock.__file__))!r})
mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)
with mod.hold_run_dir(sys.argv[1]):
    print("held", flush=True)
    sys.stdin.read()
"""


@pytest.fixture
def holder():
    """``holder(run_dir)``: a process that holds ``run_dir`` until the test ends (or kills it)."""
    procs: list[subprocess.Popen] = []

    def start(run_dir: Path) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(run_dir)], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        procs.append(proc)
        assert proc.stdout.readline().strip() == "held"
        return proc

    yield start
    for proc in procs:
        proc.kill()
        proc.wait()


def test_a_held_run_dir_names_its_holder_and_refuses_a_second_hold(tmp_path):
    assert run_dir_holder(tmp_path) is None
    with hold_run_dir(tmp_path):
        info = run_dir_holder(tmp_path)
        assert info["pid"] == os.getpid() and info["command"] == " ".join(sys.argv)
        with pytest.raises(RunDirInUse, match=rf"in use: pid {os.getpid()} on .* kill -TERM {os.getpid()}") as err:
            with hold_run_dir(tmp_path):
                pass
        assert err.value.holder["pid"] == os.getpid()
        assert run_dir_holder(tmp_path)["pid"] == os.getpid()  # the refused hold changed nothing
    assert not (tmp_path / LOCK_NAME).exists() and run_dir_holder(tmp_path) is None
    with pytest.raises(KeyError), hold_run_dir(tmp_path):  # released on an error too
        raise KeyError("x")
    assert not (tmp_path / LOCK_NAME).exists()
    with hold_run_dir(tmp_path):  # and free again
        pass


def test_another_process_holds_it_until_it_dies_and_leaves_no_stale_lock(tmp_path, holder):
    proc = holder(tmp_path)
    assert run_dir_holder(tmp_path)["pid"] == proc.pid
    with pytest.raises(RunDirInUse, match=f"pid {proc.pid}"), hold_run_dir(tmp_path):
        pass
    os.kill(proc.pid, signal.SIGKILL)  # no chance to clean up: the file stays, the lock goes
    proc.wait()
    assert (tmp_path / LOCK_NAME).exists() and run_dir_holder(tmp_path) is None
    with hold_run_dir(tmp_path):
        assert run_dir_holder(tmp_path)["pid"] == os.getpid()


def test_a_second_start_of_a_held_run_exits_75_and_changes_nothing(tmp_path, holder):
    run = tmp_path / "run"
    run.mkdir()
    torch.save({"config": recipe_config("traced_maze", *TINY, "updates=5"), "state": {"marker": 7},
                "domain": "maze", "updates": 3}, run / "checkpoint.pt")
    (run / "hydra").mkdir()
    (run / "hydra" / "config.yaml").write_text("algo: traced\n")
    proc = holder(run)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}  # run.lock: the holder's
    for start in ([f"resume={run}"], ["resume=auto", f"hydra.run.dir={run}"]):
        code, err = recipe_exit_here("traced_maze", *start)
        assert code == 75 and f"run dir {run} is in use: pid {proc.pid}" in err, err
        assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before  # no hydra/resume_<time>/
    # past the early check (the holder came after it): the start's Hydra files go, exit 75
    files = run / "hydra" / "resume_x"
    files.mkdir()
    launch = Launch({}, run, state={"marker": 7}, updates_done=3, start_files=files)
    with pytest.raises(SystemExit) as exit_, launch.hold():
        raise AssertionError("the body must not run")
    assert exit_.value.code == 75 and not files.exists()
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before


def test_a_new_run_in_a_dir_being_started_is_refused_before_hydra_writes(tmp_path, holder):
    run = tmp_path / "run"  # a first start that has made its dir and not yet a checkpoint
    (run / "hydra").mkdir(parents=True)
    (run / "hydra" / "config.yaml").write_text("algo: traced\n")
    holder(run)
    code, err = recipe_exit_here("traced_maze", *TINY, "algo=accel", f"hydra.run.dir={run}")
    assert code == 75 and "is in use" in err
    assert (run / "hydra" / "config.yaml").read_text() == "algo: traced\n"


def test_a_run_leaves_no_lock_and_a_failed_start_still_removes_its_dir(tmp_path):
    run = tmp_path / "run"
    run_recipe_here("traced_maze", *TINY, "updates=1", f"hydra.run.dir={run}")
    assert (run / "checkpoint.pt").is_file() and not (run / LOCK_NAME).exists()
    fresh = tmp_path / "fresh"
    (fresh / "hydra").mkdir(parents=True)
    with pytest.raises(RuntimeError), Launch({}, fresh).hold(), Launch({}, fresh).guard():
        raise RuntimeError("build failed")  # the lock file is not a reason to keep the dir
    assert not fresh.exists()


def test_a_file_system_without_locks_trains_with_a_warning(tmp_path, monkeypatch, caplog):
    import errno

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(run_lock.fcntl, "flock", no_locks)
    with caplog.at_level("WARNING", logger="traced_rl"), hold_run_dir(tmp_path):
        assert run_dir_holder(tmp_path) is None and not (tmp_path / LOCK_NAME).exists()
    assert "no file locks on this file system (" in caplog.text and "No locks available" in caplog.text
