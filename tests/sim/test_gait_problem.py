"""The assembled walking model: determinism, restart, symmetry, statics, smoothness.

Real PyBullet rollouts. Numbers compared against: body weight (statics), the model's own
mirror image (symmetry), the full re-simulation (restart), and finite differences at three
step sizes against each other (smoothness).
"""
import numpy as np
import pytest

from model import contact
from model.api import perturb
from model.gait2354 import COORD_INDEX, GRAVITY, MUSCLE_MIRROR, N_DOF
from model.problem import GaitConfig, GaitProblem
from model.symmetry import mirror_coordinates


@pytest.fixture(scope="module")
def problem():
    p = GaitProblem(GaitConfig())
    yield p
    p.close()


def _bits(ev):
    return (np.float64(ev.cost).tobytes(), ev.eq.tobytes(), ev.ok, ev.reason)


def test_default_controls_evaluate(problem):
    ev = problem.evaluate(problem.spec.x0)
    assert ev.ok, ev.reason
    assert ev.eq.shape == (90,)
    assert np.isfinite(ev.cost) and ev.cost > 0
    for term in ("basal", "activation", "maintenance", "shortening"):
        assert ev.info[f"metabolic_{term}_J"] >= 0.0
    # basal heat alone over 0.56 s: basal_rate(mass) * T
    from model.metabolics import basal_rate
    assert ev.info["metabolic_basal_J"] == pytest.approx(basal_rate(problem.sim.body.mass) * 0.56, rel=1e-9)


def test_initial_state_matches_measured_vertical_force(problem):
    init = problem.initial
    # paper: pelvis height, tilt and subtalar solved so vertical GRF at t=0 ~ measured
    assert init.grf_body_weights[0] == pytest.approx(init.target[0], abs=0.05)
    assert init.grf_body_weights[1] == pytest.approx(init.target[1], abs=0.05)


def test_determinism_same_process_and_new_instance(problem):
    rng = np.random.default_rng(5)
    x = np.clip(problem.spec.x0 + rng.normal(0, 0.02, problem.spec.n), 0, 1)
    a = problem.evaluate(x)
    problem.evaluate(problem.spec.x0)  # history in between must not matter
    b = problem.evaluate(x)
    assert _bits(a) == _bits(b)
    other = GaitProblem(GaitConfig())
    try:
        c = other.evaluate(x)
    finally:
        other.close()
    assert _bits(a) == _bits(c)


def test_restart_from_snapshot_is_bitwise_full_resimulation(problem):
    # a non-uniform x, so a wrong restart step, node index or mirror tie would show
    rng = np.random.default_rng(11)
    x = np.clip(problem.spec.x0 + rng.uniform(0.0, 0.15, problem.spec.n), 0, 1)
    nom = problem.nominal(x)
    lay = problem.layout
    for idx in (lay.excitation_index(3, 5), lay.excitation_index(20, 13), lay.excitation_index(40, 1),
                lay.excitation_index(27, 0), lay.excitation_index(52, 9), lay.activation_index(2)):
        for h in (1e-4, -1e-3):
            fast = problem.evaluate_perturbed(nom, idx, h)
            full = problem.evaluate(perturb(x, idx, h))
            assert _bits(fast) == _bits(full), (idx, h)
    assert problem.restart_step(lay.excitation_index(3, 5)) > 0


def test_mirrored_controls_give_mirrored_trajectory(problem):
    sim = problem.sim
    init = problem.initial
    rng = np.random.default_rng(7)
    x = np.clip(problem.spec.x0 + rng.uniform(0, 0.2, problem.spec.n), 0, 1)
    u, a0 = problem._excitations(x)
    steps = 150
    s = sim.start(init.q, init.qd, a0)
    end, _ = sim.run(s, u, steps)
    sm = sim.start(mirror_coordinates(init.q), mirror_coordinates(init.qd), a0[MUSCLE_MIRROR])
    endm, _ = sim.run(sm, u[:, MUSCLE_MIRROR], steps)
    assert not end.diverged and not endm.diverged
    np.testing.assert_allclose(endm.q, mirror_coordinates(end.q), atol=1e-6)
    np.testing.assert_allclose(endm.qd, mirror_coordinates(end.qd), atol=1e-4)
    np.testing.assert_allclose(endm.state.a, end.state.a[MUSCLE_MIRROR], atol=1e-12)


def _gains():
    """PD gains per coordinate: stiff at hips, knees and back; soft at the light foot segments
    (talus, toes: I ~ 1e-3 kg m^2) where an explicit 1 ms step needs dt kd / I < 2."""
    kp, kd = np.zeros(N_DOF), np.zeros(N_DOF)
    kp[6:], kd[6:] = 2000.0, 20.0
    for side in ("r", "l"):
        for name, p_, d_ in (("ankle_angle", 800.0, 0.5), ("subtalar_angle", 800.0, 0.5), ("mtp_angle", 200.0, 0.3)):
            kp[COORD_INDEX[f"{name}_{side}"]], kd[COORD_INDEX[f"{name}_{side}"]] = p_, d_
    return kp, kd


def _hold_posture(sim, q_hold, q0, qd0, steps):
    """Joints held by PD torques (pelvis free); returns the contact forces of each step."""
    kp, kd = _gains()
    body = sim.body
    body.set_state(q0, qd0)
    pos, _ = body.contact_kinematics()
    anchor = contact.initial_bristles(pos)
    out = []
    for _ in range(steps):
        q, qd = body.get_state()
        pos, vel = body.contact_kinematics()
        f = contact.contact_forces(sim.contact_params, pos, vel, anchor)
        anchor = contact.bristle_step(sim.contact_params, pos, vel, anchor, sim.dt)
        tau = np.zeros(N_DOF)
        tau[6:] = -kp[6:] * (q[6:] - q_hold[6:]) - kd[6:] * qd[6:]
        body.step(tau, f)
        out.append(f)
    return np.array(out), body.get_state()


def _standing_posture(sim):
    """Upright posture with the feet flat and the centre of mass over the middle of the feet,
    lowest contact point at ground level: pelvis tilt and both ankles solved (the neutral q = 0
    has the COM above the heels, so a rigidly held body would topple backwards)."""
    from scipy.optimize import least_squares
    body = sim.body
    it, ir, il = COORD_INDEX["pelvis_tilt"], COORD_INDEX["ankle_angle_r"], COORD_INDEX["ankle_angle_l"]

    def posture(z):
        q = np.zeros(N_DOF)
        q[it], q[ir], q[il] = z[0], z[1], z[1]
        body.set_state(q, np.zeros(N_DOF))
        return q

    def residual(z):
        posture(z)
        pos, _ = body.contact_kinematics()
        com, _ = body.com()
        heel, fore = pos[[0, 1, 5, 6], 1].mean(), pos[[2, 3, 7, 8], 1].mean()
        centre = 0.5 * (pos[[0, 1, 5, 6], 0].mean() + pos[[2, 3, 7, 8], 0].mean())
        return [com[0] - centre, heel - fore]

    z = least_squares(residual, [0.0, 0.0], xtol=1e-12, ftol=1e-12).x
    q = posture(z)
    pos, _ = body.contact_kinematics()
    q[COORD_INDEX["pelvis_ty"]] = -pos[:, 1].min()
    return q


def test_resting_on_feet_carries_body_weight(problem):
    sim = problem.sim
    q = _standing_posture(sim)
    forces, (qf, qdf) = _hold_posture(sim, q, q, np.zeros(N_DOF), steps=2500)
    weight = sim.body.mass * GRAVITY
    fy = forces[-200:, :, 1].sum(axis=1)
    assert np.all(np.isfinite(forces))
    assert np.mean(fy) == pytest.approx(weight, rel=0.01)
    assert np.max(np.abs(qdf)) < 0.1  # settled to a slow sway (foot springs damp at ~0.2 of critical)


def test_passive_drop_settles(problem):
    sim = problem.sim
    q = _standing_posture(sim)
    q_drop = q.copy()
    q_drop[COORD_INDEX["pelvis_ty"]] += 0.05
    forces, (qf, qdf) = _hold_posture(sim, q, q_drop, np.zeros(N_DOF), steps=2500)
    assert np.all(np.isfinite(forces))
    assert np.max(np.abs(qdf)) < 0.05
    # it lands near where it rests: within 3 cm of the touching height
    assert abs(qf[COORD_INDEX["pelvis_ty"]] - q[COORD_INDEX["pelvis_ty"]]) < 0.03
    # the impact force stays bounded (no numerical spike): below 10 body weights
    assert forces[:, :, 1].sum(axis=1).max() < 10 * sim.body.mass * GRAVITY


def test_finite_differences_are_smooth(problem):
    """Forward differences at 1e-3, 1e-4, 1e-5 of cost and all 90 constraints agree: 1e-4 and
    1e-5 to 1 %, and 1e-3 to 10 % with the gap shrinking ~10x per decade of step (the O(h)
    truncation of a smooth function; a kink or a switch would not shrink)."""
    x = problem.spec.x0.copy()
    base = problem.evaluate(x)
    lay = problem.layout
    for idx in (lay.excitation_index(21, 3), lay.excitation_index(9, 7), lay.excitation_index(0, 0),
                lay.activation_index(19)):
        grads = []
        for h in (1e-3, 1e-4, 1e-5):
            ev = problem.evaluate(perturb(x, idx, h))
            assert ev.ok
            grads.append(np.concatenate([[ev.cost - base.cost], ev.eq - base.eq]) / h)
        g3, g4, g5 = grads
        scale = np.abs(g4).max()
        assert scale > 0
        gap3, gap5 = np.abs(g3 - g4).max(), np.abs(g5 - g4).max()
        assert gap5 <= 0.01 * scale, idx
        assert gap3 <= 0.10 * scale, idx
        assert gap5 <= 0.3 * gap3 + 1e-9 * scale, idx


def test_terminal_band_is_the_same_constraints_as_inequalities(problem):
    """[gait] terminal_band: the 90 equalities as 180 inequalities band - c >= 0, band + c >=
    0 (band = fraction x tolerance); the same c, recovered exactly; the paper's problem keeps
    its digest and equalities."""
    from model.symmetry import constraint_names
    from model.terminal import problem_tolerances
    banded = GaitProblem(GaitConfig(terminal_band=0.5))
    try:
        assert banded.spec.n_eq == 0 and banded.spec.n_ineq == 180 and banded.spec.digest != problem.spec.digest
        x = np.clip(problem.spec.x0 + np.random.default_rng(2).uniform(0, 0.1, 810), 0, 1)
        e, b = problem.evaluate(x), banded.evaluate(x)
        assert b.ok and e.ok and b.cost == e.cost
        np.testing.assert_allclose(banded.constraints_of(b), e.eq, rtol=0, atol=1e-15)
        tol = 0.5 * problem_tolerances(constraint_names())
        np.testing.assert_array_equal(b.ineq, np.concatenate([tol - e.eq, tol + e.eq]))
        assert np.any(b.ineq < 0)  # this x is far from periodic: outside the band somewhere
    finally:
        banded.close()
    with pytest.raises(Exception, match="terminal_band"):
        GaitConfig(terminal_band=0.5, feasibility_weight=1.0).validate()
