"""Each domain's levels to and from the tensors ADD's diffusion model and critic work on.

A codec is the one domain-specific piece of :class:`~traced_rl.curriculum.add_teacher.ADDTeacher`:

* ``domain``: the name a generator file records (``"maze"``, ``"bipedal"``);
* ``shape``: one sample's tensor shape;
* ``return_range``: ``(low, high)``, what the critic's return bins cover (returns outside are
  clipped into the end bins);
* ``encode(levels) -> float[B, *shape]`` in ``[-1, 1]``;
* ``decode(x, generator) -> (levels, repaired)``: always valid levels, and ``bool[B]``, True
  where the raw sample broke a rule and was repaired (never rejected).

:class:`MazeCodec` is :mod:`~traced_rl.curriculum.level_codec`'s layout (5 channels over the
interior). :class:`BipedalCodec` maps the 8 terrain parameters linearly from their FULL ranges
to ``[-1, 1]``, as the official code maps its generator's ``[0, 1]`` outputs onto the ranges
(clipped, then ``low + u (high - low)``; docs/curriculum.md, ADD).
"""

from __future__ import annotations

from typing import Any, Protocol

import torch

from traced_rl.curriculum.level_codec import NUM_CHANNELS, decode_levels, encode_levels
from traced_rl.envs.bipedal.generators import draw_seeds
from traced_rl.envs.bipedal.level import FULL_HIGH, FULL_LOW, NUM_PARAMS, BipedalLevel

__all__ = ["LevelCodec", "MazeCodec", "BipedalCodec", "make_codec", "generator_shape"]

_STAIR_STEPS = NUM_PARAMS - 1


class LevelCodec(Protocol):
    domain: str
    shape: tuple[int, ...]
    return_range: tuple[float, float]

    def encode(self, levels: Any) -> torch.Tensor: ...

    def decode(self, x: torch.Tensor, generator: torch.Generator | None = None) -> tuple[Any, torch.Tensor]: ...


class MazeCodec:
    """Maze levels of outer size ``size`` as ``float[B, 5, size - 2, size - 2]``; returns in ``[0, 1]``.

    Args:
        size: the maze's outer size (border included).
        max_walls: the decoder's wall cap (``None``: none); the official code keeps ``n_clutter - 1``.
    """

    domain = "maze"
    return_range = (0.0, 1.0)

    def __init__(self, size: int, max_walls: int | None = None):
        self.size, self.max_walls = int(size), max_walls
        self.shape = (NUM_CHANNELS, self.size - 2, self.size - 2)

    def encode(self, levels) -> torch.Tensor:
        return encode_levels(levels)

    def decode(self, x: torch.Tensor, generator: torch.Generator | None = None):
        # the maze's decoding is deterministic: ``generator`` is not drawn from
        return decode_levels(x, max_walls=self.max_walls)


class BipedalCodec:
    """BipedalWalker levels as ``float[B, 8]``, each parameter's FULL range mapped onto ``[-1, 1]``.

    Decoding clips to ``[-1, 1]`` (NaN counts as -1, the low end), maps back, rounds
    ``stair_steps`` (as :class:`~traced_rl.envs.bipedal.generators.FullGenerator` does) and
    draws a fresh terrain seed per level from ``generator``; a level is *repaired* when any of
    its 8 values was outside ``[-1, 1]`` or not finite. Returns lie in ``[0, 300]`` (the
    official critic's bins: a fall's -100 lands in the lowest bin, a solved course's ~300 in
    the highest).
    """

    domain = "bipedal"
    shape = (NUM_PARAMS,)
    return_range = (0.0, 300.0)

    def encode(self, levels: BipedalLevel) -> torch.Tensor:
        """``BipedalLevel[B]`` -> ``float32[B, 8]`` in ``[-1, 1]``."""
        if not isinstance(levels, BipedalLevel) or levels.batch_dims != 1:
            raise ValueError(f"levels must be a 1-D batch of BipedalLevel, got {type(levels).__name__}")
        low, high = FULL_LOW.to(levels.params), FULL_HIGH.to(levels.params)
        return ((levels.params - low) / (high - low) * 2 - 1).float()

    def decode(self, x: torch.Tensor, generator: torch.Generator | None = None) -> tuple[BipedalLevel, torch.Tensor]:
        """``float[B, 8]`` (any values) -> ``(BipedalLevel[B], bool[B])``; draws ``B`` seeds from ``generator``."""
        if x.dim() != 2 or x.shape[1] != NUM_PARAMS:
            raise ValueError(f"x must be [B, {NUM_PARAMS}] (the terrain parameters), got {tuple(x.shape)}")
        x = x.detach().float().cpu()
        repaired = (~torch.isfinite(x) | (x.abs() > 1)).any(-1)
        u = (torch.nan_to_num(x, nan=-1.0, posinf=1.0, neginf=-1.0).clamp(-1, 1) + 1) / 2
        params = FULL_LOW + u * (FULL_HIGH - FULL_LOW)
        params[:, _STAIR_STEPS] = torch.round(params[:, _STAIR_STEPS])
        # the clip can leave a hair outside a range in float32: keep every value inside it
        params = torch.minimum(torch.maximum(params, FULL_LOW), FULL_HIGH)
        seeds = draw_seeds(x.shape[0], generator)  # None: torch's global generator
        return BipedalLevel(params=params, seed=seeds, batch_size=[x.shape[0]]), repaired


def make_codec(domain: str, size: int | None = None, max_walls: int | None = None) -> MazeCodec | BipedalCodec:
    """The codec of ``domain``: ``"maze"`` (needs ``size``) or ``"bipedal"``."""
    if domain == "maze":
        if size is None:
            raise ValueError("the maze codec needs the maze size")
        return MazeCodec(size, max_walls)
    if domain == "bipedal":
        return BipedalCodec()
    raise ValueError(f"unknown ADD domain {domain!r}; known: 'maze', 'bipedal'")


def generator_shape(domain: str, size: int | None = None) -> tuple[int, ...]:
    """One sample's shape for a generator of ``domain`` (and maze ``size``)."""
    return make_codec(domain, size).shape
