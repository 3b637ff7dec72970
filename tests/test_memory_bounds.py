"""Issue 13: the shapes the transition model meets are bucketed, so its kernel caches stay bounded."""

from __future__ import annotations

import pytest

from traced_rl.scoring.atpl import _bucket


@pytest.mark.parametrize("per_octave,limit", [(1, 1.0), (2, 0.5), (4, 0.25)])
def test_buckets_pad_at_most_their_share_and_are_few(per_octave, limit):
    sizes = {_bucket(n, per_octave) for n in range(1, 4097)}
    for n in range(1, 4097):
        b = _bucket(n, per_octave)
        assert n <= b <= n * (1 + limit) and _bucket(b, per_octave) == b  # a bucket is its own bucket
    assert len(sizes) <= 2 * per_octave + 12 * per_octave  # exact up to 2·per_octave, then per_octave per octave
    assert [_bucket(n, 4) for n in (1, 8, 9, 10, 11, 17, 100)] == [1, 8, 10, 10, 12, 20, 112]


def test_bucket_refuses_other_resolutions():
    with pytest.raises(ValueError, match="per_octave must be 1, 2, 4 or 8"):
        _bucket(10, 3)
