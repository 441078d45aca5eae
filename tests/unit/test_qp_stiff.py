"""The interior-point QP (coordinator.sqp.qp.solve_qp) on stiff Gauss-Newton-like boxes: H =
2 J^T J + I with residual sensitivities up to ~1e5 (the multiple-shooting stages' defects in
tolerance units), q of order 1, the max_step box +-0.2. Before the fix the bound slacks were
recomputed as z - lo, reached exactly 0 on strongly active bounds (mu ~ 1e-18) and the run
ended in NaN; and the dual residual was judged against tol x (1 + |q|), which the rounding of
H z alone exceeds. Checked against the KKT conditions and against the optimum of an
independent method: the same QP as a bounded least-squares problem (H = A^T A with A = [sqrt(2)
J; I]), solved by scipy's active-set BVLS."""
import numpy as np
import pytest
from scipy.optimize import lsq_linear

from coordinator.sqp.qp import solve_qp


def _jacobian_and_q(seed, N=200, k=60):
    """A random stiff J (k, N) (row scales 1..1e4, column scales 0.01..10) and q (N,)."""
    rng = np.random.default_rng(seed)
    J = rng.normal(size=(k, N)) * 10 ** rng.uniform(0, 4, size=(k, 1)) * 10 ** rng.uniform(-2, 1, size=(1, N))
    return J, rng.normal(size=N) * 3


def _problem(seed, N=200, k=60):
    """(H, q, lo, hi): H = 2 J^T J + I of _jacobian_and_q's J, its q, the +-0.2 box."""
    J, q = _jacobian_and_q(seed, N, k)
    return 2 * J.T @ J + np.eye(N), q, np.full(N, -0.2), np.full(N, 0.2)


@pytest.mark.parametrize("seed", [0, 1, 5])
def test_stiff_box_qp_converges_to_its_kkt_point(seed):
    H, q, lo, hi = _problem(seed)
    J, _ = _jacobian_and_q(seed)
    N = q.size
    r = solve_qp(H, q, np.zeros((0, N)), np.zeros(0), np.zeros((0, N)), np.zeros(0), lo, hi,
                 tol=1e-9, max_iter=200)
    assert r.converged, r.message
    z = r.z
    assert np.all(np.isfinite(z)) and np.all(z >= lo) and np.all(z <= hi)
    grad = H @ z + q
    # the solver's own yardstick: what H z and q can resolve, over the whole vector
    scale = 1.0 + float(np.max(np.abs(H) @ np.abs(z))) + float(np.max(np.abs(q)))
    at_lo, at_hi = np.isclose(z, lo, rtol=0, atol=1e-8), np.isclose(z, hi, rtol=0, atol=1e-8)
    free = ~(at_lo | at_hi)
    assert np.all(np.abs(grad[free]) <= 1e-7 * scale)
    assert np.all(grad[at_lo] >= -1e-7 * scale) and np.all(grad[at_hi] <= 1e-7 * scale)
    assert at_lo.any() or at_hi.any()  # the box is active: the case that broke

    # 0.5 z^T H z + q^T z = 0.5 |A z - b|^2 - 0.5 |q|^2 with A = [sqrt(2) J; I], b = [0; -q]
    A = np.vstack([np.sqrt(2.0) * J, np.eye(N)])
    b = np.concatenate([np.zeros(J.shape[0]), -q])
    ref = lsq_linear(A, b, bounds=(lo, hi), method="bvls", tol=1e-14)

    def f(x):
        return 0.5 * x @ H @ x + q @ x
    # within 1e-7 of the exact optimum (measured 1e-9 to 1.1e-8 relative over these seeds)
    assert abs(f(z) - f(ref.x)) <= 1e-7 * abs(f(ref.x))
