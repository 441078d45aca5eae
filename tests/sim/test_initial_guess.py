"""The static-optimisation starting point (model/initial_guess.py) and the inverse dynamics it
uses (model/body.py)."""
import numpy as np
import pytest

from model import activation
from model.body import Body
from model.gait2354 import COORD_INDEX, N_DOF, TOTAL_MASS
from model.initial_guess import excitation_from_activation, static_guess
from model.problem import GaitConfig, GaitProblem


@pytest.fixture(scope="module")
def body():
    b = Body()
    yield b
    b.close()


def test_inverse_dynamics_weight_and_mass_matrix(body):
    q = np.zeros(N_DOF)
    q[COORD_INDEX["pelvis_ty"]] = 1.0
    rest = body.inverse_dynamics(q, np.zeros(N_DOF), np.zeros(N_DOF))
    # at rest the vertical pelvis translation carries the body's weight (gait2354 mass) less the
    # 1e-4 kg link of the pelvis_tx joint, which sits before pelvis_ty in the chain (model/body.py)
    assert rest[COORD_INDEX["pelvis_ty"]] == pytest.approx((TOTAL_MASS - 1e-4) * 9.80665, rel=1e-12)
    rng = np.random.default_rng(4)
    q[6:] = rng.normal(0, 0.3, N_DOF - 6)
    qd = rng.normal(0, 1.0, N_DOF)
    h = body.inverse_dynamics(q, qd, np.zeros(N_DOF))
    M = np.stack([body.inverse_dynamics(q, qd, e) - h for e in np.eye(N_DOF)], axis=1)
    # a wrong coordinate <-> joint permutation would break the symmetry of M
    np.testing.assert_allclose(M, M.T, atol=1e-9 * np.abs(M).max())
    assert np.linalg.eigvalsh(0.5 * (M + M.T)).min() > 0


def test_excitation_from_activation_inverts_the_activation_dynamics():
    t = np.linspace(0.0, 0.56, 561)
    u = 0.3 + 0.25 * np.sin(2 * np.pi * t / 0.56)
    a = np.empty_like(u)
    a[0] = 0.3
    for k in range(len(t) - 1):
        a[k + 1] = activation.activation_step(u[k:k + 1], a[k:k + 1], t[1] - t[0])[0]
    rec = excitation_from_activation(a[:, None], t)[:, 0]
    assert np.abs(rec[5:-5] - u[5:-5]).max() < 0.02  # O(dt) of the one-sided step above


def test_static_guess_gives_controls_that_hold_the_body_up():
    p = GaitProblem(GaitConfig())
    try:
        g = static_guess(p, n_samples=29)
        assert g.x.shape == (p.spec.n,) and np.all((g.x >= 0) & (g.x <= 1))
        bw = p.sim.body.mass * 9.80665
        grf = g.grf[:, :, 1].sum(axis=1) / bw
        assert 0.6 < np.median(grf) < 1.4  # the feet carry about the body weight
        ev = p.evaluate(g.x)
        assert ev.ok and ev.info["min_pelvis_height_m"] > 0.65
    finally:
        p.close()
