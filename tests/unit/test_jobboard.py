"""Job board lease state machine: duplicates, late results, expiry, worker loss, index order."""
from __future__ import annotations

import numpy as np
import pytest

from coordinator.jobboard import JobBoard
from coordinator.sqp import EvalResult


def res(v: float) -> EvalResult:
    return EvalResult(cost=v, eq=np.array([v]), ineq=np.zeros(0))


def board(n=5, timeout=10.0) -> JobBoard:
    return JobBoard("run1", iteration=3, batch_id=7, n_jobs=n, lease_timeout_s=timeout)


def test_lease_hands_out_queued_jobs_in_index_order():
    b = board()
    assert b.lease("a", 0.0, 2) == [0, 1]
    assert b.lease("b", 0.0, 2) == [2, 3]
    assert b.lease("c", 0.0, 5) == [4]
    assert b.lease("c", 0.0, 5) == []  # nothing queued, nothing overdue
    assert b.counts() == {"queued": 0, "in_flight": 5, "done": 0}
    assert b.holder(3) == "b" and b.matches("run1", 3, 7) and not b.matches("run1", 3, 8)


def test_duplicates_and_unknown_results_are_ignored():
    b = board(3)
    b.lease("a", 0.0, 3)
    assert b.complete(1, "a", res(1.0), 1.0) == "accepted"
    assert b.complete(1, "a", res(99.0), 1.5) == "duplicate"
    assert b.complete(2, "x", res(2.0), 1.5) == "unknown"  # never leased to x
    assert b.complete(5, "a", res(2.0), 1.5) == "unknown"  # no such job
    assert b.counts() == {"queued": 0, "in_flight": 2, "done": 1}
    for i in (0, 2):
        assert b.complete(i, "a", res(float(i)), 2.0) == "accepted"
    assert [r.cost for r in b.results()] == [0.0, 1.0, 2.0]
    assert b.worker_stats()["a"]["jobs_done"] == 3 and b.worker_stats()["a"]["late_or_duplicate"] == 1


def test_lease_expiry_reassigns_and_late_result_is_ignored():
    b = board(2, timeout=10.0)
    assert b.lease("slow", 0.0, 2) == [0, 1]
    assert b.complete(0, "slow", res(0.0), 1.0) == "accepted"
    assert b.lease("fast", 5.0, 4) == []  # lease of job 1 still valid
    assert b.lease("fast", 10.0, 4) == [1]  # deadline 10.0 passed: reassigned
    assert b.reassignments == 1 and b.holder(1) == "fast"
    assert b.complete(1, "fast", res(1.0), 11.0) == "accepted"
    assert b.complete(1, "slow", res(-1.0), 12.0) == "late"  # the stalled worker wakes up
    assert b.done() and [r.cost for r in b.results()] == [0.0, 1.0]


def test_original_worker_finishing_first_after_reassignment_is_accepted_exactly_once():
    b = board(1, timeout=1.0)
    b.lease("slow", 0.0, 1)
    assert b.expire(2.0) == [0]
    assert b.counts()["queued"] == 1
    assert b.lease("fast", 2.0, 1) == [0]
    assert b.complete(0, "slow", res(5.0), 2.5) == "accepted"  # former holder came first
    assert b.complete(0, "fast", res(5.0), 3.0) == "late"
    assert b.counts() == {"queued": 0, "in_flight": 0, "done": 1}
    assert b.results()[0].cost == 5.0


def test_expired_job_not_yet_reassigned_accepts_the_former_holder():
    b = board(2, timeout=1.0)
    b.lease("a", 0.0, 2)
    assert b.expire(0.5) == []
    assert b.expire(1.0) == [0, 1]
    assert b.complete(1, "a", res(1.0), 1.2) == "accepted"
    assert b.lease("b", 1.3, 5) == [0]  # job 1 is done and must not be handed out again


def test_worker_loss_requeues_its_jobs():
    b = board(4)
    b.lease("a", 0.0, 2)
    b.lease("b", 0.0, 2)
    assert b.worker_lost("a") == [0, 1]
    assert b.counts() == {"queued": 2, "in_flight": 2, "done": 0}
    assert b.lease("b", 1.0, 8) == [0, 1]
    assert b.worker_lost("nobody") == []


def test_results_in_index_order_independent_of_arrival_order():
    orders = [[4, 1, 3, 0, 2], [0, 1, 2, 3, 4], [2, 4, 0, 3, 1]]
    outs = []
    for order in orders:
        b = board(5)
        b.lease("a", 0.0, 3)
        b.lease("b", 0.0, 3)
        for i in order:
            w = "a" if i < 3 else "b"
            assert b.complete(i, w, res(10.0 + i), 1.0) == "accepted"
        outs.append([r.cost for r in b.results()])
    assert outs[0] == outs[1] == outs[2] == [10.0, 11.0, 12.0, 13.0, 14.0]


def test_restore_results_from_journal_and_misuse():
    b = board(3)
    b.restore_results({0: res(0.0), 2: res(2.0)})
    assert b.counts() == {"queued": 1, "in_flight": 0, "done": 2}
    assert b.lease("a", 0.0, 3) == [1]
    with pytest.raises(RuntimeError, match="before all jobs are done"):
        b.results()
    assert b.complete(1, "a", res(1.0), 1.0) == "accepted"
    assert [r.cost for r in b.results()] == [0.0, 1.0, 2.0]
    with pytest.raises(ValueError, match="journal index 3"):
        board(3).restore_results({3: res(0.0)})


def test_renew_extends_deadlines():
    b = board(1, timeout=2.0)
    b.lease("a", 0.0, 1)
    assert b.renew("a", 1.5) == [0]
    assert b.expire(2.5) == [] and b.next_deadline() == 3.5
    assert b.expire(3.5) == [0] and b.next_deadline() is None


def _reference_lease(b: JobBoard, worker: str, now: float, k: int, take_from=frozenset()) -> list[int]:
    """What lease must hand out, by its docstring's rule, computed from the board's state by
    sorting (the form lease had before its heap): queued jobs lowest index first (none
    excluded for this worker), then overdue or taken-from leases, lowest index first."""
    from coordinator.verify import source
    me = source(worker)
    picked = [i for i in sorted(b._queued) if me not in b._exclude.get(i, ())][:k]
    if len(picked) < k:
        overdue = sorted(i for i, t in b._deadline.items()
                         if (t <= now or b._holder[i] in take_from)
                         and b._holder[i] != worker and me not in b._exclude.get(i, ()))
        picked += overdue[:k - len(picked)]
    return picked


def test_lease_order_matches_the_sorted_rule_under_random_traffic():
    rng = np.random.default_rng(7)
    workers = ["w1", "w2", "w3"]
    for trial in range(20):
        n = int(rng.integers(1, 60))
        b = JobBoard("r", 1, trial, n, lease_timeout_s=5.0)
        now = 0.0
        for _ in range(400):
            now += float(rng.uniform(0.0, 2.0))
            op = rng.integers(0, 9)
            w = workers[int(rng.integers(0, 3))]
            if op <= 1:
                k = int(rng.integers(0, 6))
                want = _reference_lease(b, w, now, k)
                assert b.lease(w, now, k) == want
            elif op == 6:  # a lease taking from a worker (reassignment)
                k, take = int(rng.integers(1, 6)), frozenset({workers[int(rng.integers(0, 3))]})
                want = _reference_lease(b, w, now, k, take)
                assert b.lease(w, now, k, take_from=take) == want
            elif op == 7 and n:  # a former holder's result for a job queued again (stale heap entry)
                i = int(rng.integers(0, n))
                if b.is_queued(i) and b._past[i]:
                    b.complete(i, sorted(b._past[i])[0], res(float(i)), now)
            elif op == 8 and n:  # results restored from the journal
                i = int(rng.integers(0, n))
                b.restore_results({i: res(float(i))})
            elif op == 2 and b._holder:
                i = sorted(b._holder)[int(rng.integers(0, len(b._holder)))]
                b.complete(i, b._holder[i], res(float(i)), now)
            elif op == 3:
                b.expire(now)
            elif op == 4 and n:
                i = int(rng.integers(0, n))
                b.requeue(i, exclude=frozenset({w}) if rng.random() < 0.5 else frozenset())
            elif op == 5:
                b.worker_lost(w)
            if b.done():
                break
        # every job not done is queued or leased exactly once, and the heap stays bounded
        assert len(b._heap) <= 2 * n + 1
        assert b._queued.isdisjoint(b._holder)
        assert b._queued | set(b._holder) | set(b._done_by) == set(range(n))
