"""TRACED and its baselines on BipedalWalker, one loop for all (paper §3.3, Alg. 1).

    python recipes/traced_bipedal.py algo=traced updates=200 seed=0
    python recipes/traced_bipedal.py algo=accel env.workers=2      # Box2D in 2 worker processes
    python recipes/traced_bipedal.py resume=runs/bipedal_traced_seed0_20261213-120000   # its stored config
    python recipes/traced_bipedal.py algo=traced resume=auto time_limit_minutes=230      # a requeued job

Writes under the run dir (``hydra.run.dir``, default ``runs/bipedal_<algo>_seed<seed>_<time>``):
``metrics/`` (CSV) or ``wandb/`` (offline), ``checkpoint.pt`` and ``hydra/`` (the config).
Every ``eval.interval`` updates: ``eval/<terrain>/solved_rate`` (raw return > 230) and
``eval/<terrain>/mean_return`` on the six held-out terrains, ``eval.episodes`` each, by
``eval.protocol``: ``slots`` (one env slot per episode, all at once) or ``official`` (``eval.workers``
slots play until ``eval.episodes`` episodes finished, as the official ``eval.py``).
"""

from __future__ import annotations

import logging

import hydra
import torch
from omegaconf import DictConfig

from traced_rl.eval import evaluate_suite
from traced_rl.train.bipedal import BIPEDAL_SCHEMA, build_bipedal_run, eval_suite
from traced_rl.train.checkpoint import load_run_state
from traced_rl.train.command_line import refuse_unknown_keys
from traced_rl.train.launch import Launch, prepare_from_hydra, setup_logging, thread_warning
from traced_rl.train.logging import make_logger, trim_metrics
from traced_rl.train.session import run_session

log = logging.getLogger("traced_rl")


@hydra.main(config_path="config", config_name="traced_bipedal", version_base=None)
def main(cfg: DictConfig) -> None:
    setup_logging()
    launch = prepare_from_hydra(cfg, BIPEDAL_SCHEMA)  # on resume: the run's stored config, allowed changes only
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
    e = config["eval"]
    with launch.guard():  # a start that fails before writing anything leaves no run dir behind
        suite = eval_suite(config)
        run = build_bipedal_run(config)
    try:
        if launch.resumed:
            load_run_state(run, launch.state)
            if dropped := trim_metrics(run_dir, launch.updates_done, launch.metric_sizes):  # a killed run's
                log.info("dropped %d metric rows logged after the last checkpoint (update %d)", dropped,
                         launch.updates_done)
        logger = make_logger(config["logger"]["backend"], run_dir, mode=config["logger"]["mode"],
                             project=config["logger"]["project"], config=config)

        def evaluate(progress) -> dict[str, float]:  # raw returns: the eval envs have no return scaling
            return evaluate_suite(run.agent.actor, suite, e["episodes"], seed=config["seed"],
                                  deterministic=e["deterministic"], device=config["device"],
                                  protocol=e["protocol"], workers=e["workers"], progress=progress)

        run_session(run, config, run_dir, logger, evaluate=evaluate)  # until `updates`, or SIGINT / SIGTERM
    finally:
        run.close()


if __name__ == "__main__":
    refuse_unknown_keys(BIPEDAL_SCHEMA)  # before Hydra, whose "not in struct" error names no other key
    main()
