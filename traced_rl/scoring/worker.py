"""Run a scoring engine (the transition model's trainer) in a child process.

A worker *thread* already overlaps ATPL with the student's rollouts and PPO updates,
but both threads then compete for Python's GIL (measured: the student's PPO update 18%
slower, its rollout 13% slower). A child process has its own interpreter, so on a
2-core machine the student keeps one core to itself. Jobs run in submission order in
the child, so results are identical to running inline.

The worker knows nothing about ATPL: it runs any picklable :class:`Engine` (in this
package, ``transition.TransitionTrainer``, the same object that runs inline or in a thread).
The engine is pickled into the child, whose unpickling imports the engine's module; this
module imports nothing from ``traced_rl``, so the import graph stays acyclic.

Protocol (``torch.multiprocessing`` queues; tensors travel through shared memory):

* parent -> child: ``("job", id, job)``, ``("barrier", id)``, ``("get_state", id)``,
  ``("set_state", id, state)``, ``("stop",)``;
* child -> parent: ``(id, "ok" | "error", value)``; a job's reply is sent as soon as the
  engine publishes its scores (for a per-batch step, before the step); a training error
  is reported by the next request.
"""

from __future__ import annotations

import ctypes
import itertools
import os
import queue
import sys
import threading
from concurrent.futures import Future
from multiprocessing import resource_sharer
from typing import Any, Protocol

import torch
import torch.multiprocessing as mp

from traced_rl.children import child_process_setup

__all__ = ["Engine", "ProcessWorker"]


class Engine(Protocol):
    """What the child process runs (picklable; its class importable by the child)."""

    def run(self, job: Any, scores_ready: Future) -> None:
        """Do one job; put its result (or the error that prevented it) on ``scores_ready``
        as soon as it exists; may go on working (training) afterwards and raise then."""

    def training_state(self) -> dict[str, Any]:
        """A picklable copy of the engine's state."""

    def load_training_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`training_state` returned."""


def _trim() -> None:
    """Give freed heap back to the OS (glibc): every job's batch has other tensor sizes, and
    without this the worker's RSS grew by fragments (~8 MB per 10 s in batch mode)."""
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


try:
    _LIBC = ctypes.CDLL("libc.so.6") if sys.platform.startswith("linux") else None
except OSError:
    _LIBC = None


def _serve(engine: Engine, num_threads: int, jobs, results, parent_pid: int) -> None:
    """Child process main loop."""
    # a scheduler's SIGTERM or a terminal's Ctrl-C reaches the whole process group: the
    # parent decides (the recipes finish the cycle and checkpoint, which needs this process
    # alive) and stops us with "stop"; if the parent dies, so do we
    child_process_setup(parent_pid)
    torch.set_num_threads(num_threads)
    training_error: BaseException | None = None
    while True:
        msg = jobs.get()
        kind = msg[0]
        if kind == "stop":
            break
        job_id = msg[1]
        if kind == "job":
            ready: Future = Future()
            ready.add_done_callback(lambda f, i=job_id: results.put(
                (i, "error", f.exception()) if f.exception() is not None else (i, "ok", f.result())))
            try:
                engine.run(msg[2], ready)
            except BaseException as err:  # noqa: BLE001 - a failed step is reported, not fatal
                training_error = err
            del msg  # the job's shared-memory tensors go now, not at the next message
            _trim()
            continue
        if training_error is not None:
            results.put((job_id, "error", training_error))
            training_error = None
            continue
        try:
            if kind == "barrier":
                results.put((job_id, "ok", None))
            elif kind == "get_state":
                results.put((job_id, "ok", engine.training_state()))
            elif kind == "set_state":
                engine.load_training_state(msg[2])
                results.put((job_id, "ok", None))
            else:
                results.put((job_id, "error", ValueError(f"unknown request {kind!r}")))
        except BaseException as err:  # noqa: BLE001
            results.put((job_id, "error", err))


#: how often the results thread checks that the child is still alive (seconds)
_POLL_S = 0.5


class ProcessWorker:
    """A child process running an :class:`Engine`'s jobs in submission order.

    Args:
        engine: pickled into the child (a copy: the caller's object is not updated; its
            tensors are moved to shared memory by the pickling, so pass one the caller no
            longer uses, e.g. a ``copy.deepcopy``).
    """

    def __init__(self, engine: Engine):
        ctx = mp.get_context("spawn")  # fork is unsafe once torch has started threads
        self._jobs, self._results = ctx.Queue(), ctx.Queue()
        self._proc = ctx.Process(target=_serve, daemon=True, name="atpl-worker",
                                 args=(engine, torch.get_num_threads(), self._jobs, self._results, os.getpid()))
        self._proc.start()
        self._futures: dict[int, Future] = {}
        self._lock = threading.Lock()
        self._ids = itertools.count()
        self._listener = threading.Thread(target=self._listen, daemon=True, name="atpl-results")
        self._listener.start()

    def _listen(self) -> None:
        while True:
            try:
                msg = self._results.get(timeout=_POLL_S)
            except queue.Empty:
                if not self._proc.is_alive():
                    self._fail_pending()
                    return
                continue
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

    def _fail_pending(self) -> None:
        """The child died (killed, out of memory, an error outside a job): every waiting
        future gets the error now, so the run stops with it instead of waiting forever."""
        err = RuntimeError(f"the transition-model worker process died (exit code {self._proc.exitcode}); "
                           "its pending jobs are lost (a run stopped here resumes from its last checkpoint)")
        with self._lock:
            pending, self._futures = self._futures, {}
        for future in pending.values():
            if not future.done():
                future.set_exception(err)

    def _send(self, kind: str, *payload) -> Future:
        if not self._proc.is_alive():
            raise RuntimeError(f"the transition-model worker process has stopped (exit code {self._proc.exitcode})")
        future: Future = Future()
        with self._lock:
            job_id = next(self._ids)
            self._futures[job_id] = future
        self._jobs.put((kind, job_id, *payload))
        return future

    def submit(self, job: Any) -> Future:
        """Queue a job; the future resolves to what the engine publishes (the scores)."""
        return self._send("job", job)

    def barrier(self) -> None:
        """Block until all queued work has finished; re-raise a training error."""
        self._send("barrier").result()

    def get_state(self) -> dict[str, Any]:
        """The engine's state (after all queued work)."""
        return self._send("get_state").result()

    def set_state(self, state: dict[str, Any]) -> None:
        self._send("set_state", state).result()

    def close(self) -> None:
        """Stop the child, then every thread this worker started in this process (idempotent).

        Nothing may be left running into interpreter shutdown: multiprocessing's fd-sharing
        thread (started when tensors went to the child) blocked in ``accept()`` there made
        the process abort now and then ("terminate called without an active exception")."""
        if self._proc.is_alive():
            self._jobs.put(("stop",))
            self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=5)
        if self._listener.is_alive():
            self._results.put(None)
            self._listener.join(timeout=5)
        for q in (self._jobs, self._results):
            q.close()
            q.join_thread()
        resource_sharer.stop(timeout=5)
