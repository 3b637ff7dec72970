"""What every domain's run shares: the run record, presets and the curriculum factories.

A recipe's config has the groups ``env``, ``collector``, ``agent``, ``loss``, ``optim``,
``level_buffer``, ``scores``, ``novelty``, ``eval``, ``logger`` and ``checkpoint``. The domain modules
(:mod:`traced_rl.train.maze`, :mod:`traced_rl.train.bipedal`) build the env, the student
and the generators; the PPO, the level buffer and the regret score come from here, so
that ``loss`` / ``optim`` / ``level_buffer`` / ``scores`` mean the same in every recipe.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from traced_rl.agents.ppo import PPO, PPOConfig
from traced_rl.curriculum import CurriculumConfig, LevelBuffer
from traced_rl.curriculum.add_teacher import load_generator
from traced_rl.curriculum.learnability import LearnabilityPool
from traced_rl.curriculum.loop import ALGORITHMS, AlgorithmSpec, UEDLoop
from traced_rl.scoring import RegretScore, TransitionPredictionLoss, make_score
from traced_rl.scoring.novelty import NoveltyScore

__all__ = ["UEDRun", "resolve_preset", "algorithm_spec", "make_ppo", "make_level_buffer", "make_novelty",
           "make_regret", "make_pool", "learnability_evaluator", "replay_draws", "add_problems"]


@dataclass
class UEDRun:
    """Everything one training run holds (what :mod:`traced_rl.train.checkpoint` saves).

    Domains subclass it to say where the student's parameters and the env's generator are
    (:attr:`policy_module`, :meth:`env_rng`) and what else changes during a run
    (:meth:`extra_state`).
    """

    #: the domain's name (``"maze"``, ``"bipedal"``), saved in checkpoints and snapshots
    domain: ClassVar[str] = ""

    cfg: dict
    env: Any
    agent: Any
    ppo: PPO
    generator: Any
    editor: Any | None
    buffer: LevelBuffer | None
    regret: RegretScore
    loop: UEDLoop

    @property
    def transition(self) -> TransitionPredictionLoss | None:
        return self.regret.transition

    @property
    def policy_module(self) -> nn.Module:
        """The module whose ``state_dict`` holds every student parameter."""
        raise NotImplementedError

    def env_rng(self) -> torch.Generator | None:
        """The training env's own generator, if it has one in this process."""
        return None

    def extra_state(self) -> dict[str, Any]:
        """Domain state beyond the common one (saved under these keys)."""
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        return

    def close(self) -> None:
        if self.transition is not None:
            self.transition.close()


def resolve_preset(cfg: dict, defaults: dict[str, dict[tuple[str, str], Any]]) -> dict:
    """A copy of ``cfg`` with every ``null`` that the algorithm or ``defaults[cfg["preset"]]``
    decides filled in.

    ``defaults`` maps a preset name to ``{(group, key): value}``; the algorithm's own
    ``replay_prob`` (:class:`AlgorithmSpec`) comes before the preset's.
    """
    preset = cfg["preset"]
    if preset not in defaults:
        raise ValueError(f"preset must be one of {sorted(defaults)}, got {preset!r}")
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in cfg.items()}
    own = algorithm_spec(cfg["algo"]).replay_prob
    if own is not None and out["level_buffer"].get("replay_prob") is None:
        out["level_buffer"]["replay_prob"] = own
    for (group, key), value in defaults[preset].items():
        if out[group].get(key) is None:
            out[group][key] = value
    return out


def algorithm_spec(algo: str) -> AlgorithmSpec:
    if algo not in ALGORITHMS:
        raise ValueError(f"algo must be one of {sorted(ALGORITHMS)}, got {algo!r}")
    return ALGORITHMS[algo]


def make_ppo(actor, critic, loss: dict, optim: dict, **fixed) -> PPO:
    """The PPO of a recipe: every key of the ``loss`` and ``optim`` groups is a
    :class:`PPOConfig` field; ``fixed`` holds what the domain decides (and the trunk / heads
    of a shared-trunk student, passed on to :class:`PPO`)."""
    ppo_kwargs = {k: fixed.pop(k) for k in ("trunk", "heads") if k in fixed}
    config = PPOConfig(**{**loss, "bootstrap": bool(loss["bootstrap"])}, **optim, **fixed)
    return PPO(actor, critic, config, **ppo_kwargs)


def make_level_buffer(cfg: dict, spec: AlgorithmSpec, seed: int) -> LevelBuffer | None:
    """The level buffer of ``cfg["level_buffer"]`` (β from ``scores.beta`` where the algorithm uses CL)."""
    if not spec.buffer:
        return None
    lb = cfg["level_buffer"]
    return LevelBuffer(CurriculumConfig(
        capacity=lb["capacity"], temperature=lb["temperature"], staleness_coef=lb["staleness_coef"],
        beta=cfg["scores"]["beta"] if spec.beta else 0.0, replay_prob=lb["replay_prob"], min_fill=lb["min_fill"],
        novelty_weight=cfg["novelty"]["weight"] if spec.novelty else 0.0,
        preset=cfg["preset"], replay_draws=lb.get("replay_draws"),
        reject_unsolvable=lb.get("reject_unsolvable", False)), seed=seed)


def replay_draws(buffer: LevelBuffer | None) -> str:
    """The loop's ``replay_draws`` (``level_buffer.replay_draws``; ``rollout`` without a buffer)."""
    return "rollout" if buffer is None else buffer.config.replay_draws


class _PoolLevels:
    """The held-out-entry interface of :func:`~traced_rl.eval.heldout.run_episodes` over given levels."""

    def __init__(self, levels, make_env: Callable[..., Any], max_steps: int, solved_threshold: float):
        self._levels, self.make_env = levels, make_env
        self.max_steps, self.solved_threshold = max_steps, solved_threshold

    def levels(self, n: int, seed: int = 0):
        return self._levels


def learnability_evaluator(actor, make_env: Callable[..., Any], *, max_steps: int, solved_threshold: float,
                           episodes: int, chunk: int, env_transforms: Callable[[], list] | None = None,
                           device: str | torch.device = "cpu") -> Callable[[Any, int], tuple[torch.Tensor, int]]:
    """SFL's ``evaluate(levels, seed) -> (success rate float[P], env steps)``: each level played
    ``episodes`` times by ``actor`` (stochastic), in batched envs of ``make_env(num_envs,
    device=, seed=)`` holding at most ``chunk`` episodes at a time; an episode is solved if it
    ends with a return above ``solved_threshold`` within ``max_steps``. The training's env and
    global RNG are untouched (:func:`~traced_rl.eval.heldout.run_episodes`)."""
    from traced_rl.eval.heldout import run_episodes

    per_chunk = max(1, chunk // episodes)  # levels per batched env

    def evaluate(levels, seed: int) -> tuple[torch.Tensor, int]:
        solved, steps = [], 0
        for c, start in enumerate(range(0, levels.shape[0], per_chunk)):
            part = levels[start:start + per_chunk]
            slots = part[torch.arange(part.shape[0]).repeat_interleave(episodes)]
            entry = _PoolLevels(slots, make_env, max_steps, solved_threshold)
            out = run_episodes(actor, entry, slots.shape[0], seed=seed * 10_007 + c, env_transforms=env_transforms,
                               device=device)
            solved.append(out["solved"].float().reshape(part.shape[0], episodes).mean(1))
            steps += int(out["length"].sum())
        return torch.cat(solved), steps

    return evaluate


def make_pool(cfg: dict, spec: AlgorithmSpec, generator, evaluate, seed: int) -> LearnabilityPool | None:
    """SFL's learnability pool from ``cfg["sfl"]`` where the algorithm has one."""
    if spec.teacher != "learnability":
        return None
    s = cfg["sfl"]
    return LearnabilityPool(generator, evaluate, pool=s["pool"], keep=s["keep"], interval=s["interval"],
                            share=s["share"], seed=seed)


def make_novelty(cfg: dict, spec: AlgorithmSpec, *, state_key: str, num_actions: int | None,
                 seed: int) -> NoveltyScore | None:
    """CENIE's novelty score from ``cfg["novelty"]`` where the algorithm has one."""
    if not spec.novelty:
        return None
    n = cfg["novelty"]
    return NoveltyScore(state_key=state_key, num_actions=num_actions, components=n["components"],
                        covariance=n["covariance"], reg_covar=n["reg_covar"], window=n["window"],
                        pairs_per_level=n["pairs_per_level"], seed=seed, threads=int(cfg["threads"]))


def make_regret(cfg: dict, spec: AlgorithmSpec, make_model: Callable[[], nn.Module], *,
                obs_key: str, novelty: NoveltyScore | None = None) -> RegretScore:
    """``value score + α·ATPL`` from ``cfg["scores"]``; ``make_model()`` builds the transition
    model on its device, called only when the algorithm has ATPL (its init draws from the
    global torch RNG); ``novelty``: CENIE's side score (:func:`make_novelty`)."""
    s = cfg["scores"]
    transition = None
    if spec.alpha:
        transition = TransitionPredictionLoss(make_model(), obs_key=obs_key, background=s["atpl_background"] or False,
                                              autocast_dtype=torch.bfloat16 if s["atpl_bfloat16"]
                                              or cfg.get("precision") == "bf16" else None,
                                              fused_optimizer=s["atpl_fused_adamw"],
                                              train_steps=s["atpl_train_steps"])
    return RegretScore(make_score(s["value_score"]), transition, alpha=s["alpha"] if spec.alpha else 0.0,
                       reduction=s["reduction"], level_score=s["level_score"], novelty=novelty)


def add_problems(cfg: dict, *, domain: str, size: int | None = None, hint: str) -> list[str]:
    """What is wrong with an ``algo=add`` config's ``add`` keys, before any work (issue 40):
    no generator file (``hint`` says where one comes from), one that does not load for
    ``domain`` (and maze ``size``), or a critic batch larger than its ring."""
    if cfg.get("algo") != "add":
        return []
    a = cfg.get("add") or {}
    problems = []
    if a.get("generator") is None:
        problems.append(f"add.generator: algo=add needs a pre-trained generator file ({hint}; docs/curriculum.md, ADD)")
    else:
        try:
            load_generator(a["generator"], domain=domain, size=size)
        except (FileNotFoundError, ValueError) as err:
            problems.append(f"add.generator={a['generator']}: {err}")
    if isinstance(a.get("critic_batch"), int) and isinstance(a.get("critic_capacity"), int) \
            and a["critic_batch"] > a["critic_capacity"]:
        problems.append(f"add.critic_batch={a['critic_batch']}: must be <= add.critic_capacity ({a['critic_capacity']})")
    return problems
