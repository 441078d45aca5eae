"""The job server's side of leasing: who gets which jobs of the current batch, the batch
announcement a lease gives access to, and the requests no worker can be sent.

A mixin of JobServer (coordinator/jobserver.py): it reads and changes the server's current
batch (``cur``: board, batch, announcement), ``status``, ``tokens``, ``barred`` and ``log``;
the rules are protocol/messages.py's "Binding" and the module doc of jobserver.py.
"""
from __future__ import annotations

import json
import math
import re
import time
from typing import Any, NamedTuple

import numpy as np

from protocol import codec, keys
from protocol import messages as m
from protocol.files import atomic_write
from protocol.session import Incoming

from .sqp import EvalResult

NO_WORK_RETRY_S = 0.05  # a worker that found nothing to lease asks again after this
#: s a lease request that finds nothing to lease is held before it is answered NoWork: it is
#: answered with a Lease as soon as jobs are queued (the next batch, a requeue) instead of
#: the worker asking again every NO_WORK_RETRY_S (a storm of NoWork at every batch's tail with
#: many workers). Well below a worker's query timeout (worker.service, request_timeout_s 10).
PARK_S = 1.0
#: a floating-point environment digest as model.numerics.fingerprint makes it (16 hex digits;
#: up to 64, a whole sha256, accepted); anything else never reaches a log or numerics.json
DIGEST = re.compile(r"[0-9a-f]{16,64}")


class Held(NamedTuple):
    """A lease request held for work (LeasingServer._answer_or_park)."""

    inc: Incoming
    host: str
    max_jobs: int
    prefix: bytes  # the encoded AckBatch the lease rides in, or b"" for a LeaseRequest
    deadline: float  # monotonic s: answered NoWork then


def barred_credential(cred: str) -> str:
    """The entry of the barred set (and barred.json) that bars every session of a worker
    certificate (coordinator/verification.py bars a liar's credential with its identity)."""
    return f"credential:{cred}"


class LeasingServer:
    def _on_lease(self, inc: Incoming, req: m.LeaseRequest) -> None:
        err = self._check_run_worker(req.run_id, req.worker_id)
        if not err and req.max_jobs < 1:
            err = f"LeaseRequest.max_jobs: must be >= 1, got {req.max_jobs}"
        if err:
            return self._reject(inc, err)
        cred = keys.credential_of(inc.key)
        if cred is None:
            return self._reject(inc, f"lease key {inc.key}: no credential chunk (gaitopt/RUN/lease/CRED)")
        try:
            ident = keys.bound_identity(cred, keys.worker_identity(req.worker_id, req.worker_key))
        except ValueError as exc:
            return self._reject(inc, f"LeaseRequest.worker_key: {exc}", refused="bad_worker_key")
        if ident in self.barred or barred_credential(cred) in self.barred:
            return self._reject(inc, "this worker is barred: its answers were contradicted by "
                                     "two other workers", refused="barred")
        why = self._numerics_refusal(ident, req.numerics)
        if why:
            return self._reject(inc, why, refused="numerics")
        self._answer_or_park(inc, ident, req.host, req.max_jobs)

    def _answer_or_park(self, inc: Incoming, ident: str, host: str, max_jobs: int,
                        prefix: bytes = b"") -> None:
        """Reply to a request for work: a Lease, a NoWork that waiting cannot change (no
        liveliness, barred, failed on this batch), or, when there is simply nothing to lease
        now, hold the query up to PARK_S (_release_parked answers it). ``prefix``: the encoded
        AckBatch the lease rides in (a ResultBatch's next_jobs), or b"" for a LeaseRequest."""
        old = self._parked.pop(ident, None)
        if old is not None:  # the same worker asks again: its earlier query is moot (given up)
            self._reply_parked(old, self._no_work("all jobs leased"))
        ans = self._lease_answer(ident, host, max_jobs)
        if ans is not None:
            return inc.reply(codec.with_lease(prefix, ans) if prefix else ans)
        inc.held = True
        self._parked[ident] = Held(inc, host, max_jobs, prefix, time.monotonic() + PARK_S)

    def _no_work(self, reason: str) -> bytes:
        return codec.encode(m.NoWork(run_id=self.s.run_id, retry_s=NO_WORK_RETRY_S, reason=reason))

    @staticmethod
    def _reply_parked(h: Held, ans: bytes) -> None:
        h.inc.reply(codec.with_lease(h.prefix, ans) if h.prefix else ans)

    def _release_parked(self, now: float, final: str = "") -> None:
        """Answer held lease requests: with a Lease once jobs are queued (tried only when the
        batch or its queued count changed since the last pass, and only while some are
        queued), NoWork at their deadline, or all of them NoWork with reason ``final`` (the
        batch is done: none is held through the optimizer's step, which can outlast a
        worker's query timeout; the session closes or is swapped)."""
        if not self._parked:
            return
        if final:
            entries, self._parked = list(self._parked.values()), {}
            for h in entries:
                self._reply_parked(h, self._no_work(final))
            return
        mark = None if self.cur is None else (self.cur.batch.seq, self.cur.board.counts()["queued"])
        lease = mark is not None and mark[1] > 0 and mark != self._park_tried
        self._park_tried = mark
        for ident, h in list(self._parked.items()):  # in the order they asked
            ans = None
            if lease:
                ans = self._lease_answer(ident, h.host, h.max_jobs)
                lease = self.cur.board.counts()["queued"] > 0  # the rest wait for a change
            if ans is None and now >= h.deadline:
                ans = self._no_work("all jobs leased")
            if ans is not None:
                del self._parked[ident]
                self._reply_parked(h, ans)

    def _numerics_refusal(self, ident: str, numerics: str) -> str:
        """Why worker ``ident`` may not take jobs of this run for its floating-point
        environment digest (model/numerics.py), or "". The first worker to ask sets the
        run's digest (kept in numerics.json); the others must match it, unless [server]
        mixed_numerics: their results would differ in the last bits from the run's."""
        if not DIGEST.fullmatch(numerics):
            shown = "empty" if not numerics else f"{numerics[:40]!r} is not 16-64 lowercase hex digits"
            return f"{m.NUMERICS_MISMATCH}LeaseRequest.numerics: {shown} (a worker sends its digest)"
        if self.status.numerics is None:
            self.status.numerics = numerics
            if self.s.numerics_path is not None:
                atomic_write(self.s.numerics_path, json.dumps(
                    {"numerics": numerics, "first_worker": ident, "time": round(time.time(), 3)}).encode())
            self.log(f"floating-point environment of this run: {numerics} (set by worker {ident})")
            return ""
        if numerics == self.status.numerics or self.s.mixed_numerics:
            return ""
        where = f" ({self.s.numerics_path})" if self.s.numerics_path is not None else ""
        return (f"{m.NUMERICS_MISMATCH}this worker's floating-point environment {numerics} differs "
                f"from the run's {self.status.numerics}{where}: its results would not agree bit for "
                "bit with the run's (libm, numpy or library versions differ; `python -m "
                "model.numerics` prints a host's digest). Run it where the digest matches, or "
                "set [server] mixed_numerics = true (the run is then not bitwise reproducible)")

    def _lease_answer(self, worker_id: str, host: str, max_jobs: int) -> bytes | None:
        """The encoded Lease or NoWork for worker identity ``worker_id`` (keys.worker_identity:
        proven by its key in a LeaseRequest, or by its lease tokens in a ResultBatch asking for
        next_jobs) that holds nothing and asks for up to ``max_jobs`` jobs. The Lease carries a
        new token; it must go only into the reply to the query that asked. None when there is
        just nothing to lease now (between batches, all leased): the query is held for work."""
        w = self.status.workers.get(worker_id)
        if w is None or not w.alive:
            # Leases only to a session that holds its liveliness token (so each identity is
            # a live session, admitted by the transport's access control).
            self.status.refused["no_liveliness"] = self.status.refused.get("no_liveliness", 0) + 1
            return codec.encode(m.NoWork(run_id=self.s.run_id, retry_s=0.1,
                                         reason="no liveliness token for this worker yet"))
        if worker_id in self.barred or barred_credential(keys.credential_of_identity(worker_id)) in self.barred:
            # (a LeaseRequest of a barred worker is refused before; this is the piggybacked one)
            return codec.encode(m.NoWork(run_id=self.s.run_id, retry_s=5.0, reason="this worker is barred"))
        self.status.seen(worker_id, host)
        now = time.monotonic()
        if self.cur is not None:
            # A worker asks for work only when it holds none (it runs one lease at a time), so
            # jobs still leased to it never reached it: a lease reply that arrived after its
            # request had timed out (a busy coordinator), or a batch it could not fetch. Requeue
            # them now; renewing them instead kept them in flight for ever (a run stalled so).
            stale = self.cur.board.worker_lost(worker_id)
            if stale:
                self.log(f"worker {worker_id} asks for work while holding jobs {stale[:10]}: "
                         "their lease never reached it; requeued")
        if self.cur is None:
            return None
        if worker_id in self.cur.broken:
            return codec.encode(m.NoWork(run_id=self.s.run_id, retry_s=5.0,
                                         reason="this worker failed on this batch"))
        # Spread small batches (line search, SOC) over the live workers: no more than an even
        # share of what is queued per lease (never less than one job).
        live = max(1, len(self.status.live_workers()))
        share = -(-self.cur.board.counts()["queued"] // live)
        # A worker that has not delivered an accepted result yet gets one job at a time (so
        # ever new identities cannot hoard a batch).
        # A proven worker that finds the queue empty takes over jobs held by unproven ones
        # (the first result wins; honest duplicates are harmless): hoarders only delay a
        # batch until some worker has proven itself.
        cap = self.s.batch_size if w.jobs_done > 0 else 1
        unproven = frozenset() if w.jobs_done == 0 else frozenset(
            h for h, s in self.cur.board.stats.items() if s.in_flight > 0 and self._unproven(h))
        idx = self.cur.board.lease(worker_id, now, max(1, min(max_jobs, cap, share)),
                                   take_from=unproven)
        if not idx:
            return None
        reqs = self.cur.batch.requests
        jobs = tuple(m.Job(index=int(i), kind=reqs[i].kind, var=int(reqs[i].var),
                           step=float(reqs[i].step),
                           x=None if reqs[i].x is None else np.asarray(reqs[i].x, dtype=np.float64))
                     for i in idx)
        self._update_jobs()
        token = self.tokens.issue(worker_id, self.cur.batch.seq, idx,
                                  cap=4 * (len(self.cur.batch.requests) + 256))
        try:
            return codec.encode(m.Lease(run_id=self.s.run_id, batch_id=self.cur.batch.seq,
                                        iteration=self.cur.batch.iteration, jobs=jobs,
                                        token=token, worker=worker_id))
        except codec.ProtocolError as exc:  # our own request cannot be sent: never lease it
            self.cur.board.restore_results({int(i): EvalResult.failed(self.s.spec, f"invalid request: {exc}")
                                            for i in idx})
            self.log(f"batch {self.cur.batch.seq}: jobs {list(idx)} cannot be encoded ({exc}); "
                     f"answered as failed evaluations")
            return codec.encode(m.NoWork(run_id=self.s.run_id, retry_s=0.0, reason="try again"))

    def _on_batch(self, inc: Incoming, q: m.BatchQuery) -> None:
        err = self._check_run_worker(q.run_id, q.worker_id)
        if err:
            return self._reject(inc, err)
        if keys.batch_id_of(inc.key) != q.batch_id:
            return self._reject(inc, f"BatchQuery.batch_id {q.batch_id} does not match key {inc.key}")
        if self.cur is not None and q.batch_id == self.cur.batch.seq:
            rec, why = self.tokens.lookup(q.token, q.batch_id, None)
            if rec is None:
                return self._reject(inc, f"BatchQuery.token: {why}", refused="batch_without_lease")
        if self.cur is None or q.batch_id != self.cur.batch.seq:
            cur = None if self.cur is None else self.cur.batch.seq
            return inc.reply(codec.encode(m.ErrorReply(
                reason=f"batch {q.batch_id} is not being served (current: {cur})")))
        inc.reply(self.cur.announce)


def invalid_requests(batch: Any, spec: Any) -> dict:
    """{index: failed EvalResult} for requests no worker can evaluate (non-finite or
    wrongly sized points, variables out of range): they are answered here as failed
    evaluations, which the optimizer handles, instead of being leased forever."""
    def failed(reason: str):
        return EvalResult.failed(spec, reason)

    base = np.asarray(batch.base_x, dtype=np.float64)
    base_ok = base.shape == (spec.n,) and bool(np.all(np.isfinite(base)))
    out = {}
    for r in batch.requests:
        if r.kind in ("base", "perturb") and not base_ok:
            out[r.index] = failed("invalid request: base_x non-finite or of the wrong size")
        elif r.kind == "perturb" and not (0 <= r.var < spec.n and math.isfinite(r.step)):
            out[r.index] = failed(f"invalid request: perturb var {r.var}, step {r.step}")
        elif r.kind == "point":
            x = None if r.x is None else np.asarray(r.x, dtype=np.float64)
            if x is None or x.shape != (spec.n,) or not np.all(np.isfinite(x)):
                out[r.index] = failed("invalid request: point x missing, non-finite or of the wrong size")
        elif r.kind not in ("base", "perturb", "point"):
            out[r.index] = failed(f"invalid request: unknown kind {r.kind!r}")
    return out
