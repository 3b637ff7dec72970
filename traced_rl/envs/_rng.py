"""Seeded torch generators for level generators and editors."""

from __future__ import annotations

import torch

__all__ = ["make_rng"]


def make_rng(seed: int | None, generator: torch.Generator | None, device) -> torch.Generator:
    """``generator`` if given, else a new one on ``device`` seeded with ``seed`` (``None``: fresh entropy)."""
    if generator is not None:
        return generator
    rng = torch.Generator(device=device)
    if seed is None:
        rng.seed()
    else:
        rng.manual_seed(int(seed))
    return rng
