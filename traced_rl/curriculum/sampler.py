"""`TaskPrioritySampler`: rank-based Task Priority plus staleness, as a TorchRL ``Sampler``.

Per slot ``i`` of a buffer of capacity ``N`` it keeps ``difficulty`` (the latest
approximated regret), ``co_learnability``, ``staleness`` and validity, plus named
extras (e.g. ``max_return`` for MaxMC). The replay distribution (paper eq. 4 with PLR's
staleness mix, spec §1.5) is

    S_i = difficulty_i + β · co_learnability_i
    h_i ∝ rank_i^(-1/T)      rank 1 = highest S among the ranked slots
    c_i ∝ staleness_i        (uniform over occupied slots if all are 0)
    P_i = (1 − ρ) · h_i + ρ · c_i,   0 for empty slots.

Ties in ``S`` are ranked by slot index (lower first), so ranks are distinct and
deterministic. ``rank_over="all"`` ranks empty slots too (with ``S = 0``), as the
official code does; it only matters when scores go negative.

Drawing ``n`` levels is ``n`` sequential draws: after each, every slot's staleness grows
by one and the drawn slot's resets to 0 (spec §1.5), so the staleness part changes
between draws while the rank part does not.

All state is plain tensors (no sum-tree: rank priorities cannot live in one, and
TorchRL's compiled sum-tree does not load against torch 2.13).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torchrl.data.replay_buffers.samplers import Sampler

__all__ = ["TaskPrioritySampler"]


class TaskPrioritySampler(Sampler):
    """Sampler of a level buffer by Task Priority and staleness.

    Args:
        capacity: number of slots N.
        temperature: T > 0.
        staleness_coef: ρ in [0, 1].
        beta: β, weight of Co-Learnability in the ranked score.
        rank_over: ``"occupied"`` or ``"all"`` (see the module docstring).
        generator: randomness for draws (the buffer passes its own).
    """

    def __init__(self, capacity: int, temperature: float = 0.3, staleness_coef: float = 0.3, beta: float = 1.0,
                 rank_over: str = "occupied", generator: torch.Generator | None = None):
        if capacity <= 0:
            raise ValueError(f"capacity must be > 0, got {capacity}")
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        if not 0 <= staleness_coef <= 1:
            raise ValueError(f"staleness_coef must be in [0, 1], got {staleness_coef}")
        if rank_over not in ("occupied", "all"):
            raise ValueError(f"rank_over must be 'occupied' or 'all', got {rank_over!r}")
        self.capacity, self.temperature, self.staleness_coef = capacity, float(temperature), float(staleness_coef)
        self.beta, self.rank_over = float(beta), rank_over
        self._rng = generator
        self._empty()

    # ------------------------------------------------------------------ state
    def _empty(self) -> None:
        n = self.capacity
        self.valid = torch.zeros(n, dtype=torch.bool)
        self.difficulty = torch.zeros(n)
        self.co_learnability = torch.zeros(n)
        self.staleness = torch.zeros(n)
        self.extras: dict[str, torch.Tensor] = {}

    def extra(self, name: str, dtype: torch.dtype = torch.float32, fill: float = 0.0) -> torch.Tensor:
        """The per-slot extra ``name`` (created on first use, filled with ``fill``)."""
        if name not in self.extras:
            self.extras[name] = torch.full((self.capacity,), fill, dtype=dtype)
        return self.extras[name]

    def __len__(self) -> int:
        return int(self.valid.sum())

    # ------------------------------------------------------------------ distribution
    def priority_scores(self) -> torch.Tensor:
        """``S = difficulty + β·CL`` per slot, ``float[N]`` (0 for empty slots)."""
        return torch.where(self.valid, self.difficulty + self.beta * self.co_learnability, 0.0)

    def ranks(self) -> torch.Tensor:
        """Rank of every slot by ``S`` (1 = highest), ``int64[N]``; unranked empty slots get
        ranks after all occupied ones."""
        s = self.priority_scores()
        if self.rank_over == "occupied":
            s = torch.where(self.valid, s, float("-inf"))
        order = torch.argsort(-s, stable=True)  # stable: ties by slot index
        ranks = torch.empty(self.capacity, dtype=torch.int64)
        ranks[order] = torch.arange(1, self.capacity + 1)
        return ranks

    def _normalize(self, w: torch.Tensor) -> torch.Tensor:
        w = torch.where(self.valid, w, 0.0)
        total = w.sum()
        if total > 0:
            return w / total
        count = self.valid.sum()
        return self.valid.float() / count if count > 0 else w

    def score_weights(self) -> torch.Tensor:
        """``h``: the rank part of the distribution, ``float[N]``."""
        return self._normalize(self.ranks().double().pow(-1.0 / self.temperature).float())

    def staleness_weights(self) -> torch.Tensor:
        """``c``: the staleness part of the distribution, ``float[N]``."""
        return self._normalize(self.staleness)

    def weights(self, h: torch.Tensor | None = None) -> torch.Tensor:
        """Replay probabilities ``P = (1 − ρ)·h + ρ·c``, ``float[N]`` (0 for empty slots)."""
        h = self.score_weights() if h is None else h
        if self.staleness_coef == 0:
            return h
        return (1 - self.staleness_coef) * h + self.staleness_coef * self.staleness_weights()

    # ------------------------------------------------------------------ Sampler API
    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        """Draw ``batch_size`` slots one after another (staleness updated after each)."""
        if not bool(self.valid.any()):
            raise RuntimeError("cannot sample from an empty level buffer")
        h = self.score_weights()
        out = torch.empty(batch_size, dtype=torch.int64)
        for m in range(batch_size):
            i = torch.multinomial(self.weights(h), 1, generator=self._rng)
            self.staleness += 1
            self.staleness[i] = 0
            out[m] = i
        return out, {}

    def update_priority(self, index, priority, *, storage=None) -> None:
        """TorchRL's priority hook: set ``difficulty`` of ``index`` to ``priority``."""
        index = torch.as_tensor(index, dtype=torch.int64).reshape(-1)
        self.difficulty[index] = torch.as_tensor(priority, dtype=torch.float32).reshape(-1).expand(index.numel())

    def add(self, index: int) -> None:
        self.extend(torch.tensor([index]))

    def extend(self, index) -> None:
        """Mark slots written by the replay buffer as occupied (fresh, stale 0)."""
        index = torch.as_tensor(index, dtype=torch.int64).reshape(-1)
        self.valid[index] = True
        self.staleness[index] = 0

    def mark_update(self, index, *, storage=None) -> None:
        return

    @property
    def default_priority(self) -> float:
        return 0.0

    def state_dict(self) -> dict[str, Any]:
        return {
            "config": {"capacity": self.capacity, "temperature": self.temperature,
                       "staleness_coef": self.staleness_coef, "beta": self.beta, "rank_over": self.rank_over},
            "valid": self.valid.clone(),
            "difficulty": self.difficulty.clone(),
            "co_learnability": self.co_learnability.clone(),
            "staleness": self.staleness.clone(),
            "extras": {k: v.clone() for k, v in self.extras.items()},
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        mismatched = sorted(k for k, v in state_dict["config"].items() if getattr(self, k) != v)
        if mismatched:
            raise ValueError(f"sampler state is from another config: {', '.join(mismatched)} differ "
                             f"({ {k: state_dict['config'][k] for k in mismatched} } vs "
                             f"{ {k: getattr(self, k) for k in mismatched} })")
        self.valid = state_dict["valid"].clone()
        self.difficulty = state_dict["difficulty"].clone()
        self.co_learnability = state_dict["co_learnability"].clone()
        self.staleness = state_dict["staleness"].clone()
        self.extras = {k: v.clone() for k, v in state_dict["extras"].items()}

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path / "task_priority_sampler.pt")

    def loads(self, path) -> None:
        self.load_state_dict(torch.load(Path(path) / "task_priority_sampler.pt", weights_only=True))

    def __repr__(self) -> str:
        return (f"TaskPrioritySampler(capacity={self.capacity}, size={len(self)}, temperature={self.temperature}, "
                f"staleness_coef={self.staleness_coef}, beta={self.beta}, rank_over={self.rank_over!r})")
