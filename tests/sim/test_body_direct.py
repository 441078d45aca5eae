"""model.body_direct.DirectBody (pybullet's C API, whole stretches of steps in one compiled call)
against model.body.Body (the pybullet module): the same commands to the same engine, so the same
bits, not just close. Real PyBullet on both sides; the reference is the module's own layer.
"""
import ctypes.util

import numpy as np
import pytest

from model.body import Body
from model.body_direct import DirectBody, capi
from model.body_links import BODY_LINKS, FOOT_LINKS
from model.problem import GaitConfig, GaitProblem
from model.rollout import Recorder, Simulator


def _bits(x) -> bytes:
    return np.asarray(x, dtype=np.float64).tobytes()


@pytest.fixture()
def pair():
    ref, direct = Body(), DirectBody()
    yield ref, direct
    ref.close()
    direct.close()


def _drive(body, tau, steps):
    for k in range(steps):
        body.step_generalized(tau * np.cos(0.01 * k))


def test_the_same_body_in_the_same_states(pair):
    ref, direct = pair
    assert direct.mass == ref.mass
    assert _bits(direct._link_mass) == _bits(ref._link_mass)
    assert _bits(direct._link_inertia) == _bits(ref._link_inertia)
    rng = np.random.default_rng(3)
    q0 = 0.2 * rng.standard_normal(23)
    q0[4] = 0.95
    qd0 = rng.standard_normal(23)
    tau = np.zeros(23)
    tau[6:] = 20.0 * rng.standard_normal(17)
    for b in pair:
        b.set_state(q0, qd0)
    assert [_bits(v) for v in ref.get_state()] == [_bits(v) for v in direct.get_state()]
    for b in pair:
        _drive(b, tau, 250)
    (q, qd), (qx, qdx) = ref.get_state(), direct.get_state()
    assert np.max(np.abs(q - q0)) > 0.1  # it moved: the comparison is not of two bodies at rest
    assert _bits(q) == _bits(qx) and _bits(qd) == _bits(qdx)
    for got, want in zip(direct._link_states(BODY_LINKS + FOOT_LINKS), ref._link_states(BODY_LINKS + FOOT_LINKS)):
        for item in (0, 1, 6, 7):  # COM pose and velocities (the items Body uses)
            assert _bits(got[item]) == _bits(want[item])
    for f in ("com", "body_poses", "momentum", "contact_kinematics", "contact_kinematics_pybullet"):
        for got, want in zip(getattr(direct, f)(), getattr(ref, f)()):
            assert _bits(got) == _bits(want), f
    qdd = rng.standard_normal(23)
    assert _bits(direct.inverse_dynamics(q, qd, qdd)) == _bits(ref.inverse_dynamics(q, qd, qdd))
    assert _bits(direct.get_state()[0]) == _bits(qx)  # inverse dynamics left the state alone


def test_snapshots_restore_the_same_bits(pair):
    _, direct = pair
    tau = np.zeros(23)
    tau[6:] = 5.0
    _drive(direct, tau, 20)
    sid = direct.save()
    _drive(direct, tau, 30)
    q_after, _ = direct.get_state()
    direct.restore(sid)
    _drive(direct, tau, 30)
    assert _bits(direct.get_state()[0]) == _bits(q_after)
    direct.remove(sid)
    with pytest.raises(RuntimeError, match="restoreState"):
        direct.restore(sid)  # removed: the engine refuses, and the error names the command


def test_misuse_gets_clear_errors():
    with pytest.raises(ValueError, match="joint_torques"):
        DirectBody(contact_path="external_forces")
    libm = ctypes.util.find_library("m")
    assert libm is not None
    with pytest.raises(RuntimeError, match="has no C function b3"):
        capi(libm)
    b = DirectBody()
    b.close()
    with pytest.raises(RuntimeError, match="closed"):
        b.save()
    with pytest.raises(ValueError, match="capi"):
        Simulator(0.001, fused=False, engine="capi")
    with pytest.raises(ValueError, match="engine"):
        Simulator(0.001, engine="opengl")


@pytest.fixture(scope="module")
def problems():
    cfg = GaitConfig()
    fast, ref = GaitProblem(cfg), GaitProblem(cfg)
    ref.__dict__["sim"] = Simulator(cfg.dt_s, metabolic_params=cfg.metabolics, engine="python")
    assert fast.sim.engine == "capi" and isinstance(fast.sim.body, DirectBody)
    assert type(ref.sim.body) is Body
    yield fast, ref
    fast.close()
    ref.close()


def _same_evaluation(a, b):
    assert a.ok == b.ok and a.reason == b.reason
    assert a.cost == b.cost
    assert _bits(a.eq) == _bits(b.eq) and _bits(a.ineq) == _bits(b.ineq)


def test_rollouts_are_bitwise_the_python_loop(problems):
    """Whole half cycles (full rollouts, and prefix restarts from mid-run snapshots, which break
    run_steps' stretches at the snapshot steps) give the same cost and constraints bit for bit."""
    fast, ref = problems
    rng = np.random.default_rng(11)
    x0 = fast.spec.x0
    xs = [x0, np.clip(x0 + 0.05 * rng.standard_normal(x0.shape), 0.0, 1.0)]
    for x in xs:
        _same_evaluation(fast.evaluate(x), ref.evaluate(x))
    nom_f, nom_r = fast.nominal(xs[1]), ref.nominal(xs[1])
    k_half = fast.layout.free_nodes // 2 + 1
    for idx in (fast.layout.excitation_index(3, k_half), fast.layout.excitation_index(40, 2)):
        assert fast.restart_step(idx) > 0  # a real restart from a snapshot
        _same_evaluation(fast.evaluate_perturbed(nom_f, idx, 1e-4), ref.evaluate_perturbed(nom_r, idx, 1e-4))


def test_a_recorded_run_is_the_unrecorded_one(problems):
    """With a recorder the capi engine steps one by one from Python (every step is recorded);
    the run ends in the same state as the compiled stretch."""
    fast, _ = problems
    sim, init = fast.sim, fast.initial
    u_hist, a0 = fast._excitations(fast.spec.x0)
    end, _ = sim.run(sim.start(init.q, init.qd, a0), u_hist, 200)
    rec = Recorder(sim)
    end_rec, _ = sim.run(sim.start(init.q, init.qd, a0), u_hist, 200, recorder=rec)
    assert len(rec.trajectory().t) == 200
    assert _bits(end.q) == _bits(end_rec.q) and _bits(end.state.energy) == _bits(end_rec.state.energy)
    assert _bits(end.state.lm) == _bits(end_rec.state.lm)


def test_a_refused_engine_command_is_a_clear_error_not_a_wrong_rollout():
    """run_steps checks the status of every state read and step: a body id the engine does not
    know makes the read fail, and Simulator.run raises naming the step (nothing is simulated
    on garbage)."""
    cfg = GaitConfig()
    prob = GaitProblem(cfg)
    try:
        sim, init = prob.sim, prob.initial
        u_hist, a0 = prob._excitations(prob.spec.x0)
        start = sim.start(init.q, init.qd, a0)
        good = sim.body._bid
        sim.body._bid = good + 99
        try:
            with pytest.raises(RuntimeError, match="refused a command at step 0"):
                sim.run(start, u_hist, 50)
        finally:
            sim.body._bid = good
        end, _ = sim.run(sim.start(init.q, init.qd, a0), u_hist, 50)  # and the body still works
        assert not end.diverged and end.state.step == 50
    finally:
        prob.close()


def test_a_library_without_the_c_api_falls_back_to_the_python_engine(problems):
    """Default engine, a shared library lacking the C functions (libm stands for another
    pybullet build): a RuntimeWarning naming the missing function, the pybullet-module engine,
    and the same rollout bits as that engine; asked for explicitly, "capi" refuses."""
    libm = ctypes.util.find_library("m")
    assert libm is not None
    _, ref = problems
    cfg = GaitConfig()
    with pytest.warns(RuntimeWarning, match="has no C function b3"):
        sim = Simulator(cfg.dt_s, metabolic_params=cfg.metabolics, engine_library=libm)
    try:
        assert sim.engine == "python" and type(sim.body) is Body and "same results" in sim.engine_note
        init = ref.initial
        u_hist, a0 = ref._excitations(ref.spec.x0)
        end, _ = sim.run(sim.start(init.q, init.qd, a0), u_hist, 120)
        end_ref, _ = ref.sim.run(ref.sim.start(init.q, init.qd, a0), u_hist, 120)
        assert _bits(end.q) == _bits(end_ref.q) and _bits(end.state.lm) == _bits(end_ref.state.lm)
    finally:
        sim.close()
    with pytest.raises(RuntimeError, match="has no C function"):
        Simulator(cfg.dt_s, engine="capi", engine_library=libm)
