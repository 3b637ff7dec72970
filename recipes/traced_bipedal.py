"""TRACED and its baselines on BipedalWalker, one loop for all (paper §3.3, Alg. 1).

    python recipes/traced_bipedal.py algo=traced updates=200 seed=0
    python recipes/traced_bipedal.py algo=accel env.workers=2      # Box2D in 2 worker processes
    python recipes/traced_bipedal.py resume=runs/bipedal_traced_seed0_20261213-120000

Writes under the run dir (``hydra.run.dir``, default ``runs/bipedal_<algo>_seed<seed>_<time>``):
``metrics/`` (CSV) or ``wandb/`` (offline), ``checkpoint.pt`` and ``hydra/`` (the config).
Every ``eval.interval`` updates: ``eval/<terrain>/solved_rate`` (raw return > 230) and
``eval/<terrain>/mean_return`` on the six held-out terrains, ``eval.episodes`` each, by
``eval.protocol``: ``slots`` (one env slot per episode, all at once) or ``official`` (``eval.workers``
slots play until ``eval.episodes`` episodes finished, as the official ``eval.py``).
"""

from __future__ import annotations

from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from traced_rl.eval import check_protocol, evaluate_suite
from traced_rl.train.bipedal import build_bipedal_run, eval_suite
from traced_rl.train.checkpoint import load_checkpoint, load_run_state
from traced_rl.train.logging import make_logger
from traced_rl.train.session import run_session


@hydra.main(config_path="config", config_name="traced_bipedal", version_base=None)
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.resume) if cfg.resume else Path(HydraConfig.get().runtime.output_dir)
    config = OmegaConf.to_container(cfg, resolve=True)
    suite = eval_suite(config)  # checks eval.terrains before any work
    try:
        check_protocol(cfg.eval.protocol, cfg.eval.workers)
    except ValueError as err:
        raise ValueError(f"eval.{err}") from None  # eval.protocol must be ... / eval.workers ...
    run = build_bipedal_run(config)
    if cfg.resume:
        load_run_state(run, load_checkpoint(run_dir / "checkpoint.pt", config))
    logger = make_logger(cfg.logger.backend, run_dir, mode=cfg.logger.mode, project=cfg.logger.project,
                         config=config)

    def evaluate() -> dict[str, float]:  # raw returns: the eval envs have no return scaling
        return evaluate_suite(run.agent.actor, suite, cfg.eval.episodes, seed=cfg.seed,
                              deterministic=cfg.eval.deterministic, device=cfg.device,
                              protocol=cfg.eval.protocol, workers=cfg.eval.workers)

    try:
        run_session(run, config, run_dir, logger, evaluate=evaluate)  # until `updates`, or SIGINT / SIGTERM
    finally:
        run.close()


if __name__ == "__main__":
    main()
