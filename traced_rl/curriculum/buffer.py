"""`LevelBuffer`: the curriculum's level store, a TorchRL replay buffer with Task Priority.

A small vocabulary (as JaxUED's level sampler), every tensor shape given:

* ``sample_replay_decision() -> bool``: replay now, or make new levels?
* ``sample_replay_levels(n) -> (indices int64[n], levels[n])``: draws by Task Priority;
* ``observe(n) -> stamps int64[n]``: stamp ``n`` unseen levels before their rollout;
* ``insert_batch(levels[B], scores float[B], extras, observed=stamps[B]) -> indices int64[B]``
  (−1 = rejected);
* ``update_batch(indices int64[B], scores float[B], extras)``: new scores of replayed levels;
* ``replace_batch(indices, levels, scores, extras)``: children take their parents' slots;
* ``end_replay_cycle() -> dict``: Co-Learnability once per replay cycle;
* ``level_weights() -> float[N]``, ``stats() -> dict``, ``level_ids(indices)``,
  ``slots_of(level_ids)``.

Levels are any tensorclass / tensordict batch (``MazeLevel`` here, BipedalWalker
parameters later), kept in a ``LazyTensorStorage`` inside a ``TensorDictReplayBuffer``
whose sampler is :class:`TaskPrioritySampler`, so ``dumps`` / ``loads`` checkpoint the whole
buffer. Each inserted level gets a fresh int64 id: give it to the env
(``env.reset(levels=..., level_ids=...)``) and scores come back attributed to it, even
if its slot has been reused meanwhile.
"""

from __future__ import annotations

import heapq
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase, is_tensorclass
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from traced_rl.curriculum.colearn import make_colearnability
from traced_rl.curriculum.config import CurriculumConfig
from traced_rl.curriculum.sampler import TaskPrioritySampler

__all__ = ["LevelBuffer"]


def _check_count(n, name: str, minimum: int) -> None:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {n!r}")


def _as_int_tensor(values, name: str) -> torch.Tensor:
    """``values`` as a flat int64 tensor; floats or bools are refused (they would truncate)."""
    t = torch.as_tensor(values)
    if t.dtype.is_floating_point or t.dtype.is_complex or t.dtype == torch.bool:
        raise ValueError(f"{name} must be integers, got dtype {t.dtype}")
    return t.to(torch.int64).reshape(-1)


def _default_metrics(levels) -> dict[str, torch.Tensor]:
    metrics = getattr(levels, "metrics", None)
    return metrics() if callable(metrics) else {}


class LevelBuffer:
    """Level buffer with rank-based Task Priority, staleness, Co-Learnability and ACCEL's
    insertion rules.

    Args:
        config: a :class:`CurriculumConfig`, or its fields as keyword arguments
            (``LevelBuffer(capacity=4000, preset="reference")``).
        seed: seed of the buffer's generator (replay decisions and draws).
        level_metrics: ``levels -> {name: float[B]}`` computed once at insertion and kept
            per slot for :meth:`stats`; defaults to ``levels.metrics()`` when the levels
            have one (``MazeLevel``: ``num_blocks``, ``shortest_path_length``, ``solvable``).
    """

    def __init__(self, config: CurriculumConfig | None = None, *, seed: int | None = None,
                 level_metrics: Callable[[Any], dict[str, torch.Tensor]] | None = _default_metrics, **kwargs):
        if config is None:
            config = CurriculumConfig.from_dict(kwargs)
        elif kwargs:
            raise ValueError("pass either a CurriculumConfig or keyword arguments, not both")
        self.config = config
        self.rng = torch.Generator()
        if seed is None:
            self.rng.seed()
        else:
            self.rng.manual_seed(int(seed))
        self.sampler = TaskPrioritySampler(config.capacity, config.temperature, config.staleness_coef,
                                           config.beta, config.rank_over, generator=self.rng,
                                           novelty_weight=config.novelty_weight)
        self._rb = TensorDictReplayBuffer(storage=LazyTensorStorage(config.capacity), sampler=self.sampler,
                                          batch_size=1)
        self.sampler._rng = self.rng  # the replay buffer may have set its own
        self.colearn = make_colearnability(config.colearnability, config.capacity)
        self.level_metrics = level_metrics
        self._ids = torch.full((config.capacity,), -1, dtype=torch.int64)
        self._hash = torch.zeros(config.capacity, dtype=torch.int64)
        self._hash_weights: torch.Tensor | None = None
        self._slots_by_hash: dict[int, set[int]] = {}  # fingerprint -> slots holding it
        self._level_type: type | None = None  # the tensorclass of the levels, restored on reads
        self._next_id = 0
        self._observed = 0  # unseen levels observed so far (the official running_sample_count)
        self.counters = {"inserted": 0, "rejected": 0, "duplicates": 0, "evicted": 0, "replaced": 0,
                         "updated": 0, "replay_decisions": 0, "replays": 0}

    # ------------------------------------------------------------------ basics
    def __len__(self) -> int:
        return len(self.sampler)

    @property
    def capacity(self) -> int:
        return self.config.capacity

    @property
    def fill(self) -> float:
        return len(self) / self.capacity

    def level_ids(self, indices: torch.Tensor) -> torch.Tensor:
        """Ids of the levels in slots ``indices`` (``int64[B]``)."""
        return self._ids[torch.as_tensor(indices, dtype=torch.int64)]

    def slots_of(self, level_ids: torch.Tensor) -> torch.Tensor:
        """Slot of each level id, −1 if it is not (or no longer) in the buffer, ``int64[B]``."""
        level_ids = torch.as_tensor(level_ids, dtype=torch.int64).reshape(-1)
        valid = self.sampler.valid
        match = (self._ids.unsqueeze(0) == level_ids.unsqueeze(1)) & valid.unsqueeze(0)
        return torch.where(match.any(1), match.to(torch.uint8).argmax(1), -1)

    def levels(self, indices: torch.Tensor):
        """The levels in slots ``indices``."""
        indices = torch.as_tensor(indices, dtype=torch.int64).reshape(-1)
        if indices.numel() and not bool(self.sampler.valid[indices].all()):
            bad = indices[~self.sampler.valid[indices]].tolist()
            raise IndexError(f"slots {bad} of the level buffer are empty")
        return self._wrap(self._rb[indices])

    def _wrap(self, data):
        """Storage reads after a checkpoint load are plain tensordicts: give back the level type."""
        if self._level_type is not None and not isinstance(data, self._level_type):
            return self._level_type.from_tensordict(data)
        return data

    def level_weights(self) -> torch.Tensor:
        """Replay probability of every slot, ``float[N]`` (0 for empty slots)."""
        return self.sampler.weights()

    def top_levels(self, n: int):
        """The ``k = min(n, levels with weight > 0)`` levels most likely to be replayed and
        their replay probabilities (``float[k]``, descending); ``None`` when ``k == 0``."""
        weights = self.level_weights()
        k = min(n, int((weights > 0).sum()))
        if k == 0:
            return None
        top = torch.topk(weights, k)
        return self.levels(top.indices), top.values

    # ------------------------------------------------------------------ replay
    def sample_replay_decision(self) -> bool:
        """Whether this cycle replays (else: new levels). ``fixed``: with ``replay_prob`` once
        the fill reaches ``min_fill``; ``proportionate``: with ``min(fill, replay_prob)`` once
        the fill reaches ``min_fill`` (spec §1.7)."""
        cfg = self.config
        self.counters["replay_decisions"] += 1
        if len(self) == 0 or self.fill < cfg.min_fill:
            return False
        p = cfg.replay_prob if cfg.replay_schedule == "fixed" else min(self.fill, cfg.replay_prob)
        replay = bool(torch.rand((), generator=self.rng) < p)
        self.counters["replays"] += int(replay)
        return replay

    def sample_replay_levels(self, n: int) -> tuple[torch.Tensor, Any]:
        """Draw ``n`` slots by Task Priority (with replacement, staleness updated per draw).

        Returns:
            ``(indices int64[n], levels[n])``; ``level_ids(indices)`` gives their ids.
        """
        _check_count(n, "n", minimum=1)
        indices, _ = self.sampler.sample(None, n)  # RuntimeError on an empty buffer, before any change
        return indices, self._wrap(self._rb[indices])

    # ------------------------------------------------------------------ writes
    def observe(self, n: int) -> torch.Tensor:
        """Stamp ``n`` unseen levels (new levels or children, before their rollout).

        With ``insert_staleness="observed"`` a level inserted later starts with staleness
        ``observed so far − its stamp`` (spec §1.5: the official ``running_sample_count −
        timestamp``, 0..n−1 for a batch of ``n``), else 0. Returns ``int64[n]`` stamps."""
        _check_count(n, "n", minimum=0)
        stamps = torch.arange(self._observed + 1, self._observed + n + 1, dtype=torch.int64)
        self._observed += n
        return stamps

    def _level_hash(self, levels: TensorDictBase) -> torch.Tensor:
        """An int64 fingerprint per level (collisions are re-checked exactly); zeros when
        ``dedup`` is off (nothing reads them then)."""
        if not self.config.dedup:
            return torch.zeros(levels.shape[0], dtype=torch.int64)
        td = levels.to_tensordict() if hasattr(levels, "to_tensordict") else levels
        # flatten(1), not reshape(B, -1): an empty batch (no level scored) must work too
        rows = [v.flatten(1) if v.dim() > 1 else v.unsqueeze(1)
                for _, v in sorted(td.items(True, True), key=lambda kv: str(kv[0]))]
        flat = torch.cat([v.to(torch.int64) if not v.is_floating_point() else v.double().view(torch.int64)
                          for v in rows], 1)
        width = flat.shape[1]
        if self._hash_weights is None or self._hash_weights.numel() != width:
            self._hash_weights = torch.randint(-(2**62), 2**62, (width,), generator=torch.Generator().manual_seed(0))
        return (flat * self._hash_weights).sum(1)

    def _find_duplicate(self, levels, b: int, h: torch.Tensor) -> int:
        candidates = np.flatnonzero((self._hash.numpy() == int(h)) & self.sampler.valid.numpy())
        for slot in candidates.tolist():  # a hash match is confirmed exactly
            if bool((self._rb[slot].to_tensordict() == levels[b].to_tensordict()).all()):
                return slot
        return -1

    def _eviction_heap(self, remaining: int) -> list[tuple[float, int]]:
        """``(S, slot)`` of the ``remaining + 1`` lowest-priority slots, as a heap.

        At most ``remaining`` evictions follow in this batch, so the true minimum is always
        in this heap (which also receives the newcomers): some original candidate is still
        in it and every other original slot scores at least as high. Ties go to the lower
        slot, as ``argmin`` does."""
        scores = torch.where(self.sampler.valid, self.sampler.priority_scores(), float("inf"))
        k = min(remaining + 1, self.capacity)
        values, slots = torch.topk(scores, k, largest=False, sorted=False)
        heap = list(zip(values.tolist(), slots.tolist(), strict=True))
        heapq.heapify(heap)
        return heap

    def _store(self, slots: list[int], levels, rows: list[int], extras: dict[str, torch.Tensor],
               metrics: dict[str, torch.Tensor], hashes: torch.Tensor) -> None:
        """Write levels ``rows`` into ``slots`` (the last write to a slot wins)."""
        if self._level_type is None and hasattr(type(levels), "from_tensordict"):
            self._level_type = type(levels)  # reads give back this type (checked by _check_levels)
        last = dict(zip(slots, rows, strict=True))
        if not last:
            return
        slot_t = torch.tensor(list(last), dtype=torch.int64)
        row_t = torch.tensor(list(last.values()), dtype=torch.int64)
        storage = self._rb.storage
        # slots fill as a prefix and are never freed: new slots extend the storage length,
        # overwrites must not (the default cursor update would inflate it)
        grow = slot_t >= len(storage)
        if bool(grow.any()):
            first = not storage.initialized
            order = torch.argsort(slot_t[grow])
            storage.set(slot_t[grow][order], levels[row_t[grow][order]], set_cursor=True)
            if first:  # the lazy storage is allocated uninitialised: keep checkpoints free of junk
                self._zero_unwritten()
        if bool((~grow).any()):
            kept = row_t[~grow]
            same = kept.numel() == levels.shape[0] and bool((kept == torch.arange(kept.numel())).all())
            storage.set(slot_t[~grow], levels if same else levels[kept], set_cursor=False)
        for name, values in {**extras, **metrics}.items():
            fill = float("-inf") if name == "max_return" else 0.0
            self.sampler.extra(name, values.dtype, fill)[slot_t] = values[row_t]
        if self.config.dedup:
            for slot, old, new in zip(slot_t.tolist(), self._hash[slot_t].tolist(), hashes[row_t].tolist(),
                                      strict=True):
                held = self._slots_by_hash.get(old)
                if held is not None:
                    held.discard(slot)
                    if not held:  # only fingerprints of buffered levels stay (bounded by capacity)
                        del self._slots_by_hash[old]
                self._slots_by_hash.setdefault(new, set()).add(slot)
        self._hash[slot_t] = hashes[row_t]

    def insert_batch(self, levels, scores: torch.Tensor, extras: dict[str, torch.Tensor] | None = None,
                     kind: str = "new", observed: torch.Tensor | None = None) -> torch.Tensor:
        """Offer new levels to the buffer, one after another.

        Each goes to an empty slot while there is one; in a full buffer, ``eviction="paper"``
        evicts the lowest-priority slot and inserts, ``"reference"`` takes the
        lowest-probability slot only if the newcomer's score is >= that slot's difficulty
        (else the newcomer is rejected). With ``dedup``, a level identical to a buffered one
        updates it instead (and counts as a draw of it for staleness).

        Args:
            levels: ``[B]`` levels; scores: ``float[B]``; extras: ``name -> [B]`` per-slot values.
            kind: ``"new"`` or ``"edit"`` (for Co-Learnability bookkeeping).
            observed: ``int64[B]`` stamps from :meth:`observe` (the inserted levels' initial
                staleness with ``insert_staleness="observed"``; ignored otherwise).

        Returns:
            ``int64[B]`` slot of each level, −1 where rejected.
        """
        # everything is checked before any state changes: a bad batch leaves the buffer as it was
        scores, extras, n = self._check_batch(levels, scores, extras)
        self._check_levels(levels)
        fresh = [0.0] * n  # initial staleness of each newcomer
        if observed is not None:
            observed = _as_int_tensor(observed, "observed")
            if observed.numel() != n:
                raise ValueError(f"{observed.numel()} observation stamps for {n} levels")
            if observed.numel() and (int(observed.min()) < 1 or int(observed.max()) > self._observed):
                raise ValueError(f"observation stamps must come from observe() (1..{self._observed}), "
                                 f"got {observed.tolist()}")
            if self.config.insert_staleness == "observed":
                fresh = (self._observed - observed).double().tolist()
        hashes = self._level_hash(levels)
        metrics = self.level_metrics(levels) if self.level_metrics is not None else {}
        out = [-1] * n
        s = self.sampler
        written, rows = [], []
        occupant: dict[int, int] = {}  # slot -> the newcomer of this batch now in it
        size = len(self)
        stored = len(self._rb.storage)  # slots below this already hold a level
        heap: list | None = None  # paper eviction: (S, slot) of the evictable slots
        score_list = scores.tolist()
        # ranked novelty is written as each newcomer lands: the next eviction ranks by it
        novelty = extras["novelty"].tolist() if self.config.novelty_weight > 0 else None
        if self.config.dedup:  # which newcomers might equal a buffered level (hash match)
            hash_list = hashes.tolist()
            maybe = [h in self._slots_by_hash for h in hash_list]
            batch_hashes: dict[int, int] = {}  # hash -> newcomer of this batch now in the buffer
        for b in range(n):
            score = score_list[b]
            if self.config.dedup:
                dup = self._find_duplicate(levels, b, hashes[b]) if maybe[b] else -1
                earlier = batch_hashes.get(hash_list[b])
                if dup < 0 and earlier is not None and out[earlier] >= 0 and bool(
                        (levels[earlier].to_tensordict() == levels[b].to_tensordict()).all()):
                    dup = out[earlier]  # equal to a newcomer of this very batch
                if dup >= 0:
                    s.staleness += 1
                    s.staleness[dup] = 0
                    self._update_slots(torch.tensor([dup]), scores[b:b + 1],
                                       {k: v[b:b + 1] for k, v in extras.items()}, kind)
                    self.counters["duplicates"] += 1
                    out[b] = dup
                    continue
            if size < self.capacity:
                slot = size  # slots fill as a prefix
                size += 1
                s.valid[slot] = True
                s.difficulty[slot] = score
                s.co_learnability[slot] = 0.0
            elif self.config.eviction == "paper":  # the lowest-priority slot, always replaced
                if heap is None:
                    heap = self._eviction_heap(n - b)
                slot = heapq.heappop(heap)[1]
                heapq.heappush(heap, (float(np.float32(score)), slot))
                s.difficulty[slot] = score
                s.co_learnability[slot] = 0.0
            else:  # reference: the lowest-probability slot, if the newcomer scores as high
                slot = s.evict_for(score, None if novelty is None else novelty[b])
                if slot < 0:
                    self.counters["rejected"] += 1
                    continue
            if novelty is not None:
                s.extra("novelty")[slot] = novelty[b]
            if slot in occupant:  # a newcomer of this very batch is evicted again
                out[occupant[slot]] = -1
            if self.config.dedup:
                batch_hashes[hash_list[b]] = b
            if slot < stored or slot in occupant:
                self.counters["evicted"] += 1
            occupant[slot] = b
            s.staleness.numpy()[slot] = fresh[b]
            self._ids.numpy()[slot] = self._next_id
            self._next_id += 1
            written.append(slot)
            rows.append(b)
            out[b] = slot
        self._store(written, levels, rows, extras, metrics, hashes)
        self.counters["inserted"] += len(written)
        out = torch.tensor(out, dtype=torch.int64)
        kept = (out >= 0).nonzero().squeeze(-1)
        if kept.numel():
            slots = out[kept]
            self.colearn.on_score(s, slots, torch.zeros(kept.numel()), scores[kept], self._ids[slots], kind)
        return out

    def replace_batch(self, indices: torch.Tensor, levels, scores: torch.Tensor,
                      extras: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Children replace their parents (paper Alg. 1): level ``b`` goes into slot
        ``indices[b]`` with a fresh id. Returns the slots (``int64[B]``)."""
        scores, extras, n = self._check_batch(levels, scores, extras)
        self._check_levels(levels)
        indices = _as_int_tensor(indices, "parent slots")
        if indices.numel() != n:
            raise ValueError(f"{indices.numel()} parent slots for {n} children")
        if indices.unique().numel() != n:
            raise ValueError(f"parent slots must be distinct, got {indices.tolist()}")
        self._check_slots(indices)
        hashes = self._level_hash(levels)
        metrics = self.level_metrics(levels) if self.level_metrics is not None else {}
        s = self.sampler
        old = s.difficulty[indices].clone()
        s.difficulty[indices] = scores
        s.co_learnability[indices] = 0.0
        s.staleness[indices] = 0.0
        self._ids[indices] = torch.arange(self._next_id, self._next_id + n)
        self._next_id += n
        self._store(indices.tolist(), levels, list(range(n)), extras, metrics, hashes)
        self.counters["replaced"] += n
        self.colearn.on_score(s, indices, old, scores, self._ids[indices], "edit")
        return indices

    def update_batch(self, indices: torch.Tensor, scores: torch.Tensor,
                     extras: dict[str, torch.Tensor] | None = None) -> None:
        """New scores for replayed levels in slots ``indices`` (``int64[B]``, ``float[B]``).

        A slot listed twice keeps its last score."""
        indices = _as_int_tensor(indices, "slot indices")
        scores, extras, n = self._check_batch(None, scores, extras, n=indices.numel())
        self._check_slots(indices)
        self._update_slots(indices, scores, extras, "replay")

    def _update_slots(self, indices: torch.Tensor, scores: torch.Tensor, extras: dict[str, torch.Tensor],
                      kind: str) -> None:
        last = dict(zip(indices.tolist(), range(indices.numel()), strict=True))  # last entry per slot
        slots = torch.tensor(list(last), dtype=torch.int64)
        rows = torch.tensor(list(last.values()), dtype=torch.int64)
        s = self.sampler
        old = s.difficulty[slots].clone()
        s.difficulty[slots] = scores[rows]
        if self.colearn.reset_on_rescore:
            s.co_learnability[slots] = 0.0
        for name, values in extras.items():
            if name == "max_return":  # a running max stays a max (MaxMC's best return)
                current = s.extra(name, values.dtype, float("-inf"))
                current[slots] = torch.maximum(current[slots], values[rows])
            else:
                s.extra(name, values.dtype)[slots] = values[rows]
        self.counters["updated"] += slots.numel()
        self.colearn.on_score(s, slots, old, scores[rows], self._ids[slots], kind)

    def end_replay_cycle(self) -> dict[str, float]:
        """Co-Learnability for the replay cycle that just ended (call after ``update_batch``).

        Returns its statistics (``cl``, ``diff_mean``/``max``/``min``/``std``, counts)."""
        return self.colearn.end_cycle(self.sampler, self.slots_of)

    # ------------------------------------------------------------------ checks
    def _check_levels(self, levels) -> None:
        """Type, fields, per-level shapes and dtypes (as the buffer stores them), finiteness and
        the level type's own ``validate()``: a ``ValueError`` naming the problem, before any write."""
        if not (isinstance(levels, TensorDictBase) or is_tensorclass(levels)):
            raise ValueError(f"levels must be a tensorclass or tensordict batch, got {type(levels).__name__}")
        if self._level_type is not None and not isinstance(levels, self._level_type):
            raise ValueError(f"this buffer holds {self._level_type.__name__} levels, got {type(levels).__name__}")
        # items() of the tensorclass / tensordict itself: no copy (this runs every cycle, and
        # the storage holds the whole buffer)
        fields = dict(levels.items(True, True))
        got = {k: (tuple(v.shape[1:]), v.dtype) for k, v in fields.items()}
        if len(self._rb.storage):
            want = {k: (tuple(v.shape[1:]), v.dtype) for k, v in self._rb.storage._storage.items(True, True)}
            if set(got) != set(want):
                raise ValueError(f"levels have fields {sorted(map(str, got))}, the buffer stores "
                                 f"{sorted(map(str, want))}")
            for k, (shape, dtype) in got.items():
                if shape != want[k][0]:
                    raise ValueError(f"levels field {k!r} has shape {shape} per level, the buffer stores "
                                     f"{want[k][0]} (another grid or level size?)")
                if dtype != want[k][1]:
                    raise ValueError(f"levels field {k!r} has dtype {dtype}, the buffer stores {want[k][1]}")
        for k, v in fields.items():
            if v.is_floating_point() and not bool(torch.isfinite(v).all()):
                bad = (~torch.isfinite(v.reshape(v.shape[0], -1))).any(1).nonzero().squeeze(-1).tolist()
                raise ValueError(f"levels field {k!r} has NaN or inf values (batch indices {bad})")
        validate = getattr(levels, "validate", None)
        if callable(validate):
            validate()  # e.g. MazeLevel: positions inside the grid, not on walls, agent != goal

    def _check_batch(self, levels, scores, extras, n: int | None = None):
        if levels is not None:
            if getattr(levels, "batch_dims", 1) != 1:
                raise ValueError(f"levels must be a 1-D batch, got batch shape {tuple(levels.batch_size)}")
            n = levels.shape[0]
        scores = torch.as_tensor(scores, dtype=torch.float32).reshape(-1).cpu()
        if scores.numel() != n:
            raise ValueError(f"{scores.numel()} scores for {n} levels")
        if not bool(torch.isfinite(scores).all()):
            raise ValueError(f"scores must be finite, got {scores.tolist()}")
        extras = {k: torch.as_tensor(v).reshape(-1).cpu() for k, v in (extras or {}).items()}
        for k, v in extras.items():
            if v.numel() != n:
                raise ValueError(f"extra {k!r} has {v.numel()} values for {n} levels")
            if v.is_floating_point() and not bool(torch.isfinite(v).all()):
                raise ValueError(f"extra {k!r} must be finite, got {v.tolist()}")
        if self.config.novelty_weight > 0 and "novelty" not in extras:
            raise ValueError(f"the buffer ranks novelty (novelty_weight={self.config.novelty_weight}): "
                             f"scores need a 'novelty' extra, got extras {sorted(extras)}")
        return scores, extras, n

    def _check_slots(self, indices: torch.Tensor) -> None:
        idx = indices.numpy()
        if idx.size and (idx.min() < 0 or idx.max() >= self.capacity):
            raise IndexError(f"slot indices must be in [0, {self.capacity}), got {idx.tolist()}")
        valid = self.sampler.valid.numpy()[idx]
        if not valid.all():
            raise IndexError(f"slots {idx[~valid].tolist()} of the level buffer are empty")

    # ------------------------------------------------------------------ stats
    def stats(self) -> dict[str, float]:
        """Buffer statistics; level metrics are weighted by replay probability (the
        emergent-complexity curves)."""
        s = self.sampler
        v = s.valid
        out: dict[str, float] = {"size": float(v.sum()), "fill": self.fill}
        if not bool(v.any()):
            return out
        p = s.weights().numpy()
        vn = v.numpy()
        diff = s.difficulty.numpy()[vn]
        cl = s.co_learnability.numpy()[vn]
        out.update(
            difficulty_mean=float(diff.mean()), difficulty_max=float(diff.max()),
            staleness_mean=float(s.staleness.numpy()[vn].mean()), co_learnability_mean=float(cl.mean()),
            priority_max=float((diff + np.float32(s.beta) * cl).max()),
        )
        for name, values in s.extras.items():
            vals = np.nan_to_num(values.numpy().astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
            out[f"weighted_{name}"] = float(p @ vals)
        return out

    def census(self, flag: str = "solvable") -> dict[bool, dict[str, float]]:
        """The buffer split by a boolean level metric (maze: ``solvable``): for each side
        (``True`` / ``False``), ``levels`` (how many), ``replay_weight`` (their total replay
        probability) and the mean ``difficulty``, ``co_learnability`` and ``staleness`` of its
        levels and of every other kept level metric (maze: ``num_blocks``,
        ``shortest_path_length``), unweighted (NaN for a side without levels). ``KeyError``
        naming the kept metrics when ``flag`` is not one of them."""
        s = self.sampler
        if flag not in s.extras:
            raise KeyError(f"the level buffer keeps no level metric {flag!r}; it keeps {sorted(s.extras)}")
        valid = s.valid.numpy()
        on = s.extras[flag].numpy().astype(bool)
        p = s.weights().numpy()
        out = {}
        for side in (True, False):
            m = valid & (on == side)
            columns = {k: getattr(s, k) for k in ("difficulty", "co_learnability", "staleness")}
            columns.update((k, v) for k, v in s.extras.items() if k != flag)
            means = {k: float(v.numpy()[m].mean()) if m.any() else float("nan") for k, v in columns.items()}
            out[side] = {"levels": float(m.sum()), "replay_weight": float(p[m].sum()), **means}
        return out

    # ------------------------------------------------------------------ checkpoints
    def _extra_state(self) -> dict[str, Any]:
        return {"config": self.config.to_dict(), "colearn": self.colearn.state_dict(),
                "ids": self._ids.clone(), "hash": self._hash.clone(), "next_id": self._next_id,
                "observed": self._observed,
                "rng": self.rng.get_state(), "counters": dict(self.counters), "level_type": self._level_type}

    def _check_config(self, saved: dict[str, Any], source: str) -> None:
        mine = self.config.to_dict()
        mismatched = sorted(k for k, v in saved.items() if mine.get(k) != v)
        if mismatched:
            raise ValueError(f"{source} is from another config; mismatched keys: {mismatched}")

    def _load_extra(self, extra: dict[str, Any]) -> None:
        self.colearn.load_state_dict(extra["colearn"])
        self._ids, self._hash = extra["ids"].clone(), extra["hash"].clone()
        self._slots_by_hash = {}
        for slot in self.sampler.valid.nonzero().squeeze(-1).tolist():
            self._slots_by_hash.setdefault(int(self._hash[slot]), set()).add(slot)
        self._next_id = int(extra["next_id"])
        self._observed = int(extra.get("observed", 0))
        self.rng.set_state(extra["rng"])
        self.counters = dict(extra["counters"])
        self._level_type = extra.get("level_type")

    def state_dict(self) -> dict[str, Any]:
        return {**self._extra_state(), "storage": self._rb.storage.state_dict(),
                "sampler": self.sampler.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`; a state from another config or a broken one raises
        ``ValueError`` and leaves the buffer as it was."""
        missing = sorted({"config", "storage", "sampler", "colearn", "ids", "hash", "next_id", "rng", "counters"}
                         - set(state if isinstance(state, dict) else ()))
        if missing:
            raise ValueError(f"not a level buffer state: missing {missing}")
        self._check_config(state["config"], "level buffer state")
        backup = self.state_dict()
        try:
            self._rb.storage.load_state_dict(state["storage"])
            self.sampler.load_state_dict(state["sampler"])
            self._load_extra(state)
            self._zero_unwritten()  # checkpoints written before this was done carry junk there
        except Exception as err:
            self._restore(backup)
            raise ValueError(f"level buffer state could not be loaded ({type(err).__name__}: {err}); "
                             "the buffer is unchanged") from err

    def _zero_unwritten(self) -> None:
        """Zero the storage rows no level was written to (slots at or beyond ``len(storage)``).

        They are never read, but ``LazyTensorStorage`` allocates with ``empty_like``, so
        without this two identical runs write different checkpoint bytes (and a checkpoint
        carries whatever memory the process had freed)."""
        storage = self._rb.storage
        if storage.initialized and len(storage) < self.capacity:
            storage._storage[len(storage):].zero_()

    def _restore(self, state: dict[str, Any]) -> None:
        self._rb.storage.load_state_dict(state["storage"])
        self.sampler.load_state_dict(state["sampler"])
        self._load_extra(state)

    def dumps(self, path) -> None:
        """Write the whole buffer (levels, sampler, Co-Learnability, ids, rng) under ``path``."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self._rb.dumps(path / "replay_buffer")
        torch.save(self._extra_state(), path / "level_buffer.pt")
        (path / "config.json").write_text(json.dumps(self.config.to_dict(), indent=1))

    def loads(self, path) -> None:
        path = Path(path)
        self._check_config(json.loads((path / "config.json").read_text()), f"level buffer at {path}")
        self._rb.loads(path / "replay_buffer")
        self._load_extra(torch.load(path / "level_buffer.pt", weights_only=False))
        self._zero_unwritten()
