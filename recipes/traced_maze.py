"""TRACED and its baselines on the maze, one loop for all (paper §3.3, Alg. 1).

    python recipes/traced_maze.py algo=traced updates=200 seed=0
    python recipes/traced_maze.py algo=accel preset=reference
    python recipes/traced_maze.py resume=runs/traced_seed0_20261213-120000   # its stored config
    python recipes/traced_maze.py algo=traced seed=1 resume=auto time_limit_minutes=230  # a requeued job

Writes under the run dir (``hydra.run.dir``, default ``runs/<algo>_seed<seed>_<time>``):
``metrics/`` (CSV) or ``wandb/`` (offline), ``checkpoint.pt``, ``hydra/`` (the config) and,
with ``logger.image_interval``, ``levels/top_<update>.png`` (the highest-priority levels).
"""

from __future__ import annotations

import logging

import hydra
import torch
from omegaconf import DictConfig

from traced_rl.eval import evaluate_suite
from traced_rl.train.command_line import refuse_unknown_keys
from traced_rl.train.launch import Launch, prepare_from_hydra, setup_logging, thread_warning
from traced_rl.train.logging import log_top_levels, make_logger, trim_metrics
from traced_rl.train.maze import MAZE_SCHEMA, build_maze_run, eval_suite, load_run_state
from traced_rl.train.session import run_session

log = logging.getLogger("traced_rl")


@hydra.main(config_path="config", config_name="traced_maze", version_base=None)
def main(cfg: DictConfig) -> None:
    setup_logging()
    launch = prepare_from_hydra(cfg, MAZE_SCHEMA)  # on resume: the run's stored config, allowed changes only
    with launch.hold():  # one process per run dir: a second start in it exits 75 and changes nothing
        train(launch)


def train(launch: Launch) -> None:
    log.info(launch.describe())  # a resume whose run has its updates already: "nothing to do"
    if launch.nothing_to_do:
        launch.discard_start()  # no hydra/resume_<time>/ for a start that did nothing
        return
    config, run_dir = launch.config, launch.run_dir
    torch.set_num_threads(config["threads"])
    if (warning := thread_warning(config)) is not None:
        log.warning(warning)
    with launch.guard():  # a start that fails before writing anything leaves no run dir behind
        suite = eval_suite(config)
        run = build_maze_run(config)
    try:
        if launch.resumed:
            load_run_state(run, launch.state)
            if dropped := trim_metrics(run_dir, launch.updates_done, launch.metric_sizes):  # a killed run's
                log.info("dropped %d metric rows logged after the last checkpoint (update %d)", dropped,
                         launch.updates_done)
        e = config["eval"]
        logger = make_logger(config["logger"]["backend"], run_dir, mode=config["logger"]["mode"],
                             project=config["logger"]["project"], config=config)

        def evaluate(progress) -> dict[str, float]:
            return evaluate_suite(run.agent.actor_step, suite, e["episodes"], seed=config["seed"],
                                  deterministic=e["deterministic"], env_transforms=lambda: [run.agent.primer()],
                                  device=config["device"], progress=progress)

        def pictures(updates: int) -> None:  # the 16 highest-priority buffer levels
            every = config["logger"]["image_interval"]
            if every and run.buffer is not None and updates % every == 0:
                log_top_levels(run.buffer, run_dir / "levels" / f"top_{updates:06d}.png", logger, updates)

        run_session(run, config, run_dir, logger, evaluate=evaluate, after_update=pictures)  # until `updates`
    finally:
        run.close()


if __name__ == "__main__":
    refuse_unknown_keys(MAZE_SCHEMA)  # before Hydra, whose "not in struct" error names no other key
    main()
