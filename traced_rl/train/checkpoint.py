"""Checkpoints of a :class:`~traced_rl.train.common.UEDRun`, for every recipe.

``run_state`` / ``load_run_state`` capture everything a resume needs: the student's
parameters, the optimizer, the loop's counters, every random generator (torch, the env's,
the level generator's and the editor's ``.rng``), the level buffer, the transition model
and its optimizer, and what the domain adds (:meth:`UEDRun.extra_state`, e.g. the return
scaling's running statistics). ``save_checkpoint`` writes atomically; ``load_checkpoint``
refuses a checkpoint from another config, naming the keys.

Beside the one resume checkpoint (``run_dir/checkpoint.pt``, overwritten), a run archives a
*snapshot* at every checkpoint interval: ``run_dir/checkpoints/update_<NNNNNN>.pt`` with the
domain, the resolved config, the update count, the student's parameters and the level
buffer. Snapshots are what ``python -m traced_rl.eval --checkpoint N`` evaluates and what the
report's level galleries draw; they are a few MB each and cannot resume a run.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from traced_rl.train.common import UEDRun

__all__ = ["RESUME_IGNORED_KEYS", "SNAPSHOT_DIR", "atomic_write", "run_state", "load_run_state", "save_checkpoint", "load_checkpoint", "read_checkpoint",
           "snapshot_path", "save_snapshot", "previous_checkpoint"]

#: config keys that may differ between a checkpoint and the run that resumes it
RESUME_IGNORED_KEYS = ("updates", "resume", "eval", "logger", "checkpoint", "threads", "device", "time_limit_minutes")
#: the folder of a run dir that holds its snapshots
SNAPSHOT_DIR = "checkpoints"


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
        "novelty": run.regret.novelty.training_state() if run.regret.novelty is not None else None,
        "teacher": run.loop.teacher.state_dict() if run.loop.teacher is not None else None,
        # levels scored but not yet admitted (level_buffer.defer_admissions), after "transition":
        # their scores are ready once the worker's queue is done
        "pending_admission": run.loop.pending_state(),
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
    if run.regret.novelty is not None:
        run.regret.novelty.load_training_state(state["novelty"])
    if run.loop.teacher is not None:
        run.loop.teacher.load_state_dict(state["teacher"])
    run.loop.load_pending_state(state.get("pending_admission"))  # checkpoints before issue 41 have none
    run.load_extra_state(state)


def _what_is_left(path: Path) -> str:
    prev = previous_checkpoint(path)
    hint = ""
    if prev.exists():
        hint += f"; the previous checkpoint {prev} is there: resume from it with `cp {prev} {path}`"
    snaps = sorted((path.parent / SNAPSHOT_DIR).glob("update_*.pt"))
    if snaps:
        hint += f"; the snapshots in {path.parent / SNAPSHOT_DIR} ({snaps[0].name} .. {snaps[-1].name}) can be evaluated"
    return hint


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


def atomic_write(path: str | Path, write: Callable[[str], None]) -> Path:
    """``write(tmp)`` into a temp file beside ``path``, then rename it to ``path``: a crash or an
    error leaves the previous file (or none) intact, never half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)  # atomic on POSIX
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def _atomic_save(obj: Any, path: str | Path) -> Path:
    return atomic_write(path, lambda tmp: torch.save(obj, tmp))


def previous_checkpoint(path: str | Path) -> Path:
    """Where the checkpoint before ``path`` is kept: ``checkpoint.pt`` -> ``checkpoint.prev.pt``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def save_checkpoint(path: str | Path, run: UEDRun, cfg: dict, *, metric_sizes: dict[str, int] | None = None) -> Path:
    """Write ``{"config", "state", "domain", "updates"}`` to ``path`` atomically (temp file + rename);
    the checkpoint it replaces is kept as :func:`previous_checkpoint` (``checkpoint.prev.pt``).

    ``metric_sizes`` (``{metric CSV: bytes}``, :func:`traced_rl.train.logging.metric_sizes`) is
    stored as ``"metric_sizes"``: a resume cuts each metric file back to it (older checkpoints, from
    before issue 42, have none, and their resumes trim by update)."""
    path = Path(path)
    # the whole config (less Hydra's own group): what `resume=<run dir>` continues with
    obj = {"config": {k: v for k, v in cfg.items() if k != "hydra"}, "state": run_state(run), "domain": run.domain,
           "updates": run.ppo.num_updates}
    if metric_sizes is not None:
        obj["metric_sizes"] = dict(metric_sizes)

    def write(tmp: str) -> None:
        torch.save(obj, tmp)
        if path.exists():  # the new one is complete: the old one becomes the previous
            os.replace(path, previous_checkpoint(path))

    return atomic_write(path, write)


def snapshot_path(run_dir: str | Path, updates: int) -> Path:
    return Path(run_dir) / SNAPSHOT_DIR / f"update_{updates:06d}.pt"


def save_snapshot(run_dir: str | Path, run: UEDRun) -> Path:
    """Archive the student and the level buffer at this update (``checkpoints/update_<NNNNNN>.pt``)."""
    updates = run.ppo.num_updates
    return _atomic_save({"domain": run.domain, "config": {k: v for k, v in run.cfg.items() if k != "hydra"},
                         "updates": updates, "agent": run.policy_module.state_dict(),
                         "buffer": run.buffer.state_dict() if run.buffer is not None else None},
                        snapshot_path(run_dir, updates))


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The whole checkpoint at ``path`` (``config``, ``state``, ``domain``, ``updates``, and
    ``metric_sizes`` in one written since issue 42).

    A missing, truncated or corrupt file raises ``FileNotFoundError`` / ``ValueError`` that
    names what is still there: the previous checkpoint (``checkpoint.prev.pt``) and the
    snapshots (these evaluate, but cannot resume)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}{_what_is_left(path)}")
    try:
        saved = torch.load(path, weights_only=False)
        if not isinstance(saved, dict) or not {"config", "state"} <= saved.keys():
            raise ValueError("not a run checkpoint (no config and state)")
    except Exception as err:  # torch raises unpickling, zip and EOF errors of many types
        raise ValueError(f"checkpoint {path} is truncated or corrupt ({type(err).__name__}: {err})"
                         f"{_what_is_left(path)}") from err
    return saved


def load_checkpoint(path: str | Path, cfg: dict) -> dict[str, Any]:
    """The state saved at ``path``; refuses one from an incompatible config, naming the keys
    (every key but :data:`RESUME_IGNORED_KEYS` must match). Errors as :func:`read_checkpoint`."""
    saved = read_checkpoint(path)
    mine, theirs = _flatten(_comparable(cfg)), _flatten(_comparable(saved["config"]))
    mismatched = sorted(k for k in mine.keys() | theirs.keys() if mine.get(k) != theirs.get(k))
    if mismatched:
        raise ValueError(f"checkpoint {path} is from an incompatible config; mismatched keys: {mismatched}")
    return saved["state"]
