"""Lease tokens: what each unguessable token handed out with a Lease stands for.

A result, a worker error or a batch-announcement query is accepted only with the token of a
lease of that batch (covering the job, for a result); the lease's holder is who answered.
Tokens of the current batch and the one before are kept (a result of the previous batch is
"late", not forged); at most ``cap`` per batch, the oldest going first (a result under a
forgotten token is refused and its job simply redone). Pure state, no I/O.
"""
from __future__ import annotations

import secrets
from dataclasses import dataclass
from typing import Iterable

TOKEN_BYTES = 16  # 128 bits from the OS's CSPRNG
# tokens drawn from the CSPRNG per read: one getrandom call costs ~30 us on the 2-core VM,
# about a fifth of the job server's CPU per lease at batch size 1; slices of one larger read
# are as unpredictable (each byte is used once)
POOL_TOKENS = 256


@dataclass(frozen=True)
class LeaseRec:
    """What a lease token stands for: the identity it was given to, its batch and jobs."""

    identity: str
    batch_id: int
    indices: frozenset


class LeaseTokens:
    def __init__(self):
        self._by_token: dict[str, LeaseRec] = {}
        self._pool, self._at = b"", 0

    def _new_token(self) -> str:
        if self._at >= len(self._pool):
            self._pool, self._at = secrets.token_bytes(TOKEN_BYTES * POOL_TOKENS), 0
        self._at += TOKEN_BYTES
        return self._pool[self._at - TOKEN_BYTES:self._at].hex()

    def __len__(self) -> int:
        return len(self._by_token)

    def issue(self, identity: str, batch_id: int, indices: Iterable[int], cap: int) -> str:
        """A new token for a lease of ``indices`` of batch ``batch_id`` to ``identity``."""
        while len(self._by_token) >= max(1, cap):
            self._by_token.pop(next(iter(self._by_token)))
        token = self._new_token()
        self._by_token[token] = LeaseRec(identity, int(batch_id), frozenset(int(i) for i in indices))
        return token

    def keep_only(self, batch_id: int | None) -> None:
        """Forget every token not of batch ``batch_id`` (called when a new batch starts)."""
        self._by_token = {t: r for t, r in self._by_token.items() if r.batch_id == batch_id}

    def lookup(self, token: str, batch_id: int, index: int | None) -> tuple[LeaseRec | None, str]:
        """The lease ``token`` stands for if it is one of batch ``batch_id`` (covering job
        ``index`` unless None), else None and why."""
        rec = self._by_token.get(token) if isinstance(token, str) else None
        if rec is None:
            return None, "not the token of any lease of this run (a result needs the token of its lease)"
        if rec.batch_id != batch_id:
            return None, f"the token is of a lease of batch {rec.batch_id}, not {batch_id}"
        if index is not None and index not in rec.indices:
            return None, f"the token's lease does not cover job {index}"
        return rec, ""
