"""The feasible line search (coordinator/sqp/restoration.py): trial points corrected back onto
the constraints before they are judged. On a circle constraint (min -x0 - 0.1 x1 s.t.
x0^2 + x1^2 = 1, the optimum on the circle at angle atan(0.1) is known in closed form) every
accepted iterate stays within restoration_target of the tolerance, the run ends converged at
that optimum, corrections were needed (phase "restore" was asked for), a state in that phase
survives a checkpoint round trip bit for bit, and the config checks its ranges."""
import dataclasses
import math

import numpy as np
import pytest

from coordinator import sqp as opt
from coordinator.checkpoint import decode_state, encode_state
from coordinator.sqp.types import Phase
from model.api import Evaluation, ProblemSpec
from model.configtools import ConfigError
from test_optimizer import fingerprint


class Circle:
    def __init__(self, tol=1e-3):
        self.spec = ProblemSpec(name="circle", n=2, n_eq=1, n_ineq=0, lower=np.full(2, -2.0),
                                upper=np.full(2, 2.0), x0=np.array([math.cos(1.4), math.sin(1.4)]),
                                digest="circle", eq_tol=np.array([tol]))

    def evaluate(self, x):
        return Evaluation(cost=float(-x[0] - 0.1 * x[1]), eq=np.array([x @ x - 1.0]), ineq=np.zeros(0))


CFG = opt.OptConfig(restoration_steps=3, restoration_target=0.5, max_step=0.3, central=True,
                    fd_step=1e-6, max_iterations=60, hessian_initial=1.0)


def drive(problem, cfg, on_batch=None):
    st = opt.init(problem.spec, cfg)
    while (b := opt.ask(st)) is not None:
        if on_batch:
            on_batch(st)
        st = opt.tell(st, [opt.EvalResult.from_evaluation(problem.evaluate(r.point(b.base_x)))
                           for r in b.requests])
    return st


def test_feasible_iterates_reach_the_optimum_on_the_circle():
    phases = []
    st = drive(Circle(), CFG, lambda s: phases.append(s.phase))
    r = opt.result(st)
    assert r.success and st.reason == "kkt", r.message
    th = math.atan(0.1)
    np.testing.assert_allclose(r.x, [math.cos(th), math.sin(th)], atol=1e-4)
    assert Phase.RESTORE in phases  # the curved constraint needed corrections
    assert np.all(st.history_feas <= CFG.restoration_target)  # every accepted iterate
    assert st.history.shape[0] == st.iteration > 1


def test_without_tolerances_or_when_off_the_merit_search_runs():
    seen = []
    drive(Circle(), dataclasses.replace(CFG, restoration_steps=0), lambda s: seen.append(s.phase))
    assert Phase.RESTORE not in seen
    p = Circle()
    p.spec = dataclasses.replace(p.spec, eq_tol=np.zeros(0))
    seen.clear()
    drive(p, CFG, lambda s: seen.append(s.phase))
    assert Phase.RESTORE not in seen


def test_a_state_in_the_restore_phase_round_trips_a_checkpoint():
    states = []
    drive(Circle(), CFG, lambda s: states.append(s) if s.phase == Phase.RESTORE else None)
    st = states[0]
    assert st.rs_x.shape == (st.rs_alpha.size, 2) and st.rs_alpha.size > 0
    back, _ = decode_state(encode_state(st))
    assert fingerprint(back) == fingerprint(st)
    assert [q.x.tobytes() for q in opt.ask(back).requests] == [q.x.tobytes() for q in opt.ask(st).requests]


@pytest.mark.parametrize("bad", [dict(restoration_steps=-1), dict(restoration_steps=21),
                                 dict(restoration_target=0.0), dict(restoration_target=1.5)])
def test_config_ranges(bad):
    with pytest.raises(ConfigError):
        opt.OptConfig(**bad).validate()
