"""What schedulers and people do to a run: SIGTERM / SIGINT to the whole process group or to
the main process alone ends with a checkpoint at the last finished cycle and rc 0, from which
the run resumes bit for bit (resumed for the SIGTERM to the group; the others reach the same
stop); after ``kill -9`` of the main process no child is left.

The maze TRACED run has the transition-model worker process (``scores.atpl_background=process``);
BipedalWalker's env worker processes are covered by ``test_bipedal_recipe.py``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from .recipes import run_recipe, signal_and_expect_rc_0, start_recipe, wait_for_first_cycle
from .test_recipe import TINY

PROCESS = [*TINY, "algo=traced", "scores.atpl_background=process"]


def start(run: Path, err: Path, *overrides: str) -> subprocess.Popen:
    return start_recipe("traced_maze", *PROCESS, *overrides, f"hydra.run.dir={run}", stderr=err)


def children_of(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def still_running(pids: list[int], grace: float = 10.0) -> list[int]:
    """Those of ``pids`` still running after up to ``grace`` seconds."""
    deadline = time.monotonic() + grace
    while any(map(running, pids)) and time.monotonic() < deadline:
        time.sleep(0.2)
    return [p for p in pids if running(p)]


def agent(run: Path) -> dict[str, torch.Tensor]:
    return torch.load(run / "checkpoint.pt", weights_only=False)["state"]["agent"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig,group", [(signal.SIGTERM, True), (signal.SIGTERM, False), (signal.SIGINT, True)],
                         ids=["sigterm-group", "sigterm-main", "sigint-group"])
def test_a_signal_checkpoints_and_the_run_resumes_bit_for_bit(sig, group, tmp_path):
    run, err = tmp_path / "signalled", tmp_path / "stderr.txt"
    proc = start(run, err, "updates=100000")
    wait_for_first_cycle(proc, err)
    kids = children_of(proc.pid)
    time.sleep(1.0)
    signal_and_expect_rc_0(proc, err, sig, group=group)
    assert kids and not still_running(kids), "children outlived the run"
    checkpoint = torch.load(run / "checkpoint.pt", weights_only=False)
    saved = checkpoint["state"]
    done = saved["ppo"]["num_updates"]
    assert saved["loop"]["cycles"] >= 1 and done < 100000 and checkpoint["updates"] == done
    if sig != signal.SIGTERM or not group:
        return  # the same stop and checkpoint as SLURM's SIGTERM to the group, resumed below (~25 s saved each)
    target = done + 2
    run_recipe("traced_maze", *PROCESS, f"updates={target}", f"resume={run}", f"hydra.run.dir={run}")
    straight = tmp_path / "straight"
    run_recipe("traced_maze", *PROCESS, f"updates={target}", f"hydra.run.dir={straight}")
    a, b = agent(run), agent(straight)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_the_main_process_leaves_no_child(tmp_path):
    run, err = tmp_path / "killed", tmp_path / "stderr.txt"
    proc = start(run, err, "updates=100000")
    try:
        wait_for_first_cycle(proc, err)
        kids = children_of(proc.pid)
        assert kids, "the run should have a transition-model worker"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        assert not still_running(kids), "children outlived the main process"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
