"""Issue 13: the shapes the models meet are bucketed, so their kernel caches stay bounded."""

from __future__ import annotations

import pytest
import torch

from traced_rl.shapes import bucket, pad_rows, padded_index


@pytest.mark.parametrize("per_octave,limit", [(1, 1.0), (2, 0.5), (4, 0.25)])
def test_buckets_pad_at_most_their_share_and_are_few(per_octave, limit):
    sizes = {bucket(n, per_octave) for n in range(1, 4097)}
    for n in range(1, 4097):
        b = bucket(n, per_octave)
        assert n <= b <= n * (1 + limit) and bucket(b, per_octave) == b  # a bucket is its own bucket
    assert len(sizes) <= 2 * per_octave + 12 * per_octave  # exact up to 2·per_octave, then per_octave per octave
    assert [bucket(n, 4) for n in (0, 1, 8, 9, 10, 11, 17, 100)] == [0, 1, 8, 10, 10, 12, 20, 112]
    assert [bucket(n, 1) for n in (1, 3, 5, 64, 65)] == [1, 4, 8, 64, 128]


def test_bucket_refuses_bad_arguments():
    with pytest.raises(ValueError, match="per_octave must be 1, 2, 4 or 8"):
        bucket(10, 3)
    with pytest.raises(ValueError, match="n must be >= 0"):
        bucket(-1)


def test_padding_keeps_the_rows_and_adds_valid_ones():
    x = torch.arange(9 * 2, dtype=torch.float32).view(9, 2)
    padded = pad_rows(x)
    assert padded.shape == (10, 2) and torch.equal(padded[:9], x) and torch.equal(padded[9], torch.zeros(2))
    assert pad_rows(x[:8]) is not None and pad_rows(x[:8]).shape == (8, 2)  # already a bucket: unchanged
    index = padded_index(9)
    assert index.tolist() == [*range(9), 0]
    assert torch.equal(x[index][:9], x) and torch.equal(x[index][9], x[0])  # copies of row 0, not zeros
