"""Factories for the BipedalWalker recipe (``recipes/traced_bipedal.py``).

``build_bipedal_run(cfg)`` turns the recipe's config (the groups of
``recipes/config/traced_bipedal.yaml``, the same as the maze recipe's) into:

* the training env: ``BipedalLevelEnv(num_envs)`` in this process (``env.workers=0``; with
  ``collector.fused``, the default, on the CPU its rollouts are
  :class:`~traced_rl.envs.bipedal.rollout.BipedalRollout`'s, the same batches as TorchRL's
  ``env.rollout`` at about half the cost), or ``workers`` slices of ``num_envs / workers`` slots,
  batch ``[workers, num_envs / workers]``: worker processes (``env.backend=process``,
  ``make_parallel_bipedal_env``) or Ray actors (``env.backend=ray``,
  :class:`~traced_rl.envs.bipedal.ray_env.RayBipedalEnv`, on the cluster ``env.ray_address``), with
  :class:`~traced_rl.envs.transforms.ReturnScaling` (``env.return_scaling``, the official
  code's return normalisation: PPO, GAE and the scores see scaled rewards; episode
  returns and ``train/solved_rate`` use the raw ones, ``("next", "reward_raw")``);
* the student (MLPs 64-64, diagonal Gaussian) and the one PPO, flat minibatches of steps
  (:data:`~traced_rl.agents.ppo.BIPEDAL_PPO`'s fixed choices);
* EASY new levels for the ACCEL family, FULL ones for DR / PLR⊥ (the loop's ``"empty"`` /
  ``"clutter"``), the editor (3 edits), the level buffer, PVL + α·ATPL with a
  :class:`~traced_rl.scoring.VectorTransitionModel` (MSE on ``"observation"``), and the loop
  (solved = raw return > 230, ``level_buffer/band_*`` every cycle).

Checkpoints are :mod:`traced_rl.train.checkpoint`'s; this run adds the return scaling's
running statistics to them.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import nn
from torchrl.envs import TransformedEnv

from traced_rl.agents.bipedal import BipedalAgent, BipedalAgentConfig, make_bipedal_agent
from traced_rl.agents.ppo import BIPEDAL_PPO
from traced_rl.curriculum import LevelBuffer
from traced_rl.curriculum.add import make_critic
from traced_rl.curriculum.add_codecs import BipedalCodec
from traced_rl.curriculum.add_teacher import CRITIC_ROWS, ADDTeacher, file_digest, load_generator
from traced_rl.curriculum.loop import ALGORITHMS, UEDLoop
from traced_rl.envs.bipedal import (
    ACTION_DIM,
    BAND_NAMES,
    OBS_DIM,
    BipedalEditor,
    BipedalLevelEnv,
    ParallelBipedalEnv,
    make_generator,
    make_parallel_bipedal_env,
)
from traced_rl.envs.bipedal.rollout import BipedalRollout
from traced_rl.envs.bipedal.suite import SOLVED_THRESHOLD
from traced_rl.envs.bipedal.suite import SUITES as BIPEDAL_SUITES
from traced_rl.envs.transforms import ReturnScaling
from traced_rl.scoring import VectorTransitionModel
from traced_rl.train import common
from traced_rl.train.common import (
    UEDRun,
    add_problems,
    algorithm_spec,
    make_level_buffer,
    make_novelty,
    make_ppo,
    make_regret,
    replay_draws,
)
from traced_rl.train.schema import COMMON_KEYS, POSITIVE_INT, Key, Schema, merge_keys

if TYPE_CHECKING:  # Ray is imported only when env.backend=ray builds its env
    from traced_rl.envs.bipedal.ray_env import RayBipedalEnv

__all__ = ["BipedalRun", "BIPEDAL_SCHEMA", "BIPEDAL_ALGORITHMS", "PRESET_DEFAULTS", "GENERATORS", "resolve_preset", "build_bipedal_agent", "build_bipedal_run",
           "build_bipedal_add_teacher",
           "band_proportions", "eval_suite"]

#: what ``preset`` decides outside the level buffer (a ``null`` in the config takes these)
PRESET_DEFAULTS = {
    "paper": {("loss", "bootstrap"): True, ("scores", "reduction"): "mean", ("scores", "level_score"): "mean",
              ("scores", "atpl_train_steps"): "batch", ("level_buffer", "replay_prob"): 0.9},
    "reference": {("loss", "bootstrap"): False, ("scores", "reduction"): "episode_sum",
                  ("scores", "level_score"): "last", ("scores", "atpl_train_steps"): "episode",
                  ("level_buffer", "replay_prob"): 0.9},
}
#: the loop's generator names -> BipedalWalker generators (spec §6.1 modes)
GENERATORS = {"clutter": "full", "empty": "easy"}
#: what the feed-forward student's PPO fixes (not config keys)
_FIXED_PPO = {"minibatch_over": BIPEDAL_PPO.minibatch_over,
              "normalize_advantage_over": BIPEDAL_PPO.normalize_advantage_over}


@dataclass
class BipedalRun(UEDRun):
    domain = "bipedal"

    agent: BipedalAgent
    editor: BipedalEditor | None
    return_scaling: ReturnScaling | None = None

    @property
    def policy_module(self) -> nn.Module:
        return self.agent.module

    def env_rng(self) -> torch.Generator | None:
        # the workers of a ParallelEnv keep theirs; training never draws from it anyway
        # (levels come in at every reset and replay their own seeds)
        base = self.env.base_env
        return base._rng if isinstance(base, BipedalLevelEnv) else None

    def extra_state(self) -> dict[str, Any]:
        return {"return_scaling": self.return_scaling.state_dict() if self.return_scaling is not None else None}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        if self.return_scaling is not None:
            self.return_scaling.load_state_dict(state["return_scaling"])

    def close(self) -> None:
        super().close()
        if not self.env.is_closed:
            self.env.close()


def resolve_preset(cfg: dict) -> dict:
    """A copy of ``cfg`` with every ``null`` that the preset decides filled in."""
    return common.resolve_preset(cfg, PRESET_DEFAULTS)


def band_proportions(buffer: LevelBuffer) -> dict[str, float]:
    """Fraction of the buffer's levels in each difficulty band (spec §6.5): ``band_easy``,
    ``band_moderate``, ``band_challenging``; ``{}`` for an empty buffer. Unweighted: every
    stored level counts once, as the paper's curriculum-progression table."""
    valid = buffer.sampler.valid
    bands = buffer.sampler.extras.get("difficulty_band")
    if bands is None or not bool(valid.any()):
        return {}
    bands = bands[valid]
    return {f"band_{name.lower()}": float((bands == i).float().mean()) for i, name in enumerate(BAND_NAMES)}


def _across_keys(cfg: dict) -> list[str]:
    """The rules across keys, checked before anything is built (no ATPL or env process yet)."""
    n, workers, parents = cfg["collector"]["num_envs"], cfg["env"]["workers"], cfg["level_buffer"]["num_parents"]
    backend, address = cfg["env"]["backend"], cfg["env"]["ray_address"]
    problems = []
    if backend == "process" and workers != 0 and (workers < 2 or n % workers):
        problems.append(f"env.workers={workers}: must be 0 (one process) or >= 2 dividing collector.num_envs ({n})")
    if backend == "ray":
        if workers < 1 or n % workers:
            problems.append(f"env.workers={workers}: env.backend=ray needs >= 1 Ray actors dividing "
                            f"collector.num_envs ({n})")
        if importlib.util.find_spec("ray") is None:
            problems.append('env.backend=ray: Ray is not installed (pip install -e ".[cluster]")')
    if address is not None and backend != "ray":
        problems.append(f"env.ray_address={address!r}: only used with env.backend=ray (env.backend={backend!r})")
    if workers and torch.device(cfg["device"]).type != "cpu":
        problems.append(f"env.workers={workers}: worker processes run on the CPU only, not device={cfg['device']!r}")
    if algorithm_spec(cfg["algo"]).editor and n % parents:
        problems.append(f"level_buffer.num_parents={parents}: collector.num_envs ({n}) must be a multiple of it")
    steps = n * cfg["collector"]["rollout_length"]
    if cfg["loss"]["minibatches"] > steps:
        problems.append(f"loss.minibatches={cfg['loss']['minibatches']}: must be <= the steps of a rollout "
                        f"(collector.num_envs x collector.rollout_length = {steps})")
    problems += add_problems(cfg, domain="bipedal", hint="the committed recipes/generators/bipedal.pt, or python -m "
                             "traced_rl.curriculum.add_teacher pretrain --domain bipedal --out <file>")
    if cfg["eval"]["terrains"] is not None:
        try:
            eval_suite(cfg)
        except ValueError as err:
            problems.append(str(err))
    return problems


#: the algorithms this recipe trains: all but the maze-only two (the schema's ``algo`` choices,
#: so the refusal, ``--help`` and the docs say the same)
MAZE_ONLY = {
    # its success rates would need thousands of 2000-step episodes per refresh
    "sfl": "sfl: maze only for now (BipedalWalker's success, return > 230, is rare for a young student and each "
           "episode is up to 2000 steps)",
    "paired": "paired: maze only (its adversary builds maze levels)",
}
BIPEDAL_ALGORITHMS = tuple(a for a in ALGORITHMS if a not in MAZE_ONLY)

#: every key of ``recipes/config/traced_bipedal.yaml``: its type and range
BIPEDAL_SCHEMA = Schema("bipedal", merge_keys(COMMON_KEYS, {
    "algo": Key(str, choices=BIPEDAL_ALGORITHMS, hint="; ".join(MAZE_ONLY.values()) + "; see docs/curriculum.md"),
    "env": {"max_steps": POSITIVE_INT, "workers": Key(int, min=0), "backend": Key(str, choices=("process", "ray")),
            "ray_address": Key(str, null="the Ray this process is connected to, RAY_ADDRESS, or a new local cluster"),
            "num_edits": POSITIVE_INT, "return_scaling": Key(bool)},
    "collector": {"num_envs": POSITIVE_INT, "rollout_length": POSITIVE_INT, "fused": Key(bool)},
    "agent": {"hidden": Key(list, item=POSITIVE_INT, nonempty=True)},
    "loss": {"clip_value": Key(float, min=0, min_open=True, null="no value clipping"),
             "value_loss": Key(str, choices=("l2", "smooth_l1"))},
    "eval": {"suite": Key(str, choices=BIPEDAL_SUITES),
             "terrains": Key(list, item=Key(str), null="all six"),
             "protocol": Key(str, choices=("slots", "official")),
             "workers": POSITIVE_INT},
    "add": {"generator": Key(str, null="none: algo=add refuses to start without one"),
            "guidance_weight": Key(float, min=0), "alpha": Key(float, min=0, max=1, min_open=True),
            "num_bins": POSITIVE_INT, "sample_steps": POSITIVE_INT,
            "critic_capacity": POSITIVE_INT, "critic_batch": POSITIVE_INT, "critic_iterations": POSITIVE_INT,
            "critic_lr": Key(float, min=0, min_open=True), "critic_weight_decay": Key(float, min=0),
            "critic": Key(str, choices=("mlp",)), "critic_rows": Key(str, choices=CRITIC_ROWS)},
}), cross=(_across_keys,))


def _make_env(cfg: dict, seed: int, device) -> BipedalLevelEnv | ParallelBipedalEnv | RayBipedalEnv:
    n, workers, max_steps = cfg["collector"]["num_envs"], cfg["env"]["workers"], cfg["env"]["max_steps"]
    if cfg["env"]["backend"] == "ray":  # the same [W, E] batch and worker seeds as the processes
        from traced_rl.envs.bipedal.ray_env import RayBipedalEnv

        return RayBipedalEnv(workers, n // workers, max_steps=max_steps, seed=seed,
                             ray_address=cfg["env"]["ray_address"])
    if workers == 0:
        return BipedalLevelEnv(n, max_steps=max_steps, seed=seed, device=device)
    return make_parallel_bipedal_env(workers, n // workers, max_steps=max_steps, seed=seed)


def build_bipedal_agent(cfg: dict) -> BipedalAgent:
    """The student of a BipedalWalker config (``agent.hidden``), on ``cfg["device"]``; its
    initial weights come from the global torch RNG."""
    return make_bipedal_agent(BipedalAgentConfig(obs_dim=OBS_DIM, action_dim=ACTION_DIM,
                                                 hidden=tuple(cfg["agent"]["hidden"])), device=cfg["device"])


def build_bipedal_add_teacher(cfg: dict, seed: int, return_key) -> ADDTeacher:
    """ADD's teacher over the 8 terrain parameters: the generator file of ``add.generator``
    (checked by the schema), a fresh MLP critic (its init from the global torch RNG), returns
    (``return_key``, unscaled) binned over ``[0, 300]``, the official BipedalWalker ``add.*``."""
    a = cfg["add"]
    diffusion = load_generator(a["generator"], domain="bipedal", sample_steps=a["sample_steps"])
    critic = make_critic(a["critic"], diffusion.shape, a["num_bins"])
    return ADDTeacher(diffusion, critic, guidance_weight=a["guidance_weight"], alpha=a["alpha"],
                      return_key=return_key, critic_capacity=a["critic_capacity"], critic_batch=a["critic_batch"],
                      critic_iterations=a["critic_iterations"], critic_lr=a["critic_lr"],
                      critic_weight_decay=a["critic_weight_decay"], generator_digest=file_digest(a["generator"]),
                      seed=seed, critic_rows=a["critic_rows"], codec=BipedalCodec())


def build_bipedal_run(cfg: dict) -> BipedalRun:
    """Everything a BipedalWalker run needs, from the recipe config (a ``dict``).

    ``null`` values of ``loss.bootstrap`` and ``scores.reduction`` follow ``preset``
    (:data:`PRESET_DEFAULTS`). Bad values raise ``ValueError`` naming the key, before any
    env process starts.
    """
    BIPEDAL_SCHEMA.validate(cfg)
    cfg = resolve_preset(cfg)
    algo = cfg["algo"]
    spec = algorithm_spec(algo)
    seed, device = int(cfg["seed"]), cfg["device"]
    e, c, lb = cfg["env"], cfg["collector"], cfg["level_buffer"]
    torch.manual_seed(seed)
    agent = build_bipedal_agent(cfg)
    ppo = make_ppo(agent.actor, agent.critic, cfg["loss"], cfg["optim"], **_FIXED_PPO)
    generator = make_generator(GENERATORS[spec.generator], seed=seed + 1, device=device)
    editor = BipedalEditor(num_edits=e["num_edits"], seed=seed + 2, device=device) if spec.editor else None
    buffer = make_level_buffer(cfg, spec, seed + 3)
    novelty = make_novelty(cfg, spec, state_key="observation", num_actions=None, seed=seed + 4)
    regret = make_regret(cfg, spec, lambda: VectorTransitionModel(OBS_DIM, ACTION_DIM).to(device),
                         obs_key="observation", novelty=novelty)
    scaling = ReturnScaling() if e["return_scaling"] else None
    return_key = ("next", scaling.raw_key) if scaling is not None else ("next", "reward")
    teacher = build_bipedal_add_teacher(cfg, seed + 7, return_key) if spec.teacher == "diffusion" else None
    # the env last: whatever can reject the config has run before any walker or worker exists
    env = TransformedEnv(_make_env(cfg, seed, device))
    if scaling is not None:
        env.append_transform(scaling)
    # collector.fused: the serial CPU env collects with BipedalRollout (the same batches as
    # env.rollout); worker processes or Ray actors (env.workers > 0) and other devices keep TorchRL's rollout
    fused = c.get("fused", True) and e["workers"] == 0 and torch.device(device).type == "cpu"
    loop = UEDLoop(env, agent.actor, ppo, algo=algo, generator=generator, editor=editor, buffer=buffer,
                   regret=regret, rollout_length=c["rollout_length"], num_parents=lb["num_parents"],
                   return_key=return_key, solved_threshold=SOLVED_THRESHOLD, buffer_metrics=band_proportions,
                   replay_draws=replay_draws(buffer), teacher=teacher,
                   defer_admissions=lb.get("defer_admissions", False), rollout=BipedalRollout(env, agent) if fused else None)
    return BipedalRun(dict(cfg), env, agent, ppo, generator, editor, buffer, regret, loop, scaling)


def eval_suite(cfg: dict) -> dict:
    """The held-out entries the recipe evaluates on: ``eval.suite``, restricted to
    ``eval.terrains`` when given (``ValueError`` naming ``eval.terrains`` for unknown names)."""
    from traced_rl.envs.suites import suite_subset

    return suite_subset(cfg["eval"]["suite"], cfg["eval"].get("terrains"), key="eval.terrains")
