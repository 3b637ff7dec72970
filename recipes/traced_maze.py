"""TRACED and its baselines on the maze, one loop for all (paper §3.3, Alg. 1).

    python recipes/traced_maze.py algo=traced updates=200 seed=0
    python recipes/traced_maze.py algo=accel preset=reference
    python recipes/traced_maze.py resume=runs/traced_seed0_20261213-120000

Writes under the run dir (``hydra.run.dir``, default ``runs/<algo>_seed<seed>_<time>``):
``metrics/`` (CSV) or ``wandb/`` (offline), ``checkpoint.pt``, ``hydra/`` (the config) and,
with ``logger.image_interval``, ``levels/top_<update>.png`` (the highest-priority levels).
"""

from __future__ import annotations

from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from traced_rl.eval import evaluate_suite
from traced_rl.train.logging import log_top_levels, make_logger
from traced_rl.train.maze import build_maze_run, load_checkpoint, load_run_state
from traced_rl.train.session import run_session


@hydra.main(config_path="config", config_name="traced_maze", version_base=None)
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.resume) if cfg.resume else Path(HydraConfig.get().runtime.output_dir)
    config = OmegaConf.to_container(cfg, resolve=True)
    run = build_maze_run(config)
    if cfg.resume:
        load_run_state(run, load_checkpoint(run_dir / "checkpoint.pt", config))
    logger = make_logger(cfg.logger.backend, run_dir, mode=cfg.logger.mode, project=cfg.logger.project,
                         config=config)

    def evaluate() -> dict[str, float]:
        return evaluate_suite(run.agent.actor_step, cfg.eval.suite, cfg.eval.episodes, seed=cfg.seed,
                              deterministic=cfg.eval.deterministic, env_transforms=lambda: [run.agent.primer()],
                              device=cfg.device)

    def pictures(updates: int) -> None:  # the 16 highest-priority buffer levels
        if cfg.logger.image_interval and run.buffer is not None and updates % cfg.logger.image_interval == 0:
            log_top_levels(run.buffer, run_dir / "levels" / f"top_{updates:06d}.png", logger, updates)

    try:
        run_session(run, config, run_dir, logger, evaluate=evaluate, after_update=pictures)  # until `updates`
    finally:
        run.close()


if __name__ == "__main__":
    main()
