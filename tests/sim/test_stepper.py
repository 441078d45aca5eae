"""model.stepper (one compiled call per step) against the three separate calls it fuses.

The fused-per-step loop must be the SAME arithmetic as Body.get_state / contact_kinematics,
FusedStep and Body.step called one after the other: the same bits after many steps (not just
close), the divergence guard at the same step, and a refused pelvis torque.
"""
import numpy as np
import pytest

from model import fused, stepper
from model.problem import GaitConfig, GaitProblem
from model.rollout import CHECK_EVERY, DIVERGED_RATE, Simulator

STEPS = 150


def separate_calls(sim: Simulator, state, u_hist, steps):
    """The pre-stepper loop: three compiled calls and the body's own checks per step."""
    body, fs = sim.body, sim.fused
    lm, a, z = state.lm.copy(), state.a.copy(), state.bristle.copy()
    fs.acc[:] = 0.0
    fs.acc[0:5], fs.acc[5], fs.acc[6] = state.energy, state.ligament_penalty, state.min_pelvis_height
    for n in range(steps):
        q, qd = body.get_state()
        pos, vel = body.contact_kinematics()
        fs(q, qd, pos, vel, u_hist[n], lm, a, z)
        lm, a, z = fs.lm_next.copy(), fs.a_next.copy(), fs.z_next.copy()
        body.step(fs.tau, fs.forces)
    q, qd = body.get_state()
    return q, qd, lm, a, z, fs.acc.copy()


@pytest.fixture(scope="module")
def problem():
    prob = GaitProblem(GaitConfig())
    yield prob
    prob.close()


def test_stepper_loop_is_bitwise_the_separate_calls(problem):
    rng = np.random.default_rng(5)
    x = np.clip(problem.spec.x0 + rng.uniform(0, 0.4, problem.spec.n), 0, 1)
    u_hist, a0 = problem._excitations(x)
    sim, init = problem.sim, problem.initial
    start = sim.start(init.q, init.qd, a0)
    end, _ = sim.run(start, u_hist, STEPS)
    assert not end.diverged
    start = sim.start(init.q, init.qd, a0)
    q, qd, lm, a, z, acc = separate_calls(sim, start, u_hist, STEPS)
    for got, ref in ((end.q, q), (end.qd, qd), (end.state.lm, lm), (end.state.a, a), (end.state.bristle, z),
                     (end.state.energy, acc[0:5])):
        assert got.tobytes() == ref.tobytes()
    assert end.state.ligament_penalty == acc[5] and end.state.min_pelvis_height == acc[6]
    assert end.state.step == STEPS


def test_divergence_guard_inside_the_kernel(problem):
    """A joint rate at the guard stops the run at the next check step, before that step."""
    sim, init = problem.sim, problem.initial
    u_hist, a0 = problem._excitations(problem.spec.x0)
    qd = init.qd.copy()
    qd[9] = DIVERGED_RATE  # not < the limit: diverged
    start = sim.start(init.q, qd, a0)
    end, _ = sim.run(start, u_hist, 50)
    assert end.diverged and end.state.step == 0 and "diverged" in end.reason
    qd[9] = np.nan
    start = sim.start(init.q, qd, a0)
    end, _ = sim.run(start, u_hist, 50)
    assert end.diverged and end.state.step == 0
    assert CHECK_EVERY > 1  # the guard runs on steps 0, CHECK_EVERY, ...


def test_kernel_refuses_pelvis_torque(problem):
    sim = problem.sim
    u_hist, a0 = problem._excitations(problem.spec.x0)
    init = problem.initial
    st = sim.start(init.q, init.qd, a0)
    sp = sim._stepper
    step = sp.bind(np.ascontiguousarray(u_hist), st.lm.copy(), st.a.copy(), st.bristle.copy())
    sim.body.read_state_into(sp.q, sp.qd)
    assert step(1) == stepper.OK
    # a moment arm on a pelvis coordinate would put muscle torque on the unactuated pelvis
    fs = sim.fused
    arm_coord = fs.geo[fused.GEO_ARM_COORD]
    saved = arm_coord[0]
    try:
        arm_coord[0] = 3  # pelvis_tx
        assert step(1) == stepper.PELVIS_TORQUE
    finally:
        arm_coord[0] = saved
    assert step(1) == stepper.OK
