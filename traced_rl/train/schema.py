"""The recipes' config schema: every key's type and range, checked before any work.

A schema is a nested ``{key: Key | {key: ...}}`` mapping with the shape of the recipe's YAML
plus, per domain, checks that relate several keys (:class:`Schema`). :meth:`Schema.check`
returns every problem at once, each naming the key, the value and what is allowed::

    MAZE_SCHEMA.check({"updates": "abc", ...})
    # ["updates='abc': must be an int >= 1 (got a str)", ...]

and :meth:`Schema.validate` raises :class:`ConfigError` with all of them. The recipes run it
in a Hydra callback (:class:`traced_rl.train.launch.CheckConfig`), before Hydra makes the
run dir, and the factories (``build_maze_run`` / ``build_bipedal_run``) run it too.

An unknown key names its close matches (difflib: ``collector.num_env`` -> ``collector.num_envs``,
a key in the wrong group -> where it lives) and the keys of its group; :meth:`Schema.unknown`
gives the same text for one dotted key, as the recipes' command line types it.

Booleans are not ints here (``collector.num_envs=true`` is refused), ints are accepted where
a float is asked for, and ``null`` only where the key says what it means (a preset decides).
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from traced_rl.curriculum.config import PRESETS
from traced_rl.curriculum.loop import ALGORITHMS
from traced_rl.precision import check_autocast
from traced_rl.scoring.novelty import COVARIANCES
from traced_rl.scoring.regret import LEVEL_SCORES, REDUCTIONS
from traced_rl.scoring.transition import TRAIN_STEPS
from traced_rl.scoring.value import SCORES

__all__ = ["Key", "Schema", "ConfigError", "COMMON_KEYS", "UNKNOWN_KEY", "flatten"]

_TYPE_NAMES = {int: "an int", float: "a number", bool: "true or false", str: "a string", list: "a list"}
#: what a wrong value is, in the messages
_GOT = {int: "an int", float: "a float", bool: "a bool", str: "a string", list: "a list", tuple: "a list", dict: "a group"}
#: what every unknown key's problem says after its name (how callers tell these problems apart)
UNKNOWN_KEY = "unknown key"


class ConfigError(ValueError):
    """A recipe config with bad values; ``problems`` lists each (key, value and what is allowed)."""

    def __init__(self, problems: Sequence[str]):
        self.problems = list(problems)
        lines = "\n  ".join(self.problems)
        super().__init__(f"bad config ({len(self.problems)} problem{'s' if len(self.problems) > 1 else ''}):\n  {lines}")


@dataclass(frozen=True)
class Key:
    """One config key.

    Args:
        type: ``int``, ``float``, ``bool``, ``str`` or ``list``.
        min, max: the range (inclusive; ``min_open`` / ``max_open`` make that end exclusive).
        choices: the allowed values (for ``str`` keys, or mixed ones such as ``false | thread``).
        null: what ``null`` means, if it is allowed (e.g. ``"the preset decides"``).
        item: the :class:`Key` of each element of a ``list``; ``nonempty`` refuses ``[]``.
        odd: the int must be odd.
        check: a last check, ``value -> problem text | None`` (e.g. a torch device string).
        hint: added to every problem of this key (e.g. what to do instead).
    """

    type: type
    min: float | None = None
    max: float | None = None
    min_open: bool = False
    max_open: bool = False
    choices: tuple | None = None
    null: str | None = None
    item: Key | None = None
    nonempty: bool = False
    odd: bool = False
    check: Callable[[Any], str | None] | None = None
    hint: str = ""

    def allowed(self) -> str:
        """What this key accepts, in words (the end of every error message)."""
        if self.choices is not None:
            text = "one of " + ", ".join(_show(c) for c in self.choices)
        else:
            text = _TYPE_NAMES[self.type]
            if self.type is list and self.item is not None:
                text = f"a {'non-empty ' if self.nonempty else ''}list, each item {self.item.allowed()}"
            if self.odd:
                text = "an odd int"
            ends = []
            if self.min is not None:
                ends.append(f"{'>' if self.min_open else '>='} {_show(self.min)}")
            if self.max is not None:
                ends.append(f"{'<' if self.max_open else '<='} {_show(self.max)}")
            if ends:
                text += " " + " and ".join(ends)
        if self.null is not None:
            text += f", or null ({self.null})"
        return text

    def problem(self, value: Any) -> str | None:
        """``None`` if ``value`` is allowed, else why not (without the key's name)."""
        if value is None:
            return None if self.null is not None else f"must be {self.allowed()} (got null)"
        if self.choices is not None:
            # bools and strings compare by type too: `true` is not "true" and 1 is not True
            if not any(type(value) is type(c) and value == c for c in self.choices):
                return f"must be {self.allowed()}"
            return None
        if not _is(value, self.type):
            return f"must be {self.allowed()} (got {_got(value)})"
        if self.type is float and not math.isfinite(value):
            return f"must be {self.allowed()} (got {value})"
        if self.type in (int, float):
            if self.min is not None and (value < self.min or (self.min_open and value == self.min)):
                return f"must be {self.allowed()}"
            if self.max is not None and (value > self.max or (self.max_open and value == self.max)):
                return f"must be {self.allowed()}"
            if self.odd and value % 2 == 0:
                return f"must be {self.allowed()}"
        if self.type is list:
            if self.nonempty and not value:
                return f"must be {self.allowed()} (got [])"
            if self.item is not None:
                bad = [v for v in value if self.item.problem(v) is not None]
                if bad:
                    return f"must be {self.allowed()} (got {_show(bad[0])} in it)"
        if self.check is not None:
            return self.check(value)
        return None


def _got(value: Any) -> str:
    for kind, name in _GOT.items():
        if type(value) is kind:
            return name
    if isinstance(value, Mapping):
        return "a group"
    return "a list" if isinstance(value, Sequence) else type(value).__name__


def _is(value: Any, kind: type) -> bool:
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is list:  # OmegaConf's ListConfig is a Sequence too
        return isinstance(value, Sequence) and not isinstance(value, str)
    return isinstance(value, kind)


def _show(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    if isinstance(value, str):
        return repr(value)
    return str(value)


def flatten(cfg: Mapping, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists stay values)."""
    out: dict[str, Any] = {}
    for k, v in cfg.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


@dataclass(frozen=True)
class Schema:
    """The keys of one recipe and its checks across keys (each ``cfg -> [problems]``)."""

    domain: str
    keys: Mapping[str, Any]
    cross: tuple[Callable[[Mapping], list[str]], ...] = ()
    # keys added after runs were stored, each with the value that reproduces such a run (a
    # resume of a run without the key takes it, not the recipe's newer default)
    legacy: Mapping[str, Any] = field(default_factory=dict)

    def check(self, cfg: Mapping) -> list[str]:
        """Every problem of ``cfg`` (its ``hydra`` group is ignored): unknown and missing keys,
        bad values, then (only when each key is fine) the checks across keys."""
        problems: list[str] = []
        self._walk(self.keys, {k: v for k, v in cfg.items() if k != "hydra"}, "", problems)
        if not problems:
            for cross in (*COMMON_CROSS, *self.cross):
                problems.extend(cross(cfg))
        return problems

    def validate(self, cfg: Mapping) -> None:
        """Raise :class:`ConfigError` listing every problem of ``cfg``."""
        problems = self.check(cfg)
        if problems:
            raise ConfigError(problems)

    def key(self, dotted: str) -> Key | None:
        node = self._node(dotted)
        return node if isinstance(node, Key) else None

    def has(self, dotted: str) -> bool:
        """``dotted`` names a key or a group of keys (``collector``, ``collector.num_envs``)."""
        return self._node(dotted) is not None

    def flat(self) -> dict[str, Key]:
        """Every key by its dotted name, in the schema's order."""
        return dict(self._leaves(self.keys, ""))

    def unknown(self, dotted: str) -> str | None:
        """``None`` if ``dotted`` names a key or group, else the problem :meth:`check` would give for
        it (its close matches and the keys of the group it is not in)."""
        node: Any = self.keys
        parts = dotted.split(".")
        for i, part in enumerate(parts):
            prefix = ".".join(parts[:i])
            if isinstance(node, Key):  # `updates.x`: a key is not a group (`agent.hidden.0`: an item is fine)
                if node.type is list and all(p.isdigit() for p in parts[i:]):
                    return None
                return f"{dotted}: {UNKNOWN_KEY} ({prefix} is a key, not a group of keys)"
            if part not in node:
                return self._unknown(f"{prefix}." if prefix else "", part, node, rest=parts[i + 1:])
            node = node[part]
        return None

    def _node(self, dotted: str) -> Any:
        node: Any = self.keys
        for part in dotted.split("."):
            if not isinstance(node, Mapping) or part not in node:
                return None
            node = node[part]
        return node

    def _leaves(self, node: Mapping, prefix: str) -> Iterator[tuple[str, Key]]:
        for name, sub in node.items():
            if isinstance(sub, Key):
                yield f"{prefix}{name}", sub
            else:
                yield from self._leaves(sub, f"{prefix}{name}.")

    def _unknown(self, prefix: str, name: str, group: Mapping, rest: Sequence[str] = ()) -> str:
        """``<prefix><name>[.rest]``: unknown in ``group`` (the schema node at ``prefix``)."""
        full = ".".join([f"{prefix}{name}", *rest])
        matches = []
        # a typo in this group (`collector.num_env`, or `colector.num_envs` when the rest exists there)
        for near in difflib.get_close_matches(name, list(group), n=3, cutoff=0.6):
            fixed = ".".join([f"{prefix}{near}", *rest])
            matches.append(fixed if self.has(fixed) else f"{prefix}{near}")
        # a key of another group (`num_envs=8`, `env.num_envs=8`): the same or a close last name
        last = rest[-1] if rest else name
        for dotted in self.flat():
            if dotted not in matches and difflib.SequenceMatcher(None, last, dotted.rsplit(".", 1)[-1]).ratio() >= 0.8:
                matches.append(dotted)
        hint = f"; did you mean {' or '.join(matches[:4])}?" if matches else ""
        where = f"the keys of {prefix.rstrip('.')}" if prefix else "the top-level keys"
        return f"{full}: {UNKNOWN_KEY}{hint} ({where} are {', '.join(group)})"

    def _walk(self, schema: Mapping, cfg: Any, prefix: str, problems: list[str]) -> None:
        if not isinstance(cfg, Mapping):
            problems.append(f"{prefix.rstrip('.')}={_show(cfg)}: must be a group of keys ({', '.join(schema)})")
            return
        for name in cfg:
            if name not in schema:
                problems.append(self._unknown(prefix, name, schema))
        for name, sub in schema.items():
            full = f"{prefix}{name}"
            if name not in cfg:
                problems.append(f"{full}: missing")
            elif isinstance(sub, Mapping):
                self._walk(sub, cfg[name], f"{full}.", problems)
            else:
                why = sub.problem(cfg[name])
                if why is not None:
                    problems.append(f"{full}={_show(cfg[name])}: {why}{f' ({sub.hint})' if sub.hint else ''}")


# ----------------------------------------------------------------------------- shared keys
def _device(value: str) -> str | None:
    try:
        device = torch.device(value)
    except (RuntimeError, ValueError):
        return "must be a torch device (cpu, cuda, cuda:1, mps)"
    if device.type == "cuda" and not torch.cuda.is_available():
        return "asks for CUDA, which this machine's torch cannot use (torch.cuda.is_available() is False)"
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        return f"there are {torch.cuda.device_count()} CUDA devices"
    return None


def _preset(what: str) -> str:
    return f"the preset decides: {what}"


POSITIVE_INT = Key(int, min=1)
COUNT = Key(int, min=0)
UNIT = Key(float, min=0, max=1)

#: the top-level keys and the groups ``loss``, ``optim``, ``level_buffer``, ``scores``,
#: ``novelty``, ``logger`` and ``checkpoint`` (their domain-specific keys are added by each domain)
COMMON_KEYS: dict[str, Any] = {
    "algo": Key(str, choices=tuple(ALGORITHMS)),
    "preset": Key(str, choices=tuple(PRESETS)),
    # updates=0 would train nothing and only rewrite the checkpoint: refused, with what to do instead
    "updates": Key(int, min=1, hint="PPO updates to train up to; to evaluate a run use python -m traced_rl.eval"),
    "seed": COUNT,
    "device": Key(str, check=_device),
    "threads": POSITIVE_INT,
    "resume": Key(str, null="a new run"),
    "time_limit_minutes": Key(float, min=0),
    # bf16: the student's matmuls over all steps and the transition model in bfloat16 (issue 14)
    "precision": Key(str, choices=("fp32", "bf16")),
    "loss": {
        "gamma": Key(float, min=0, max=1, min_open=True),
        "lmbda": UNIT,
        "epochs": POSITIVE_INT,
        "minibatches": POSITIVE_INT,
        "clip_epsilon": Key(float, min=0, min_open=True),
        "clip_value": Key(float, min=0, min_open=True),
        "value_coef": Key(float, min=0),
        "entropy_coef": Key(float, min=0),
        "bootstrap": Key(bool, null=_preset("paper true, reference false")),
    },
    "optim": {
        "lr": Key(float, min=0, min_open=True),
        "adam_eps": Key(float, min=0, min_open=True),
        "max_grad_norm": Key(float, min=0, min_open=True),
    },
    "level_buffer": {
        "capacity": POSITIVE_INT,
        "temperature": Key(float, min=0, min_open=True),
        "staleness_coef": UNIT,
        "replay_prob": Key(float, min=0, max=1, null="the algorithm decides: plr 0.5 (the official PLR⊥ "
                                                       "configs), the others the recipe's p (maze 0.8, "
                                                       "BipedalWalker 0.9)"),
        "min_fill": Key(float, min=0, max=1, min_open=True),
        "num_parents": POSITIVE_INT,
        "replay_draws": Key(str, choices=("episode", "rollout"), null=_preset("reference episode, paper rollout")),
        "defer_admissions": Key(bool),
    },
    "scores": {
        "value_score": Key(str, choices=tuple(SCORES)),
        "alpha": Key(float, min=0),
        "beta": Key(float, min=0),
        "reduction": Key(str, choices=REDUCTIONS, null=_preset("paper mean, reference episode_sum")),
        "level_score": Key(str, choices=LEVEL_SCORES, null=_preset("paper mean, reference last")),
        "atpl_train_steps": Key(str, choices=TRAIN_STEPS, null=_preset("paper batch, reference episode")),
        "atpl_background": Key(object, choices=(False, "thread", "process")),
        "atpl_bfloat16": Key(bool),
        "atpl_fused_adamw": Key(bool),
    },
    "novelty": {
        "weight": UNIT,
        "components": POSITIVE_INT,
        "covariance": Key(str, choices=COVARIANCES),
        "reg_covar": Key(float, min=0, min_open=True),
        "window": POSITIVE_INT,
        "pairs_per_level": POSITIVE_INT,
    },
    "eval": {
        "interval": Key(int, min=0),
        "episodes": POSITIVE_INT,
        "deterministic": Key(bool),
    },
    "logger": {
        "backend": Key(str, choices=("wandb", "csv", "none")),
        "mode": Key(str, choices=("offline", "online")),
        "project": Key(str),
    },
    "checkpoint": {
        "interval": Key(int, min=0),
        "keep": Key(bool),
    },
}


def _precision_runs_here(cfg: Mapping) -> list[str]:
    """bfloat16 only where the device runs it natively (:mod:`traced_rl.precision`)."""
    asked = [key for key, on in (("precision=bf16", cfg.get("precision") == "bf16"),
                                 ("scores.atpl_bfloat16=true", cfg["scores"].get("atpl_bfloat16") is True)) if on]
    if not asked:
        return []
    try:
        check_autocast(torch.bfloat16, cfg["device"], ", ".join(asked))
    except ValueError as err:
        return [str(err)]
    return []


#: checks across keys that every recipe runs
COMMON_CROSS: tuple[Callable[[Mapping], list[str]], ...] = (_precision_runs_here,)


def merge_keys(base: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``extra``'s keys added (groups merged key by key)."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in base.items()}
    for name, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(name), Mapping):
            out[name].update(value)
        else:
            out[name] = value
    return out


def divides_num_envs(cfg: Mapping) -> list[str]:
    """``level_buffer.num_parents`` must divide ``collector.num_envs`` for the editing algorithms."""
    n, parents = cfg["collector"]["num_envs"], cfg["level_buffer"]["num_parents"]
    if ALGORITHMS[cfg["algo"]].editor and n % parents:
        return [f"level_buffer.num_parents={parents}: must divide collector.num_envs ({n}) for algo={cfg['algo']} "
                f"(each parent gets num_envs / num_parents children)"]
    return []
