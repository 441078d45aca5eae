"""The stateless worker: find the run, pull leases, evaluate jobs with model/, return results.

The worker holds no state the run depends on: everything it needs arrives with the batch
announcement (problem name, config TOML, digest, base x), and every result is keyed by
(run id, batch id, index), so killing a worker at any moment loses at most its leased jobs,
which the coordinator leases again. A bad job or an exception in evaluation becomes an
ok=False result with the reason; the worker never dies of one job. When the coordinator is
gone it waits with backoff and carries on with the same (resumed) or a new run.

This module is the loop (discovery, leases, delivery, backoff); evaluating a job is
worker/evaluate.py, running several worker processes worker/pool.py.
"""
from __future__ import annotations

import os
import re
import secrets
import socket
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from model.numerics import fingerprint
from protocol import codec, keys
from protocol import messages as m
from protocol import site as site_mod
from protocol.session import Session, StopFlag

from .evaluate import BatchContext, ProblemCache, evaluate_job

#: s of evaluation after which a worker sends the results it holds even if its lease is not done
RESULT_FLUSH_S = 0.5
#: s a worker may take to stop after SIGTERM before it prints its stacks and exits 1 (StopFlag):
#: below its unit's TimeoutStopSec = 120 (deploy/systemd/gaitopt-worker@.service). A stop takes
#: well under a second when the coordinator answers; with the coordinator unreachable it tries
#: each pending delivery three times at request_timeout_s (10 s) before giving the jobs up,
#: which can exceed this, and then the watchdog ends it: nothing is lost, the leases expire.
STOP_GRACE_S = 100.0
#: a worker refused for its floating-point environment asks again after this, s
NUMERICS_RETRY_S = 5.0
#: s an abandoned session's close may take (in a thread of its own) before the worker goes on
#: without waiting for it: a wedged transport can hold zenoh's close as long as it holds reads
ABANDON_CLOSE_S = 10.0
#: a failed query that took at least this fraction of its timeout ran into it (see reopen_after_s)
TIMED_OUT = 0.9


@dataclass(frozen=True)
class WorkerConfig:
    """connect: zenoh endpoints of the coordinator (or a router), e.g. ("tcp/127.0.0.1:7447",).
    worker_id: unique name (key chars only). max_jobs: jobs asked per lease (the coordinator
    caps it at its batch_size). request_timeout_s: per query, s. backoff_max_s: longest wait
    between attempts while the coordinator is unreachable, s. reopen_after_s: s of queries
    that ran into their timeout without a reply (from the send of the first of them on, none
    answered since) after which the worker closes its zenoh session and opens a new one,
    default 60, 0 = never, else at least request_timeout_s: a transport wedged inside zenoh
    (one of two workers here, after both ends were frozen at once; zenoh issues 1886, 2806)
    stays "connected", takes queries and never answers them, for good. Queries that fail at
    once (nothing answers: the coordinator is down and zenoh knows it) neither start nor end
    such a stretch; zenoh reconnects those sessions by itself."""

    connect: tuple[str, ...]
    worker_id: str
    host: str
    max_jobs: int = 64
    request_timeout_s: float = 10.0
    backoff_max_s: float = 2.0
    verbose: bool = False
    site: str = ""  # site directory: TLS with the worker certificate + access control
    insecure: bool = False  # allow plain tcp/ on a non-loopback address
    reopen_after_s: float = 60.0

    def __post_init__(self):
        if not (self.reopen_after_s == 0 or self.reopen_after_s >= self.request_timeout_s):  # (NaN too)
            raise ValueError(f"reopen_after_s (--reopen-after): {self.reopen_after_s} s; must be 0 (never) "
                             f"or at least the {self.request_timeout_s:g} s query timeout")


def default_worker_id(suffix: str = "") -> str:
    """host-pid[-suffix], reduced to the characters a key chunk allows."""
    host = re.sub(r"[^A-Za-z0-9_.\-]", "_", socket.gethostname())[:60] or "host"
    return f"{host}-{os.getpid()}{('-' + suffix) if suffix else ''}"


class _Backoff:
    def __init__(self, lo: float, hi: float):
        self.lo, self.hi, self.cur = lo, hi, lo

    def next(self) -> float:
        v = self.cur
        self.cur = min(self.hi, self.cur * 2.0)
        return v

    def reset(self) -> None:
        self.cur = self.lo


class Worker:
    """One worker process: ``run()`` loops until stopped, returns the exit code (0)."""

    def __init__(self, config: WorkerConfig, stop: StopFlag, problem_factory=None,
                 open_session: Callable[..., Session] | None = None):
        """problem_factory: (name, section, where) -> Problem instead of the registry's (a
        module-level function: spawned children import it). open_session: the session opener
        (``protocol.site.open_role_session``'s signature; an in-process transport in tests)."""
        keys.check_id(config.worker_id, "worker id")
        self.cfg = config
        # This process's secret: sent only in lease requests; the coordinator knows us by
        # the identity derived from it (protocol/messages.py, "Binding").
        self.key = secrets.token_hex(16)
        self.identity = keys.worker_identity(config.worker_id, self.key)
        self.site = site_mod.resolve(config.site or None)
        site_mod.check_endpoints(config.connect, self.site, config.insecure)  # fail at start
        # the name of our certificate in the run's keys (protocol/keys.py): the access
        # control lets our session use only keys with it, so it proves nothing we could forge
        self.cred = self.site.worker_credential() if self.site is not None else keys.ANONYMOUS
        self.problems = ProblemCache(problem_factory)
        # our floating-point environment: a run leases only to workers whose results agree
        # bit for bit (model/numerics.py)
        self.numerics = fingerprint()
        self._numerics_refused: str | None = None  # the run that refused us for it (said once)
        self._open_session = open_session or site_mod.open_role_session
        self.stop = stop
        self.session: Session | None = None
        self.run_id: str | None = None
        self.token: Any = None
        self.ctx: BatchContext | None = None
        self.jobs_done = 0
        self._lease_failures = 0  # lease requests in a row without a reply
        self._failing_since: float | None = None  # send time of the first timed-out query since a reply
        self.reopened = 0  # sessions renewed by the reopen_after_s watchdog
        self._error_backoff = _Backoff(0.5, max(0.5, config.backoff_max_s))

    def log(self, text: str, always: bool = True) -> None:
        if always or self.cfg.verbose:
            print(f"[worker {self.cfg.worker_id}] {text}", file=sys.stderr, flush=True)

    # ------------------------------------------------------------------ session and run
    def _open(self) -> bool:
        back = _Backoff(0.1, self.cfg.backoff_max_s)
        attempts = 0
        while not self.stop.is_set():
            try:
                self.session = self._open_session(
                    "worker", "client", connect=self.cfg.connect, site=self.site,
                    insecure=self.cfg.insecure,
                    warn=lambda t: self.log(t, always=attempts == 0))
                if attempts:
                    self.log(f"connected to {', '.join(self.cfg.connect)}", always=attempts > 1)
                return True
            except Exception as exc:  # endpoint not reachable yet
                attempts += 1
                # Say it once (a wrong endpoint should not look like silence), then only verbose.
                self.log(f"cannot connect to {', '.join(self.cfg.connect)} ({exc}); retrying",
                         always=attempts == 2)
                self.stop.wait(back.next())
        return False

    def _query(self, key: str, msg, expect, timeout: float | None = None):
        """Send msg, decode the reply as one of ``expect`` (+ ErrorReply); None on no reply
        (queries that time out for reopen_after_s renew the session first: WorkerConfig)."""
        if self.session is None:  # a renewal that was stopped before it connected
            return None
        timeout = timeout or self.cfg.request_timeout_s
        sent = time.monotonic()
        rep = self.session.request(key, codec.encode(msg), timeout)
        if rep.data is None:
            now = time.monotonic()
            if now - sent >= TIMED_OUT * timeout:  # it went out and nothing came back
                if self._failing_since is None:
                    self._failing_since = sent
                silent = now - self._failing_since
                if 0 < self.cfg.reopen_after_s <= silent and not self.stop.is_set():
                    self._renew_session(silent, rep.reason)
            return None
        self._failing_since = None
        try:
            return codec.decode(rep.data, expect + (m.ErrorReply,))
        except codec.ProtocolError as exc:
            self.log(f"bad reply on {key}: {exc}")
            return None

    def _renew_session(self, silent_s: float, reason: str) -> None:
        """Close the session (in a thread of its own, waited for ABANDON_CLOSE_S at most) and
        open a new one, with our liveliness token for the run we serve declared on it. Nothing
        the run depends on is lost: our identity (key) stays, jobs leased to us are requeued
        by the coordinator (when the old token's deletion reaches it, when we next ask for
        work, or at their lease deadline), and results still to deliver are sent again over
        the new session (answered as usual: accepted, late or duplicate)."""
        self.reopened += 1
        self.log(f"no reply from the coordinator for {silent_s:.0f} s ({reason}); reopening the "
                 f"zenoh session (a wedged transport does not recover by itself)")
        old, self.session, self.token = self.session, None, None
        closer = threading.Thread(target=old.close, name="close-abandoned", daemon=True)
        closer.start()
        closer.join(ABANDON_CLOSE_S)
        if closer.is_alive():
            self.log(f"the old session did not close within {ABANDON_CLOSE_S:g} s; left behind")
        self._failing_since = None
        if not self._open():
            return  # stopped meanwhile; run() ends and closes nothing more
        if self.run_id is not None:
            self._declare_token()

    def _declare_token(self) -> None:
        """Our liveliness token for the run we serve, on the current session (no lease comes
        without it); a failure is logged and the next lease request tries again."""
        try:
            self.token = self.session.token(keys.worker_token(self.run_id, self.identity, self.cred))
        except Exception as exc:  # noqa: BLE001 - retried before the next lease request
            self.log(f"could not declare our liveliness token ({exc}); trying again")

    def _discover(self) -> bool:
        info = self._query(keys.RUN, m.RunQuery(worker_id=self.cfg.worker_id), (m.RunInfo,),
                           timeout=3.0)
        if not isinstance(info, m.RunInfo):
            return False
        try:
            keys.check_id(info.run_id, "run id")
        except ValueError as exc:
            self.log(f"coordinator announced an unusable run id: {exc}")
            return False
        if info.run_id != self.run_id:
            self._forget_run()
            self.run_id = info.run_id
            self._declare_token()
            self.log(f"serving run {self.run_id} (problem {info.problem}, state {info.state})")
        return True

    def _forget_run(self) -> None:
        if self.token is not None:
            self.session.undeclare(self.token)
            self.token = None
        self.run_id = None
        self.ctx = None

    # ------------------------------------------------------------------ batches and jobs
    def _fetch_batch(self, batch_id: int, token: str) -> bool:
        if self.ctx is not None and self.ctx.announce.batch_id == batch_id:
            return True
        for _ in range(3):
            ann = self._query(keys.batch(self.run_id, batch_id),
                              m.BatchQuery(run_id=self.run_id, batch_id=batch_id,
                                           worker_id=self.cfg.worker_id, token=token),
                              (m.BatchAnnounce,))
            if isinstance(ann, m.BatchAnnounce) and ann.batch_id == batch_id:
                problem, err = self.problems.get(ann)
                if err:
                    self.log(err)
                self.ctx = BatchContext(announce=ann, problem=problem, error=err)
                return True
            if isinstance(ann, m.ErrorReply) and not ann.reason.startswith(m.RATE_LIMITED):
                self.log(f"batch {batch_id} refused: {ann.reason}")
                return False
            if self.stop.wait(0.2):
                return False
        return False

    def _send(self, res: m.ResultMsg) -> str:
        """Deliver one result; the Ack status, "error" if refused, "gone" if given up."""
        return self._deliver(res, (m.Ack,), [])[0]

    def _send_many(self, results: list, next_jobs: int = 0) -> tuple[list[str], Any]:
        """Deliver the results of (part of) a lease in one ResultBatch (a single result with no
        next lease asked for as a plain ResultMsg): (one status per result, or ["error"] /
        ["gone"] for all; the next Lease or NoWork if ``next_jobs`` > 0 and it came, else None)."""
        if len(results) == 1 and next_jobs == 0:
            return [self._send(results[0])], None
        rb = m.ResultBatch(run_id=self.run_id, batch_id=results[0].batch_id, worker_id=self.cfg.worker_id,
                           results=tuple(results), next_jobs=int(next_jobs), host=self.cfg.host)
        out: list = []
        statuses = self._deliver(rb, (m.AckBatch,), out)
        return statuses, (out[0].lease if out else None)

    def _deliver(self, msg, expect: tuple, replies: list) -> list[str]:
        """Send ``msg`` until an answer comes (Ack / AckBatch, which is also appended to
        ``replies``); the statuses, ["error"] if refused, ["gone"] if given up."""
        back = _Backoff(0.05, self.cfg.backoff_max_s)
        failures = 0
        what = (f"result {msg.batch_id}/{msg.index}" if isinstance(msg, m.ResultMsg)
                else f"results {msg.batch_id}/{[r.index for r in msg.results][:8]}")
        while True:
            ack = self._query(keys.result(self.run_id, self.cred), msg, expect)
            if isinstance(ack, m.Ack):
                return [ack.status]
            if isinstance(ack, m.AckBatch):
                replies.append(ack)
                if len(ack.acks) != len(msg.results):
                    self.log(f"{what}: {len(ack.acks)} acks for {len(msg.results)} results")
                    return ["error"]
                return [a.status for a in ack.acks]
            if isinstance(ack, m.ErrorReply) and ack.reason.startswith(m.RATE_LIMITED):
                # nothing was done: the same results again, later (handed back when stopping)
                if self.stop.wait(back.next()):
                    return ["gone"]
                continue
            if isinstance(ack, m.ErrorReply):
                self.log(f"{what} refused: {ack.reason}")
                return ["error"]
            failures += 1
            # When stopping, try briefly, then hand the job back (its lease will be requeued).
            if self.stop.is_set() and failures >= 3:
                return ["gone"]
            if failures % 10 == 0:  # is the run still there (perhaps resumed)? a new run?
                info = self._query(keys.RUN, m.RunQuery(worker_id=self.cfg.worker_id),
                                   (m.RunInfo,), timeout=3.0)
                if isinstance(info, m.RunInfo) and info.run_id != self.run_id:
                    return ["gone"]
            self.stop.wait(back.next())

    def _work(self, lease: m.Lease):
        """Evaluate the lease's jobs and return their results together (one ResultBatch per
        RESULT_FLUSH_S of work at most, so long jobs still report progress, and the lease's
        deadlines are renewed). The last ResultBatch also asks for the next lease (one round
        trip instead of two); that reply (Lease or NoWork), or None, is returned. Every result
        carries the lease's token (the coordinator refuses a batch without it). A worker
        error is sent at once, alone, and ends the lease."""
        if not self._fetch_batch(lease.batch_id, lease.token):
            return None  # the jobs come back to the pool when the lease expires
        pending: list = []
        since = time.monotonic()
        nxt = None

        def flush(last: bool) -> bool:
            """Send what is pending; False if the rest of this lease is moot."""
            nonlocal pending, since, nxt
            if not pending:
                return True
            batch, pending = pending, []
            statuses, nxt = self._send_many(batch, self.cfg.max_jobs if last else 0)
            since = time.monotonic()
            ok = [st in ("accepted", "duplicate", "late") for st in statuses]
            self.jobs_done += sum(st == "accepted" for st in statuses)
            return len(statuses) == len(batch) and all(ok)

        for job in lease.jobs:
            if self.stop.is_set():
                flush(False)
                return None  # hand back the rest: our token goes away, the coordinator requeues
            res = evaluate_job(self.ctx, job, self.cfg.worker_id, self.run_id, lease.token)
            if m.is_worker_error(res.ok, res.reason):
                flush(False)
                self._send(res)
                self.log(f"cannot evaluate batch {lease.batch_id}: {res.reason}")
                self.stop.wait(self._error_backoff.next())  # do not spin on a broken batch
                return None
            pending.append(res)
            if time.monotonic() - since >= RESULT_FLUSH_S and not flush(False):
                return None  # unknown batch, refused, requeued, gone: the rest of this lease is moot
        if flush(not self.stop.is_set()):
            self._error_backoff.reset()
        return nxt

    # ------------------------------------------------------------------ main loop
    def run(self) -> int:
        """Find the run, lease, work, deliver, until stopped; the exit code (0)."""
        if not self._open():
            return 0
        try:
            back = _Backoff(0.05, self.cfg.backoff_max_s)
            while not self.stop.is_set():
                if self.run_id is None:
                    if not self._discover():
                        self.stop.wait(back.next())
                        continue
                    back.reset()
                rep = self._request_lease()
                if rep is None:  # coordinator gone or restarting: wait, then look again
                    self.stop.wait(back.next())
                    continue
                back.reset()
                self._take(rep)
        finally:
            renewed = f"; session reopened {self.reopened} time(s)" if self.reopened else ""
            self.log(f"stopping ({self.stop.signal_name or 'done'}); {self.jobs_done} jobs accepted{renewed}",
                     always=self.cfg.verbose or bool(self.stop.signal_name))
            if self.session is not None:
                self.session.close()
        return 0

    def _request_lease(self):
        """A LeaseRequest's reply (Lease, NoWork or ErrorReply), or None when none came; after
        five in a row without one, the run is looked up again (resumed, or a new one)."""
        if self.token is None and self.session is not None:  # a renewal could not declare it
            self._declare_token()
        req = m.LeaseRequest(run_id=self.run_id, worker_id=self.cfg.worker_id, host=self.cfg.host,
                             max_jobs=self.cfg.max_jobs, worker_key=self.key, numerics=self.numerics)
        rep = self._query(keys.lease(self.run_id, self.cred), req, (m.Lease, m.NoWork))
        if rep is not None:
            self._lease_failures = 0
            return rep
        self._lease_failures += 1
        if self._lease_failures >= 5:
            self._lease_failures = 0
            self._discover()
        return None

    def _take(self, rep) -> None:
        """Act on a lease request's reply: work a Lease (and the leases its last results bring
        back in the same round trip), wait out a NoWork, forget the run on a refusal."""
        if isinstance(rep, m.ErrorReply) and rep.reason.startswith(m.RATE_LIMITED):
            self.stop.wait(0.2)  # over our query rate: ask again later, the run is fine
            return
        if isinstance(rep, m.ErrorReply) and rep.reason.startswith(m.NUMERICS_MISMATCH):
            # nothing is wrong with us or the run; we just cannot share its bits: say so once,
            # then ask now and then (the run may be restarted to accept us)
            if self._numerics_refused != self.run_id:
                self.log(f"lease refused: {rep.reason}; asking again every {NUMERICS_RETRY_S:g} s")
                self._numerics_refused = self.run_id
            self.stop.wait(NUMERICS_RETRY_S)
            return
        if isinstance(rep, m.ErrorReply):
            self.log(f"lease refused: {rep.reason}")
            self._forget_run()
            self.stop.wait(0.5)
            return
        if isinstance(rep, m.Lease) and rep.run_id == self.run_id:
            rep = self._work(rep)  # (it hands the lease back at once when stopping)
            while isinstance(rep, m.Lease) and rep.run_id == self.run_id and not self.stop.is_set():
                rep = self._work(rep)
        if isinstance(rep, m.NoWork):
            self.stop.wait(min(max(rep.retry_s, 0.01), 5.0))


def run_worker(config: WorkerConfig, problem_factory=None) -> int:
    """Entry point of one worker process (also the target of spawned children)."""
    stop = StopFlag(grace_s=STOP_GRACE_S)
    return Worker(config, stop, problem_factory).run()
