"""The transition-model worker process: a child that dies fails the waiting jobs instead of
leaving the run waiting forever (issue 14's TRACED timing runs found the hang)."""

from __future__ import annotations

import os
import time

import pytest

from traced_rl.scoring.worker import ProcessWorker


class DyingEngine:
    """Publishes a result for job "ok" and dies (exit code 3) on any other job."""

    def run(self, job, scores_ready) -> None:
        if job == "ok":
            scores_ready.set_result("scores")
            return
        os._exit(3)

    def training_state(self) -> dict:
        return {}

    def load_training_state(self, state: dict) -> None:
        pass


def test_a_dead_worker_fails_its_pending_jobs_and_refuses_new_ones():
    worker = ProcessWorker(DyingEngine())
    try:
        assert worker.submit("ok").result(timeout=60) == "scores"
        start = time.monotonic()
        with pytest.raises(RuntimeError, match=r"worker process died \(exit code 3\)"):
            worker.submit("die").result(timeout=60)
        assert time.monotonic() - start < 30  # noticed within the poll interval, not at a timeout
        with pytest.raises(RuntimeError, match=r"has stopped \(exit code 3\)"):
            worker.submit("ok")
    finally:
        worker.close()
