"""Loggers of the recipes: W&B offline by default, CSV fallback when W&B cannot start."""

from __future__ import annotations

import pytest

from traced_rl.train.logging import NullLogger, make_logger


def test_csv_logger_writes_one_file_per_metric(tmp_path):
    logger = make_logger("csv", tmp_path)
    logger.log_scalar("train/loss_critic", 0.5, step=3)
    logger.log_scalar("train/loss_critic", 0.25, step=4)
    rows = (tmp_path / "metrics" / "scalars" / "train" / "loss_critic.csv").read_text().split()
    assert rows == ["3,0.5", "4,0.25"]


def test_csv_logger_keeps_no_history_in_memory(tmp_path):
    """Issue 13: TorchRL's CSV experiment appended every scalar to a list (the main process
    grew ~0.4 MB per 100 cycles); ours only writes the files."""
    logger = make_logger("csv", tmp_path)
    for step in range(1000):
        for name in ("a/x", "a/y", "b"):
            logger.log_scalar(name, step * 0.5, step=step)
    logger.log_scalar("c", 1.0)  # step=None: numbered per name, as TorchRL's
    logger.log_scalar("c", 2.0)
    assert all(len(v) == 0 for v in logger.experiment.scalars.values())
    scalars = tmp_path / "metrics" / "scalars"
    rows = (scalars / "a" / "y.csv").read_text().split()
    assert len(rows) == 1000 and rows[0] == "0,0.0" and rows[-1] == "999,499.5"
    assert (scalars / "c.csv").read_text().split() == ["0,1.0", "1,2.0"]


def test_wandb_runs_offline_without_network(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_SILENT", "true")
    logger = make_logger("wandb", tmp_path / "run", config={"algo": "traced"})
    try:
        assert type(logger.wandb).__name__ == "WandbLogger"
        assert logger.experiment.settings.mode in ("offline", "dryrun")  # wandb's name for offline
        logger.log_scalar("eval/mean/solved_rate", 0.5, step=1)
        assert logger.experiment.config["algo"] == "traced"
    finally:
        logger.experiment.finish()
    assert list((tmp_path / "run" / "wandb").glob("offline-run-*"))
    # the CSV copy the report reads
    assert (tmp_path / "run" / "metrics" / "scalars" / "eval" / "mean" / "solved_rate.csv").read_text() == "1,0.5\n"


def test_wandb_failure_falls_back_to_csv_with_a_warning(tmp_path, monkeypatch):
    import torchrl.record.loggers as loggers

    class Broken:
        def __init__(self, *args, **kwargs):
            raise RuntimeError("no wandb today")

    monkeypatch.setattr(loggers, "WandbLogger", Broken)
    with pytest.warns(UserWarning, match="W&B could not start.*no wandb today"):
        logger = make_logger("wandb", tmp_path)
    assert isinstance(logger, loggers.CSVLogger)
    logger.log_scalar("train/kl_approx", 0.01, step=1)
    assert (tmp_path / "metrics" / "scalars" / "train" / "kl_approx.csv").exists()


def test_none_and_bad_backends(tmp_path):
    assert isinstance(make_logger("none", tmp_path), NullLogger)
    with pytest.raises(ValueError, match="logger.backend"):
        make_logger("tensorboard", tmp_path)
    with pytest.raises(ValueError, match="logger.mode"):
        make_logger("wandb", tmp_path, mode="cloud")
