"""The job server's side of redundant evaluation (coordinator/verify.py keeps the answers).

A mixin of JobServer (coordinator/jobserver.py): it reads and changes the server's current
batch (``cur``: board, verifier), ``status``, ``barred``, ``journal`` and ``log``. Also says
which workers are still unproven (no accepted result yet): they get one job per lease, and a
proven worker may take over their jobs.
"""
from __future__ import annotations

import json
import time

from protocol import messages as m
from protocol.files import atomic_write

from .sqp import EvalResult
from .verify import source


class VerifyingServer:
    def _unproven(self, identity: str) -> bool:
        w = self.status.workers.get(identity)
        return w is None or w.jobs_done == 0

    def _second_opinion(self, r: m.ResultMsg, res: EvalResult, now: float) -> EvalResult | None:
        """An answer to a job chosen for verification: the agreed answer once two workers
        agree (liars barred), or None after requeueing the job for another worker."""
        cur = self.cur
        v = cur.verifier.offer(r.index, r.worker_id, res)
        if v.action == "again" and self._alone_settles() and not self._alone[0] - v.exclude:
            # nobody else could take it and the wait is over: the answer stands now (asking
            # again would leave the one worker polling until the next _settle_unverifiable)
            got = cur.verifier.give_up(r.index)
            if got is not None:
                self.status.unverified_jobs += 1
                return got[1]
        if v.action == "again":
            cur.board.requeue(r.index, v.exclude)
            cur.board.renew(r.worker_id, now)
            return None
        if v.action == "failed":
            self.log(f"batch {cur.batch.seq} job {r.index}: no two of {len(v.exclude)} answers agree; "
                     "answered as failed")
            return EvalResult.failed(self.s.spec, "unverifiable: no two workers gave the same answer")
        self.status.verified_jobs += 1
        for liar in v.liars:
            self.status.verify_mismatches += 1
            self._bar(liar, f"batch {cur.batch.seq} job {r.index}")
        return v.result

    def _bar(self, identity: str, where: str) -> None:
        if identity in self.barred:
            return
        self.barred.add(identity)
        self.status.barred_workers.append(identity)
        host = source(identity)
        if host != identity:
            # its own certificate too (verify.source: never site init's shared one, which every
            # host may hold): a new process (a new key, so a new identity) of the same host gets
            # nothing either, until the site revokes the credential
            self.barred.add(host)
            self.status.barred_workers.append(host)
        if self.s.barred_path is not None:
            atomic_write(self.s.barred_path, json.dumps(sorted(self.barred)).encode())
        lost = self.cur.board.worker_lost(identity) if self.cur is not None else []
        self.log(f"worker {identity} barred: its answer to {where} was contradicted by two other "
                 f"workers; its jobs {lost[:10]} are requeued")

    def _able_sources(self) -> frozenset:
        """The sources (verify.source) that could give a second opinion now: live, not barred,
        and asking (heard from within verify_wait_s; a token holder that never asks for work,
        a hoarder say, must not keep a job waiting for ever)."""
        recent = time.time() - max(1.0, self.s.verify_wait_s)
        return frozenset({source(w.id) for w in self.status.live_workers()
                          if w.last_seen >= recent and w.id not in self.barred} - self.barred)

    def _alone_settles(self) -> bool:
        """Have the able sources been the same for verify_wait_s (alone_due; updates it)?"""
        self._alone, due = alone_due(self._alone, self._able_sources(), time.monotonic(),
                                     self.s.verify_wait_s)
        return due

    def _settle_unverifiable(self) -> None:
        """A chosen job with one answer, queued, that no other able worker can take, once the
        able workers have been the same for verify_wait_s (a one-worker run, or one host
        certificate): the answer stands, counted as unverified. Able: live, not barred, and
        heard from within verify_wait_s. The wait is for the run, not per job (``alone_due``):
        a one-worker run waits once, not in every batch that draws a job for verification."""
        if self.s.verify_fraction <= 0:
            return
        # sampled every tick (10 Hz), answers waiting or not: a worker that joins and falls
        # silent between two answers to chosen jobs still starts the wait again
        due = self._alone_settles()
        cur = self.cur
        if not due or cur is None or not cur.verifier.answers:
            return
        able = self._alone[0]
        for i in list(cur.verifier.answers):
            if not cur.board.is_queued(i) or able - cur.verifier.answered_by(i):
                continue
            got = cur.verifier.give_up(i)
            if got is None:
                continue
            ident, res = got
            if cur.board.complete(i, ident, res, time.monotonic()) == "accepted":
                if self.journal is not None:
                    self.journal.append(cur.key, i, res)
                self.status.accepted(ident)
                self.status.unverified_jobs += 1


def alone_due(state: tuple | None, able: frozenset, now: float, wait_s: float) -> tuple[tuple, bool]:
    """(new state, due): ``state`` is (the able sources, since when they have been those),
    monotonic s; due once the same set has stood for ``wait_s``. A change of the set (a worker
    joins, leaves or falls silent) starts the wait again: a second opinion may be coming. Per
    job this wait cost every short batch of a one-worker run verify_wait_s (2 s by default,
    most of the wall time of a small problem's solve)."""
    if state is None or state[0] != able:
        state = (able, now)
    return state, now - state[1] >= wait_s
