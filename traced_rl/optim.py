"""Optimizer state that keeps the optimizer's own implementation across a load.

The library's optimizers (PPO's Adam, the transition model's AdamW) are built with
``foreach=True``: torch picks its multi-tensor implementation by default only on CUDA and
on the CPU loops over the parameters in Python instead. On the CPU the multi-tensor ops
run the same per-tensor kernels, so the numbers are the same bit for bit (tested), and a
step costs less Python: the per-episode schedule of ATPL takes one AdamW step per episode,
~100 per maze batch (docs/benchmarks.md, "Optimizer steps").

``Optimizer.load_state_dict`` replaces every param group's settings by the saved ones,
implementation flags included, so a checkpoint written by an optimizer built without the
flag would switch it back off; :func:`load_optimizer_state` keeps them.
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["IMPLEMENTATION_FLAGS", "load_optimizer_state"]

#: param-group settings that choose how a step is computed, not what it computes
IMPLEMENTATION_FLAGS = ("foreach", "fused")


def load_optimizer_state(optimizer: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    """``optimizer.load_state_dict(state)``, keeping ``optimizer``'s own
    :data:`IMPLEMENTATION_FLAGS` (the state's hyperparameters and moments are loaded)."""
    flags = [{k: group[k] for k in IMPLEMENTATION_FLAGS if k in group} for group in optimizer.param_groups]
    optimizer.load_state_dict(state)
    for group, own in zip(optimizer.param_groups, flags, strict=True):
        group.update(own)
