"""Checkpoints of a :class:`~traced_rl.train.common.UEDRun`, for every recipe.

``run_state`` / ``load_run_state`` capture everything a resume needs: the student's
parameters, the optimizer, the loop's counters, every random generator (torch, the env's,
the level generator's and the editor's ``.rng``), the level buffer, the transition model
and its optimizer, and what the domain adds (:meth:`UEDRun.extra_state`, e.g. the return
scaling's running statistics). ``save_checkpoint`` writes atomically; ``load_checkpoint``
refuses a checkpoint from another config, naming the keys.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from traced_rl.train.common import UEDRun

__all__ = ["RESUME_IGNORED_KEYS", "run_state", "load_run_state", "save_checkpoint", "load_checkpoint"]

#: config keys that may differ between a checkpoint and the run that resumes it
RESUME_IGNORED_KEYS = ("updates", "resume", "eval", "logger", "checkpoint", "threads", "device")


def run_state(run: UEDRun) -> dict[str, Any]:
    """Everything that changes during a run (for a bit-exact resume on the same machine)."""
    env_rng = run.env_rng()
    return {
        "agent": run.policy_module.state_dict(),
        "ppo": run.ppo.state_dict(),
        "loop": vars(run.loop.counters).copy(),
        "rng": {"torch": torch.get_rng_state(), "env": env_rng.get_state() if env_rng is not None else None,
                "generator": run.generator.rng.get_state(),
                "editor": run.editor.rng.get_state() if run.editor is not None else None},
        "buffer": run.buffer.state_dict() if run.buffer is not None else None,
        "transition": run.transition.training_state() if run.transition is not None else None,
        **run.extra_state(),
    }


def load_run_state(run: UEDRun, state: dict[str, Any]) -> None:
    run.policy_module.load_state_dict(state["agent"])
    run.ppo.load_state_dict(state["ppo"])
    for key, value in state["loop"].items():
        setattr(run.loop.counters, key, value)
    rng = state["rng"]
    torch.set_rng_state(rng["torch"])
    env_rng = run.env_rng()
    if env_rng is not None and rng["env"] is not None:
        env_rng.set_state(rng["env"])
    run.generator.rng.set_state(rng["generator"])
    if run.editor is not None:
        run.editor.rng.set_state(rng["editor"])
    if run.buffer is not None:
        run.buffer.load_state_dict(state["buffer"])
    if run.transition is not None:
        run.transition.load_training_state(state["transition"])
    run.load_extra_state(state)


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


def save_checkpoint(path: str | Path, run: UEDRun, cfg: dict) -> Path:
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
