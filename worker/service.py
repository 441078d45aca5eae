"""The stateless worker: find the run, pull leases, evaluate jobs with model/, return results.

The worker holds no state the run depends on: everything it needs arrives with the batch
announcement (problem name, config TOML, digest, base x), and every result is keyed by
(run id, batch id, index), so killing a worker at any moment loses at most its leased jobs,
which the coordinator leases again. A bad job or an exception in evaluation becomes an
ok=False result with the reason; the worker never dies of one job. When the coordinator is
gone it waits with backoff and carries on with the same (resumed) or a new run.
"""
from __future__ import annotations

import math
import os
import re
import secrets
import socket
import sys
import time
import tomllib
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol import codec, keys
from protocol import messages as m
from protocol import site as site_mod
from protocol.transport import Session, StopFlag

#: s of evaluation after which a worker sends the results it holds even if its lease is not done
RESULT_FLUSH_S = 0.5


@dataclass(frozen=True)
class WorkerConfig:
    """connect: zenoh endpoints of the coordinator (or a router), e.g. ("tcp/127.0.0.1:7447",).
    worker_id: unique name (key chars only). max_jobs: jobs asked per lease (the coordinator
    caps it at its batch_size). request_timeout_s: per query, s. backoff_max_s: longest wait
    between attempts while the coordinator is unreachable, s."""

    connect: tuple[str, ...]
    worker_id: str
    host: str
    max_jobs: int = 64
    request_timeout_s: float = 10.0
    backoff_max_s: float = 2.0
    verbose: bool = False
    site: str = ""  # site directory: TLS with the worker certificate + access control
    insecure: bool = False  # allow plain tcp/ on a non-loopback address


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


@dataclass
class _BatchCtx:
    announce: m.BatchAnnounce
    problem: Any  # model.api.Problem, or None if it could not be built
    error: str  # why problem is None
    nominal: Any = None
    nominal_error: str = ""
    nominal_done: bool = False


def _result_of(ctx: _BatchCtx, job: m.Job, worker_id: str, run_id: str, token: str = "") -> m.ResultMsg:
    """Evaluate one job; never raises (failures become ok=False with the reason)."""
    t0 = time.process_time()
    spec = getattr(ctx.problem, "spec", None)
    n_eq = spec.n_eq if spec is not None else 0
    n_ineq = spec.n_ineq if spec is not None else 0

    def fail(reason: str, worker_error: bool = True) -> m.ResultMsg:
        # worker_error: a failure of this worker (not of the model at x): never the job's answer
        text = (m.WORKER_ERROR + reason) if worker_error else reason
        return m.ResultMsg(run_id=run_id, batch_id=ctx.announce.batch_id, index=job.index,
                           worker_id=worker_id, cost=0.0, eq=np.zeros(n_eq),
                           ineq=np.zeros(n_ineq), ok=False, reason=text[:500],
                           cpu_s=max(0.0, time.process_time() - t0), token=token)

    if ctx.problem is None:
        return fail(ctx.error)
    base = ctx.announce.base_x
    if job.kind in ("base", "perturb") and base.shape != (spec.n,):
        return fail(f"bad batch: base_x has shape {base.shape}, problem needs ({spec.n},)")
    try:
        if job.kind == "base":
            ev = ctx.problem.evaluate(base)
        elif job.kind == "point":
            if job.x is None or job.x.shape != (spec.n,):
                return fail(f"bad job {job.index}: point x must have shape ({spec.n},)")
            ev = ctx.problem.evaluate(job.x)
        elif job.kind == "perturb":
            if not 0 <= job.var < spec.n:
                return fail(f"bad job {job.index}: var {job.var} not in [0, {spec.n})")
            if not ctx.nominal_done:
                ctx.nominal_done = True
                try:
                    ctx.nominal = ctx.problem.nominal(base)
                except Exception as exc:  # noqa: BLE001 - reported, not fatal
                    ctx.nominal_error = f"nominal failed: {type(exc).__name__}: {exc}"
            if ctx.nominal_error:
                return fail(ctx.nominal_error)
            ev = ctx.problem.evaluate_perturbed(ctx.nominal, job.var, job.step)
        else:
            return fail(f"bad job {job.index}: unknown kind {job.kind!r}")
    except Exception as exc:  # noqa: BLE001 - one bad job must not kill the worker
        return fail(f"exception: {type(exc).__name__}: {exc}")
    eq = np.asarray(ev.eq, dtype=np.float64).reshape(-1)
    ineq = np.asarray(ev.ineq, dtype=np.float64).reshape(-1)
    res = np.asarray(getattr(ev, "res", np.zeros(0)), dtype=np.float64).reshape(-1)
    n_res = getattr(spec, "n_res", 0)
    cost = float(ev.cost)
    if eq.shape != (n_eq,) or ineq.shape != (n_ineq,):
        return fail(f"evaluation gave eq {eq.shape}, ineq {ineq.shape}; expected ({n_eq},), ({n_ineq},)")
    if not ev.ok:  # an outcome of the model at x (diverged, ...): deterministic, the answer
        return fail(ev.reason or "evaluation not ok", worker_error=False)
    if res.shape != (n_res,):
        return fail(f"evaluation gave res {res.shape}; expected ({n_res},)")
    if not (math.isfinite(cost) and np.all(np.isfinite(eq)) and np.all(np.isfinite(ineq))
            and np.all(np.isfinite(res))):
        return fail("non-finite evaluation", worker_error=False)
    return m.ResultMsg(run_id=run_id, batch_id=ctx.announce.batch_id, index=job.index,
                       worker_id=worker_id, cost=cost, eq=eq, ineq=ineq, ok=True,
                       reason=(ev.reason or "")[:500], cpu_s=max(0.0, time.process_time() - t0),
                       res=res, token=token)


class Worker:
    """One worker process: ``run()`` loops until stopped, returns the exit code (0)."""

    def __init__(self, config: WorkerConfig, stop: StopFlag, problem_factory=None):
        keys.check_id(config.worker_id, "worker id")
        self.cfg = config
        # This process's secret: sent only in lease requests; the coordinator knows us by
        # the identity derived from it (protocol/messages.py, "Binding").
        self.key = secrets.token_hex(16)
        self.identity = keys.worker_identity(config.worker_id, self.key)
        self.site = site_mod.resolve(config.site or None)
        site_mod.check_endpoints(config.connect, self.site, config.insecure)  # fail at start
        # (name, section, where) -> Problem; model.registry.make_problem unless a benchmark
        # substitutes its own (a module-level function, so spawned children can import it).
        self.problem_factory = problem_factory
        self.stop = stop
        self.session: Session | None = None
        self.run_id: str | None = None
        self.token: Any = None
        self.ctx: _BatchCtx | None = None
        self.problems: dict[tuple[str, str, str], Any] = {}
        self.jobs_done = 0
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
                self.session = site_mod.open_role_session(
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
        """Send msg, decode the reply as one of ``expect`` (+ ErrorReply); None on no reply."""
        rep = self.session.request(key, codec.encode(msg), timeout or self.cfg.request_timeout_s)
        if rep.data is None:
            return None
        try:
            return codec.decode(rep.data, expect + (m.ErrorReply,))
        except codec.ProtocolError as exc:
            self.log(f"bad reply on {key}: {exc}")
            return None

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
            self.token = self.session.token(keys.worker_token(self.run_id, self.identity))
            self.log(f"serving run {self.run_id} (problem {info.problem}, state {info.state})")
        return True

    def _forget_run(self) -> None:
        if self.token is not None:
            self.session.undeclare(self.token)
            self.token = None
        self.run_id = None
        self.ctx = None

    # ------------------------------------------------------------------ batches and jobs
    def _problem(self, ann: m.BatchAnnounce) -> tuple[Any, str]:
        key = (ann.problem, ann.problem_digest, ann.problem_config_toml)
        if key in self.problems:
            return self.problems[key], ""
        try:
            from model.registry import make_problem
            factory = self.problem_factory or make_problem
            section = tomllib.loads(ann.problem_config_toml) if ann.problem_config_toml else {}
            problem = factory(ann.problem, section, "batch announcement")
        except Exception as exc:  # noqa: BLE001 - reported in every result of the batch
            return None, f"cannot build problem {ann.problem!r}: {type(exc).__name__}: {exc}"
        if problem.spec.digest != ann.problem_digest:
            return None, (f"problem digest mismatch: worker built {problem.spec.digest[:16]}, "
                          f"run expects {ann.problem_digest[:16]}")
        if len(self.problems) >= 2:  # keep memory bounded (a gait problem is large)
            self.problems.pop(next(iter(self.problems)))
        self.problems[key] = problem
        return problem, ""

    def _fetch_batch(self, batch_id: int, token: str) -> bool:
        if self.ctx is not None and self.ctx.announce.batch_id == batch_id:
            return True
        for _ in range(3):
            ann = self._query(keys.batch(self.run_id, batch_id),
                              m.BatchQuery(run_id=self.run_id, batch_id=batch_id,
                                           worker_id=self.cfg.worker_id, token=token),
                              (m.BatchAnnounce,))
            if isinstance(ann, m.BatchAnnounce) and ann.batch_id == batch_id:
                problem, err = self._problem(ann)
                if err:
                    self.log(err)
                self.ctx = _BatchCtx(announce=ann, problem=problem, error=err)
                return True
            if isinstance(ann, m.ErrorReply):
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
            ack = self._query(keys.result(self.run_id), msg, expect)
            if isinstance(ack, m.Ack):
                return [ack.status]
            if isinstance(ack, m.AckBatch):
                replies.append(ack)
                if len(ack.acks) != len(msg.results):
                    self.log(f"{what}: {len(ack.acks)} acks for {len(msg.results)} results")
                    return ["error"]
                return [a.status for a in ack.acks]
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
            res = _result_of(self.ctx, job, self.cfg.worker_id, self.run_id, lease.token)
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
        if not self._open():
            return 0
        try:
            back = _Backoff(0.05, self.cfg.backoff_max_s)
            failures = 0
            while not self.stop.is_set():
                if self.run_id is None:
                    if not self._discover():
                        self.stop.wait(back.next())
                        continue
                    back.reset()
                req = m.LeaseRequest(run_id=self.run_id, worker_id=self.cfg.worker_id,
                                     host=self.cfg.host, max_jobs=self.cfg.max_jobs,
                                     known_batch=self.ctx.announce.batch_id if self.ctx else -1,
                                     worker_key=self.key)
                rep = self._query(keys.lease(self.run_id), req, (m.Lease, m.NoWork))
                if rep is None:  # coordinator gone or restarting: wait, then look again
                    failures += 1
                    if failures >= 5:
                        failures = 0
                        self._discover()
                    self.stop.wait(back.next())
                    continue
                failures = 0
                back.reset()
                if isinstance(rep, m.ErrorReply):
                    self.log(f"lease refused: {rep.reason}")
                    self._forget_run()
                    self.stop.wait(0.5)
                elif isinstance(rep, m.NoWork):
                    self.stop.wait(min(max(rep.retry_s, 0.01), 5.0))
                elif rep.run_id == self.run_id:
                    # a lease's last results ask for the next lease in the same round trip
                    nxt = self._work(rep)
                    while isinstance(nxt, m.Lease) and nxt.run_id == self.run_id and not self.stop.is_set():
                        nxt = self._work(nxt)
                    if isinstance(nxt, m.NoWork):
                        self.stop.wait(min(max(nxt.retry_s, 0.01), 5.0))
        finally:
            self.log(f"stopping ({self.stop.signal_name or 'done'}); {self.jobs_done} jobs accepted",
                     always=self.cfg.verbose or bool(self.stop.signal_name))
            self.session.close()
        return 0


def run_worker(config: WorkerConfig, problem_factory=None) -> int:
    """Entry point of one worker process (also the target of spawned children)."""
    stop = StopFlag()
    return Worker(config, stop, problem_factory).run()


def _die_with_parent() -> None:
    """Linux: SIGTERM this process when its parent dies (a kill -9 of `solve` or of a pool
    must not leave orphan workers retrying for ever). Best effort elsewhere."""
    import ctypes
    import signal
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG = 1 (prctl(2))
    except (OSError, AttributeError):
        pass


def _child_main(config: WorkerConfig, problem_factory, parent_pid: int) -> int:
    _die_with_parent()
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        return 0
    return run_worker(config, problem_factory)


def _spawn_one(config: WorkerConfig, worker_id: str, problem_factory):
    import multiprocessing as mp

    cfg = WorkerConfig(**{**config.__dict__, "worker_id": worker_id})
    p = mp.get_context("spawn").Process(target=_child_main, args=(cfg, problem_factory, os.getpid()),
                                        name=cfg.worker_id)
    p.start()
    return p


def spawn_workers(config: WorkerConfig, processes: int, problem_factory=None) -> list:
    """Start ``processes`` worker processes with the "spawn" method (never fork: a child
    forked after a zenoh session exists hangs); ids are <worker_id>-<i>."""
    return [_spawn_one(config, f"{config.worker_id}-{i}", problem_factory) for i in range(processes)]


class Supervisor:
    """Keeps ``processes`` local workers alive: a child that died (kill -9, a crash) is
    replaced by a new one with a fresh id, up to ``restarts`` replacements in all."""

    def __init__(self, config: WorkerConfig, processes: int, problem_factory=None,
                 restarts: int | None = None, log=None):
        self.config, self.factory = config, problem_factory
        self.children = spawn_workers(config, processes, problem_factory)
        self.budget = 4 * processes if restarts is None else restarts
        self.replaced = 0
        self.log = log or (lambda text: print(text, file=sys.stderr, flush=True))

    def check(self) -> int:
        """Replace dead children (within the budget); returns how many were replaced now."""
        n = 0
        for i, p in enumerate(self.children):
            if p.is_alive() or self.replaced >= self.budget:
                continue
            self.replaced += 1
            wid = f"{self.config.worker_id}-{i}r{self.replaced}"
            self.log(f"[supervisor] worker {p.name} exited (code {p.exitcode}); starting {wid}")
            self.children[i] = _spawn_one(self.config, wid, self.factory)
            n += 1
        return n

    def stop(self) -> None:
        stop_workers(self.children)


def stop_workers(children: list, timeout: float = 30.0) -> None:
    """SIGTERM every child, wait up to ``timeout`` s, then kill what is left."""
    import signal

    for p in children:
        if p.is_alive() and p.pid:
            try:
                os.kill(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    end = time.monotonic() + timeout
    for p in children:
        p.join(timeout=max(0.1, end - time.monotonic()))
    for p in children:
        if p.is_alive():
            p.kill()
            p.join(timeout=5)


def run_pool(config: WorkerConfig, processes: int, problem_factory=None) -> int:
    """Run ``processes`` workers, each a spawned process with its own session (the parent
    opens no zenoh session). SIGTERM/SIGINT are passed on; 0 if every child exits 0."""
    if processes <= 1:
        return run_worker(config, problem_factory)
    stop = StopFlag()
    sup = Supervisor(config, processes, problem_factory)
    try:
        while not stop.wait(0.5):
            sup.check()
            if not any(p.is_alive() for p in sup.children):
                break
    finally:
        sup.stop()
    return 0 if all(p.exitcode == 0 for p in sup.children) else 1
