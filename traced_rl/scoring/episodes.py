"""Episodes inside a collected ``[N, T]`` batch, and reductions over them.

A TorchRL collector (or ``env.rollout``) returns ``N`` rows of ``T`` steps; each row
holds consecutive episodes of one env slot. Scores are defined per *episode* and then
per *level*, so everything here works on "segments": the maximal runs of steps of one
episode inside one row.

The rule for episodes cut by the batch (documented in ``docs/scores.md``):

* a segment is **complete** when it both starts and ends inside the batch: its last step
  has ``("next", "done")`` (terminated *or* truncated: a time-limit end is an end) and its
  first step is an episode start;
* the first step of a row counts as an episode start unless the batch carries
  ``is_init`` (TorchRL's ``InitTracker``), which then decides; the UED loop loads fresh
  levels before every rollout, so its rows always start episodes;
* only complete segments are scored, as in JaxUED and the official code; a level with no
  complete episode in the batch gets no score at all (it is absent from the output).

All reductions are scatter ops over the flattened batch: no Python loop over episodes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["Episodes", "MissingKeyError", "find_episodes", "check_finite", "per_level_mean", "per_level_last"]


class MissingKeyError(KeyError):
    """A batch lacks an entry a score needs (a ``KeyError`` with a readable message)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


@dataclass
class Episodes:
    """Segment bookkeeping of one ``[N, T]`` batch (``S`` segments in row-major order).

    Attributes:
        segment: ``int64[N, T]`` segment id of every step.
        position: ``int64[N, T]`` index of the step inside its segment.
        length: ``int64[S]`` steps per segment.
        level_id: ``int64[S]`` level of each segment (its first step's ``level_id``).
        complete: ``bool[S]`` the segment starts and ends inside the batch.
        row: ``int64[S]`` batch row of each segment.
        start: ``int64[S]`` time index of each segment's first step.
    """

    segment: torch.Tensor
    position: torch.Tensor
    length: torch.Tensor
    level_id: torch.Tensor
    complete: torch.Tensor
    row: torch.Tensor
    start: torch.Tensor

    @property
    def num_segments(self) -> int:
        return self.length.shape[0]

    def mean(self, values: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-segment mean of ``values`` (``[N, T]``), over the steps where ``mask`` holds.

        Returns ``float[S]``; a segment with no masked step gets 0.
        """
        total = self.sum(values if mask is None else values * mask)
        count = self.length.to(total.dtype) if mask is None else self.sum(mask.to(total.dtype))
        return torch.where(count > 0, total / count.clamp_min(1), torch.zeros_like(total))

    def sum(self, values: torch.Tensor) -> torch.Tensor:
        """Per-segment sum of ``values`` (``[N, T]``), ``[S]``."""
        out = torch.zeros(self.num_segments, dtype=values.dtype, device=values.device)
        return out.index_add_(0, self.segment.reshape(-1), values.reshape(-1))

    def broadcast(self, per_segment: torch.Tensor) -> torch.Tensor:
        """Spread a per-segment value ``[S, ...]`` back to its steps, ``[N, T, ...]``."""
        return per_segment[self.segment]


def _get(batch: TensorDictBase, key: NestedKey) -> torch.Tensor:
    value = batch.get(key, None)
    if value is None:
        raise MissingKeyError(f"the batch has no {key!r} entry; keys: {sorted(map(str, batch.keys(True, True)))}")
    return value


def _per_step(batch: TensorDictBase, key: NestedKey) -> torch.Tensor:
    """``batch[key]`` as ``[N, T]``, dropping a trailing singleton feature dim."""
    value = _get(batch, key)
    if value.dim() == 3 and value.shape[-1] == 1:
        value = value.squeeze(-1)
    if tuple(value.shape) != tuple(batch.shape):
        raise ValueError(f"{key!r} must have shape [N, T] or [N, T, 1] = {tuple(batch.shape)}, "
                         f"got {tuple(value.shape)}")
    return value


def check_finite(name: NestedKey, value: torch.Tensor) -> None:
    """Raise ``ValueError`` if a floating tensor holds NaN or inf."""
    if value.is_floating_point() and not bool(torch.isfinite(value).all()):
        bad = (~torch.isfinite(value)).nonzero()[:5].tolist()
        raise ValueError(f"{name!r} has NaN or inf values (first at indices {bad})")


def find_episodes(
    batch: TensorDictBase,
    *,
    done_key: NestedKey = ("next", "done"),
    level_id_key: NestedKey = "level_id",
    is_init_key: NestedKey = "is_init",
) -> Episodes:
    """Segment a collected batch into episodes (see the module docstring for the rule).

    Args:
        batch: a ``[N, T]`` tensordict with ``done_key`` and ``level_id_key``.
    """
    if batch.batch_dims != 2:
        raise ValueError(f"scores need a [N, T] batch (envs x time), got batch shape {tuple(batch.shape)}")
    n, t = batch.shape
    done = _per_step(batch, done_key).bool()
    level_id = _per_step(batch, level_id_key).long()
    is_init = batch.get(is_init_key, None)
    dev = done.device

    first = torch.zeros(n, t, dtype=torch.bool, device=dev)  # first step of each segment
    first[:, 0] = True
    first[:, 1:] = done[:, :-1]
    # a segment after a done starts an episode; a row's first segment does unless is_init says no
    true_start = first.clone()
    if is_init is not None:
        true_start[:, 0] = _per_step(batch, is_init_key).bool()[:, 0]
    segment = first.reshape(-1).cumsum(0).reshape(n, t) - 1
    num = int(segment[-1, -1]) + 1
    flat_first = first.reshape(-1)
    start_index = flat_first.nonzero().squeeze(-1)  # flat index of each segment's first step
    length = torch.zeros(num, dtype=torch.int64, device=dev).index_add_(
        0, segment.reshape(-1), torch.ones(n * t, dtype=torch.int64, device=dev)
    )
    last_index = start_index + length - 1
    complete = true_start.reshape(-1)[start_index] & done.reshape(-1)[last_index]
    steps = torch.arange(n * t, device=dev)
    position = (steps - start_index[segment.reshape(-1)]).reshape(n, t)
    return Episodes(
        segment=segment,
        position=position,
        length=length,
        level_id=level_id.reshape(-1)[start_index],
        complete=complete,
        row=start_index // t,
        start=start_index % t,
    )


def per_level_mean(level_id: torch.Tensor, values: torch.Tensor, mask: torch.Tensor,
                   extra: dict[str, tuple[torch.Tensor, str]] | None = None) -> TensorDict:
    """Average per-episode ``values`` by level over the episodes where ``mask`` holds.

    Args:
        level_id: ``int64[S]``; values: ``float[S]``; mask: ``bool[S]``.
        extra: more per-episode tensors to reduce per level, ``name -> (values[S], "mean" | "amax")``.

    Returns:
        A ``[L]`` tensordict sorted by ``level_id`` with ``level_id``, ``score`` (mean of
        ``values``) and ``num_episodes``, plus the ``extra`` entries; levels without a
        masked episode are absent.
    """
    return _per_level(level_id, values, mask, extra, last=False)


def per_level_last(level_id: torch.Tensor, values: torch.Tensor, mask: torch.Tensor,
                   extra: dict[str, tuple[torch.Tensor, str]] | None = None) -> TensorDict:
    """Like :func:`per_level_mean`, but a level gets the value of its **last** masked
    episode in segment order (row-major: the highest segment id), and so do the
    ``extra`` entries marked ``"mean"``; ``"amax"`` entries stay maxima and
    ``num_episodes`` stays the count.

    This is the official code's rule (spec §1.4 step 5): it walks the workers one by one,
    overwriting a level's score after every episode, so the last one wins.
    """
    return _per_level(level_id, values, mask, extra, last=True)


def _per_level(level_id: torch.Tensor, values: torch.Tensor, mask: torch.Tensor,
               extra: dict[str, tuple[torch.Tensor, str]] | None, last: bool) -> TensorDict:
    ids = level_id[mask]
    vals = values[mask]
    levels, inverse = torch.unique(ids, sorted=True, return_inverse=True)
    num = levels.shape[0]
    count = torch.zeros(num, dtype=torch.int64, device=vals.device).index_add_(0, inverse, torch.ones_like(inverse))
    if last:
        # masking keeps segment order, so the last episode is the largest masked index
        order = torch.arange(ids.shape[0], device=ids.device)
        pick = torch.full((num,), -1, dtype=torch.int64, device=ids.device).scatter_reduce_(
            0, inverse, order, "amax")

    def reduce(v: torch.Tensor) -> torch.Tensor:
        if last:
            return v[pick]
        total = torch.zeros(num, dtype=v.dtype, device=v.device).index_add_(0, inverse, v)
        return total / count.clamp_min(1).to(v.dtype)

    out = {"level_id": levels, "score": reduce(vals), "num_episodes": count}
    for name, (v, how) in (extra or {}).items():
        v = v[mask]
        if how == "mean":
            out[name] = reduce(v)
        else:
            init = torch.full((num,), float("-inf"), dtype=v.dtype, device=v.device)
            out[name] = init.scatter_reduce_(0, inverse, v, how)
    return TensorDict(out, batch_size=[num], device=vals.device)
