"""Per-peer rate limits of the job server: one token bucket per claimed identity.

A "peer" is what a query says it is (a worker identity, proven later by its key or lease
tokens; "run" for run queries; "invalid" for bytes that decode to no message), because the
transport does not tell the coordinator which session sent a query. So a flood under one
identity is cut to ``rate`` per second, and a flood of garbage shares one bucket; a flood
under ever new identities is bounded by the leasing rules (no liveliness token, no work; one
job at a time until proven) and by ``max_keys`` (the least recently used bucket is dropped).
Pure: the caller passes the clock.
"""
from __future__ import annotations

from collections import OrderedDict


class TokenBuckets:
    """allow(key, now) -> bool: each key earns ``rate`` tokens per second up to ``burst`` and
    spends one per allowed query; rate 0 = no limit. At most ``max_keys`` buckets are kept."""

    def __init__(self, rate: float, burst: float, max_keys: int = 4096):
        if rate < 0 or (rate > 0 and burst < 1) or max_keys < 1:
            raise ValueError(f"TokenBuckets: need rate >= 0, burst >= 1, max_keys >= 1; got "
                             f"{rate}, {burst}, {max_keys}")
        self.rate, self.burst, self.max_keys = float(rate), float(burst), int(max_keys)
        self._b: OrderedDict[str, tuple[float, float]] = OrderedDict()  # key -> (tokens, at)

    def allow(self, key: str, now: float) -> bool:
        if self.rate == 0:
            return True
        tokens, at = self._b.pop(key, (self.burst, now))
        tokens = min(self.burst, tokens + max(0.0, now - at) * self.rate)
        ok = tokens >= 1.0
        self._b[key] = (tokens - 1.0 if ok else tokens, now)
        while len(self._b) > self.max_keys:
            self._b.popitem(last=False)
        return ok

    def __len__(self) -> int:
        return len(self._b)
