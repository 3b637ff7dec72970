"""Run a transition model's scoring and training in a child process.

A worker *thread* already overlaps ATPL with the student's rollouts and PPO updates,
but both threads then compete for Python's GIL (measured: the student's PPO update 18%
slower, its rollout 13% slower). A child process has its own interpreter, so on a
2-core machine the student keeps one core to itself. Jobs run in submission order in
the child, so results are identical to running inline.

Protocol (``torch.multiprocessing`` queues; tensors travel through shared memory):

* parent -> child: ``("job", id, inputs, transitions, num_segments, train)``,
  ``("barrier", id)``, ``("get_state", id)``, ``("set_state", id, state)``,
  ``("stop",)``;
* child -> parent: ``(id, "ok" | "error", value)``; a job's reply is sent as soon as its
  scores exist, before its training step; a training error is reported by the next
  request.
"""

from __future__ import annotations

import itertools
import signal
import threading
from concurrent.futures import Future
from typing import Any

import torch
import torch.multiprocessing as mp

__all__ = ["ProcessWorker"]


def _serve(model: torch.nn.Module, config: dict[str, Any], num_threads: int, jobs, results) -> None:
    """Child process main loop."""
    from traced_rl.scoring.atpl import TransitionPredictionLoss

    # a terminal's Ctrl-C reaches the whole process group: the parent decides (the recipes
    # finish the cycle and checkpoint, which needs this process alive); it stops us with "stop"
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(num_threads)
    module = TransitionPredictionLoss(model, **config, background=False)
    training_error: BaseException | None = None
    while True:
        msg = jobs.get()
        kind = msg[0]
        if kind == "stop":
            break
        job_id = msg[1]
        if kind == "job":
            _, _, inputs, tr, num_segments, train = msg
            ready: Future = Future()
            ready.add_done_callback(lambda f, i=job_id: results.put(
                (i, "error", f.exception()) if f.exception() is not None else (i, "ok", f.result())))
            try:
                module._run(inputs, tr, num_segments, train, ready)
            except BaseException as err:  # noqa: BLE001 - a failed step is reported, not fatal
                training_error = err
            continue
        if training_error is not None:
            results.put((job_id, "error", training_error))
            training_error = None
            continue
        try:
            if kind == "barrier":
                results.put((job_id, "ok", None))
            elif kind == "get_state":
                results.put((job_id, "ok", module.training_state()))
            elif kind == "set_state":
                module.load_training_state(msg[2])
                results.put((job_id, "ok", None))
            else:
                results.put((job_id, "error", ValueError(f"unknown request {kind!r}")))
        except BaseException as err:  # noqa: BLE001
            results.put((job_id, "error", err))


class ProcessWorker:
    """A child process holding an inline copy of a :class:`TransitionPredictionLoss`.

    Args:
        model: the transition model (pickled into the child; its class must be importable).
        config: the ``TransitionPredictionLoss`` keyword arguments (without ``background``).
    """

    def __init__(self, model: torch.nn.Module, config: dict[str, Any]):
        ctx = mp.get_context("spawn")  # fork is unsafe once torch has started threads
        self._jobs, self._results = ctx.Queue(), ctx.Queue()
        self._proc = ctx.Process(target=_serve, daemon=True, name="atpl-worker",
                                 args=(model, config, torch.get_num_threads(), self._jobs, self._results))
        self._proc.start()
        self._futures: dict[int, Future] = {}
        self._lock = threading.Lock()
        self._ids = itertools.count()
        self._listener = threading.Thread(target=self._listen, daemon=True, name="atpl-results")
        self._listener.start()

    def _listen(self) -> None:
        while True:
            try:
                msg = self._results.get()
            except (EOFError, OSError, ValueError):  # the queue closed at interpreter exit
                return
            if msg is None:
                return
            job_id, status, value = msg
            with self._lock:
                future = self._futures.pop(job_id)
            if status == "ok":
                future.set_result(value)
            else:
                future.set_exception(value)

    def _send(self, kind: str, *payload) -> Future:
        if not self._proc.is_alive():
            raise RuntimeError("the transition-model worker process has stopped")
        future: Future = Future()
        with self._lock:
            job_id = next(self._ids)
            self._futures[job_id] = future
        self._jobs.put((kind, job_id, *payload))
        return future

    def submit(self, inputs, transitions, num_segments: int, train: bool) -> Future:
        """Queue a job; the future resolves to the per-segment scores."""
        return self._send("job", inputs, transitions, num_segments, train)

    def barrier(self) -> None:
        """Block until all queued work has finished; re-raise a training error."""
        self._send("barrier").result()

    def get_state(self) -> dict[str, Any]:
        """The child's model and optimizer state (after all queued work)."""
        return self._send("get_state").result()

    def set_state(self, state: dict[str, Any]) -> None:
        self._send("set_state", state).result()

    def close(self) -> None:
        if self._proc.is_alive():
            self._jobs.put(("stop",))
            self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.kill()
        self._results.put(None)
