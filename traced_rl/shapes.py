"""Bucketed batch sizes, so that a long run meets a bounded set of tensor shapes (issue 13).

On CPU, torch runs convolutions, transposed convolutions and LSTMs through oneDNN, which
builds a kernel for every distinct input shape and keeps it: in oneDNN's primitive cache
(``ONEDNN_PRIMITIVE_CACHE_CAPACITY``, 1024 entries) and in torch's own
(``LRU_CACHE_CAPACITY``, 1024 entries). One shape costs 150-330 KiB (measured with torch 2.13
on the maze transition model; ``benchmarks/memory_soak.py``, docs/benchmarks.md). A model
fed batches whose size changes from call to call, say one row per episode of a rollout,
keeps building kernels: its process grows by that much per new size until the caches are
full, hundreds of MB later. It is no leak in the strict sense, but it looked like one in
every soak (the transition-model worker grew ~30 MB per 1000 jobs in the paper preset; the
main process ~0.3 MB per 100 cycles, from the critic's bootstrap rows).

:func:`bucket` rounds a size up to one of a few sizes per octave; :func:`pad_rows` and
:func:`padded_index` pad a batch to it. The caller runs the model on the padded batch and
drops the extra rows' outputs, which rows of a batch never influence (convolutions, linear
layers and single LSTM steps are per row; in an LSTM's time dimension the extra steps come
after the real ones). Bucketed, the caches also hit, which made the transition model's
batch steps ~20% faster.
"""

from __future__ import annotations

import torch

__all__ = ["bucket", "pad_rows", "padded_index"]


def bucket(n: int, per_octave: int = 4) -> int:
    """``n`` rounded up: exact up to ``2 * per_octave``, then ``per_octave`` sizes per octave
    (4: ..., 8, 10, 12, 14, 16, 20, 24, ...; 2: ..., 4, 6, 8, 12, 16, 24, ...; 1: powers of
    two), at most 25% / 50% / 100% more."""
    if per_octave not in (1, 2, 4, 8):
        raise ValueError(f"per_octave must be 1, 2, 4 or 8, got {per_octave}")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    step = 1 << max(0, (n - 1).bit_length() - per_octave.bit_length())
    return -(-n // step) * step


def pad_rows(x: torch.Tensor, per_octave: int = 4) -> torch.Tensor:
    """``x`` with zero rows appended up to ``bucket(len(x))`` rows (``x`` itself if none)."""
    n = x.shape[0]
    extra = bucket(n, per_octave) - n
    return x if extra == 0 else torch.cat([x, x.new_zeros(extra, *x.shape[1:])])


def padded_index(n: int, per_octave: int = 4, device: torch.device | str | None = None) -> torch.Tensor:
    """``arange(n)`` followed by zeros up to ``bucket(n)`` entries: indexing a batch with it
    pads the batch with copies of its first row (valid inputs for any model, unlike zeros)."""
    index = torch.zeros(bucket(n, per_octave), dtype=torch.int64, device=device)
    index[:n] = torch.arange(n, device=device)
    return index
