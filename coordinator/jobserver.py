"""The job server: one batch at a time, served to pulling workers over Zenoh.

One thread owns all state. Zenoh queries (run discovery, leases, batch announcements,
results, status) and liveliness changes arrive in one queue (protocol.transport pumps them
there) and are answered from this thread, so no locks are needed and nothing runs inside a
zenoh callback.

Who may do what (protocol/messages.py, "Binding"): a lease goes only to a worker identity
(name + hash of its secret key) whose liveliness token is present, one job at a time until
it has delivered an accepted result; each lease has an unguessable token; batch
announcements, results and worker errors are accepted only with a token of a lease of that
batch, and the token (not a name in the payload) says which worker answered. The same for a
ResultBatch: every item needs the token of a lease covering its job, all of one identity,
else the whole batch is refused (and counted); its piggybacked next lease goes to that
identity, with a new token, only in the reply. Workers that
hold nothing and were silent for ``forget_worker_s`` are forgotten; at most ``max_workers``
are tracked. One pump handles at most PUMP_BUDGET queries before the lease timers run again,
and refusals are logged at most LOG_REFUSALS times per LOG_WINDOW_S, truncated. A seeded
fraction of each batch is answered only when two workers agree (coordinator/verify.py,
verification.py); a contradicted worker is barred.

Per batch: JobBoard -> leases to workers (``batch_size`` jobs each) -> results (one query per
result, or a worker's results of a lease in one ResultBatch) validated, journaled (one fsync per
query) before they are acknowledged -> expired leases and jobs of workers whose
liveliness token vanished go back to the queue -> every job done: the results in INDEX order.
The run loop around it (ask, tell, checkpoint, resume) is coordinator/service.py.
"""
from __future__ import annotations

import dataclasses
import json
import math
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from protocol import codec, keys
from protocol import messages as m
from protocol.transport import Incoming, LivelinessEvent, Session, StopFlag

from . import sqp as opt
from .jobboard import JobBoard
from .leasetokens import LeaseTokens
from .sqp import EvalResult
from .status import Status
from .verification import VerifyingServer
from .verify import Verifier

STATUS_REFRESH_S = 0.02  # the status snapshot is at most this old while serving
NO_WORK_RETRY_S = 0.05  # a worker that found nothing to lease asks again after this
MAX_LOSSES = 3  # workers lost holding one job before it counts as failed (Ray, Dask: 3)
PUMP_BUDGET = 200  # queries handled per pump before the lease timers run again
LOG_REFUSALS = 20  # refusals logged per LOG_WINDOW_S (the rest are only counted)
LOG_WINDOW_S = 10.0
SHOWN_CHARS = 200  # longest piece of a refused message's text that goes into a log line


def _shown(text: str) -> str:
    text = str(text)
    return text if len(text) <= SHOWN_CHARS else text[:SHOWN_CHARS] + f"... ({len(text)} chars)"


@dataclass(frozen=True)
class Served:
    """What the service serves: the run id, the problem (name, digest, config TOML text), its
    spec (sizes for validation) and the job server settings."""

    run_id: str
    problem: str
    problem_toml: str
    spec: Any  # model.api.ProblemSpec
    lease_timeout_s: float
    batch_size: int
    forget_worker_s: float = 60.0
    max_workers: int = 1024
    seed: int = 0
    verify_fraction: float = 0.0
    verify_tolerance: float = 0.0
    verify_wait_s: float = 2.0


@dataclass
class _Current:
    batch: Any  # optimizer.Batch
    board: Any  # jobboard.JobBoard
    key: str  # batch key for the journal
    announce: bytes  # encoded BatchAnnounce
    losses: dict = field(default_factory=dict)  # index -> workers lost while holding it
    broken: set = field(default_factory=set)  # workers that reported a worker error on this batch
    verifier: Any = None  # coordinator.verify.Verifier of this batch
    alone_since: dict = field(default_factory=dict)  # index -> since when no other worker could check it


class JobServer(VerifyingServer):
    """Serves batches to workers over one zenoh session; owns the status counters."""

    def __init__(self, served: Served, session: Session, stop: StopFlag, journal: Any = None,
                 log: Callable[[str], None] | None = None):
        self.s = served
        self.session = session
        self.stop = stop
        self.journal = journal
        self.log = log or (lambda text: print(f"[coordinator] {text}", file=sys.stderr, flush=True))
        self.inbox: queue.Queue = queue.Queue()
        self.status = Status(run_id=served.run_id, problem=served.problem)
        self.cur: _Current | None = None
        self.cpu_s = 0.0  # workers' CPU time of accepted results, s
        self.job_cpu_s: dict[int, float] = {}  # index -> worker CPU s of the current batch's accepted results
        self._pending_journal: list = []  # (batch key, index, EvalResult) accepted, not yet journaled
        self.tokens = LeaseTokens()  # lease token -> lease (this batch and the last)
        self.barred: set[str] = set()  # identities whose answers other workers contradicted
        self._log_window = (0.0, 0, 0)  # (window start, logged, suppressed)
        self._next_forget = 0.0
        self.status.max_workers = served.max_workers
        rid = served.run_id
        session.serve(keys.RUN, "run", self.inbox)
        # Status is answered by its own thread from a snapshot, so it answers even while
        # the main thread is busy in optimizer.tell or writing a checkpoint.
        self.status_inbox: queue.Queue = queue.Queue()
        self._snapshot = b"{}"
        self._snap_at = 0.0
        self._closed = threading.Event()
        self.refresh_status()
        session.serve(keys.STATUS_ANY, "status", self.status_inbox)
        session.serve(keys.status(rid), "status", self.status_inbox)
        threading.Thread(target=self._status_loop, name="status", daemon=True).start()
        session.serve(keys.lease(rid), "lease", self.inbox)
        session.serve(keys.result(rid), "result", self.inbox)
        session.serve(keys.batch_all(rid), "batch", self.inbox)
        session.watch_liveliness(keys.workers_all(rid), "live", self.inbox)

    # ------------------------------------------------------------------ status
    def refresh_status(self) -> None:
        """Publish the current status document to the status thread (one atomic swap)."""
        self._snapshot = json.dumps(self.status.document()).encode()
        self._snap_at = time.monotonic()

    def _status_loop(self) -> None:
        while not self._closed.is_set():
            try:
                inc = self.status_inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            inc.reply(self._snapshot)

    def close(self) -> None:
        self._closed.set()
        if self._log_window[2]:
            self.log(f"... and {self._log_window[2]} more refused message(s) not logged")
            self._log_window = (0.0, 0, 0)

    # ------------------------------------------------------------------ serving one batch
    def serve_batch(self, batch: Any, done_results: dict | None = None) -> list | None:
        """Lease the jobs of ``batch`` until all are done; their results in index order
        (None if stopped first). ``done_results``: {index: EvalResult} already known."""
        n = len(batch.requests)
        self.job_cpu_s = {}
        board = JobBoard(self.s.run_id, batch.iteration, batch.seq, n, self.s.lease_timeout_s)
        bad = invalid_requests(batch, self.s.spec)
        if bad:
            self.log(f"batch {batch.seq}: {len(bad)} request(s) cannot be sent (e.g. job "
                     f"{min(bad)}: {bad[min(bad)].reason}); answered as failed evaluations")
        done_results = {**bad, **(done_results or {})}
        if done_results:
            board.restore_results(done_results)
        ann = m.BatchAnnounce(
            run_id=self.s.run_id, iteration=batch.iteration, batch_id=batch.seq, phase=batch.phase,
            problem=self.s.problem, problem_digest=self.s.spec.digest,
            problem_config_toml=self.s.problem_toml,
            base_x=np.asarray(batch.base_x, dtype=np.float64), n_jobs=n)
        prev = None if self.cur is None else self.cur.batch.seq
        self.tokens.keep_only(prev)
        self.cur = _Current(batch=batch, board=board, key=opt.batch_key(batch),
                            announce=codec.encode(ann),
                            verifier=Verifier(self.s.seed, batch.seq, n, self.s.verify_fraction,
                                              self.s.verify_tolerance))
        self.status.iteration, self.status.phase, self.status.batch_id = (
            batch.iteration, batch.phase, batch.seq)
        next_expire = 0.0
        while not board.done():
            if self.stop.is_set():
                return None
            self._update_jobs()
            self._pump(0.05)
            now = time.monotonic()
            self._forget(now)
            if now >= next_expire:
                next_expire = now + 0.1
                self._settle_unverifiable()
                expired = board.expire(now)
                if expired:
                    self.status.expired_leases += len(expired)
                    self.log(f"batch {batch.seq}: lease of job(s) {list(expired)[:10]} expired; requeued")
        self._update_jobs()
        res = board.results()
        if isinstance(res, dict):
            res = [res[i] for i in range(n)]
        return list(res)

    def idle(self, seconds: float) -> None:
        """Answer queries for ``seconds`` without a batch (e.g. before exit)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end and not self.stop.is_set():
            self._pump(min(0.05, end - time.monotonic()))
            self._forget(time.monotonic())

    def _forget(self, now: float) -> None:
        """Once a second: forget workers that hold no lease, have no liveliness token and
        were silent for forget_worker_s."""
        if now < self._next_forget:
            return
        self._next_forget = now + 1.0
        holding = set() if self.cur is None else {
            w for w, s in self.cur.board.stats.items() if s.in_flight > 0}
        self.status.forget(self.s.forget_worker_s, holding)

    def _update_jobs(self) -> None:
        st = self.status
        if self.cur is None:
            st.jobs = {"total": 0, "queued": 0, "in_flight": 0, "done": 0}
            st.in_flight_by_worker = {}
        else:
            st.in_flight_by_worker = {w: s.in_flight for w, s in self.cur.board.stats.items()
                                      if s.in_flight > 0}
            c = self.cur.board.counts()
            st.jobs = {"total": len(self.cur.batch.requests), "queued": int(c.get("queued", 0)),
                       "in_flight": int(c.get("in_flight", c.get("leased", 0))),
                       "done": int(c.get("done", 0))}
        if st.state in ("starting", "waiting", "running"):
            st.state = "running" if st.live_workers() else "waiting"
            st.message = "" if st.state == "running" else "waiting for workers"

    def _count_loss(self, index: int, worker_id: str) -> None:
        """A job whose workers keep vanishing (a crash in its evaluation, say) is answered as
        a failed evaluation after MAX_LOSSES, journaled like any result, so the run goes on
        (and a resumed run sees the same answer)."""
        cur = self.cur
        cur.losses[index] = cur.losses.get(index, 0) + 1
        if cur.losses[index] < MAX_LOSSES:
            return
        spec = self.s.spec
        res = EvalResult(cost=0.0, eq=np.zeros(spec.n_eq), ineq=np.zeros(spec.n_ineq), ok=False,
                         reason=f"poisoned: {MAX_LOSSES} workers were lost while evaluating it "
                                f"(last {worker_id})")
        cur.board.restore_results({index: res})
        if self.journal is not None:
            self.journal.append(cur.key, index, res)
        self.log(f"batch {cur.batch.seq} job {index}: {res.reason}; answered as failed")

    def _pump(self, timeout: float) -> None:
        try:
            item = self.inbox.get(timeout=max(timeout, 0.0))
        except queue.Empty:
            if time.monotonic() - self._snap_at >= STATUS_REFRESH_S:
                self.refresh_status()
            return
        for _ in range(PUMP_BUDGET):
            self._handle(item)
            try:
                item = self.inbox.get_nowait()
            except queue.Empty:
                break
        else:
            self._handle(item)
        if time.monotonic() - self._snap_at >= STATUS_REFRESH_S:
            self.refresh_status()

    # ------------------------------------------------------------------ messages
    def _reject(self, inc: Incoming, reason: str, refused: str | None = None) -> None:
        """Refuse a query with an ErrorReply; ``refused``: the status.refused counter (a
        message that lacked a valid token or key) to count it under as well."""
        self.status.rejected_messages += 1
        if refused is not None:
            self.status.refused[refused] = self.status.refused.get(refused, 0) + 1
        reason = _shown(reason)
        now = time.monotonic()
        start, logged, suppressed = self._log_window
        if now - start > LOG_WINDOW_S:
            if suppressed:
                self.log(f"... and {suppressed} more refused message(s) not logged")
            start, logged, suppressed = now, 0, 0
        if logged < LOG_REFUSALS:
            self.log(f"rejected message on {_shown(inc.key)}: {reason}")
            logged += 1
        else:
            suppressed += 1
        self._log_window = (start, logged, suppressed)
        self.refresh_status()  # before the reply: whoever was refused sees it counted
        inc.reply(codec.encode(m.ErrorReply(reason=reason)))

    def _handle(self, item: Any) -> None:
        if isinstance(item, LivelinessEvent):
            wid = keys.worker_of_token(item.key)
            if wid is None:
                return
            if not self.status.token(wid, item.alive):
                return  # not tracked (MAX_WORKERS unproven workers already)
            self._update_jobs()
            if not item.alive:
                lost = self.cur.board.worker_lost(wid) if self.cur is not None else []
                self.log(f"worker {wid} left (liveliness token gone); its jobs {list(lost)[:10]} are requeued")
                for i in lost:
                    self._count_loss(int(i), wid)
            return
        inc: Incoming = item
        try:
            if inc.tag == "run":
                codec.decode(inc.payload, m.RunQuery)
                inc.reply(codec.encode(m.RunInfo(run_id=self.s.run_id, problem=self.s.problem,
                                                 state=self.status.state)))
            elif inc.tag == "lease":
                self._on_lease(inc, codec.decode(inc.payload, m.LeaseRequest))
            elif inc.tag == "batch":
                self._on_batch(inc, codec.decode(inc.payload, m.BatchQuery))
            elif inc.tag == "result":
                msg = codec.decode(inc.payload, (m.ResultMsg, m.ResultBatch))
                if isinstance(msg, m.ResultBatch):
                    self._on_result_batch(inc, msg)
                else:
                    self._on_result(inc, msg)
            else:
                self._reject(inc, f"no handler for {inc.tag!r}")
        except codec.ProtocolError as exc:
            self._reject(inc, str(exc))
        finally:
            inc.drop()  # no-op once replied; a query must always be finalized

    def _check_run_worker(self, run_id: str, worker_id: str) -> str:
        if run_id != self.s.run_id:
            return f"unknown run id {run_id!r} (this coordinator serves {self.s.run_id!r})"
        try:
            keys.check_id(worker_id, "worker id")
        except ValueError as exc:
            return str(exc)
        return ""

    def _on_lease(self, inc: Incoming, req: m.LeaseRequest) -> None:
        err = self._check_run_worker(req.run_id, req.worker_id)
        if not err and req.max_jobs < 1:
            err = f"LeaseRequest.max_jobs: must be >= 1, got {req.max_jobs}"
        if err:
            return self._reject(inc, err)
        try:
            ident = keys.worker_identity(req.worker_id, req.worker_key)
        except ValueError as exc:
            return self._reject(inc, f"LeaseRequest.worker_key: {exc}", refused="bad_worker_key")
        if ident in self.barred:
            return self._reject(inc, "this worker is barred: its answers were contradicted by "
                                     "two other workers", refused="barred")
        inc.reply(self._lease_answer(ident, req.host, req.max_jobs))

    def _lease_answer(self, worker_id: str, host: str, max_jobs: int) -> bytes:
        """The encoded Lease or NoWork for worker identity ``worker_id`` (keys.worker_identity:
        proven by its key in a LeaseRequest, or by its lease tokens in a ResultBatch asking for
        next_jobs) that holds nothing and asks for up to ``max_jobs`` jobs. The Lease carries a
        new token; it must go only into the reply to the query that asked."""
        w = self.status.workers.get(worker_id)
        if w is None or not w.alive:
            # Leases only to a session that holds its liveliness token (so each identity is
            # a live session, admitted by the transport's access control).
            self.status.refused["no_liveliness"] = self.status.refused.get("no_liveliness", 0) + 1
            return codec.encode(m.NoWork(run_id=self.s.run_id, retry_s=0.1,
                                         reason="no liveliness token for this worker yet"))
        if worker_id in self.barred:  # (a LeaseRequest of a barred worker is refused before)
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
            return codec.encode(m.NoWork(run_id=self.s.run_id, retry_s=0.2, reason="between batches"))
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
            return codec.encode(m.NoWork(run_id=self.s.run_id, retry_s=NO_WORK_RETRY_S, reason="all jobs leased"))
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
                                        iteration=self.cur.batch.iteration,
                                        deadline_s=self.s.lease_timeout_s, jobs=jobs,
                                        token=token, worker=worker_id))
        except codec.ProtocolError as exc:  # our own request cannot be sent: never lease it
            spec = self.s.spec
            self.cur.board.restore_results({int(i): EvalResult(
                cost=0.0, eq=np.zeros(spec.n_eq), ineq=np.zeros(spec.n_ineq), ok=False,
                reason=f"invalid request: {exc}") for i in idx})
            self.log(f"batch {self.cur.batch.seq}: jobs {list(idx)} cannot be encoded ({exc}); "
                     f"answered as failed evaluations")
            return codec.encode(m.NoWork(run_id=self.s.run_id, retry_s=0.0, reason="try again"))

    def _holder_of(self, r: m.ResultMsg, kind: str):
        """(r with worker_id = the identity its lease token was given to, None), or (None,
        (reason, refused counter)) when the token is not one of a lease covering the job:
        who answered is the lease's holder, never the name in the payload."""
        rec, why = self.tokens.lookup(r.token, r.batch_id, r.index)
        if rec is None:
            return None, (f"ResultMsg.token: {why}", kind)
        return dataclasses.replace(r, worker_id=rec.identity), None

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

    def _result_error(self, r: m.ResultMsg) -> str:
        """Why ``r`` must be refused ("" if it may be taken)."""
        err = self._check_run_worker(r.run_id, r.worker_id)
        spec = self.s.spec
        if not err and m.is_worker_error(r.ok, r.reason):
            return ""
        if not err:
            if r.eq.shape != (spec.n_eq,):
                err = f"ResultMsg.eq: {r.eq.size} values, problem {spec.name} has n_eq={spec.n_eq}"
            elif r.ineq.shape != (spec.n_ineq,):
                err = f"ResultMsg.ineq: {r.ineq.size} values, problem {spec.name} has n_ineq={spec.n_ineq}"
            elif r.ok and r.res.shape != (spec.n_res,):
                err = f"ResultMsg.res: {r.res.size} values, problem {spec.name} has n_res={spec.n_res}"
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
                                 else "result_without_lease")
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
                e = self._result_error(r)
                err = f"ResultBatch.results[{i}]: {e}" if e else ""
        if err:
            return self._reject(inc, err)
        bound, ident = [], None
        for i, r in enumerate(rb.results):
            b, why = self._holder_of(r, "result_without_lease")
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
        acks = [self._take_result(r) for r in bound]
        if self.journal is not None and self._pending_journal:
            self._flush_journal()  # durable before the acks
        reply = codec.encode(m.AckBatch(run_id=self.s.run_id, batch_id=rb.batch_id, acks=tuple(acks)))
        if rb.next_jobs > 0:  # the lease's last results and the next LeaseRequest in one round trip
            lease = self._lease_answer(ident, rb.host, rb.next_jobs)
            reply = codec.with_lease(reply, lease)
        inc.reply(reply)

    def _flush_journal(self) -> None:
        key, items = self._pending_journal[0][0], [(i, res) for _, i, res in self._pending_journal]
        self._pending_journal = []
        self.journal.append_many(key, items)

    def _take_result(self, r: m.ResultMsg) -> m.Ack:
        """Take one validated result whose worker_id is its lease's holder (see _result_error,
        _holder_of); the Ack to send. Accepted results are queued for the journal (the caller
        flushes before it acks)."""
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
            if verdict in ("accepted", "duplicate", "late"):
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
        self._update_jobs()
        return m.Ack(run_id=self.s.run_id, batch_id=r.batch_id, index=r.index, status=verdict)


def invalid_requests(batch: Any, spec: Any) -> dict:
    """{index: failed EvalResult} for requests no worker can evaluate (non-finite or
    wrongly sized points, variables out of range): they are answered here as failed
    evaluations, which the optimizer handles, instead of being leased forever."""
    def failed(reason: str):
        return EvalResult(cost=0.0, eq=np.zeros(spec.n_eq), ineq=np.zeros(spec.n_ineq),
                          ok=False, reason=reason)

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
