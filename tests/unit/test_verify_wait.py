"""coordinator.verification.alone_due: the wait before a job no other worker can check is
answered with its one answer is per run (per set of able workers), not per job."""
from __future__ import annotations

from coordinator.verification import alone_due

A, B = "anonymous:a.1", "anonymous:b.2"


def test_the_same_able_workers_wait_once():
    state, due = alone_due(None, frozenset({A}), 100.0, 2.0)
    assert not due and state == (frozenset({A}), 100.0)
    state, due = alone_due(state, frozenset({A}), 101.9, 2.0)
    assert not due
    state, due = alone_due(state, frozenset({A}), 102.0, 2.0)
    assert due
    # every later batch of the same one-worker run: due at once, the clock is not restarted
    for t in (150.0, 150.01, 300.0):
        state, due = alone_due(state, frozenset({A}), t, 2.0)
        assert due and state == (frozenset({A}), 100.0)


def test_a_change_of_the_able_workers_waits_again():
    state, _ = alone_due(None, frozenset({A}), 0.0, 2.0)
    state, due = alone_due(state, frozenset({A}), 5.0, 2.0)
    assert due
    # B joins: a second opinion may be coming; then B leaves (or falls silent): wait again
    state, due = alone_due(state, frozenset({A, B}), 6.0, 2.0)
    assert not due and state == (frozenset({A, B}), 6.0)
    state, due = alone_due(state, frozenset({A}), 7.0, 2.0)
    assert not due and state == (frozenset({A}), 7.0)
    state, due = alone_due(state, frozenset({A}), 9.0, 2.0)
    assert due
    # nobody able (the one worker silent): a set of its own
    state, due = alone_due(state, frozenset(), 9.5, 2.0)
    assert not due


def test_no_wait():
    assert alone_due(None, frozenset({A}), 3.0, 0.0)[1]
