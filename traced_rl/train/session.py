"""The recipes' outer loop: cycles until ``updates`` PPO updates, with logging, evaluation,
checkpoints and a clean stop on SIGINT / SIGTERM.

    run_session(run, config, run_dir, logger, evaluate=lambda: evaluate_suite(...))

Every cycle's metrics (``UEDLoop.cycle``, plus ``time/cycle_s`` and
``time/env_steps_per_s``) are logged at step = PPO updates so far. Whenever a cycle takes
an update: every ``eval.interval`` updates ``evaluate()`` runs and its results are logged
under ``eval/`` (``time/eval_s``), ``after_update(updates)`` runs (e.g. pictures of the
buffer), and every ``checkpoint.interval`` updates the run is checkpointed (and, with
``checkpoint.keep``, a snapshot archived in ``checkpoints/update_<N>.pt``); the run is
always checkpointed at the end, also after a signal (which finishes the current cycle).
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from pathlib import Path

from tqdm import tqdm

from traced_rl.train.checkpoint import save_checkpoint, save_snapshot
from traced_rl.train.common import UEDRun

__all__ = ["run_session"]


def run_session(run: UEDRun, cfg: dict, run_dir: str | Path, logger, *,
                evaluate: Callable[[], dict[str, float]] | None = None,
                after_update: Callable[[int], None] | None = None) -> Path:
    """Train ``run`` until ``cfg["updates"]`` PPO updates (or a signal); returns the checkpoint path.

    Args:
        cfg: the resolved recipe config (reads ``updates``, ``eval.interval``, ``checkpoint.interval``
            and ``checkpoint.keep``).
        run_dir: the checkpoint goes to ``run_dir / "checkpoint.pt"``, snapshots to ``run_dir / "checkpoints"``.
        logger: anything with ``log_scalar(name, value, step)``.
    """
    ckpt = Path(run_dir) / "checkpoint.pt"
    eval_every, ckpt_every = cfg["eval"]["interval"], cfg["checkpoint"]["interval"]
    keep = cfg["checkpoint"].get("keep", True)

    def checkpoint() -> None:
        save_checkpoint(ckpt, run, cfg)
        if keep:
            save_snapshot(run_dir, run)

    stop = {"now": False}  # SIGINT / SIGTERM: finish the cycle, checkpoint, return
    previous = {sig: signal.signal(sig, lambda *_: stop.update(now=True)) for sig in (signal.SIGINT, signal.SIGTERM)}
    progress = tqdm(total=cfg["updates"], initial=run.ppo.num_updates, unit="update", dynamic_ncols=True)
    start_steps, start = run.loop.counters.env_steps, time.perf_counter()
    try:
        while run.ppo.num_updates < cfg["updates"] and not stop["now"]:
            before = run.ppo.num_updates
            tic = time.perf_counter()
            metrics = run.loop.cycle()
            metrics["time/cycle_s"] = time.perf_counter() - tic
            elapsed = time.perf_counter() - start
            metrics["time/env_steps_per_s"] = (run.loop.counters.env_steps - start_steps) / max(elapsed, 1e-9)
            updates = run.ppo.num_updates
            stepped = updates > before
            if evaluate is not None and eval_every and stepped and updates % eval_every == 0:
                tic = time.perf_counter()
                metrics.update({f"eval/{k}": v for k, v in evaluate().items()})
                metrics["time/eval_s"] = time.perf_counter() - tic
            for name, value in metrics.items():
                logger.log_scalar(name, value, step=updates)
            if after_update is not None and stepped:
                after_update(updates)
            if ckpt_every and stepped and updates % ckpt_every == 0:
                checkpoint()
            progress.update(updates - before)
            progress.set_postfix(steps_per_s=f"{metrics['time/env_steps_per_s']:.0f}")
        checkpoint()
    finally:
        progress.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return ckpt
