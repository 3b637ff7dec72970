"""Co-Learnability: how much replaying some levels lowered the difficulty of the next ones.

Both variants are driven by the buffer the same way: every time a slot's difficulty is
written, :meth:`on_score` hears the old and new values; once per replay cycle, after the
PPO update and the re-scoring of the replayed levels, :meth:`end_cycle` computes that
cycle's Co-Learnability and credits it. They write ``sampler.co_learnability`` (raw; the
sampler ranks by ``difficulty + β·co_learnability``).

**Paper** (Definition 3). Index replay cycles by ``k``; ``T_k`` = the levels replayed at
``k``; ``TD(j, k)`` = ``j``'s latest difficulty at ``k``. When cycle ``k+1``'s replayed
levels ``j ∈ T_{k+1}`` are re-scored, their ``TD(j, k)`` is the value being overwritten
and ``TD(j, k+1)`` the new one, so

    CL_i(k) = 1/|T_{k+1}| · Σ_{j ∈ T_{k+1}} [TD(j, k) − TD(j, k+1)]     for every i ∈ T_k,

computed at the end of cycle ``k+1`` and first used to rank at cycle ``k+2``. A level
keeps its latest ``CL_i`` until it is credited again; a level that was evicted in the
meantime is skipped (levels are tracked by id, not slot). New levels and children are not
in ``T``: only re-scores of *replayed* levels count.

**Reference** (spec §2.3, the official code). ``Ch_k`` = every slot whose difficulty was
written since the last call (replayed, new and edited levels alike). For ``j ∈ Ch_k``,
``d_j = prev_j − current_j`` with ``prev_j`` the slot's score at its previous call (0 for
a never-used slot, and then ``d_j = 0``; the history is *not* reset when the slot gets a
new level); then ``prev_j ← current_j``. ``CL_k = mean_j d_j`` is *added* to the slots of
``Ch_{k−1}`` (whatever level holds them now), and a slot's accumulated value is dropped
when it is re-scored.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from traced_rl.curriculum.sampler import TaskPrioritySampler

__all__ = ["PaperCoLearnability", "ReferenceCoLearnability", "make_colearnability"]


def _stats(diffs: torch.Tensor) -> dict[str, float]:
    if diffs.numel() == 0:
        return {"cl": 0.0, "num_diffs": 0}
    return {"cl": float(diffs.mean()), "num_diffs": int(diffs.numel()), "diff_mean": float(diffs.mean()),
            "diff_max": float(diffs.max()), "diff_min": float(diffs.min()),
            "diff_std": float(diffs.std(unbiased=False))}


class PaperCoLearnability:
    """Definition 3 of the paper (see the module docstring)."""

    reset_on_rescore = False

    def __init__(self) -> None:
        self._diffs: list[torch.Tensor] = []
        self._current_ids: list[torch.Tensor] = []
        self._previous_ids = torch.zeros(0, dtype=torch.int64)

    def on_score(self, sampler: TaskPrioritySampler, slots: torch.Tensor, old: torch.Tensor, new: torch.Tensor,
                 level_ids: torch.Tensor, kind: str) -> None:
        if kind == "replay":
            self._diffs.append(old - new)
            self._current_ids.append(level_ids)

    def end_cycle(self, sampler: TaskPrioritySampler, slot_of_id) -> dict[str, float]:
        diffs = torch.cat(self._diffs) if self._diffs else torch.zeros(0)
        current = torch.cat(self._current_ids).unique() if self._current_ids else torch.zeros(0, dtype=torch.int64)
        stats = _stats(diffs)
        if diffs.numel() and self._previous_ids.numel():
            slots = slot_of_id(self._previous_ids)
            slots = slots[slots >= 0]  # evicted since: nothing to credit
            sampler.co_learnability[slots] = float(diffs.mean())
            stats["num_credited"] = int(slots.numel())
        self._previous_ids = current
        self._diffs, self._current_ids = [], []
        return stats

    def state_dict(self) -> dict[str, Any]:
        return {"previous_ids": self._previous_ids.clone(),
                "diffs": [d.clone() for d in self._diffs], "current_ids": [c.clone() for c in self._current_ids]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._previous_ids = state["previous_ids"].clone()
        self._diffs = [d.clone() for d in state["diffs"]]
        self._current_ids = [c.clone() for c in state["current_ids"]]


class ReferenceCoLearnability:
    """The official code's variant (see the module docstring)."""

    reset_on_rescore = True

    def __init__(self, capacity: int) -> None:
        self.prev = torch.zeros(capacity)
        self.used = torch.zeros(capacity, dtype=torch.bool)
        self.changed = torch.zeros(capacity, dtype=torch.bool)
        self.last_changed = torch.zeros(capacity, dtype=torch.bool)

    def on_score(self, sampler: TaskPrioritySampler, slots: torch.Tensor, old: torch.Tensor, new: torch.Tensor,
                 level_ids: torch.Tensor, kind: str) -> None:
        self.changed[slots] = True

    def end_cycle(self, sampler: TaskPrioritySampler, slot_of_id) -> dict[str, float]:
        # numpy views of the per-slot tensors (in place, ~1 us per op)
        prev, used, changed = self.prev.numpy(), self.used.numpy(), self.changed.numpy()
        ch = changed & sampler.valid.numpy()
        current = sampler.difficulty.numpy()
        fresh = ~used & (prev == 0)
        d = np.where(fresh, 0.0, prev - current)[ch]
        prev[ch] = current[ch]
        used |= ch
        changed &= ~ch
        stats = _stats(torch.from_numpy(d.astype(np.float32)))
        if d.size:
            sampler.co_learnability[self.last_changed] += float(d.mean())
            stats["num_credited"] = int(self.last_changed.sum())
        self.last_changed = torch.from_numpy(ch.copy())
        return stats

    def state_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k).clone() for k in ("prev", "used", "changed", "last_changed")}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for k in ("prev", "used", "changed", "last_changed"):
            setattr(self, k, state[k].clone())


def make_colearnability(name: str, capacity: int) -> PaperCoLearnability | ReferenceCoLearnability:
    if name == "paper":
        return PaperCoLearnability()
    if name == "reference":
        return ReferenceCoLearnability(capacity)
    raise ValueError(f"colearnability must be 'paper' or 'reference', got {name!r}")
