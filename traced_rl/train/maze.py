"""Factories and checkpoints for the maze recipe (``recipes/traced_maze.py``).

``build_maze_run(cfg)`` turns the recipe's config (a mapping with the groups of
``recipes/config/traced_maze.yaml``) into the env, student, PPO, level buffer, regret
score and :class:`~traced_rl.curriculum.loop.UEDLoop`. ``run_state`` / ``load_run_state``
capture everything a resume needs (parameters, optimizers, the transition model, the
buffer, counters and every random generator), and ``save_checkpoint`` writes atomically.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import Compose, InitTracker, TransformedEnv

from traced_rl.agents import MazeAgent, MazeAgentConfig, make_maze_agent
from traced_rl.agents.ppo import PPO, PPOConfig
from traced_rl.curriculum import CurriculumConfig, LevelBuffer
from traced_rl.curriculum.loop import ALGORITHMS, UEDLoop
from traced_rl.envs.maze import ClutterGenerator, EmptyRoomGenerator, MazeEditor, MazeEnv
from traced_rl.scoring import (
    ImageTransitionModel,
    RegretScore,
    TransitionPredictionLoss,
    make_score,
)

__all__ = ["MazeRun", "PRESET_DEFAULTS", "resolve_preset", "build_maze_run", "run_state", "load_run_state", "save_checkpoint", "load_checkpoint",
           "RESUME_IGNORED_KEYS"]

#: config keys that may differ between a checkpoint and the run that resumes it
RESUME_IGNORED_KEYS = ("updates", "resume", "eval", "logger", "checkpoint", "threads", "device")


@dataclass
class MazeRun:
    cfg: dict
    env: TransformedEnv
    agent: MazeAgent
    ppo: PPO
    generator: Any
    editor: MazeEditor | None
    buffer: LevelBuffer | None
    regret: RegretScore
    loop: UEDLoop

    @property
    def transition(self) -> TransitionPredictionLoss | None:
        return self.regret.transition

    def close(self) -> None:
        if self.transition is not None:
            self.transition.close()


#: what ``preset`` decides outside the level buffer (a ``null`` in the config takes these)
PRESET_DEFAULTS = {
    "paper": {("agent", "heads"): [32, 32], ("loss", "bootstrap"): True, ("scores", "reduction"): "mean"},
    "reference": {("agent", "heads"): [32], ("loss", "bootstrap"): False, ("scores", "reduction"): "episode_sum"},
}


def resolve_preset(cfg: dict) -> dict:
    """A copy of ``cfg`` with every ``null`` that the preset decides filled in."""
    preset = cfg["preset"]
    if preset not in PRESET_DEFAULTS:
        raise ValueError(f"preset must be one of {sorted(PRESET_DEFAULTS)}, got {preset!r}")
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in cfg.items()}
    for (group, key), value in PRESET_DEFAULTS[preset].items():
        if out[group].get(key) is None:
            out[group][key] = value
    return out


def build_maze_run(cfg: dict) -> MazeRun:
    """Everything a maze run needs, from the recipe config (``dict`` or ``DictConfig``).

    ``null`` values of ``agent.heads``, ``loss.bootstrap`` and ``scores.reduction`` follow
    ``preset`` (:data:`PRESET_DEFAULTS`).
    """
    cfg = resolve_preset(cfg)
    algo = cfg["algo"]
    if algo not in ALGORITHMS:
        raise ValueError(f"algo must be one of {sorted(ALGORITHMS)}, got {algo!r}")
    spec = ALGORITHMS[algo]
    seed, device = int(cfg["seed"]), cfg["device"]
    e, c, s, lb = cfg["env"], cfg["collector"], cfg["scores"], cfg["level_buffer"]
    torch.manual_seed(seed)
    agent = make_maze_agent(MazeAgentConfig(view_size=e["view_size"], hidden_size=cfg["agent"]["hidden_size"],
                                            heads=tuple(cfg["agent"]["heads"])), device=device)
    env = TransformedEnv(MazeEnv(c["num_envs"], e["size"], view_size=e["view_size"], max_steps=e["max_steps"],
                                 device=device, seed=seed),
                         Compose(InitTracker(), agent.primer()))
    loss, optim = cfg["loss"], cfg["optim"]
    ppo = PPO(agent.actor, agent.critic, PPOConfig(
        gamma=loss["gamma"], lmbda=loss["lmbda"], epochs=loss["epochs"], minibatches=loss["minibatches"],
        clip_epsilon=loss["clip_epsilon"], clip_value=loss["clip_value"], value_coef=loss["value_coef"],
        entropy_coef=loss["entropy_coef"], bootstrap=bool(loss["bootstrap"]), lr=optim["lr"], adam_eps=optim["adam_eps"],
        max_grad_norm=optim["max_grad_norm"]), trunk=agent.trunk, heads=(agent.actor_head, agent.critic_head))
    if spec.generator == "clutter":
        generator = ClutterGenerator(e["size"], max_walls=e["max_walls"], seed=seed + 1, device=device)
    else:
        generator = EmptyRoomGenerator(e["size"], seed=seed + 1, device=device)
    editor = MazeEditor(num_edits=e["num_edits"], seed=seed + 2, device=device) if spec.editor else None
    buffer = None
    if spec.buffer:
        buffer = LevelBuffer(CurriculumConfig(
            capacity=lb["capacity"], temperature=lb["temperature"], staleness_coef=lb["staleness_coef"],
            beta=s["beta"] if spec.beta else 0.0, replay_prob=lb["replay_prob"], min_fill=lb["min_fill"],
            preset=cfg["preset"]), seed=seed + 3)
    transition = None
    if spec.alpha:
        background = s["atpl_background"] or False
        transition = TransitionPredictionLoss(ImageTransitionModel(view_size=e["view_size"]).to(device),
                                              background=background,
                                              autocast_dtype=torch.bfloat16 if s["atpl_bfloat16"] else None)
    regret = RegretScore(make_score(s["value_score"]), transition, alpha=s["alpha"] if spec.alpha else 0.0,
                         reduction=s["reduction"])
    loop = UEDLoop(env, agent.actor_step, ppo, algo=algo, generator=generator, editor=editor, buffer=buffer,
                   regret=regret, rollout_length=c["rollout_length"], num_parents=lb["num_parents"])
    return MazeRun(dict(cfg), env, agent, ppo, generator, editor, buffer, regret, loop)


# ---------------------------------------------------------------------------- checkpoints
def run_state(run: MazeRun) -> dict[str, Any]:
    """Everything that changes during a run (for a bit-exact resume on the same machine)."""
    base_env = run.env.base_env
    state = {
        "agent": run.agent.operator.state_dict(),
        "ppo": run.ppo.state_dict(),
        "loop": vars(run.loop.counters).copy(),
        "rng": {"torch": torch.get_rng_state(), "env": base_env._rng.get_state(),
                "generator": run.generator.rng.get_state(),
                "editor": run.editor.rng.get_state() if run.editor is not None else None},
        "buffer": run.buffer.state_dict() if run.buffer is not None else None,
        "transition": run.transition.training_state() if run.transition is not None else None,
    }
    return state


def load_run_state(run: MazeRun, state: dict[str, Any]) -> None:
    run.agent.operator.load_state_dict(state["agent"])
    run.ppo.load_state_dict(state["ppo"])
    for key, value in state["loop"].items():
        setattr(run.loop.counters, key, value)
    rng = state["rng"]
    torch.set_rng_state(rng["torch"])
    run.env.base_env._rng.set_state(rng["env"])
    run.generator.rng.set_state(rng["generator"])
    if run.editor is not None:
        run.editor.rng.set_state(rng["editor"])
    if run.buffer is not None:
        run.buffer.load_state_dict(state["buffer"])
    if run.transition is not None:
        run.transition.load_training_state(state["transition"])


def _comparable(cfg: dict) -> dict:
    return {k: v for k, v in cfg.items() if k not in RESUME_IGNORED_KEYS and k != "hydra"}


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def save_checkpoint(path: str | Path, run: MazeRun, cfg: dict) -> Path:
    """Write ``{"config", "state"}`` to ``path`` atomically (temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    try:
        torch.save({"config": _comparable(cfg), "state": run_state(run)}, tmp)
        os.replace(tmp, path)  # atomic on POSIX: a crash leaves the previous checkpoint intact
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def load_checkpoint(path: str | Path, cfg: dict) -> dict[str, Any]:
    """The state saved at ``path``; refuses one from an incompatible config, naming the keys."""
    saved = torch.load(path, weights_only=False)
    mine, theirs = _flatten(_comparable(cfg)), _flatten(saved["config"])
    mismatched = sorted(k for k in mine.keys() | theirs.keys() if mine.get(k) != theirs.get(k))
    if mismatched:
        raise ValueError(f"checkpoint {path} is from an incompatible config; mismatched keys: {mismatched}")
    return saved["state"]
