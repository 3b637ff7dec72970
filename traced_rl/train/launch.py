"""From Hydra's composed config to a checked one, a run dir and (on resume) the saved state.

    launch = prepare_from_hydra(cfg, MAZE_SCHEMA)   # in the recipe's main
    with launch.guard():                            # a failed start leaves no empty run dir
        run = build_maze_run(launch.config)
        if launch.state is not None:
            load_run_state(run, launch.state)

What the recipes' command line means here:

* ``resume=runs/x`` continues that run with **its own stored config** (the checkpoint's).
  Keys that may change on a resume (:data:`RESUME_MAY_CHANGE`: ``updates``, ``eval``,
  ``logger``, ``checkpoint``, ``threads``, ``device``, ``time_limit_minutes``, and
  ``collector.fused`` and BipedalWalker's ``env.workers`` / ``env.backend`` /
  ``env.ray_address``, which give the same batches) take the
  command line's value; any other key given on the command line must equal the stored one,
  or the start is refused, naming the key, both values and the keys of this recipe that may
  change (:func:`resume_may_change`). A resume whose run already has its ``updates`` does
  nothing, says so and leaves no ``hydra/resume_<time>/`` behind (:meth:`Launch.discard_start`).
* ``resume=auto`` continues the run in ``hydra.run.dir`` if it holds a checkpoint (a fixed
  run dir, as a cluster job that is requeued), else the latest run of the same algo and seed
  under the default ``runs/<algo>_seed<seed>_*`` (``runs/bipedal_...`` for BipedalWalker),
  else starts a new run.
* Every key is checked against the recipe's :class:`~traced_rl.train.schema.Schema`
  before any work, in a Hydra callback (:class:`CheckConfig`) that runs before Hydra makes the
  run dir (a key the command line names and the schema lacks is refused even before Hydra
  composes: :mod:`traced_rl.train.command_line`).

The YAML of each recipe wires this up: ``hydra.run.dir`` goes through the ``traced_run_dir``
resolver (a resumed run stays in its own dir), ``hydra.output_subdir`` through
``traced_output_subdir`` (a resume's Hydra files go to ``hydra/resume_<time>/`` and leave
the run's own ``hydra/`` alone), and ``hydra.callbacks.check`` is :class:`CheckConfig`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from traced_rl.curriculum.loop import ALGORITHMS
from traced_rl.train.checkpoint import read_checkpoint
from traced_rl.train.command_line import hydra_help, keys_hint, load_schema, recipe_command
from traced_rl.train.run_lock import (
    EXIT_IN_USE,
    LOCK_NAME,
    RunDirInUse,
    hold_run_dir,
    run_dir_holder,
)
from traced_rl.train.schema import UNKNOWN_KEY, ConfigError, Schema, flatten

__all__ = ["Launch", "prepare", "prepare_from_hydra", "CheckConfig", "RESUME_MAY_CHANGE", "resume_may_change",
           "latest_run", "setup_logging", "resume_command", "thread_warning"]

log = logging.getLogger("traced_rl")

#: top-level keys and groups whose values may differ between a run and its resume (of any
#: recipe: the env.* ones are BipedalWalker's)
RESUME_MAY_CHANGE = ("updates", "resume", "eval", "logger", "checkpoint", "threads", "device", "time_limit_minutes",
                     "collector.fused", "env.workers", "env.backend", "env.ray_address")


def _may_change(key: str) -> bool:
    return key in RESUME_MAY_CHANGE or key.split(".")[0] in RESUME_MAY_CHANGE


def resume_may_change(schema: Schema) -> tuple[str, ...]:
    """The keys and groups of :data:`RESUME_MAY_CHANGE` that ``schema``'s recipe has (what a
    refused resume names: the maze recipe has no ``env.workers``)."""
    return tuple(k for k in RESUME_MAY_CHANGE if schema.has(k))


# ----------------------------------------------------------------------------- run dirs
def latest_run(prefix: str | Path) -> Path | None:
    """The run dir named ``<prefix><anything>`` with the newest ``checkpoint.pt``, if any
    (``prefix`` e.g. ``runs/traced_seed0_``)."""
    prefix = Path(prefix)
    parent = prefix.parent
    if not parent.is_dir():
        return None
    found = [d for d in parent.iterdir() if d.name.startswith(prefix.name) and (d / "checkpoint.pt").is_file()]
    return max(found, key=lambda d: (d / "checkpoint.pt").stat().st_mtime) if found else None


def _run_dir(resume: str | None, prefix: str, stamp: str) -> str:
    """``hydra.run.dir``: the resumed run's dir, or ``<prefix><stamp>`` for a new one."""
    if resume is None:
        return f"{prefix}{stamp}"
    if resume == "auto":
        found = latest_run(prefix)
        return str(found) if found is not None else f"{prefix}{stamp}"
    return str(resume)


def _output_subdir(resume: str | None, run_dir: str, stamp: str) -> str:
    """``hydra.output_subdir``: ``hydra`` for a new run, ``hydra/resume_<stamp>`` for a resume."""
    if resume is None or (resume == "auto" and not (Path(run_dir) / "checkpoint.pt").is_file()):
        return "hydra"
    return f"hydra/resume_{stamp}"


def _sweep_subdir(algo: str, seed: int, others: str) -> str:
    """``hydra.sweep.subdir``: ``<algo>_seed<seed>``, then the job's other overrides (Hydra's
    ``override_dirname`` without the keys a resume may change), so a relaunched sweep finds
    each job's run dir again and two jobs never share one."""
    return f"{algo}_seed{seed}" + (f"_{others}" if others else "")


#: minutes a cluster job gets beyond the recipe's time_limit_minutes: the last cycle (an
#: evaluation included), the checkpoint and the start-up (imports, a resume's load)
JOB_MARGIN_MINUTES = 10


def _job_minutes(limit: float | str | None) -> int:
    """A launcher's ``timeout_min``: ``time_limit_minutes`` + :data:`JOB_MARGIN_MINUTES`, so the
    run stops, checkpoints and exits 0 before the scheduler kills it."""
    minutes = float(limit or 0)
    if minutes <= 0:
        raise ValueError("time_limit_minutes must be > 0 with this launcher: the job's timeout_min is "
                         f"time_limit_minutes + {JOB_MARGIN_MINUTES}, so the run checkpoints before the scheduler "
                         "stops it (e.g. time_limit_minutes=230 for a 4 h partition)")
    return int(-(-minutes // 1)) + JOB_MARGIN_MINUTES


for _name, _fn in (("traced_run_dir", _run_dir), ("traced_output_subdir", _output_subdir),
                   ("traced_sweep_subdir", _sweep_subdir), ("traced_job_minutes", _job_minutes),
                   ("traced_help", hydra_help)):  # hydra.help.template: --help from the schema
    if not OmegaConf.has_resolver(_name):
        OmegaConf.register_new_resolver(_name, _fn)


# ----------------------------------------------------------------------------- the launch
@dataclass
class Launch:
    """A checked start: the config to build the run from, where it lives, what it continues.

    Attributes:
        config: the effective config (for a resume: the stored one plus the allowed changes).
        run_dir: the run dir (Hydra has made it by the time the recipe's main runs).
        state: the checkpoint's state to load into the run (``None`` for a new run).
        updates_done: PPO updates the resumed run has (0 for a new run).
        changed: ``{key: (stored, new)}`` of a resume's changed keys.
        start_files: where Hydra wrote this resume's files (``<run dir>/hydra/resume_<time>``),
            if known.
        metric_sizes: ``{metric CSV: bytes}`` when the checkpoint was written, what
            :func:`~traced_rl.train.logging.trim_metrics` cuts the files back to (``None``:
            a new run, or a checkpoint from before it recorded them).
    """

    config: dict
    run_dir: Path
    state: dict | None = None
    updates_done: int = 0
    changed: dict[str, tuple[Any, Any]] = field(default_factory=dict)
    start_files: Path | None = None
    metric_sizes: dict[str, int] | None = None

    @property
    def resumed(self) -> bool:
        return self.state is not None

    @property
    def nothing_to_do(self) -> bool:
        """A resume whose ``updates`` the run has already reached."""
        return self.resumed and self.config["updates"] <= self.updates_done

    def describe(self) -> str:
        """One line for the log: what starts, where (or that there is nothing to do)."""
        if not self.resumed:
            return f"run dir: {self.run_dir} (new run: algo={self.config['algo']} seed={self.config['seed']})"
        if self.nothing_to_do:
            return (f"run dir: {self.run_dir}: nothing to do, the run has {self.updates_done} updates already "
                    f"(updates={self.config['updates']}); pass updates=<more than {self.updates_done}> to continue it")
        changes = ", ".join(f"{k} {_brief(a)} -> {_brief(b)}" for k, (a, b) in self.changed.items())
        return (f"run dir: {self.run_dir} (resuming at update {self.updates_done} of {self.config['updates']}, "
                f"with the run's stored config{'; changed: ' + changes if changes else ''})")

    def discard_start(self) -> None:
        """Remove this resume's Hydra files (``hydra/resume_<time>/``): for a start that does
        nothing, so that repeating it leaves the run dir as it was."""
        files = self.start_files
        if files is None or not self.resumed:
            return
        hydra_dir = (self.run_dir / "hydra").resolve()
        # only a resume_<time>/ dir of this run's hydra/: never the run's own hydra/ or anything else
        if files.resolve().parent == hydra_dir and files.name.startswith("resume_") and files.is_dir():
            shutil.rmtree(files, ignore_errors=True)

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """Hold the run dir for the body (:func:`~traced_rl.train.run_lock.hold_run_dir`):
        if another process trains in it, this start's Hydra files go
        (:meth:`discard_start`), the error names the holder, and the recipe exits with
        status :data:`~traced_rl.train.run_lock.EXIT_IN_USE` (75), touching nothing else."""
        with contextlib.ExitStack() as stack:
            try:
                stack.enter_context(hold_run_dir(self.run_dir))
            except RunDirInUse as err:
                self.discard_start()
                log.error("%s", err)
                raise SystemExit(EXIT_IN_USE) from None
            yield

    @contextlib.contextmanager
    def guard(self) -> Iterator[None]:
        """If the body fails and the run dir holds nothing but what Hydra wrote at the start
        (``hydra/``, the ``.log`` file), remove it: a failed start leaves no empty run dir."""
        try:
            yield
        except BaseException:
            if not self.resumed and _only_hydra_files(self.run_dir):
                logging.shutdown()  # Hydra's file handler holds the .log open
                shutil.rmtree(self.run_dir, ignore_errors=True)
                print(f"removed the run dir {self.run_dir}: the run failed before writing anything", file=sys.stderr)
            raise


def _brief(value: Any) -> str:
    return "null" if value is None else str(value)


def _only_hydra_files(run_dir: Path) -> bool:
    if not run_dir.is_dir():
        return False
    for entry in run_dir.iterdir():
        if entry.name in ("hydra", LOCK_NAME) or (entry.is_file() and entry.suffix == ".log"):
            continue
        if entry.is_dir() and not any(entry.rglob("*")):  # an empty metrics/ or checkpoints/
            continue
        return False
    return True


def override_keys(overrides: Sequence[str]) -> list[str]:
    """The config keys that command-line ``overrides`` set (``+a.b=1`` -> ``a.b``)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return [o.key_or_group for o in OverridesParser.create().parse_overrides(list(overrides))]


def _set(cfg: dict, dotted: str, value: Any) -> None:
    *groups, last = dotted.split(".")
    node = cfg
    for g in groups:
        node = node.setdefault(g, {})
    node[last] = value


def _get(cfg: Mapping, dotted: str, default: Any = KeyError) -> Any:
    node: Any = cfg
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            if default is KeyError:
                raise KeyError(dotted)
            return default
        node = node[part]
    return node


_MISSING = object()


def prepare(composed: Mapping, overrides: Sequence[str], run_dir: str | Path, schema: Schema) -> Launch:
    """Check a start and work out what it is (see the module docstring).

    Args:
        composed: the recipe's config as Hydra composed it, without the ``hydra`` group.
        overrides: the command line's task overrides (``["algo=accel", "updates=200"]``).
        run_dir: the run dir Hydra resolved (``hydra.run.dir``).
        schema: the recipe's schema.

    Raises :class:`~traced_rl.train.schema.ConfigError` (bad values, or a resume that changes
    a key it may not, each named), ``FileNotFoundError`` / ``ValueError`` for a missing or
    corrupt checkpoint (naming what is left).
    """
    composed = OmegaConf.to_container(composed, resolve=True) if isinstance(composed, DictConfig) else dict(composed)
    composed.pop("hydra", None)
    run_dir = Path(run_dir)
    resume = composed.get("resume")
    if resume is None or (resume == "auto" and not (run_dir / "checkpoint.pt").is_file()):
        if resume == "auto":
            composed["resume"] = None
        schema.validate(composed)
        return Launch(composed, run_dir)
    if not isinstance(resume, str):
        raise ConfigError([f"resume={resume!r}: must be a run dir, auto, or null"])
    resume_dir = run_dir if resume == "auto" else Path(resume)
    if resume_dir.resolve() != run_dir.resolve():
        raise ConfigError([f"resume={resume} but hydra.run.dir={run_dir}: a resumed run continues in its own dir "
                           f"(leave hydra.run.dir out)"])
    if not resume_dir.is_dir():
        raise ConfigError([f"resume={resume}: no such run dir"])
    saved = read_checkpoint(resume_dir / "checkpoint.pt")
    if saved.get("domain", schema.domain) != schema.domain:
        raise ConfigError([f"resume={resume}: that is a {saved['domain']} run, this recipe trains {schema.domain}"])
    stored = flatten(saved["config"])
    mine = flatten(composed)
    given = set(override_keys(overrides))
    effective: dict = {}
    changed: dict[str, tuple[Any, Any]] = {}
    refused = []
    for key, value in mine.items():
        old = stored.get(key, _MISSING)
        if old is _MISSING:  # a key newer than the run: the value the run had in effect, else this start's
            _set(effective, key, schema.legacy[key] if key in schema.legacy and key not in given else value)
            continue
        if key in given and value != old:
            if _may_change(key):
                if key != "resume":
                    changed[key] = (old, value)
                _set(effective, key, value)
                continue
            refused.append(f"{key}={_brief(value)}: the run has {key}={_brief(old)}; a resume may change only "
                           f"{', '.join(resume_may_change(schema))} (start a new run for another {key})")
            continue
        _set(effective, key, old)
    # groups given whole (`eval={...}`) or keys the run has and this version dropped
    for key, old in stored.items():
        if _get(effective, key, _MISSING) is _MISSING and key in schema_keys(schema):
            _set(effective, key, old)
    if refused:
        raise ConfigError(refused)
    effective["resume"] = str(resume_dir)
    schema.validate(effective)
    return Launch(effective, resume_dir, state=saved["state"], updates_done=int(saved.get("updates", 0)),
                  changed=changed, metric_sizes=saved.get("metric_sizes"))


def schema_keys(schema: Schema) -> set[str]:
    return set(schema.flat())


def prepare_from_hydra(cfg: DictConfig, schema: Schema) -> Launch:
    """:func:`prepare` with the overrides and the run dir of the running Hydra job; if it
    fails, a run dir with nothing but Hydra's files is removed."""
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    if cfg.get("resume") is not None:  # never remove a dir that a resume points at
        launch = prepare(cfg, list(hc.overrides.task), run_dir, schema)
        if launch.resumed and hc.output_subdir is not None:
            launch.start_files = run_dir / hc.output_subdir
        return launch
    with Launch({}, run_dir).guard():  # in a sweep (-m) the jobs' dirs exist before this check
        return prepare(cfg, list(hc.overrides.task), run_dir, schema)


class CheckConfig(Callback):
    """Hydra callback (``hydra.callbacks.check``): checks the start before Hydra makes the run
    dir; a bad one exits with status 2 and the problems on stderr, and no run dir is made; a
    run dir that another process trains in, with status 75 (:mod:`~traced_rl.train.run_lock`),
    before Hydra writes its files into it.

    Args:
        schema: ``"module:NAME"`` of the recipe's :class:`~traced_rl.train.schema.Schema`.
    """

    def __init__(self, schema: str) -> None:
        self.schema = schema

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        task = OmegaConf.to_container(config, resolve=False)
        task.pop("hydra", None)
        try:
            task = OmegaConf.to_container(OmegaConf.create(task), resolve=True)
            prepare(task, list(config.hydra.overrides.task), str(config.hydra.run.dir), load_schema(self.schema))
            if (holder := run_dir_holder(config.hydra.run.dir)) is not None:  # before Hydra writes into it
                raise RunDirInUse(Path(config.hydra.run.dir), holder)
        except RunDirInUse as err:
            print(f"error: {err}", file=sys.stderr)
            raise SystemExit(EXIT_IN_USE) from None
        except (ConfigError, FileNotFoundError, ValueError) as err:
            unknown = isinstance(err, ConfigError) and any(f": {UNKNOWN_KEY}" in p for p in err.problems)
            print(f"error: {err}" + (f"\n{keys_hint()}" if unknown else ""), file=sys.stderr)
            raise SystemExit(2) from None


# ----------------------------------------------------------------------------- the console
def thread_warning(config: Mapping) -> str | None:
    """A warning when ``threads`` > 1 would oversubscribe this machine, else ``None``.

    The run's busy threads are ``threads`` in the main process, and as many again in the
    transition-model worker when it is a process (TRACED, ACCEL+ATPL); the cores are the ones
    this process may use, and what else keeps them busy is the 1-minute load average. On the
    2-core VMs two runs side by side with ``threads=2`` each took 41 s per update instead of
    3.4-4.3 s with one thread each (docs/benchmarks.md), so this is worth saying."""
    threads = int(config["threads"])
    if threads <= 1:
        return None
    worker = bool(ALGORITHMS[config["algo"]].alpha) and config["scores"].get("atpl_background") == "process"
    busy = threads * (2 if worker else 1)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    if busy + load <= cores + 0.5:
        return None
    return (f"threads={threads}: this run keeps {busy} threads busy{' (main + transition-model worker)' if worker else ''}"
            f" on {cores} CPU cores with a load of {load:.1f} already; oversubscribed, torch's threads wait for each "
            f"other (two 2-thread runs on 2 cores: 12x slower per update, docs/benchmarks.md). threads=1 is faster here")


def setup_logging() -> None:
    """What the console shows also goes to the run's log file (Hydra's job logging): our
    messages and warnings; TorchRL's own lines lose their colour codes and, unless
    ``RL_LOGGING_LEVEL`` says otherwise, its INFO chatter."""
    logging.captureWarnings(True)
    torchrl_log = logging.getLogger("torchrl")
    for handler in list(torchrl_log.handlers):
        torchrl_log.removeHandler(handler)
    torchrl_log.propagate = True  # through Hydra's handlers: console and the .log file, no colours
    if "RL_LOGGING_LEVEL" not in os.environ:
        torchrl_log.setLevel(logging.WARNING)


def resume_command(run_dir: str | Path) -> str:
    """``python <this recipe> resume=<run_dir>``: how to continue a run."""
    return f"{recipe_command()} resume={run_dir}"
