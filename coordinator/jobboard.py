"""The job board of one batch: which job is queued, leased to whom until when, or done.

Pure state machine (no I/O, no clock: every call that needs the time takes ``now`` in seconds
on any monotonic clock). One board per optimizer batch; jobs are the batch's request indices
0..n_jobs-1.

Job states and transitions:
    queued --lease--> leased --complete(accepted)--> done
    leased --expire / worker_lost--> queued
    leased (deadline passed) --lease by another worker--> leased (reassigned)

Acceptance rule (evaluations are deterministic, so any honest result for a job is the same
bits; what matters is accepting exactly one):
* "accepted": the job is not done yet and the worker holds its lease now or held one earlier
  (its lease expired, it was reassigned or the worker was declared lost, and its result came in
  before anybody else's). The first such result wins; the job is then done.
* "duplicate": the job is done and this result comes from the worker whose result was accepted
  (a resent reply), or the job was restored from the journal.
* "late": the job is done by another worker (a stalled worker's result after reassignment).
* "unknown": index out of range, or the worker never held a lease for this job.
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Mapping

from .sqp import EvalResult
from .verify import source

JOURNAL_WORKER = "<journal>"


@dataclass
class WorkerStats:
    """What the board saw of one worker: jobs accepted from it, last contact (s), jobs leased now."""

    jobs_done: int = 0
    last_seen: float = -math.inf
    in_flight: int = 0
    leases: int = 0
    late_or_duplicate: int = 0


class JobBoard:
    """Leases of one batch. Mutable; not thread-safe (the service serialises calls)."""

    def __init__(self, run_id: str, iteration: int, batch_id: int, n_jobs: int, lease_timeout_s: float):
        if n_jobs < 0:
            raise ValueError(f"JobBoard: n_jobs must be >= 0, got {n_jobs}")
        if not lease_timeout_s > 0:
            raise ValueError(f"JobBoard: lease_timeout_s must be > 0, got {lease_timeout_s}")
        self.run_id = run_id
        self.iteration = int(iteration)
        self.batch_id = int(batch_id)
        self.n_jobs = int(n_jobs)
        self.lease_timeout_s = float(lease_timeout_s)
        self._queued: set[int] = set(range(n_jobs))
        # the queued indices as a min-heap, so a lease takes the lowest ones without sorting
        # the whole queue (that sort was ~170 us per lease of a 2000-job batch); entries of
        # jobs no longer queued are skipped when they surface
        self._heap: list[int] = list(range(n_jobs))
        self._holder: dict[int, str] = {}  # index -> worker holding the current lease
        self._deadline: dict[int, float] = {}  # index -> lease deadline
        self._past: dict[int, set[str]] = {i: set() for i in range(n_jobs)}  # every leaseholder
        self._done_by: dict[int, str] = {}
        self._exclude: dict[int, frozenset] = {}  # index -> workers it must not be leased to
        self._results: dict[int, EvalResult] = {}
        self.stats: dict[str, WorkerStats] = {}
        self.reassignments = 0

    # -------------------------------------------------------------------- queries
    def matches(self, run_id: str, iteration: int, batch_id: int) -> bool:
        """True when a job key (run id, iteration, batch id) belongs to this board."""
        return run_id == self.run_id and iteration == self.iteration and batch_id == self.batch_id

    def counts(self) -> dict:
        return {"queued": len(self._queued), "in_flight": len(self._holder), "done": len(self._done_by)}

    def done(self) -> bool:
        return len(self._done_by) == self.n_jobs

    def results(self) -> list[EvalResult]:
        """All results in index order (never arrival order); only once ``done()``."""
        if not self.done():
            raise RuntimeError(f"JobBoard {self.batch_id}: results() before all jobs are done "
                               f"({self.counts()})")
        return [self._results[i] for i in range(self.n_jobs)]

    def holder(self, index: int) -> str | None:
        return self._holder.get(index)

    def next_deadline(self) -> float | None:
        """Earliest lease deadline (for the service's timer), None if nothing is leased."""
        return min(self._deadline.values()) if self._deadline else None

    def _stat(self, worker_id: str) -> WorkerStats:
        s = self.stats.get(worker_id)
        if s is None:
            s = self.stats[worker_id] = WorkerStats()
        return s

    def _seen(self, worker_id: str, now: float) -> WorkerStats:
        s = self._stat(worker_id)
        s.last_seen = max(s.last_seen, float(now))
        return s

    def _enqueue(self, index: int) -> None:
        if index not in self._queued:
            self._queued.add(index)
            heapq.heappush(self._heap, index)

    def _release(self, index: int) -> None:
        w = self._holder.pop(index, None)
        self._deadline.pop(index, None)
        if w is not None:
            self._stat(w).in_flight -= 1

    # -------------------------------------------------------------------- transitions
    def lease(self, worker_id: str, now: float, max_jobs: int,
              take_from: frozenset = frozenset()) -> list[int]:
        """Hand out up to ``max_jobs`` jobs: queued ones first (lowest index first), then jobs
        whose lease deadline has passed or whose holder is in ``take_from`` (reassigned,
        lowest index first; never to the worker that already holds them). Each gets the
        deadline now + lease_timeout_s."""
        st = self._seen(worker_id, now)
        if max_jobs <= 0:
            return []
        ex, me = self._exclude, source(worker_id)
        picked, passed_over = [], []
        while self._heap and len(picked) < max_jobs:
            i = heapq.heappop(self._heap)
            if i not in self._queued:  # leased, done or already taken: a stale entry
                continue
            if me in ex.get(i, ()):
                passed_over.append(i)  # still queued, for another worker
                continue
            self._queued.discard(i)
            picked.append(i)
        for i in passed_over:
            heapq.heappush(self._heap, i)
        if len(picked) < max_jobs:
            overdue = sorted(i for i, t in self._deadline.items()
                             if (t <= now or self._holder[i] in take_from)
                             and self._holder[i] != worker_id and me not in ex.get(i, ()))
            picked += overdue[:max_jobs - len(picked)]
        for i in picked:
            if i in self._holder:
                self.reassignments += 1
                self._release(i)
            self._queued.discard(i)
            self._holder[i] = worker_id
            self._deadline[i] = float(now) + self.lease_timeout_s
            self._past[i].add(worker_id)
            st.in_flight += 1
            st.leases += 1
        return picked

    def renew(self, worker_id: str, now: float) -> list[int]:
        """A sign of life from ``worker_id``: push its leases' deadlines to now + timeout."""
        self._seen(worker_id, now)
        mine = sorted(i for i, w in self._holder.items() if w == worker_id)
        for i in mine:
            self._deadline[i] = float(now) + self.lease_timeout_s
        return mine

    def complete(self, index: int, worker_id: str, result: EvalResult, now: float) -> str:
        """Offer a result; returns "accepted" | "duplicate" | "late" | "unknown" (module doc)."""
        if not isinstance(index, int) or not 0 <= index < self.n_jobs:
            return "unknown"
        if worker_id not in self._past[index]:
            return "unknown"
        st = self._seen(worker_id, now)
        if index in self._done_by:
            st.late_or_duplicate += 1
            return "duplicate" if self._done_by[index] == worker_id else "late"
        if not isinstance(result, EvalResult):
            raise TypeError(f"JobBoard.complete: expected EvalResult, got {type(result).__name__}")
        self._release(index)
        self._queued.discard(index)
        self._done_by[index] = worker_id
        self._results[index] = result
        st.jobs_done += 1
        return "accepted"

    def is_done(self, index: int) -> bool:
        return index in self._done_by

    def is_queued(self, index: int) -> bool:
        return index in self._queued

    def requeue(self, index: int, exclude: frozenset = frozenset()) -> None:
        """Put a job that is not done back in the queue, never to be leased to a worker whose
        ``verify.source`` is in ``exclude`` (a second opinion: coordinator/verify.py)."""
        if index in self._done_by:
            return
        self._release(index)
        self._enqueue(index)
        self._exclude[index] = frozenset(exclude)

    def expire(self, now: float) -> list[int]:
        """Leases whose deadline has passed go back to the queue; returns their indices. The
        former holder may still deliver (accepted while nobody else has)."""
        gone = sorted(i for i, t in self._deadline.items() if t <= now)
        for i in gone:
            self._release(i)
            self._enqueue(i)
        return gone

    def worker_lost(self, worker_id: str) -> list[int]:
        """The worker vanished (liveliness token deleted): requeue every job it holds."""
        mine = sorted(i for i, w in self._holder.items() if w == worker_id)
        for i in mine:
            self._release(i)
            self._enqueue(i)
        return mine

    def restore_results(self, results: Mapping[int, EvalResult]) -> None:
        """Mark jobs done with results recovered from the journal (after a restart)."""
        for i, r in results.items():
            if not 0 <= int(i) < self.n_jobs:
                raise ValueError(f"JobBoard {self.batch_id}: journal index {i} outside 0..{self.n_jobs - 1}")
            i = int(i)
            if i in self._done_by:
                continue
            self._release(i)
            self._queued.discard(i)
            self._past[i].add(JOURNAL_WORKER)
            self._done_by[i] = JOURNAL_WORKER
            self._results[i] = r

    def worker_stats(self) -> dict[str, dict]:
        """Per-worker figures, JSON-able."""
        return {w: {"jobs_done": s.jobs_done,
                    "last_seen": s.last_seen if math.isfinite(s.last_seen) else None, "in_flight": s.in_flight,
                    "leases": s.leases, "late_or_duplicate": s.late_or_duplicate}
                for w, s in sorted(self.stats.items())}
