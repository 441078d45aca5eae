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

import json
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from protocol import codec, keys
from protocol import messages as m
from protocol.session import Incoming, LivelinessEvent, Session, StopFlag

from . import sqp as opt
from .intake import ResultIntake
from .jobboard import JobBoard
from .leasetokens import LeaseTokens
from .leasing import DIGEST, LeasingServer, invalid_requests
from .ratelimit import TokenBuckets
from .sqp import EvalResult
from .status import RunState, Status
from .verification import VerifyingServer
from .verify import Verifier

STATUS_REFRESH_S = 0.02  # the status snapshot is at most this old while serving
MAX_LOSSES = 3  # workers lost holding one job before it counts as failed (Ray, Dask: 3)
PUMP_BUDGET = 200  # queries handled per pump before the lease timers run again
LOG_REFUSALS = 20  # refusals logged per LOG_WINDOW_S (the rest are only counted)
LOG_WINDOW_S = 10.0
SHOWN_CHARS = 200  # longest piece of a refused message's text that goes into a log line
#: s a worker has to show its liveliness token on a reopened session (swap_session): the
#: link lease (protocol.transport, 2 s) for the old link to be declared gone, plus zenoh's
#: reconnect backoff and the re-declaration, with margin
REJOIN_S = 10.0
REOPEN_TRIES, REOPEN_WAIT_S = 20, 0.25  # opening the new session on the freed endpoint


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
    peer_rate_per_s: float = 0.0  # coordinator.ratelimit: 0 = no limit
    peer_burst: int = 1
    barred_path: Any = None  # pathlib.Path of the run's barred.json (kept across a resume), or None
    numerics_path: Any = None  # pathlib.Path of the run's numerics.json (kept across a resume), or None
    mixed_numerics: bool = False  # lease to workers of any floating-point environment


@dataclass
class _Current:
    batch: Any  # optimizer.Batch
    board: Any  # jobboard.JobBoard
    key: str  # batch key for the journal
    announce: bytes  # encoded BatchAnnounce
    losses: dict = field(default_factory=dict)  # index -> workers lost while holding it
    broken: set = field(default_factory=set)  # workers that reported a worker error on this batch
    verifier: Any = None  # coordinator.verify.Verifier of this batch


#: What each queryable of the server may be sent (Session.serve tag -> message types); a
#: message of another type, or bytes that decode to none, is refused with an ErrorReply.
ACCEPTS: dict[str, tuple[type, ...]] = {
    "run": (m.RunQuery,), "lease": (m.LeaseRequest,), "batch": (m.BatchQuery,),
    "result": (m.ResultMsg, m.ResultBatch),
}
#: message type -> the JobServer method that answers it (here and in leasing.py, intake.py)
HANDLERS: dict[type, str] = {
    m.RunQuery: "_on_run", m.LeaseRequest: "_on_lease", m.BatchQuery: "_on_batch",
    m.ResultMsg: "_on_result", m.ResultBatch: "_on_result_batch",
}


def load_numerics(path: Any) -> str | None:
    """The run's floating-point environment digest recorded in ``path`` (numerics.json; None
    if the file does not exist: the first worker to ask for work sets it); ValueError naming
    the file when it is not such a record."""
    if path is None or not Path(path).exists():
        return None
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: unreadable numerics record ({exc}); fix or remove it") from None
    fp = data.get("numerics") if isinstance(data, dict) else None
    if not isinstance(fp, str) or not DIGEST.fullmatch(fp):
        raise ValueError(f"{path}: expected {{\"numerics\": DIGEST, ...}}; fix or remove it "
                         "(removed, the next worker to ask for work sets it)")
    return fp


def load_barred(path: Any) -> set[str]:
    """The barred identities recorded in ``path`` (a JSON list of strings; none if the file
    does not exist); ValueError naming the file when it is not such a list."""
    if path is None or not Path(path).exists():
        return set()
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: unreadable list of barred workers ({exc}); fix or remove it") from None
    if not isinstance(data, list) or not all(isinstance(x, str) and 0 < len(x) <= 256 for x in data):
        raise ValueError(f"{path}: expected a JSON list of worker identities; fix or remove it")
    return set(data)


class JobServer(LeasingServer, ResultIntake, VerifyingServer):
    """Serves batches to workers over one zenoh session; owns the status counters. Leasing
    (leasing.py), taking results (intake.py) and redundant evaluation (verification.py) are
    the mixins' parts of it."""

    def __init__(self, served: Served, session: Session, stop: StopFlag, journal: Any = None,
                 log: Callable[[str], None] | None = None,
                 access_hook: Callable[[float], Callable[[], Session] | None] | None = None):
        """access_hook(now): polled from the serving loop; returns an opener of a new session
        when the access control changed (coordinator/accesswatch.py), else None."""
        self.s = served
        self.session = session
        self.access_hook = access_hook
        self._own_session = False  # True once swap_session opened one (closed by close())
        self._rejoin: tuple[float, set] | None = None  # (deadline, workers not back yet)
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
        # identities whose answers other workers contradicted; kept in the run dir, so a
        # resumed coordinator does not take a liar back
        self.barred: set[str] = load_barred(served.barred_path)
        # the floating-point environment this run's results come from (model/numerics.py);
        # kept in the run dir, so a resumed run goes on with the same bits
        self.status.numerics = load_numerics(served.numerics_path)
        self._log_window = (0.0, 0, 0)  # (window start, logged, suppressed)
        self._next_forget = 0.0
        self._alone = None  # verification.alone_due's state: (able sources, since), monotonic s
        # lease requests held until there is work (leasing.PARK_S): identity -> leasing.Held;
        # and the (batch, queued) they were last tried at
        self._parked: dict = {}
        self._park_tried = None
        self.status.max_workers = served.max_workers
        self.status.barred_workers = sorted(self.barred)
        self.limits = TokenBuckets(served.peer_rate_per_s, served.peer_burst,
                                   max_keys=4 * served.max_workers + 16)
        # Status is answered by its own thread from a snapshot, so it answers even while
        # the main thread is busy in optimizer.tell or writing a checkpoint.
        self.status_inbox: queue.Queue = queue.Queue()
        self._snapshot = b"{}"
        self._snap_at = 0.0
        self._closed = threading.Event()
        self.refresh_status()
        self._status_thread = threading.Thread(target=self._status_loop, name="status", daemon=True)
        self._status_thread.start()
        self._declare(session)

    def _declare(self, session: Session) -> None:
        """The run's queryables and the workers' liveliness watch, on ``session``."""
        rid = self.s.run_id
        session.serve(keys.RUN, "run", self.inbox)
        session.serve(keys.STATUS_ANY, "status", self.status_inbox)
        session.serve(keys.status(rid), "status", self.status_inbox)
        session.serve(keys.lease_all(rid), "lease", self.inbox)
        session.serve(keys.result_all(rid), "result", self.inbox)
        session.serve(keys.batch_all(rid), "batch", self.inbox)
        session.watch_liveliness(keys.workers_all(rid), "live", self.inbox)

    # ------------------------------------------------------------------ access control
    def swap_session(self, open_new: Callable[[], Session]) -> None:
        """Close the session and serve on ``open_new()`` (a session with a new access
        control) instead. Nothing of the run is lost: queries still queued are answered,
        accepted results are journaled; in-flight leases stay with their workers, and those
        of a worker whose liveliness token does not reappear on the new session within
        REJOIN_S go back to the queue (not counted against the job: coordinator.jobserver
        MAX_LOSSES). The listen endpoint is the same, so it is free only once the old
        session is closed: the new one is opened after, retried for REOPEN_TRIES x REOPEN_WAIT_S
        (RuntimeError after that: the run stops, resumable from its checkpoint and journal)."""
        self._release_parked(time.monotonic(), final="the coordinator reopens its session")
        self.session.close()
        err: Exception | None = None
        for _ in range(REOPEN_TRIES):
            try:
                new = open_new()
                break
            except Exception as exc:  # the port not free yet, say
                err = exc
                time.sleep(REOPEN_WAIT_S)
        else:
            raise RuntimeError(f"could not reopen the zenoh session after the access control changed: {err}")
        self.session, self._own_session = new, True
        self._declare(new)
        self._rejoin = (time.monotonic() + REJOIN_S, {w.id for w in self.status.live_workers()})
        self.status.access_reloads += 1

    def _check_access(self, now: float) -> None:
        if self.access_hook is not None:
            open_new = self.access_hook(now)
            if open_new is not None:
                self.swap_session(open_new)
        if self._rejoin is None or now < self._rejoin[0]:
            return
        _, missing = self._rejoin
        self._rejoin = None
        for wid in sorted(missing):
            if not self.status.token(wid, False):
                continue
            lost = self.cur.board.worker_lost(wid) if self.cur is not None else []
            self.log(f"worker {wid} did not come back after the access control changed; its jobs "
                     f"{list(lost)[:10]} are requeued")
        self._update_jobs()

    # ------------------------------------------------------------------ status
    def refresh_status(self) -> None:
        """Publish the current status document to the status thread (one atomic swap)."""
        self.status.waiting = frozenset(self._parked)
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
        self._release_parked(time.monotonic(), final="the coordinator is closing")
        self._closed.set()
        # joined before the session closes: a reply in progress is a zenoh call, and a thread
        # left inside one when the interpreter finalizes aborts it (protocol/transport.py)
        self._status_thread.join(timeout=5.0)
        if self._own_session:
            self.session.close()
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
            self._release_parked(now)
            self._forget(now)
            self._check_access(now)
            if now >= next_expire:
                next_expire = now + 0.1
                self._settle_unverifiable()
                expired = board.expire(now)
                if expired:
                    self.status.expired_leases += len(expired)
                    self.log(f"batch {batch.seq}: lease of job(s) {list(expired)[:10]} expired; requeued")
        self._release_parked(time.monotonic(), final="between batches")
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
            self._release_parked(time.monotonic())
            self._forget(time.monotonic())
            self._check_access(time.monotonic())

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
        if st.state in (RunState.STARTING, RunState.WAITING, RunState.RUNNING):
            st.state = RunState.RUNNING if st.live_workers() else RunState.WAITING
            st.message = "" if st.state == RunState.RUNNING else "waiting for workers"

    def _count_loss(self, index: int, worker_id: str) -> None:
        """A job whose workers keep vanishing (a crash in its evaluation, say) is answered as
        a failed evaluation after MAX_LOSSES, journaled like any result, so the run goes on
        (and a resumed run sees the same answer)."""
        cur = self.cur
        cur.losses[index] = cur.losses.get(index, 0) + 1
        if cur.losses[index] < MAX_LOSSES:
            return
        res = EvalResult.failed(self.s.spec, f"poisoned: {MAX_LOSSES} workers were lost while "
                                             f"evaluating it (last {worker_id})")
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

    def _limited(self, inc: Incoming, peer: str) -> bool:
        """Over its rate (coordinator.ratelimit): answered with a short error, counted in
        status (rejected_messages, refused["rate_limited"]), neither logged nor handled."""
        if self.limits.allow("w:" + peer, time.monotonic()):
            return False
        self.status.rejected_messages += 1
        self.status.refused["rate_limited"] = self.status.refused.get("rate_limited", 0) + 1
        inc.reply(codec.encode(m.ErrorReply(reason=m.RATE_LIMITED + "too many queries from this peer; retry")))
        return True

    def _handle(self, item: Any) -> None:
        if isinstance(item, LivelinessEvent):
            return self._on_liveliness(item)
        inc: Incoming = item
        try:
            accepts = ACCEPTS.get(inc.tag)
            if accepts is None:
                return self._reject(inc, f"no handler for {inc.tag!r}")
            try:
                msg = codec.decode(inc.payload, accepts)
            except codec.ProtocolError as exc:
                if self._limited(inc, "invalid"):
                    return
                return self._reject(inc, str(exc))
            if self._limited(inc, getattr(msg, "worker_id", "") if not isinstance(msg, m.RunQuery) else "run"):
                return
            getattr(self, HANDLERS[type(msg)])(inc, msg)
        except codec.ProtocolError as exc:
            self._reject(inc, str(exc))
        finally:
            if not inc.held:  # (a held query is answered by _release_parked)
                inc.drop()  # no-op once replied; a query must always be finalized

    def _on_liveliness(self, ev: LivelinessEvent) -> None:
        got = keys.worker_of_token(ev.key)
        if got is None:
            return
        wid = keys.bound_identity(*got)
        if ev.alive and self._rejoin is not None:
            self._rejoin[1].discard(wid)  # back on the new session
        if not self.status.token(wid, ev.alive):
            return  # not tracked (MAX_WORKERS unproven workers already)
        self._update_jobs()
        if not ev.alive:
            lost = self.cur.board.worker_lost(wid) if self.cur is not None else []
            self.log(f"worker {wid} left (liveliness token gone); its jobs {list(lost)[:10]} are requeued")
            for i in lost:
                self._count_loss(int(i), wid)

    def _on_run(self, inc: Incoming, q: m.RunQuery) -> None:
        inc.reply(codec.encode(m.RunInfo(run_id=self.s.run_id, problem=self.s.problem,
                                         state=self.status.state)))

    def _check_run_worker(self, run_id: str, worker_id: str) -> str:
        if run_id != self.s.run_id:
            return f"unknown run id {run_id!r} (this coordinator serves {self.s.run_id!r})"
        try:
            keys.check_id(worker_id, "worker id")
        except ValueError as exc:
            return str(exc)
        return ""
