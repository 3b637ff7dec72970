"""Training runs on disk, as the recipes leave them: their snapshots, students and logs.

A run dir holds ``checkpoint.pt`` (the latest full state, for resuming),
``checkpoints/update_<NNNNNN>.pt`` (snapshots: student + level buffer at ``N`` PPO updates, see
:mod:`traced_rl.train.checkpoint`) and ``metrics/scalars/<name>.csv`` (every logged
metric, ``step,value`` lines, step = PPO updates).

    run = load_run("runs/traced_seed0")           # RunDir: domain, algo, seed, snapshots {N: path}
    student = load_student(run)                   # the latest snapshot's policy, ready for run_episodes
    levels, weights = top_buffer_levels(run, n=16)
    curve = read_scalar(run.path, "eval/mean/solved_rate")    # [(update, value), ...]
"""

from __future__ import annotations

import csv
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from traced_rl.train.checkpoint import SNAPSHOT_DIR

__all__ = ["Domain", "DOMAINS", "RunDir", "Student", "expand_runs", "load_run", "load_student", "load_buffer",
           "top_buffer_levels", "read_scalar", "window_mean", "scalar_names"]


@dataclass(frozen=True)
class Domain:
    """What evaluation and reporting need to know about a domain.

    Attributes:
        suites: the held-out suites its students can be evaluated on.
        return_scale: ``normalized_return = return / return_scale`` (aggregates of BipedalWalker
            use it; maze returns are already in [0, 1]).
        aggregate_value: the per-episode column the rliable aggregates summarise.
        return_digits: decimals of a mean return in printed tables (maze returns lie in
            [0, 1], BipedalWalker's in the hundreds).
    """

    name: str
    suites: tuple[str, ...]
    return_scale: float
    aggregate_value: str
    return_digits: int


DOMAINS: dict[str, Domain] = {
    "maze": Domain("maze", ("minigrid", "perfect_maze"), 1.0, "solved", 3),
    "bipedal": Domain("bipedal", ("bipedal",), 300.0, "normalized_return", 1),
}

_SNAPSHOT = re.compile(r"update_(\d+)\.pt$")


@dataclass(frozen=True)
class RunDir:
    """One training run (one seed of one algorithm).

    Attributes:
        config: the run's resolved recipe config (from its latest snapshot).
        snapshots: ``{PPO updates: file}``; the resume checkpoint counts where no snapshot
            has its update count.
    """

    path: Path
    domain: str
    algo: str
    seed: int
    config: dict
    snapshots: dict[int, Path] = field(default_factory=dict)

    @property
    def suite(self) -> str | None:
        """The suite the run was evaluated on during training (``eval.suite``), if saved."""
        return (self.config.get("eval") or {}).get("suite")

    def snapshot(self, updates: int | None = None) -> tuple[int, Path]:
        """``(updates, file)`` of the snapshot at ``updates`` PPO updates (``None``: the latest)."""
        if updates is None:
            updates = max(self.snapshots)
        if updates not in self.snapshots:
            raise FileNotFoundError(f"run {self.path} has no checkpoint at {updates} PPO updates; "
                                    f"it has {sorted(self.snapshots)}")
        return updates, self.snapshots[updates]


def _load(path: Path) -> dict[str, Any]:
    """A snapshot or checkpoint file; a truncated or corrupt one raises ``ValueError`` naming it."""
    try:
        saved = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises unpickling, zip and EOF errors of many types
        others = sorted(p.name for p in path.parent.glob("update_*.pt") if p != path)
        hint = f"; the run's other snapshots: {', '.join(others)} (--checkpoint N)" if others else ""
        raise ValueError(f"{path} is truncated or corrupt ({type(err).__name__}: {err}){hint}") from err
    if not isinstance(saved, dict):
        raise ValueError(f"{path} is not a traced-rl snapshot or checkpoint")
    return saved


def _domain_of(saved: dict[str, Any], path: Path) -> str:
    domain = saved.get("domain") or ("maze" if "view_size" in saved["config"].get("env", {}) else "bipedal")
    if domain not in DOMAINS:
        raise ValueError(f"{path}: unknown domain {domain!r}; known: {sorted(DOMAINS)}")
    return domain


def load_run(path: str | Path) -> RunDir:
    """The run in ``path``; ``FileNotFoundError`` naming it when it is no run dir.

    Its snapshots are ``checkpoints/update_<NNNNNN>.pt``; a run without any (``checkpoint.keep=false``)
    offers its resume checkpoint ``checkpoint.pt`` at that checkpoint's update count.
    """
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"run dir {path} does not exist")
    snapshots = {int(m.group(1)): p for p in (path / SNAPSHOT_DIR).glob("update_*.pt")
                 if (m := _SNAPSHOT.search(p.name))}
    if snapshots:
        latest = _load(snapshots[max(snapshots)])
    elif (path / "checkpoint.pt").exists():
        latest = _load(path / "checkpoint.pt")
        snapshots = {int(latest.get("updates", latest["state"]["ppo"]["num_updates"])): path / "checkpoint.pt"}
    else:
        raise FileNotFoundError(f"{path} is no run dir: it has neither {SNAPSHOT_DIR}/update_<NNNNNN>.pt nor checkpoint.pt")
    config = latest["config"]
    return RunDir(path, _domain_of(latest, path), str(config["algo"]), int(config["seed"]), config,
                  dict(sorted(snapshots.items())))


def _is_run_dir(path: Path) -> bool:
    return (path / "checkpoint.pt").is_file() or any((path / SNAPSHOT_DIR).glob("update_*.pt"))


def expand_runs(path: str | Path) -> list[Path]:
    """``[path]`` for a run dir; for a sweep dir (``python recipes/... -m``, one run dir per job)
    its run dirs, sorted by name. ``FileNotFoundError`` naming ``path`` when it is neither."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"run dir {path} does not exist")
    if _is_run_dir(path):
        return [path]
    runs = sorted(p for p in path.iterdir() if p.is_dir() and _is_run_dir(p))
    if not runs:
        raise FileNotFoundError(f"{path} is no run dir: it has neither {SNAPSHOT_DIR}/update_<NNNNNN>.pt nor checkpoint.pt, "
                                "nor is it a sweep dir of run dirs")
    return runs


@dataclass
class Student:
    """A trained policy, ready for :func:`traced_rl.eval.heldout.run_episodes`.

    Attributes:
        actor: ``TensorDict -> TensorDict`` writing ``"action"``.
        env_transforms: extra env transforms the actor needs (the LSTM student's primer).
        agent: the domain's agent object (``MazeAgent`` / ``BipedalAgent``).
    """

    updates: int
    actor: Callable
    env_transforms: Callable[[], list] | None
    agent: Any


def load_student(run: RunDir, updates: int | None = None, *, device: str | torch.device = "cpu") -> Student:
    """The student of ``run`` at ``updates`` PPO updates (``None``: the latest snapshot), on
    ``device``. The global torch RNG is left as it was."""
    updates, path = run.snapshot(updates)
    saved = _load(path)
    weights = saved["agent"] if "agent" in saved else saved["state"]["agent"]
    cfg = {**saved["config"], "device": str(device)}
    with torch.random.fork_rng(devices=[]):  # building the net draws initial weights
        if run.domain == "maze":
            from traced_rl.train.maze import build_maze_agent

            agent = build_maze_agent(cfg)
            agent.operator.load_state_dict(weights)
            return Student(updates, agent.actor_step, lambda: [agent.primer()], agent)
        from traced_rl.train.bipedal import build_bipedal_agent

        agent = build_bipedal_agent(cfg)
        agent.module.load_state_dict(weights)
        return Student(updates, agent.actor, None, agent)


def load_buffer(run: RunDir, updates: int | None = None) -> Any:
    """``run``'s level buffer (a :class:`~traced_rl.curriculum.buffer.LevelBuffer`) at the
    snapshot of ``updates`` (``None``: latest); ``None`` for an algorithm without one (DR)."""
    _, path = run.snapshot(updates)
    saved = _load(path)
    state = saved.get("buffer", saved.get("state", {}).get("buffer"))
    if state is None:
        return None
    from traced_rl.train.common import algorithm_spec, make_level_buffer

    buffer = make_level_buffer(run.config, algorithm_spec(run.algo), seed=0)
    buffer.load_state_dict(state)
    return buffer


def top_buffer_levels(run: RunDir, updates: int | None = None, n: int = 16) -> tuple[Any, torch.Tensor] | None:
    """The ``n`` highest-weighted levels of ``run``'s level buffer at ``updates`` (``None``:
    latest) and their replay probabilities (``float[k]``, ``k <= n``, descending); ``None``
    for an algorithm without a buffer (DR) or an empty buffer."""
    buffer = load_buffer(run, updates)
    return None if buffer is None else buffer.top_levels(n)


def read_scalar(run_dir: str | Path, name: str) -> list[tuple[int, float]]:
    """``(PPO update, value)`` rows of one logged metric (the last value per update); ``[]``
    when the run did not log it."""
    path = Path(run_dir) / "metrics" / "scalars" / f"{name}.csv"
    if not path.exists():
        return []
    last: dict[int, float] = {}
    with open(path) as f:
        for row in csv.reader(f):
            if len(row) == 2:  # a line cut short by a crash is skipped
                last[int(float(row[0]))] = float(row[1])
    return sorted(last.items())


def window_mean(rows: list[tuple[int, float]], update: int, window: int) -> float | None:
    """Mean of ``rows``' values (:func:`read_scalar`'s) logged at steps in ``(update - window,
    update]``; ``None`` if there are none. A metric logged once per cycle weighs each cycle."""
    vals = [v for s, v in rows if update - window < s <= update]
    return sum(vals) / len(vals) if vals else None


def scalar_names(run_dir: str | Path, prefix: str = "") -> list[str]:
    """Names of the metrics a run logged under ``prefix`` (e.g. ``"level_buffer/"``)."""
    root = Path(run_dir) / "metrics" / "scalars"
    names = (p.relative_to(root).with_suffix("").as_posix() for p in root.rglob("*.csv"))
    return sorted(n for n in names if n.startswith(prefix))
