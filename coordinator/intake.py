"""The job server's side of results: validating what a worker sends (ResultMsg, or a lease's
results in one ResultBatch), binding it to the lease whose token it carries, taking it onto
the job board, journaling it before the acknowledgement, and worker errors.

A mixin of JobServer (coordinator/jobserver.py): it reads and changes the server's current
batch (``cur``), ``status``, ``tokens``, ``barred``, ``journal``, ``cpu_s`` / ``job_cpu_s``
and ``log``.
"""
from __future__ import annotations

import time

import numpy as np

from model.api import value_error
from protocol import codec, keys
from protocol import messages as m
from protocol.session import Incoming

from .sqp import EvalResult

#: the verdicts on a result of the current batch that are a sign of its worker's progress
PROGRESS = ("accepted", "duplicate", "late")


def shows_progress(results, acks, current_batch: int) -> bool:
    """True when some result of the current batch got a PROGRESS verdict: only then are the
    worker's other leases renewed (late results of an earlier batch, unknown ones and worker
    errors renew nothing, so replaying old results cannot keep a stalled lease alive)."""
    return any(r.batch_id == current_batch and a.status in PROGRESS for r, a in zip(results, acks))


class ResultIntake:
    def _holder_of(self, r: m.ResultMsg, kind: str, cred: str | None):
        """(r with worker_id = the identity its lease token was given to, None), or (None,
        (reason, refused counter)) when the token is not one of a lease covering the job, or
        the query came on the key of another credential than the lease's (``cred``: the key's,
        keys.credential_of): who answered is the lease's holder, never the name in the payload."""
        rec, why = self.tokens.lookup(r.token, r.batch_id, r.index)
        if rec is None:
            return None, (f"ResultMsg.token: {why}", kind)
        if cred is None or keys.credential_of_identity(rec.identity) != cred:
            return None, (f"ResultMsg.token: the lease was given to a session of another worker "
                          f"credential than this result's key ({cred})", "result_wrong_credential")
        return m.answered_by(r, rec.identity), None

    def _take_worker_error(self, r: m.ResultMsg) -> m.Ack:
        """The worker could not evaluate (see protocol.messages.WORKER_ERROR): its jobs go back
        to the queue for others, it gets no more of this batch, and the job counts a loss
        (MAX_LOSSES distinct workers failing one job poison it as a failed evaluation)."""
        cur = self.cur
        if cur is None or r.batch_id != cur.batch.seq or not 0 <= r.index < len(cur.batch.requests):
            return m.Ack(run_id=self.s.run_id, batch_id=r.batch_id, index=r.index, status="unknown")
        self.status.worker_errors += 1
        first = r.worker_id not in cur.broken
        cur.broken.add(r.worker_id)
        cur.board.worker_lost(r.worker_id)
        if first:
            self.log(f"worker {r.worker_id} cannot evaluate batch {cur.batch.seq} (job {r.index}): "
                     f"{r.reason[len(m.WORKER_ERROR):][:200]}; its jobs are requeued for others")
            self._count_loss(int(r.index), r.worker_id)
        self._update_jobs()
        return m.Ack(run_id=self.s.run_id, batch_id=r.batch_id, index=r.index, status="requeued")

    def _result_error(self, r: m.ResultMsg, checked: bool = False) -> str:
        """Why ``r`` must be refused ("" if it may be taken). checked: its run and worker id
        are a ResultBatch's, checked once for the batch."""
        err = "" if checked else self._check_run_worker(r.run_id, r.worker_id)
        spec = self.s.spec
        if not err and m.is_worker_error(r.ok, r.reason):
            return ""
        if not err:
            # finite: a decoded message holds finite numbers only (protocol.codec)
            field, why = value_error(spec, r.cost, r.eq, r.ineq, r.res, r.ok, finite=True)
            if field:
                err = f"ResultMsg.{field}: {why}"
            elif r.cpu_s < 0:
                err = f"ResultMsg.cpu_s: must be >= 0, got {r.cpu_s}"
        cur = self.cur
        if not err and (r.batch_id < 0 or cur is None or r.batch_id > cur.batch.seq):
            err = f"ResultMsg.batch_id: unknown batch {r.batch_id} (current: {None if cur is None else cur.batch.seq})"
        if not err and r.batch_id == cur.batch.seq and not 0 <= r.index < len(cur.batch.requests):
            err = f"ResultMsg.index: {r.index} not in [0, {len(cur.batch.requests)})"
        return err

    def _on_result(self, inc: Incoming, r: m.ResultMsg) -> None:
        err = self._result_error(r)
        if err:
            return self._reject(inc, err)
        r, why = self._holder_of(r, "worker_error_without_lease" if m.is_worker_error(r.ok, r.reason)
                                 else "result_without_lease", keys.credential_of(inc.key))
        if r is None:
            return self._reject(inc, why[0], refused=why[1])
        if r.worker_id in self.barred and not m.is_worker_error(r.ok, r.reason):
            return self._reject(inc, "this worker is barred", refused="barred")
        ack = self._take_result(r)
        if self.journal is not None and self._pending_journal:
            self._flush_journal()  # durable before the ack
        inc.reply(codec.encode(ack))

    def _on_result_batch(self, inc: Incoming, rb: m.ResultBatch) -> None:
        """A lease's results in one query: all validated first (one bad item refuses the
        batch, nothing taken), then taken in order, journaled with ONE fsync, acked together.
        Every item must carry the token of a lease covering its job, and all tokens must be of
        one identity: the sender (never the name in the payload). A batch with a missing or
        wrong token is refused as a whole and counted (status.refused
        "result_without_lease"); next_jobs is then not answered either."""
        err = self._check_run_worker(rb.run_id, rb.worker_id)
        if not err and rb.next_jobs < 0:
            err = f"ResultBatch.next_jobs: must be >= 0, got {rb.next_jobs}"
        if not err and rb.next_jobs > 0 and not rb.results:
            err = "ResultBatch.next_jobs: asks for work without results (use a LeaseRequest)"
        for i, r in enumerate(rb.results):
            if err:
                break
            if (r.run_id, r.batch_id, r.worker_id) != (rb.run_id, rb.batch_id, rb.worker_id):
                err = (f"ResultBatch.results[{i}]: run/batch/worker ({r.run_id}, {r.batch_id}, {r.worker_id}) "
                       f"differ from the batch's ({rb.run_id}, {rb.batch_id}, {rb.worker_id})")
            else:
                e = self._result_error(r, checked=True)
                err = f"ResultBatch.results[{i}]: {e}" if e else ""
        if err:
            return self._reject(inc, err)
        bound, ident, cred = [], None, keys.credential_of(inc.key)
        for i, r in enumerate(rb.results):
            b, why = self._holder_of(r, "result_without_lease", cred)
            if b is None:
                return self._reject(inc, f"ResultBatch.results[{i}]: {why[0]}", refused=why[1])
            if ident is not None and b.worker_id != ident:
                return self._reject(inc, f"ResultBatch.results[{i}].token: a lease of another worker "
                                         "(all results of a batch must be the sender's)",
                                    refused="result_without_lease")
            ident = b.worker_id
            bound.append(b)
        if ident is not None and ident in self.barred and not all(
                m.is_worker_error(r.ok, r.reason) for r in bound):
            return self._reject(inc, "this worker is barred", refused="barred")
        acks = [self._take_result(r, each=False) for r in bound]
        # what _take_result left to the end: a sign of life renews the worker's other leases
        # only when some result of the current batch counted (accepted, duplicate or late), as
        # per result before; replaying an old batch's results must not keep leases alive
        if self.cur is not None and ident is not None and shows_progress(bound, acks, self.cur.batch.seq):
            self.cur.board.renew(ident, time.monotonic())
        self._update_jobs()
        if self.journal is not None and self._pending_journal:
            self._flush_journal()  # durable before the acks
        reply = codec.encode(m.AckBatch(run_id=self.s.run_id, batch_id=rb.batch_id, acks=tuple(acks)))
        if rb.next_jobs > 0:  # the lease's last results and the next LeaseRequest in one round trip
            return self._answer_or_park(inc, ident, rb.host, rb.next_jobs, prefix=reply)
        inc.reply(reply)

    def _flush_journal(self) -> None:
        key, items = self._pending_journal[0][0], [(i, res) for _, i, res in self._pending_journal]
        self._pending_journal = []
        self.journal.append_many(key, items)

    def _take_result(self, r: m.ResultMsg, each: bool = True) -> m.Ack:
        """Take one validated result whose worker_id is its lease's holder (see _result_error,
        _holder_of); the Ack to send. Accepted results are queued for the journal (the caller
        flushes before it acks). each=False (a ResultBatch, all of one worker): the renewal
        of the worker's other leases and the status's job counts are left to the caller, once
        for the batch (per result they were a tenth of the job server's CPU per job)."""
        if m.is_worker_error(r.ok, r.reason):
            return self._take_worker_error(r)
        cur = self.cur
        self.status.seen(r.worker_id)
        if r.batch_id < cur.batch.seq:  # an earlier batch, already told to the optimizer
            self.status.late_results += 1
            verdict = "late"
        else:
            res = EvalResult(cost=r.cost, eq=r.eq, ineq=r.ineq, ok=r.ok, reason=r.reason,
                             res=r.res if r.ok else np.zeros(0))
            now = time.monotonic()
            if r.index in cur.verifier.chosen and not cur.board.is_done(r.index):
                res = self._second_opinion(r, res, now)
                if res is None:  # asked another worker; this one is thanked and moves on
                    self._update_jobs()
                    return m.Ack(run_id=self.s.run_id, batch_id=r.batch_id, index=r.index,
                                 status="accepted")
            verdict = cur.board.complete(r.index, r.worker_id, res, now)
            if each and verdict in PROGRESS:
                # Progress is a sign of life: the deadlines of the worker's other leased jobs
                # run from now (a lease of several long jobs must not expire while it works).
                cur.board.renew(r.worker_id, now)
            if verdict == "accepted":
                if self.journal is not None:
                    self._pending_journal.append((cur.key, r.index, res))
                self.status.accepted(r.worker_id)
                self.cpu_s += r.cpu_s
                self.job_cpu_s[r.index] = r.cpu_s
            elif verdict == "duplicate":
                self.status.duplicate_results += 1
            elif verdict == "late":
                self.status.late_results += 1
            else:
                self.status.unknown_results += 1
        if each:
            self._update_jobs()
        return m.Ack(run_id=self.s.run_id, batch_id=r.batch_id, index=r.index, status=verdict)
