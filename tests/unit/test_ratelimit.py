"""coordinator.ratelimit.TokenBuckets on a hand clock."""
from __future__ import annotations

import pytest

from coordinator.ratelimit import TokenBuckets


def test_burst_then_rate_per_key():
    b = TokenBuckets(rate=10.0, burst=5)
    assert [b.allow("a", 0.0) for _ in range(7)] == [True] * 5 + [False] * 2
    assert b.allow("b", 0.0)  # another key has its own bucket
    assert not b.allow("a", 0.05)  # 0.5 token earned: not yet
    assert b.allow("a", 0.1)  # one token (0.05 s + 0.05 s at 10/s)
    assert not b.allow("a", 0.1)
    assert [b.allow("a", 10.0) for _ in range(6)] == [True] * 5 + [False]  # refilled to burst only


def test_off_and_bounded_and_checked():
    off = TokenBuckets(rate=0.0, burst=0)
    assert all(off.allow("x", 0.0) for _ in range(10_000)) and len(off) == 0
    b = TokenBuckets(rate=1.0, burst=1, max_keys=3)
    for k in "abcd":
        assert b.allow(k, 0.0)
    assert len(b) == 3 and b.allow("a", 0.0)  # "a" was dropped (least recent): a fresh bucket
    with pytest.raises(ValueError):
        TokenBuckets(rate=-1.0, burst=1)
