"""Level sources: where a level env's auto-reset takes the next level of a slot from.

By default a level env's auto-reset after ``done`` restarts the *same* level in that slot
("AutoReplay"). The official ACCEL / TRACED runner does something else in replay
rollouts: whenever a worker's episode ends it draws a *new* level from the buffer and
loads it (spec §3.1, §9 item 9). A level source makes the env do that::

    with use_level_source(env, source):            # env: MazeEnv, BipedalLevelEnv,
        batch = env.rollout(256, policy,            # ParallelBipedalEnv, or a
                            break_when_any_done=False,  # TransformedEnv around one
                            auto_reset=False)

Inside the block every partial reset that TorchRL's auto-reset issues (a ``_reset`` mask,
no ``levels``) asks ``source.draw(k)`` for the ``k`` slots that ended, in flat slot order,
and loads what it returns; explicit ``env.reset(levels=...)`` calls are untouched. The
hook sits in the env's own ``reset``, so ``env.rollout`` and TorchRL collectors (which
both auto-reset through ``step_and_maybe_reset``) behave alike, and every step's
``level_id`` names the level it was played on.

A source is anything with ``draw(n) -> (levels[n], level_ids int64[n])``;
:class:`~traced_rl.curriculum.replay.BufferLevelSource` draws from a level buffer by
Task Priority.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Protocol, runtime_checkable

import torch
from torchrl.envs import TransformedEnv

__all__ = ["LevelSource", "use_level_source", "level_env"]


@runtime_checkable
class LevelSource(Protocol):
    """What an env's auto-reset asks for the next levels."""

    def draw(self, n: int) -> tuple[Any, torch.Tensor]:
        """``n`` levels for ``n`` slots that just ended, with their ids (``int64[n]``)."""
        ...


def level_env(env):
    """The level env under any number of TorchRL wrappers (``TransformedEnv.base_env``)."""
    base = env
    # isinstance, not hasattr: a ParallelEnv forwards unknown attributes to its workers
    while not hasattr(type(base), "level_source") and isinstance(base, TransformedEnv):
        base = base.base_env
    if not hasattr(type(base), "level_source"):
        raise TypeError(f"{type(env).__name__} has no level env that takes a level source")
    return base


@contextmanager
def use_level_source(env, source: LevelSource | None) -> Iterator[None]:
    """Within the block, the auto-resets of ``env`` load levels drawn from ``source``
    (``None``: AutoReplay, the default). The previous source is restored on exit."""
    if source is not None and not isinstance(source, LevelSource):
        raise TypeError(f"a level source needs a draw(n) method, got {type(source).__name__}")
    base = level_env(env)
    previous = base.level_source
    base.level_source = source
    try:
        yield
    finally:
        base.level_source = previous


def draw_levels(source: LevelSource, n: int, check) -> tuple[Any, torch.Tensor]:
    """``source.draw(n)`` checked: ``n`` levels and ``int64[n]`` ids (``check`` validates
    the levels for the env and raises ``ValueError`` naming the problem)."""
    levels, level_ids = source.draw(n)
    level_ids = torch.as_tensor(level_ids)
    if level_ids.dtype != torch.int64 or level_ids.shape != (n,):
        raise ValueError(f"level source {type(source).__name__} returned level_ids of "
                         f"{level_ids.dtype} {tuple(level_ids.shape)} for {n} slots; need int64 ({n},)")
    try:
        return check(levels, level_ids)
    except ValueError as err:
        raise ValueError(f"level source {type(source).__name__} returned levels this env cannot load: {err}") from err
