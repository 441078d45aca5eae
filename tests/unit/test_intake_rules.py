"""coordinator.intake.shows_progress: which results of a ResultBatch renew the worker's other
leases (the rule that held per result before a batch renewed once)."""
from __future__ import annotations

from types import SimpleNamespace as NS

from coordinator.intake import shows_progress


def _r(batch_id):
    return NS(batch_id=batch_id)


def _a(status):
    return NS(status=status)


def test_only_a_counted_result_of_the_current_batch_renews():
    assert shows_progress([_r(5), _r(5)], [_a("unknown"), _a("accepted")], 5)
    assert shows_progress([_r(5)], [_a("duplicate")], 5)
    assert shows_progress([_r(5)], [_a("late")], 5)
    # a replay of the previous batch's results ("late" verdicts) renews nothing
    assert not shows_progress([_r(4), _r(4)], [_a("late"), _a("late")], 5)
    assert not shows_progress([_r(5)], [_a("unknown")], 5)
    assert not shows_progress([_r(5)], [_a("requeued")], 5)  # a worker error
    assert not shows_progress([], [], 5)
