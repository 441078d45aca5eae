"""Hill-type muscle (model/muscle.py): curves, static balance, stability and accuracy of the step."""
from dataclasses import dataclass

import numpy as np
import pytest

from model import muscle as M
from model.activation import activation_step
from model.gait2354 import muscle_table

T = muscle_table()


def test_active_force_length_peak_and_tails():
    fl = M.force_length_active(np.array([1.0, 0.4, 1.8]))
    assert abs(fl[0] - 1.0) < 1e-3  # De Groote 2016 curve peaks at ~0.9993 at l~ = 1
    assert fl[1] < 0.03 and fl[2] < 0.035


def test_force_velocity_landmarks():
    fv = M.force_velocity(np.array([0.0, -1.0, 1.0]))
    assert abs(fv[0] - 1.0) < 1e-14
    assert 0.0 < fv[1] < 0.02  # ~0 when shortening at vmax
    assert 1.4 <= fv[2] <= 1.8  # eccentric plateau
    v = np.linspace(-1.5, 1.5, 31)
    assert np.allclose(M.force_velocity_inverse(M.force_velocity(v)), v, atol=1e-12)


def test_tendon_force_landmarks():
    ft = M.tendon_force(np.array([0.033, -0.01, 0.0]))
    assert abs(ft[0] - 1.0) < 1e-12  # 1 Fmax at Thelen's 3.3 % strain
    assert ft[1] < 1e-3 and ft[2] < 2e-3  # slack: ~0
    h = 1e-6  # linear region slope = Thelen's 1.712 / 0.033 = 51.88
    slope = (M.tendon_force(np.array([0.06 + h])) - M.tendon_force(np.array([0.06 - h])))[0] / (2 * h)
    assert abs(slope - 1.712 / 0.033) < 0.01


def test_passive_curve():
    fp = M.force_length_passive(np.array([1.0, 1.6, 0.9]))
    assert abs(fp[0]) < 1e-3  # smooth max(g, 0) at g = 0 gives delta / 2 = 5e-4
    assert abs(fp[1] - 1.0) < 1e-3  # Thelen: 1 Fmax at 60 % strain
    # below optimal: smooth max ~ delta^2 / (4 |g|) with g(0.9) = -0.0091 -> 2.7e-5, minus 3.4e-6
    assert 0.0 <= fp[2] < 5e-5


def _lmt_for_isometric_optimal(a):
    # Hand calculation: at lm = lopt (alpha = alpha0) and zero velocity the fibre force is
    # (a fl(1) + eps + fp(1)) Fmax; the tendon must carry that times cos(alpha0). Invert the softplus
    # ft = kT sT log(1 + exp((e - cT)/sT)) for the strain e, then lmt = lts (1 + e) + lopt cos(alpha0).
    fiber = a * M.force_length_active(np.ones(54)) + M.EPS_ACT + M.force_length_passive(np.ones(54))
    ft = fiber * np.cos(T.alpha0)
    strain = M.TENDON_C + M.TENDON_S * np.log(np.expm1(ft / (M.TENDON_K * M.TENDON_S)))
    return T.lts * (1 + strain) + T.lopt * np.cos(T.alpha0), ft * T.fmax


@pytest.mark.parametrize("a0", [0.3, 1.0])
def test_isometric_force_at_optimal_length(a0):
    a = np.full(54, a0)
    lmt, expected = _lmt_for_isometric_optimal(a)
    out = M.muscle_output(T, T.lopt.copy(), a, lmt)
    assert np.allclose(out.tendon_force, expected, rtol=1e-9)
    # = Fmax a cos(alpha0) up to the activation floor eps and fl(1) = 0.9993:
    assert np.allclose(out.tendon_force / (T.fmax * np.cos(T.alpha0)), a0 + 0.0105, atol=2e-3)
    assert np.max(np.abs(out.fiber_velocity / T.vmax)) < 1e-9
    assert np.allclose(out.pennation, T.alpha0, atol=1e-12)
    assert np.allclose(M.equilibrium_fiber_length(T, a, lmt), T.lopt, rtol=1e-9)


def test_force_balance_closes_along_the_tendon():
    rng = np.random.default_rng(3)
    lm = T.lopt * rng.uniform(0.6, 1.5, 54)
    lmt = T.lts * (1 + rng.uniform(-0.02, 0.05, 54)) + lm * 0.95
    out = M.muscle_output(T, lm, rng.uniform(0, 1, 54), lmt)
    along = (out.active_fiber_force + out.passive_fiber_force) * np.cos(out.pennation)
    assert np.allclose(along, out.tendon_force, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("a0", [0.01, 1.0])
def test_step_is_stable_and_converges_for_all_54_muscles(a0):
    rng = np.random.default_rng(7)
    a = np.full(54, a0)
    for lmt in (T.lts * 1.02 + T.lopt * np.cos(T.alpha0),
                T.lts * (1 + rng.uniform(-0.03, 0.05, 54)) + T.lopt * rng.uniform(0.6, 1.4, 54)):
        lm = T.lopt * rng.uniform(0.7, 1.4, 54)
        for _ in range(500):  # 0.5 s at dt = 1 ms
            lm, out = M.muscle_step(T, lm, a, lmt, np.zeros(54), 1e-3)
            assert np.all(np.isfinite(lm)) and np.all(lm > T.lopt * np.sin(T.alpha0))
        leq = M.equilibrium_fiber_length(T, a, lmt)
        assert np.max(np.abs(lm - leq) / T.lopt) < 1e-4


def _lmt(t):
    return T.lts * 1.01 + T.lopt * np.cos(T.alpha0) + 0.3 * T.lopt * np.sin(4 * np.pi * t)


def _vmt(t):
    return 0.3 * T.lopt * 4 * np.pi * np.cos(4 * np.pi * t)


def _run_step(a, dt, t_end):
    lm = M.equilibrium_fiber_length(T, a, _lmt(0.0))
    for k in range(int(round(t_end / dt))):
        lm, _ = M.muscle_step(T, lm, a, _lmt(k * dt), _vmt(k * dt), dt)
    return M.muscle_output(T, lm, a, _lmt(t_end)).tendon_force / T.fmax


def test_step_agrees_with_fine_explicit_integration():
    # Reference: explicit Euler of dl/dt = v(l, lmt(t)) at dt = 1e-5 s (stable: the fastest fibre
    # time constant here is > 1e-4 s), 0.2 s of a 2 Hz, +-0.3 lopt musculotendon oscillation.
    a, t_end, dt = np.full(54, 0.5), 0.2, 1e-5
    lm = M.equilibrium_fiber_length(T, a, _lmt(0.0))
    for k in range(int(round(t_end / dt))):
        lm = lm + dt * M.muscle_output(T, lm, a, _lmt(k * dt)).fiber_velocity
    ref = M.muscle_output(T, lm, a, _lmt(t_end)).tendon_force / T.fmax
    err1 = np.max(np.abs(_run_step(a, 1e-3, t_end) - ref))
    err2 = np.max(np.abs(_run_step(a, 5e-4, t_end) - ref))
    # The step is first order: halving dt must at least roughly halve the error (measured 0.28),
    # and at dt = 1 ms the tendon force error stays below 1 % Fmax (measured 0.34 %).
    assert err1 < 0.01
    assert err2 < 0.6 * err1


def test_rollout_is_smooth_for_finite_differences():
    # Sum of tendon forces after 0.56 s vs a scale c of a sinusoidal excitation: central
    # differences at h = 1e-3 .. 1e-5 agree to 1 %.
    def final(c):
        a = np.full(54, 0.05)
        lm = M.equilibrium_fiber_length(T, a, _lmt(0.0))
        for k in range(560):
            t = k * 1e-3
            u = np.clip(c * (0.5 + 0.5 * np.sin(2 * np.pi * 3 * t + np.arange(54))), 0, 1)
            lm, out = M.muscle_step(T, lm, a, _lmt(t), _vmt(t), 1e-3)
            a = activation_step(u, a, 1e-3)
        return np.sum(out.tendon_force)

    grads = [(final(0.6 + h) - final(0.6 - h)) / (2 * h) for h in (1e-3, 1e-4, 1e-5)]
    assert abs(grads[1]) > 1.0
    assert np.ptp(grads) < 0.01 * abs(grads[1])


def test_deterministic_bitwise():
    a = np.full(54, 0.4)
    r1 = _run_step(a, 1e-3, 0.05)
    r2 = _run_step(a, 1e-3, 0.05)
    assert r1.tobytes() == r2.tobytes()


def test_bad_table_is_named():
    @dataclass(frozen=True)
    class Bad:
        fmax: np.ndarray
        lopt: np.ndarray
        lts: np.ndarray
        alpha0: np.ndarray
        vmax: np.ndarray

    bad = Bad(T.fmax, -T.lopt, T.lts, T.alpha0, T.vmax)
    with pytest.raises(ValueError, match="lopt"):
        M.muscle_output(bad, T.lopt, np.zeros(54), T.lts + T.lopt)


def test_velocity_equilibrium_has_no_tendon_force_rate():
    # (M4): with vmt given, the fibre takes up vmt (v = vmt cos(alpha)), so the tendon length
    # and force do not change at t = 0. Checked against the continuous rate by an explicit
    # 1 us step of both lengths: dFt/dt ~ 0, while the static balance (v = 0) sees the full
    # tendon stiffness times vmt (Thelen's 51.9 Fmax per unit strain x vmt / lts).
    a = np.full(54, 0.5)
    lmt = _lmt(0.0)
    rng = np.random.default_rng(3)
    vmt = rng.uniform(-0.3, 0.3, 54) * T.vmax  # up to 0.3 vmax either way, m/s
    h = 1e-6

    def ft_rate(lm):
        out = M.muscle_output(T, lm, a, lmt)
        later = M.muscle_output(T, lm + h * out.fiber_velocity, a, lmt + h * vmt)
        return (later.tendon_force - out.tendon_force) / h / T.fmax, out

    rate_new, out = ft_rate(M.equilibrium_fiber_length(T, a, lmt, vmt=vmt))
    ca = np.cos(out.pennation)
    assert np.allclose(out.fiber_velocity, vmt * ca, rtol=0, atol=1e-9 * np.max(T.vmax))
    rate_old, _ = ft_rate(M.equilibrium_fiber_length(T, a, lmt))
    taut = np.abs(rate_old) > 1.0  # Fmax/s; muscles with a slack tendon have no rate either way
    assert taut.sum() > 40
    assert np.max(np.abs(rate_new)) < 1e-3 * np.max(np.abs(rate_old))
    # vmt = 0 is the static balance, bitwise
    assert np.array_equal(M.equilibrium_fiber_length(T, a, lmt, vmt=np.zeros(54)),
                          M.equilibrium_fiber_length(T, a, lmt))


def test_rollout_starts_without_tendon_force_transient():
    # The real start of the default controls' half cycle (Simulator.start, initial joint
    # velocities of the paper's toe-off state): the tendon forces' change over the first 1 ms
    # step with the fibres in force-length-velocity balance, against the same run started from
    # static balance (the old start). Measured: sum |dFt/dt| 81 kN/s vs 480 kN/s and the worst
    # muscle 4.0 vs 21.2 Fmax/s; what remains comes from the joints' acceleration within the
    # step and the activation change, not from the initial state.
    from dataclasses import replace

    from model.problem import GaitConfig, GaitProblem
    from model.rollout import Recorder
    prob = GaitProblem(GaitConfig())
    try:
        sim, init = prob.sim, prob.initial
        u_hist, a0 = prob._excitations(prob.spec.x0)
        lmt, _ = sim.geometry.evaluate(init.q)

        def first_rates(static: bool):
            st = sim.start(init.q, init.qd, a0)
            if static:
                st = replace(st, lm=M.equilibrium_fiber_length(sim.table, a0, lmt))
            rec = Recorder(sim)
            sim.run(st, u_hist, 3, recorder=rec)
            f = np.array([r[7] for r in rec.rows])  # tendon forces, N
            return np.diff(f, axis=0)[0] / sim.dt

        new, old = first_rates(False), first_rates(True)
    finally:
        prob.close()
    assert np.abs(old).sum() > 2e5  # the transient the old start had (N/s)
    assert np.abs(new).sum() < 0.3 * np.abs(old).sum()
    assert np.max(np.abs(new) / T.fmax) < 0.3 * np.max(np.abs(old) / T.fmax)
