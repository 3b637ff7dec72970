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

Until the level buffer holds ``min_fill · capacity`` levels no cycle replays (and PLR⊥ takes
no update): the progress bar shows ``warm-up: levels n/needed`` meanwhile, and a run whose
warm-up would take far too long (levels are scored only from episodes that end inside a
rollout) warns, naming the settings behind it (:class:`WarmupWatch`).
"""

from __future__ import annotations

import math
import signal
import time
import warnings
from collections.abc import Callable
from pathlib import Path

from tqdm import tqdm

from traced_rl.train.checkpoint import save_checkpoint, save_snapshot
from traced_rl.train.common import UEDRun

__all__ = ["run_session", "WarmupWatch"]


class WarmupWatch:
    """Watches the buffer warm-up: its progress text, and a warning when it stalls.

    After ``patience`` cycles in a row without a PPO update (and every ``patience`` cycles
    after that, up to ``max_warnings``) it warns (``RuntimeWarning``) if the buffer gains
    levels so slowly that warm-up needs more than ``horizon`` further cycles. Up front it
    warns when ``collector.rollout_length < env.max_steps`` (longer episodes are never scored).
    """

    def __init__(self, run: UEDRun, cfg: dict, *, patience: int = 50, horizon: int = 2000, max_warnings: int = 3):
        self.buffer = run.buffer
        self.patience, self.horizon, self.max_warnings = patience, horizon, max_warnings
        self.rollout_length = cfg["collector"]["rollout_length"]
        self.max_steps = cfg["env"]["max_steps"]
        self.needed = 0 if self.buffer is None else max(1, math.ceil(self.buffer.config.min_fill * self.buffer.capacity))
        self._stalled = 0
        self._size_at_stall = 0
        self._warnings = 0
        if self.warming_up and self.rollout_length < self.max_steps:
            warnings.warn(f"collector.rollout_length ({self.rollout_length}) < env.max_steps ({self.max_steps}): "
                          f"a level is scored only by an episode that ends within {self.rollout_length} steps, so "
                          f"the buffer warm-up ({self.needed} levels) may take very long", RuntimeWarning, stacklevel=3)

    @property
    def warming_up(self) -> bool:
        return self.buffer is not None and len(self.buffer) < self.needed

    def text(self) -> str | None:
        """``warm-up: levels n/needed`` while warming up, else ``None``."""
        return f"warm-up: levels {len(self.buffer)}/{self.needed}" if self.warming_up else None

    def after_cycle(self, stepped: bool) -> None:
        if stepped or not self.warming_up:
            self._stalled = 0
            return
        if self._stalled == 0:
            self._size_at_stall = len(self.buffer)
        self._stalled += 1
        if self._stalled % self.patience or self._warnings >= self.max_warnings:
            return
        gained = len(self.buffer) - self._size_at_stall
        rate = gained / self._stalled
        remaining = self.needed - len(self.buffer)
        if rate > 0 and remaining / rate <= self.horizon:
            return
        eta = "never at this rate" if rate == 0 else f"~{remaining / rate:.0f} more cycles"
        self._warnings += 1
        warnings.warn(
            f"no PPO update in {self._stalled} cycles: the level buffer holds {len(self.buffer)}/{self.needed} levels "
            f"(level_buffer.capacity x level_buffer.min_fill) and gained {rate:.2f} per cycle ({eta}). Levels are scored "
            f"only by episodes that end inside a rollout: collector.rollout_length={self.rollout_length} steps, "
            f"episodes up to env.max_steps={self.max_steps}. Raise collector.rollout_length or collector.num_envs, "
            f"or lower level_buffer.capacity / level_buffer.min_fill.", RuntimeWarning, stacklevel=2)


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
    warmup = WarmupWatch(run, cfg)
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
            warmup.after_cycle(stepped)
            progress.update(updates - before)
            status = warmup.text()
            progress.set_postfix_str(f"{status + ', ' if status else ''}steps_per_s={metrics['time/env_steps_per_s']:.0f}")
        checkpoint()
    finally:
        progress.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return ckpt
