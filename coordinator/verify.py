"""Redundant evaluation: a seeded random fraction of a batch's jobs is answered only once two
distinct workers agree.

Rollouts are bitwise deterministic (measured: the same gait evaluations give the same sha256
of cost, eq and ineq in separate processes and with 1 or 2 BLAS threads, on the one CPU model
this project can reach), so honest answers are equal bit for bit and ``tolerance`` defaults
to 0 (bitwise). A job chosen for verification (``Verifier.chosen``, drawn from the run seed
and the batch sequence number, so the same jobs are chosen on every resume) is leased again
to another identity after its first answer; the second answer either agrees (the job is done
with it) or not, and then the job goes to a third, and so on until two answers agree. Every
worker whose answer differs from the agreed one is a liar: the job server bars it.

Pure bookkeeping (no I/O, no clock); the job server asks ``offer`` for every answer to a
chosen job and ``give_up`` when no other worker could ever answer (a one-worker run).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol import keys
from protocol.credentials import SHARED

from .leasing import barred_credential
from .sqp import EvalResult

MAX_ANSWERS = 5  # distinct answers to one job without two agreeing: answered as failed


def source(identity: str) -> str:
    """Who an answer counts as coming from: the worker's own certificate ("credential:CRED",
    the form coordinator.leasing.barred_credential bars) when it has one, else the identity
    itself (anonymous workers, and site init's shared certificate, which many hosts hold).
    Two processes of one host certificate are one opinion, not two."""
    cred = keys.credential_of_identity(identity)
    return barred_credential(cred) if cred and cred not in (keys.ANONYMOUS, SHARED) else identity


def same(a: EvalResult, b: EvalResult, tolerance: float = 0.0) -> bool:
    """Do two answers agree? tolerance 0: bitwise equal cost, eq, ineq, res and ok; else each
    number within tolerance * max(1, |a|, |b|)."""
    if bool(a.ok) != bool(b.ok):
        return False
    def flat(e: EvalResult) -> np.ndarray:  # res too: the Gauss-Newton model is built from it
        return np.concatenate(([e.cost], np.asarray(e.eq, np.float64).ravel(),
                               np.asarray(e.ineq, np.float64).ravel(),
                               np.asarray(getattr(e, "res", ()), np.float64).ravel()))
    xa, xb = flat(a), flat(b)
    if xa.shape != xb.shape:
        return False
    if tolerance <= 0.0:
        return xa.astype("<f8").tobytes() == xb.astype("<f8").tobytes()
    scale = np.maximum(1.0, np.maximum(np.abs(xa), np.abs(xb)))
    return bool(np.all(np.abs(xa - xb) <= tolerance * scale))


@dataclass(frozen=True)
class Verdict:
    """What to do with an answer to a chosen job. action: "again" (lease it to another
    worker, never to ``exclude``), "done" (``result`` is the job's answer) or "failed" (no
    two of MAX_ANSWERS answers agree). liars: identities whose answers disagree with the
    agreed one."""

    action: str
    result: EvalResult | None = None
    exclude: frozenset = frozenset()
    liars: tuple = ()


@dataclass
class Verifier:
    """The verification state of one batch."""

    seed: int
    batch_seq: int
    n_jobs: int
    fraction: float
    tolerance: float = 0.0
    chosen: frozenset = field(init=False)
    answers: dict = field(default_factory=dict)  # index -> [(identity, EvalResult)]

    def __post_init__(self):
        if not 0.0 <= self.fraction <= 1.0:
            raise ValueError(f"verify fraction must be in [0, 1], got {self.fraction}")
        rng = np.random.default_rng(np.random.SeedSequence([int(self.seed) & 0xFFFFFFFF, int(self.batch_seq)]))
        draw = rng.random(self.n_jobs)
        self.chosen = frozenset(int(i) for i in np.flatnonzero(draw < self.fraction))

    def answered_by(self, index: int) -> frozenset:
        """The sources (``source``) that answered job ``index``: not to be asked again."""
        return frozenset(source(w) for w, _ in self.answers.get(index, ()))

    def offer(self, index: int, identity: str, result: EvalResult) -> Verdict:
        """An answer to chosen job ``index`` from ``identity`` (its lease's holder)."""
        got = self.answers.setdefault(index, [])
        if source(identity) in self.answered_by(index):  # the same source again: not a second opinion
            return Verdict("again", exclude=self.answered_by(index))
        got.append((identity, result))
        for w, r in got[:-1]:
            if same(r, result, self.tolerance):
                agreed = r
                liars = tuple(v for v, s in got if not same(s, agreed, self.tolerance))
                del self.answers[index]
                return Verdict("done", result=agreed, liars=liars)
        if len(got) >= MAX_ANSWERS:
            del self.answers[index]
            return Verdict("failed", exclude=frozenset(source(w) for w, _ in got))
        return Verdict("again", exclude=self.answered_by(index))

    def give_up(self, index: int) -> tuple[str, EvalResult] | None:
        """No other worker can answer: the single answer stands, (identity, result). None if
        there is none, or several that disagree (then the job must wait for another worker)."""
        got = self.answers.get(index, [])
        if len(got) != 1:
            return None
        del self.answers[index]
        return got[0]
