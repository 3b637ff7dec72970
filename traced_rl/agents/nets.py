"""Layers shared by the students."""

from __future__ import annotations

import math
from collections.abc import Sequence

from torch import nn

__all__ = ["tanh_mlp"]


def tanh_mlp(in_size: int, hidden: Sequence[int], out: int, out_gain: float) -> nn.Sequential:
    """``[*B, in_size] -> [*B, out]``: Tanh hidden layers (orthogonal, gain √2), a linear
    output (orthogonal, gain ``out_gain``), zero biases everywhere (the official code's init)."""
    layers: list[nn.Module] = []
    for size in hidden:
        linear = nn.Linear(in_size, size)
        nn.init.orthogonal_(linear.weight, gain=math.sqrt(2))
        nn.init.zeros_(linear.bias)
        layers += [linear, nn.Tanh()]
        in_size = size
    final = nn.Linear(in_size, out)
    nn.init.orthogonal_(final.weight, gain=out_gain)
    nn.init.zeros_(final.bias)
    return nn.Sequential(*layers, final)
