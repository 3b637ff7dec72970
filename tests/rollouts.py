"""Shared by the fused-rollout tests: a level source with its own generator, and an exact
TensorDict comparison."""

from __future__ import annotations

import torch


class PoolSource:
    """Draws levels from a fixed pool with its own generator (ids = pool index + 100)."""

    def __init__(self, levels, seed: int):
        self.levels, self.gen = levels, torch.Generator().manual_seed(seed)
        self.draws = 0

    def draw(self, n: int):
        idx = torch.randint(0, self.levels.shape[0], (n,), generator=self.gen)
        self.draws += n
        return self.levels[idx], idx + 100


def assert_same(a, b) -> None:
    """The same keys, batch size, dim names, dtypes, shapes and values (``torch.equal``)."""
    keys_a = set(a.keys(include_nested=True, leaves_only=True))
    assert keys_a == set(b.keys(include_nested=True, leaves_only=True))
    assert a.batch_size == b.batch_size and a.names == b.names
    for key in keys_a:
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        assert torch.equal(x, y), key
