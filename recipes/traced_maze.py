"""TRACED and its baselines on the maze, one loop for all (paper §3.3, Alg. 1).

    python recipes/traced_maze.py algo=traced updates=200 seed=0
    python recipes/traced_maze.py algo=accel preset=reference
    python recipes/traced_maze.py resume=runs/traced_seed0_20261213-120000

Writes under the run dir (``hydra.run.dir``, default ``runs/<algo>_seed<seed>_<time>``):
``metrics/`` (CSV) or ``wandb/`` (offline), ``checkpoint.pt``, ``hydra/`` (the config) and,
with ``logger.image_interval``, ``levels/top_<update>.png`` (the highest-priority levels).
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from traced_rl.eval import evaluate_suite
from traced_rl.train.logging import log_top_levels, make_logger
from traced_rl.train.maze import build_maze_run, load_checkpoint, load_run_state, save_checkpoint


@hydra.main(config_path="config", config_name="traced_maze", version_base=None)
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.resume) if cfg.resume else Path(HydraConfig.get().runtime.output_dir)
    config = OmegaConf.to_container(cfg, resolve=True)
    run = build_maze_run(config)
    ckpt = run_dir / "checkpoint.pt"
    if cfg.resume:
        load_run_state(run, load_checkpoint(ckpt, config))
    logger = make_logger(cfg.logger.backend, run_dir, mode=cfg.logger.mode, project=cfg.logger.project,
                         config=config)

    stop = {"now": False}  # SIGINT / SIGTERM: finish the cycle, checkpoint, exit
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.update(now=True))

    progress = tqdm(total=cfg.updates, initial=run.ppo.num_updates, unit="update", dynamic_ncols=True)
    start_steps, start = run.loop.counters.env_steps, time.perf_counter()
    while run.ppo.num_updates < cfg.updates and not stop["now"]:
        before = run.ppo.num_updates
        tic = time.perf_counter()
        metrics = run.loop.cycle()
        metrics["time/cycle_s"] = time.perf_counter() - tic
        elapsed = time.perf_counter() - start
        metrics["time/env_steps_per_s"] = (run.loop.counters.env_steps - start_steps) / max(elapsed, 1e-9)
        updates = run.ppo.num_updates
        if cfg.eval.interval and updates > before and updates % cfg.eval.interval == 0:
            tic = time.perf_counter()
            results = evaluate_suite(run.agent.actor_step, cfg.eval.suite, cfg.eval.episodes, seed=cfg.seed,
                                     deterministic=cfg.eval.deterministic,
                                     env_transforms=lambda: [run.agent.primer()], device=cfg.device)
            metrics.update({f"eval/{k}": v for k, v in results.items()})
            metrics["time/eval_s"] = time.perf_counter() - tic
        for name, value in metrics.items():
            logger.log_scalar(name, value, step=updates)
        if cfg.logger.image_interval and run.buffer is not None and updates > before \
                and updates % cfg.logger.image_interval == 0:
            log_top_levels(run.buffer, run_dir / "levels" / f"top_{updates:06d}.png", logger, updates)
        if cfg.checkpoint.interval and updates > before and updates % cfg.checkpoint.interval == 0:
            save_checkpoint(ckpt, run, config)
        progress.update(updates - before)
        progress.set_postfix(steps_per_s=f"{metrics['time/env_steps_per_s']:.0f}")
    progress.close()
    save_checkpoint(ckpt, run, config)
    run.close()


if __name__ == "__main__":
    main()
