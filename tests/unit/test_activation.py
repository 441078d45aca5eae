"""Activation dynamics (model/activation.py): time constants, bounds, exactness, smoothness."""
import numpy as np

from model.activation import TAU_FALL, TAU_RISE, activation_rate, activation_step


def _run(u, a0, t_end, dt=1e-3):
    a = np.array([a0])
    for _ in range(int(round(t_end / dt))):
        a = activation_step(np.array([u]), a, dt)
    return a[0]


def test_rise_time_constant_is_22_ms():
    # Eq. (A1) with u = 1: da/dt = (1 - a)/tau_rise, so a(t) = 1 - exp(-t/tau_rise): 63.2 % at 22 ms.
    assert abs(_run(1.0, 0.0, 0.022) - (1.0 - np.exp(-1.0))) < 1e-12
    assert abs(TAU_RISE - 0.022) < 1e-15


def test_decay_time_constant_is_200_ms():
    # u = 0: da/dt = -a/tau_fall, a(t) = exp(-t/tau_fall): 36.8 % at 200 ms.
    assert abs(_run(0.0, 1.0, 0.200) - np.exp(-1.0)) < 1e-12
    assert abs(TAU_FALL - 0.200) < 1e-15


def test_step_is_exact_for_constant_excitation():
    # For u = 0.4, a(t) = a_inf + (a0 - a_inf) exp(-q t) with q = u/tr + (1-u)/tf, a_inf = (u/tr)/q.
    u, a0, t = 0.4, 0.1, 0.05
    q = u / 0.022 + (1 - u) / 0.2
    a_inf = (u / 0.022) / q
    expected = a_inf + (a0 - a_inf) * np.exp(-q * t)
    assert abs(_run(u, a0, t, dt=1e-3) - expected) < 1e-12
    assert abs(_run(u, a0, t, dt=5e-2) - expected) < 1e-12


def test_rate_matches_hand_value_and_step_derivative():
    u, a = np.array([0.3]), np.array([0.6])
    hand = 0.3 / 0.022 * 0.4 - 0.6 * 0.7 / 0.2  # = 5.4545 - 2.1 = 3.3545 1/s
    assert abs(activation_rate(u, a)[0] - hand) < 1e-12
    h = 1e-7
    assert abs((activation_step(u, a, h)[0] - a[0]) / h - hand) < 1e-4


def test_stays_inside_unit_interval_for_random_inputs_and_large_steps():
    rng = np.random.default_rng(1)
    u = rng.uniform(0, 1, 10000)
    a = rng.uniform(0, 1, 10000)
    for dt in (1e-3, 0.1, 10.0):
        nxt = activation_step(u, a, dt)
        assert np.all(nxt >= 0.0) and np.all(nxt <= 1.0)
    edge = activation_step(np.array([0.0, 1.0, 0.0, 1.0]), np.array([0.0, 1.0, 1.0, 0.0]), 1e-3)
    assert np.all(edge >= 0.0) and np.all(edge <= 1.0)


def test_rollout_is_smooth_in_excitation():
    # Finite differences of a(0.56 s) w.r.t. a ramp excitation agree across step sizes.
    def final(c):
        a = np.array([0.05])
        for k in range(560):
            u = np.array([c * (0.5 + 0.5 * np.sin(k * 1e-3 * 20.0))])
            a = activation_step(u, a, 1e-3)
        return a[0]

    grads = [(final(0.5 + h) - final(0.5 - h)) / (2 * h) for h in (1e-3, 1e-4, 1e-5)]
    assert np.ptp(grads) < 0.01 * abs(grads[1])
