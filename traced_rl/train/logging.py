"""Metric loggers for the recipes: TorchRL's W&B logger (offline by default), CSV, or none."""

from __future__ import annotations

import warnings
from pathlib import Path

__all__ = ["make_logger", "NullLogger"]


class NullLogger:
    """Drops everything (``logger.backend=none``, for tests)."""

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        return


def make_logger(backend: str, run_dir: str | Path, *, mode: str = "offline", project: str = "traced-rl",
                config: dict | None = None):
    """A TorchRL logger with ``log_scalar(name, value, step)``.

    ``wandb`` runs offline unless ``mode="online"`` (no network needed); if it cannot start,
    training goes on with the CSV logger and a warning.
    """
    run_dir = Path(run_dir)
    if backend == "none":
        return NullLogger()
    if backend not in ("wandb", "csv"):
        raise ValueError(f"logger.backend must be 'wandb', 'csv' or 'none', got {backend!r}")
    from torchrl.record.loggers import CSVLogger

    if backend == "wandb":
        if mode not in ("offline", "online"):
            raise ValueError(f"logger.mode must be 'offline' or 'online', got {mode!r}")
        try:
            from torchrl.record.loggers import WandbLogger

            return WandbLogger(exp_name=run_dir.name, save_dir=str(run_dir), project=project, offline=mode == "offline",
                               config=config or {})
        except Exception as err:  # noqa: BLE001 - any start-up failure falls back to CSV
            warnings.warn(f"W&B could not start ({err!r}); logging to CSV in {run_dir}", stacklevel=2)
    return CSVLogger(exp_name="metrics", log_dir=str(run_dir))
