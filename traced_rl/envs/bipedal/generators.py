"""Batched BipedalWalker level generators and the ACCEL parameter editor.

Every class draws from its own ``torch.Generator`` :attr:`rng` (pass ``seed=`` or a
generator; recipes checkpoint ``rng.get_state()``), works on a whole batch at once and
returns valid :class:`BipedalLevel` batches with fresh 32-bit terrain seeds (the
reference draws 32 random bits from ``os.urandom``):

* :class:`EasyGenerator`: ACCEL / TRACED new levels (``BipedalWalker-Adversarial-Easy``):
  each parameter uniform over its EASY range (spec §6.1), i.e. roughness ``U[0, 0.6]``
  and the other seven fixed (pits of width 1 + U[0, 0.8], stumps U[0, 0.4], stairs with
  no steps);
* :class:`FullGenerator`: DR / PLR⊥ new levels: each parameter uniform over its FULL
  range;
* :class:`BipedalEditor`: ACCEL mutation (spec §3.3).

Pairs (pit gap, stump height, stair height) are stored as drawn; the terrain and
:meth:`BipedalLevel.metrics` sort them into low / high. ``stair_steps`` is stored rounded
to an integer (the terrain reads ``round(value)``; rounding at the source keeps what the
buffer stores equal to what is played).
"""

from __future__ import annotations

import torch

from traced_rl.envs._rng import make_rng
from traced_rl.envs.bipedal.level import (
    EASY_HIGH,
    EASY_LOW,
    FULL_HIGH,
    FULL_LOW,
    MUTATION_STEPS,
    NUM_PARAMS,
    BipedalLevel,
)

__all__ = ["EasyGenerator", "FullGenerator", "BipedalEditor", "make_generator", "SEED_HIGH", "draw_seeds"]

#: terrain seeds are drawn from ``[0, SEED_HIGH)`` (32 bits, as the reference)
SEED_HIGH = 2**32
_STAIR_STEPS = NUM_PARAMS - 1


def draw_seeds(n: int, rng: torch.Generator, device=None) -> torch.Tensor:
    """``n`` fresh terrain seeds, ``int64[n]`` uniform in ``[0, 2**32)``."""
    return torch.randint(0, SEED_HIGH, (n,), generator=rng, dtype=torch.int64, device=device)


class _UniformGenerator:
    """Each parameter uniform on ``[low, high]``; ``stair_steps`` rounded."""

    low: torch.Tensor
    high: torch.Tensor

    def __init__(self, *, seed: int | None = None, generator: torch.Generator | None = None, device="cpu"):
        self.device = torch.device(device)
        self.rng = make_rng(seed, generator, self.device)

    def sample(self, n: int) -> BipedalLevel:
        """``n`` new levels, ``BipedalLevel[n]``."""
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        low, high = self.low.to(self.device), self.high.to(self.device)
        u = torch.rand(n, NUM_PARAMS, generator=self.rng, device=self.device)
        params = low + u * (high - low)
        params[:, _STAIR_STEPS] = torch.round(params[:, _STAIR_STEPS])
        return BipedalLevel(params=params, seed=draw_seeds(n, self.rng, self.device), batch_size=[n])


class EasyGenerator(_UniformGenerator):
    """ACCEL / TRACED new levels: uniform over the EASY ranges (only the roughness varies).

    Args:
        seed / generator: randomness source (a given generator is used as is).
        device: where the levels are made.
    """

    low, high = EASY_LOW, EASY_HIGH


class FullGenerator(_UniformGenerator):
    """DR / PLR⊥ new levels: uniform over the FULL ranges, ``stair_steps`` rounded to 1..9
    (so 1 and 9 are half as likely as the others, as rounding the reference's uniform draw
    gives)."""

    low, high = FULL_LOW, FULL_HIGH


class BipedalEditor:
    """ACCEL's BipedalWalker mutation (spec §3.3), batched.

    For each level, ``num_edits`` independent edits (with replacement): a parameter index
    uniform over the 8, a direction ``d`` uniform over ``{-1, 0, +1}`` (a third are no-ops),
    ``value += d * step`` with step ``U(0, 0.6)`` for the roughness, 0.4 for the pit gaps,
    0.2 for stump and stair heights and 1 for the stair steps, clipped to that parameter's
    FULL range. An edited ``stair_steps`` is rounded, so it stays integral. Every child gets
    a new terrain seed, different from its parent's, even when every edit was a no-op.

    Args:
        num_edits: edits per level (3 in the paper's BipedalWalker runs).
    """

    def __init__(self, num_edits: int = 3, *, seed: int | None = None,
                 generator: torch.Generator | None = None, device="cpu"):
        if num_edits < 1:
            raise ValueError(f"num_edits must be >= 1, got {num_edits}")
        self.num_edits = num_edits
        self.device = torch.device(device)
        self.rng = make_rng(seed, generator, self.device)

    def mutate(self, levels: BipedalLevel) -> BipedalLevel:
        """Edited copies of ``levels`` (``BipedalLevel[n]`` in, ``BipedalLevel[n]`` out)."""
        if not isinstance(levels, BipedalLevel):
            raise ValueError(f"levels must be a BipedalLevel, got {type(levels).__name__}")
        if levels.batch_dims != 1:
            raise ValueError(f"mutate takes a 1-D batch of levels, got batch shape {tuple(levels.batch_size)}")
        levels.validate()
        n, k, dev = levels.shape[0], self.num_edits, levels.params.device
        params = levels.params.clone()
        index = torch.randint(0, NUM_PARAMS, (n, k), generator=self.rng, device=self.device).to(dev)
        direction = (torch.randint(0, 3, (n, k), generator=self.rng, device=self.device) - 1).to(dev)
        rough = torch.rand(n, k, generator=self.rng, device=self.device).to(dev) * MUTATION_STEPS[0]
        step = torch.where(index == 0, rough, MUTATION_STEPS.to(dev)[index])
        low, high = FULL_LOW.to(dev), FULL_HIGH.to(dev)
        rows = torch.arange(n, device=dev)
        for e in range(k):
            i = index[:, e]
            value = params[rows, i] + direction[:, e] * step[:, e]
            value = torch.minimum(torch.maximum(value, low[i]), high[i])
            value = torch.where(i == _STAIR_STEPS, torch.round(value), value)
            params[rows, i] = value
        seed = draw_seeds(n, self.rng, self.device).to(dev)
        seed = torch.where(seed == levels.seed, (seed + 1) % SEED_HIGH, seed)
        return BipedalLevel(params=params, seed=seed, batch_size=[n])


def make_generator(name: str, **kwargs) -> EasyGenerator | FullGenerator:
    """Generator by config name: ``"easy"`` (ACCEL / TRACED) or ``"full"`` (DR / PLR⊥)."""
    table = {"easy": EasyGenerator, "full": FullGenerator}
    if name not in table:
        raise ValueError(f"unknown BipedalWalker level generator {name!r}; choose from {sorted(table)}")
    return table[name](**kwargs)
