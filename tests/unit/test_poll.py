"""The poll (coordinator/sqp/poll.py): at a kink where central differences see a gradient
that is not there, the SQP's line search fails at its accuracy limit; with the poll the run
converges by test "poll" (success, value <= margin), without it it stops (no success). A poll
that finds a better feasible point takes it as a step; the poll's points are the same bits for
the same state, and a state in the poll phase survives a checkpoint."""
import dataclasses

import numpy as np
import pytest

from coordinator import sqp as opt
from coordinator.checkpoint import decode_state, encode_state
from coordinator.sqp import poll
from coordinator.sqp.types import EvalResult, Phase
from model.api import Evaluation, ProblemSpec
from model.configtools import ConfigError
from test_optimizer import fingerprint


class Kink:
    """f = |x0| + |x1| + 0.01 (x0 + x1) (+ 0.1 x2^2 with ``smooth``) on [-1, 1]^3. Central
    differences at x0 = x1 = 0 see the gradient (0.01, 0.01, .), which is no descent
    direction: the SQP's line search fails there. Without the smooth term x is a minimum; with
    it (x2 = 0.3) it is not, and the coordinate poll must find that."""

    def __init__(self, smooth=False):
        self.smooth = smooth
        self.spec = ProblemSpec(name="kink", n=3, n_eq=0, n_ineq=0, lower=np.full(3, -1.0),
                                upper=np.full(3, 1.0), x0=np.array([0.0, 0.0, 0.3]), digest="kink")

    def evaluate(self, x):
        f = abs(x[0]) + abs(x[1]) + 0.01 * (x[0] + x[1]) + (0.1 * x[2] ** 2 if self.smooth else 0.0)
        return Evaluation(cost=float(f), eq=np.zeros(0), ineq=np.zeros(0))


CFG = opt.OptConfig(central=True, fd_step=1e-6, max_step=0.1, max_iterations=30,
                    poll_directions=8, poll_step=1e-4, poll_margin=1e-7, stall_window=0)


def drive(problem, cfg, seen=None):
    st = opt.init(problem.spec, cfg)
    while (b := opt.ask(st)) is not None:
        if seen is not None:
            seen.append(st)
        st = opt.tell(st, [opt.EvalResult.from_evaluation(problem.evaluate(r.point(b.base_x)))
                           for r in b.requests])
    return st


def test_the_kink_converges_by_the_poll_and_not_without_it():
    seen = []
    st = drive(Kink(), CFG, seen)
    r = opt.result(st)
    assert r.success and st.reason == "poll", st.message
    assert r.stationarity_test == "poll" and r.stationarity_value <= CFG.poll_margin
    np.testing.assert_allclose(r.x[:2], 0.0, atol=1e-12)
    assert any(s.phase == Phase.POLL for s in seen)
    off = drive(Kink(), dataclasses.replace(CFG, poll_directions=0))
    assert off.reason == "line_search" and not opt.result(off).success


def test_the_poll_does_not_certify_a_point_with_descent():
    """With the smooth term the SQP still fails at every x (the kink spoils its step), but
    every poll finds the coordinate move down in x2: no convergence is claimed."""
    seen = []
    st = drive(Kink(smooth=True), CFG, seen)
    assert st.status != "converged" and not opt.result(st).success
    assert st.reason == "max_iterations"
    assert 0.29 < st.x[2] < 0.3 and sum(s.phase == Phase.POLL for s in seen) == CFG.max_iterations


def test_a_poll_point_that_gains_is_taken_as_a_step():
    st = drive(Kink(), CFG, seen := [])
    at_poll = next(s for s in seen if s.phase == Phase.POLL)
    batch = opt.ask(at_poll)
    assert len(batch.requests) == 2 * CFG.poll_directions + 6  # and +- e_i of 3 free variables
    res = [EvalResult(cost=at_poll.f + 1.0, eq=np.zeros(0), ineq=np.zeros(0)) for _ in batch.requests]
    res[3] = EvalResult(cost=at_poll.f - 0.5, eq=np.zeros(0), ineq=np.zeros(0))
    new = opt.tell(at_poll, res)
    assert new.phase == Phase.GRADIENT and new.iteration == at_poll.iteration + 1
    np.testing.assert_array_equal(new.x, batch.requests[3].point(at_poll.x))
    assert new.poll_gain == pytest.approx(0.5 / max(abs(at_poll.f), 1.0))
    assert st.status == "converged"  # the run itself (nothing gained) converged by the poll


def test_poll_points_are_reproducible_and_the_phase_round_trips():
    seen = []
    drive(Kink(), CFG, seen)
    s = next(s for s in seen if s.phase == Phase.POLL)
    a = [r.point(s.x).tobytes() for r in opt.ask(s).requests]
    assert a == [r.point(s.x).tobytes() for r in opt.ask(s).requests]
    v = poll.directions(s)
    assert v.shape == (CFG.poll_directions, 3) and np.allclose(np.abs(v).max(axis=1), 1.0)
    back, _ = decode_state(encode_state(s))
    assert fingerprint(back) == fingerprint(s)
    assert [q.point(back.x).tobytes() for q in opt.ask(back).requests] == a


@pytest.mark.parametrize("bad", [dict(poll_directions=-1), dict(poll_step=0.0), dict(poll_margin=-1.0)])
def test_config_ranges(bad):
    with pytest.raises(ConfigError):
        opt.OptConfig(**bad).validate()
