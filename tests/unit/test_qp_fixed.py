"""coordinator/sqp/qp_fixed.py: holding predicted variables at their bounds gives the full QP's
solution (checked against the full solve by both solvers), releases wrong guesses, and falls
back to the full QP; and the SQP with qp_hold_bounds reaches hs071's optimum (x1 on its bound)."""
import numpy as np
import pytest

from coordinator import sqp as opt
from coordinator.sqp import qp_fixed
from coordinator.sqp.qp import solve_qp
from coordinator.sqp.qp_conic import solve_qp_clarabel_first
from model.hs071 import F_STAR, HS071, X_STAR
from test_optimizer import run


def _qp(seed: int, N: int = 30, mi: int = 6):
    """A strictly convex QP whose unconstrained minimum lies outside the box [0, 1] in about
    half the coordinates, with a few general inequalities."""
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((N, N))
    H = M @ M.T / N + np.eye(N)
    q = rng.standard_normal(N) * 3.0
    C = rng.standard_normal((mi, N))
    d = -np.abs(rng.standard_normal(mi))
    return H, q, np.zeros((0, N)), np.zeros(0), C, d, np.zeros(N), np.ones(N)


@pytest.mark.parametrize("solver", [solve_qp, solve_qp_clarabel_first])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_held_solve_is_the_full_solution(solver, seed):
    H, q, A, b, C, d, lo, hi = _qp(seed)
    full = solver(H, q, A, b, C, d, lo, hi, tol=1e-10, max_iter=200)
    assert full.converged
    on_lo = np.abs(full.z - lo) <= 1e-9
    on_hi = np.abs(full.z - hi) <= 1e-9
    assert on_lo.sum() + on_hi.sum() >= 5  # bounds matter in this QP
    rng = np.random.default_rng(100 + seed)
    wrong = np.zeros_like(on_lo)
    wrong[rng.choice(np.flatnonzero(~on_lo & ~on_hi), 3, replace=False)] = True
    for label, hl, hh in (("exact", on_lo, on_hi), ("partial", on_lo & (rng.random(30) < 0.5), on_hi),
                          ("with wrong ones", on_lo | wrong, on_hi), ("none", on_lo & False, on_hi & False)):
        r = qp_fixed.solve_held_first(solver, H, q, A, b, C, d, lo, hi, hl, hh, 1e-10, 200)
        assert r.converged, label
        np.testing.assert_allclose(r.z, full.z, atol=1e-7, err_msg=label)
        np.testing.assert_allclose(r.lam, full.lam, atol=1e-6, err_msg=label)
        # the full problem's KKT holds with the returned multipliers
        res = H @ r.z + q - C.T @ r.lam - r.zl + r.zu
        assert np.abs(res).max() <= 1e-6, label
        assert np.all(r.zl >= 0) and np.all(r.zu >= 0), label
        if label in ("exact", "with wrong ones"):
            assert "held at their bounds" in r.message, (label, r.message)


def test_guesses_that_never_settle_fall_back_to_the_full_qp(monkeypatch):
    H, q, A, b, C, d, lo, hi = _qp(4)
    full = solve_qp(H, q, A, b, C, d, lo, hi, tol=1e-10, max_iter=200)
    monkeypatch.setattr(qp_fixed, "ROUNDS", 1)  # one round: a wrong guess cannot be released
    free = np.abs(full.z - lo) > 1e-6
    r = qp_fixed.solve_held_first(solve_qp, H, q, A, b, C, d, lo, hi, free, np.zeros(30, bool), 1e-10, 200)
    assert r.converged and "full QP" in r.message
    np.testing.assert_allclose(r.z, full.z, atol=1e-9)


def test_sqp_with_held_bounds_reaches_hs071():
    cfg = opt.OptConfig(max_iterations=200, tol_optimality=1e-6, qp_hold_bounds=True)
    st = run(HS071(), cfg)
    assert st.status == "converged", st.message
    np.testing.assert_allclose(st.x, X_STAR, atol=1e-4)
    assert st.x[0] == pytest.approx(1.0, abs=1e-9)  # x1 on its lower bound, held there
    assert st.f == pytest.approx(F_STAR, rel=1e-6)
