"""The explicit contact step's stability analysis (model.stability), on one point where the
answer is known in closed form: Jury's test of the semi-implicit Euler map (S1), and the growth
of a directly iterated spring-damper step."""
import numpy as np
import pytest

from model import stability


def one_point_gains(k: float, c: float) -> dict:
    """The contact_gains blocks of a single vertical spring-damper (no bristle coupling)."""
    g = {n: np.zeros(s) for n, s in (("dF_dpos", (10, 3, 3)), ("dF_dvel", (10, 3, 3)), ("dF_dz", (10, 3, 2)),
                                     ("dz_dpos", (10, 2, 3)), ("dz_dvel", (10, 2, 3)), ("dz_dz", (10, 2, 2)))}
    g["dF_dpos"][0, 1, 1] = -k
    g["dF_dvel"][0, 1, 1] = -c
    # the tangential axes: a damper c as well (the bristle damper of (C4)), no spring
    g["dF_dvel"][0, 0, 0] = g["dF_dvel"][0, 2, 2] = -c
    g["dz_dz"][0] = np.eye(2) * 0.5  # a decaying bristle, uncoupled
    return g


@pytest.mark.parametrize("w", [0.2, 2.5, 7.0])
def test_spectral_radius_agrees_with_jurys_test_for_one_point(w):
    dt = 1e-3
    agree = 0
    for c in np.linspace(10.0, 1500.0, 31):
        for k in (1e3, 1e5, 4e5, 1e6):
            rho = stability.spectral_radius(stability.step_matrix(np.eye(3) * w, one_point_gains(k, c), np.array([0]), dt))
            crit = stability.one_point_criterion(w, k, c, dt)
            if abs(crit - 2.0) < 1e-3:
                continue  # on the boundary itself either answer is right
            assert (rho < 1.0 + 1e-9) == (crit < 2.0), (w, c, k, rho, crit)
            agree += 1
    assert agree > 100


def test_growth_of_the_iterated_step_is_the_spectral_radius():
    # one mass-spring-damper advanced by semi-implicit Euler with an explicit force, as PyBullet
    # advances the body under the forces model.contact computed at the step's start
    w, k, c, dt = 7.0, 1.2e5, 330.0, 1e-3
    rho = stability.spectral_radius(stability.step_matrix(np.eye(3) * w, one_point_gains(k, c), np.array([0]), dt))
    assert rho > 1.05  # c w dt + k w dt^2 / 2 = 2.73: unstable
    x, v = 1e-9, 0.0
    amp = []
    for _ in range(60):
        v = v + dt * w * (-k * x - c * v)
        x = x + dt * v
        amp.append(np.hypot(x / dt, v))
    measured = (amp[-1] / amp[-21]) ** (1 / 20)
    assert measured == pytest.approx(rho, rel=1e-3)
    # a stable setting: nothing grows (rho 1 is the tangential drift, a damper without a spring)
    rho_s = stability.spectral_radius(stability.step_matrix(np.eye(3) * w, one_point_gains(k, 100.0), np.array([0]), dt))
    assert rho_s == pytest.approx(1.0, abs=1e-9)
