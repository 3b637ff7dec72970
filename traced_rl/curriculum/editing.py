"""Which replayed levels ACCEL edits (spec §3.1; paper Alg. 1).

Both rules pick the ``n`` entries with the *smallest* value of a flat vector; they differ
in what the vector holds:

* ``paper``: the approximated regret of each level just replayed (one entry per level:
  a level played by several envs counts once, with its lowest value);
* ``reference``: per env, ``mean episode return − clamp(mean |R − V|, −1, 1)`` of the
  rollout (:func:`reference_edit_statistic`), attributed to the first level that env
  played; the official code then copies each parent ``num_envs / n`` times.

Sorting is over a flattened 1-D vector: the DCD code argsorted a 2-D array and so always
picked the first level (facebookresearch/dcd issue #11).
"""

from __future__ import annotations

import torch

__all__ = ["select_for_editing", "reference_edit_statistic"]


def reference_edit_statistic(mean_return: torch.Tensor, mean_abs_value_error: torch.Tensor) -> torch.Tensor:
    """``mean_return − clamp(mean |R − V|, −1, 1)`` per env, ``float[E]`` (spec §3.1)."""
    return mean_return.reshape(-1) - mean_abs_value_error.reshape(-1).clamp(-1.0, 1.0)


def select_for_editing(indices: torch.Tensor, values: torch.Tensor, n: int, *, unique: bool = True) -> torch.Tensor:
    """The ``n`` buffer slots with the smallest ``values``.

    Args:
        indices: ``int64[...]`` buffer slots (any shape; flattened).
        values: ``float[...]`` same shape: the regret (paper) or the per-env statistic
            (reference) of each entry.
        n: how many to pick (fewer if fewer distinct entries exist with ``unique``).
        unique: one entry per slot, keeping its smallest value (paper); ``False`` keeps
            every entry (reference: one per env).

    Returns:
        ``int64[min(n, K)]`` slots, smallest value first; ties go to the earlier entry.
    """
    indices = torch.as_tensor(indices, dtype=torch.int64).reshape(-1)
    values = torch.as_tensor(values, dtype=torch.float32).reshape(-1)
    if indices.shape != values.shape:
        raise ValueError(f"indices and values must have the same number of entries, "
                         f"got {indices.numel()} and {values.numel()}")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if unique:
        slots, inverse = torch.unique(indices, return_inverse=True)
        best = torch.full((slots.numel(),), float("inf")).scatter_reduce(0, inverse, values, "amin")
        first = torch.full((slots.numel(),), indices.numel(), dtype=torch.int64).scatter_reduce(
            0, inverse, torch.arange(indices.numel()), "amin")
        # order by value, then by first appearance
        order = torch.argsort(first, stable=True)
        order = order[torch.argsort(best[order], stable=True)]
        return slots[order[:n]]
    order = torch.argsort(values, stable=True)
    return indices[order[:n]]
