"""The job server's counters and the status document (JSON) the coordinator answers with.

Pure bookkeeping, no zenoh: the service feeds events (lease given, result accepted, message
rejected, worker token seen/lost) and asks for ``document()``. ``format_table`` renders a
status document for people (`gaitopt status` without --json).
"""
from __future__ import annotations

import collections
import enum
import math
import time
from dataclasses import dataclass, field
from typing import Any

RATE_WINDOW_S = 30.0


class RunState(enum.StrEnum):
    """What a coordinator's status (and RunInfo.state on the wire) says of its run: starting
    (no batch yet), waiting (for workers), running, and how it ended."""

    STARTING = "starting"
    WAITING = "waiting"
    RUNNING = "running"
    CONVERGED = "converged"
    STOPPED = "stopped"
    FAILED = "failed"  # evals_per_s is measured over the last 30 s of accepted results


@dataclass
class WorkerStat:
    """What the coordinator knows about one worker. id: its identity (protocol.keys.
    worker_identity: name + hash of its secret key, the key of its liveliness token)."""

    id: str
    host: str = ""
    jobs_done: int = 0
    last_seen: float = 0.0  # unix time, s
    alive: bool = False  # its liveliness token is present

    @property
    def name(self) -> str:
        from protocol.keys import name_of_identity
        return name_of_identity(self.id)

    @property
    def credential(self) -> str:
        """The worker certificate its session authenticated with (protocol.keys), or
        "anonymous" without a site."""
        from protocol.keys import credential_of_identity
        return credential_of_identity(self.id)


def _num(v: Any) -> float | None:
    """JSON-safe float (None for missing/non-finite)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


@dataclass
class Status:
    """Mutable counters of one coordinator process."""

    run_id: str
    problem: str
    state: RunState = RunState.STARTING
    message: str = ""
    iteration: int = 0
    phase: str = ""
    batch_id: int = -1
    optimizer: dict = field(default_factory=dict)
    jobs: dict = field(default_factory=lambda: {"total": 0, "queued": 0, "in_flight": 0, "done": 0})
    workers: dict = field(default_factory=dict)
    checkpoint: dict = field(default_factory=lambda: {"path": None, "time": None})
    rejected_messages: int = 0
    duplicate_results: int = 0
    late_results: int = 0
    worker_errors: int = 0  # results that reported a failure of the worker, not of the model
    unknown_results: int = 0
    expired_leases: int = 0
    lost_workers: int = 0
    evaluations: int = 0
    in_flight_by_worker: dict = field(default_factory=dict)  # worker id -> jobs it holds now
    waiting: frozenset = frozenset()  # worker ids whose lease request is held for work (coordinator.leasing)
    refused: dict = field(default_factory=dict)  # why -> messages refused for lack of a valid token/key
    forgotten_workers: int = 0  # silent workers holding nothing, dropped from `workers`
    access_reloads: int = 0  # sessions reopened because the site's worker credentials changed
    verified_jobs: int = 0  # jobs answered only once two workers agreed
    verify_mismatches: int = 0  # answers that disagreed with the agreed one
    unverified_jobs: int = 0  # chosen jobs answered once because no other worker could
    barred_workers: list = field(default_factory=list)  # identities whose answers were contradicted
    max_workers: int = 1024  # most workers tracked at once
    numerics: str | None = None  # digest of the floating-point environment of the run's workers
    started: float = field(default_factory=time.time)
    _accepts: collections.deque = field(default_factory=collections.deque)

    # ------------------------------------------------------------------ events
    def seen(self, worker_id: str, host: str | None = None, now: float | None = None) -> WorkerStat:
        """A message from a worker the service has admitted (it holds a lease or a token)."""
        w = self.workers.get(worker_id)
        if w is None:
            w = self.workers[worker_id] = WorkerStat(id=worker_id)
        if host:
            w.host = host[:64]
        w.last_seen = time.time() if now is None else now
        return w

    def token(self, worker_id: str, alive: bool) -> bool:
        """A liveliness token appeared or went; False if the worker is not tracked (the
        table is full of unproven workers: at most ``max_workers``)."""
        w = self.workers.get(worker_id)
        if w is None:
            if not alive:
                return False
            if len(self.workers) >= self.max_workers and not self._evict_one():
                return False
            w = self.workers[worker_id] = WorkerStat(id=worker_id, last_seen=time.time())
        w.alive = alive
        if not alive:
            self.lost_workers += 1
        return True

    def _evict_one(self) -> bool:
        """Make room: drop the longest-silent worker without a token, else the longest-silent
        one that never delivered a result."""
        for pick in (lambda w: not w.alive, lambda w: w.jobs_done == 0):
            cands = [w for w in self.workers.values() if pick(w) and w.id not in self.in_flight_by_worker]
            if cands:
                del self.workers[min(cands, key=lambda w: w.last_seen).id]
                self.forgotten_workers += 1
                return True
        return False

    def forget(self, after_s: float, holding: set, now: float | None = None) -> int:
        """Drop workers without a token, holding no lease, silent for ``after_s``; how many."""
        now = time.time() if now is None else now
        gone = [w.id for w in self.workers.values()
                if not w.alive and w.id not in holding and now - w.last_seen > after_s]
        for wid in gone:
            del self.workers[wid]
        self.forgotten_workers += len(gone)
        return len(gone)

    def accepted(self, worker_id: str, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self.seen(worker_id).jobs_done += 1
        self.evaluations += 1
        self._accepts.append(now)

    def live_workers(self) -> list[WorkerStat]:
        return [w for w in self.workers.values() if w.alive]

    # ------------------------------------------------------------------ figures
    def evals_per_s(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        while self._accepts and now - self._accepts[0] > RATE_WINDOW_S:
            self._accepts.popleft()
        if len(self._accepts) < 2:
            return 0.0
        span = max(now - self._accepts[0], 1e-3)
        return len(self._accepts) / span

    def document(self) -> dict:
        """The status as a JSON-able dict (see coordinator/commands.py `status`)."""
        rate = self.evals_per_s()
        remaining = self.jobs.get("queued", 0) + self.jobs.get("in_flight", 0)
        eta = remaining / rate if rate > 0 and self.state == RunState.RUNNING else None
        opt = self.optimizer
        return {
            "run_id": self.run_id,
            "problem": self.problem,
            "state": self.state,
            "message": self.message,
            "iteration": self.iteration,
            "phase": self.phase,
            "batch_id": self.batch_id,
            "cost": _num(opt.get("cost")),
            "max_violation": _num(opt.get("max_violation")),
            "step": _num(opt.get("step")),
            "best_cost": _num(opt.get("best_cost")),
            "jobs": dict(self.jobs),
            "evaluations": self.evaluations,
            "evals_per_s": round(rate, 3),
            "eta_s": None if eta is None else round(eta, 2),
            "workers": [
                {"id": w.name, "identity": w.id, "credential": w.credential, "host": w.host,
                 "jobs_done": w.jobs_done,
                 "in_flight": int(self.in_flight_by_worker.get(w.id, 0)),
                 "last_seen": round(w.last_seen, 3), "alive": w.alive, "waiting": w.id in self.waiting}
                for w in sorted(self.workers.values(), key=lambda w: w.id)
            ],
            "live_workers": len(self.live_workers()),
            "waiting_workers": len(self.waiting),
            "checkpoint": dict(self.checkpoint),
            "rejected_messages": self.rejected_messages,
            "duplicate_results": self.duplicate_results,
            "late_results": self.late_results,
            "worker_errors": self.worker_errors,
            "unknown_results": self.unknown_results,
            "expired_leases": self.expired_leases,
            "lost_workers": self.lost_workers,
            "forgotten_workers": self.forgotten_workers,
            "access_reloads": self.access_reloads,
            "verification": {"verified_jobs": self.verified_jobs, "mismatches": self.verify_mismatches,
                             "unverified_jobs": self.unverified_jobs,
                             "barred_workers": list(self.barred_workers)},
            "refused": dict(sorted(self.refused.items())),
            "numerics": self.numerics,
            "uptime_s": round(time.time() - self.started, 3),
            "time": round(time.time(), 3),
        }


def _fmt(v: Any, spec: str = ".6g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def format_table(doc: dict) -> str:
    """A readable multi-line rendering of a status document."""
    jobs = doc.get("jobs", {})
    ck = doc.get("checkpoint") or {}
    lines = [
        f"run        {doc.get('run_id')}   problem {doc.get('problem')}   state {doc.get('state')}"
        + (f"   ({doc['message']})" if doc.get("message") else ""),
        f"iteration  {doc.get('iteration')}   phase {doc.get('phase') or '-'}   batch {doc.get('batch_id')}",
        f"cost       {_fmt(doc.get('cost'))}   max_violation {_fmt(doc.get('max_violation'))}"
        f"   step {_fmt(doc.get('step'))}   best_cost {_fmt(doc.get('best_cost'))}",
        f"jobs       queued {jobs.get('queued', 0)}   in_flight {jobs.get('in_flight', 0)}"
        f"   done {jobs.get('done', 0)}/{jobs.get('total', 0)}   evals/s {_fmt(doc.get('evals_per_s'), '.1f')}"
        f"   eta {_fmt(doc.get('eta_s'), '.1f')} s",
        f"checkpoint {ck.get('path') or '-'}"
        + (f"   at {time.strftime('%H:%M:%S', time.localtime(ck['time']))}" if ck.get("time") else ""),
        f"messages   rejected {doc.get('rejected_messages', 0)}   duplicate {doc.get('duplicate_results', 0)}"
        f"   late {doc.get('late_results', 0)}   expired leases {doc.get('expired_leases', 0)}",
        *([f"verify     verified {v.get('verified_jobs', 0)}   mismatches {v.get('mismatches', 0)}"
           f"   unverified {v.get('unverified_jobs', 0)}   barred {', '.join(v.get('barred_workers') or []) or '-'}"]
          if (v := doc.get("verification") or {}) else []),
        f"workers    {doc.get('live_workers', 0)} live"
        + (f", {doc['waiting_workers']} waiting for work" if doc.get("waiting_workers") else "")
        + (f"   numerics {doc['numerics']}" if doc.get("numerics") else "")
        + (f"   access control reloaded {doc['access_reloads']}x" if doc.get("access_reloads") else "")
        + (f"   refused {sum(doc['refused'].values())} without a valid lease/key "
           f"({', '.join(f'{k} {v}' for k, v in doc['refused'].items())})" if doc.get("refused") else ""),
    ]
    workers = doc.get("workers") or []
    if workers:
        now = doc.get("time") or time.time()
        lines.append(f"  {'id':<32} {'credential':<16} {'host':<20} {'jobs_done':>9} {'leased':>6} "
                     f"{'last_seen':>10} alive")
        for w in workers:
            ago = now - w["last_seen"] if w.get("last_seen") else None
            leased = "wait" if w.get("waiting") else w.get("in_flight", 0)
            lines.append(f"  {w['id']:<32} {w.get('credential', ''):<16} {w.get('host', ''):<20} {w['jobs_done']:>9} "
                         f"{leased:>6} "
                         f"{_fmt(ago, '.1f') + ' s ago':>10} {'yes' if w.get('alive') else 'no'}")
    return "\n".join(lines)
