"""The Clarabel QP (coordinator.sqp.qp_conic) against SLSQP, the KKT conditions with its
multipliers in qp.py's sign convention, the stiff boxes of test_qp_stiff, and the elastic QP
at a large penalty where the interior-point solver of qp.py stops early (the 06c_paper_central
finding: nu = 1e7, its steps left ~5e-9 of elastic slack, which cost ~17 % of the QP's
objective), and the SQP run end to end with qp_solver = "clarabel"."""
import numpy as np
import pytest
from scipy.optimize import minimize

from coordinator import sqp as opt
from coordinator.sqp.qp import solve_qp
from coordinator.sqp.qp_conic import solve_qp_clarabel_first, solve_qp_conic
from model.configtools import ConfigError
from model.hs071 import F_STAR, HS071, X_STAR
from test_optimizer import fingerprint, run
from test_qp_stiff import _problem as stiff_problem


def _random_qp(seed, N=12, me=3, mi=2):
    rng = np.random.default_rng(seed)
    G = rng.standard_normal((N, N))
    H = G @ G.T + 0.1 * np.eye(N)
    q = rng.standard_normal(N)
    A, b = rng.standard_normal((me, N)), rng.standard_normal(me) * 0.1
    C, d = rng.standard_normal((mi, N)), rng.standard_normal(mi) * 0.1 - 0.5
    lo, hi = np.full(N, -0.5), np.full(N, 0.5)
    lo[0], hi[1] = -np.inf, np.inf  # a one-sided variable each way
    return H, q, A, b, C, d, lo, hi


def _kkt(r, H, q, A, b, C, d, lo, hi, atol):
    z = r.z
    np.testing.assert_allclose(H @ z + q - A.T @ r.y - C.T @ r.lam - r.zl + r.zu, 0, atol=atol)
    np.testing.assert_allclose(A @ z, b, atol=atol)
    assert np.all(C @ z - d >= -atol) and np.all(z >= lo - atol) and np.all(z <= hi + atol)
    assert np.all(r.lam >= 0) and np.all(r.zl >= 0) and np.all(r.zu >= 0)
    # complementarity, and no bound multiplier on an infinite bound
    assert np.all(np.abs(r.lam * (C @ z - d)) <= atol)
    assert np.all(r.zl[~np.isfinite(lo)] == 0) and np.all(r.zu[~np.isfinite(hi)] == 0)


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_matches_slsqp_and_meets_kkt(seed):
    H, q, A, b, C, d, lo, hi = _random_qp(seed)
    r = solve_qp_conic(H, q, A, b, C, d, lo, hi)
    assert r.converged, r.message
    ref = minimize(lambda z: q @ z + 0.5 * z @ H @ z, np.zeros(q.size), jac=lambda z: q + H @ z,
                   method="SLSQP", bounds=list(zip(lo, hi)),
                   constraints=[{"type": "eq", "fun": lambda z: A @ z - b, "jac": lambda z: A},
                                {"type": "ineq", "fun": lambda z: C @ z - d, "jac": lambda z: C}],
                   options={"ftol": 1e-15, "maxiter": 500})
    np.testing.assert_allclose(r.z, ref.x, atol=1e-6)
    _kkt(r, H, q, A, b, C, d, lo, hi, atol=1e-8)
    # and the interior-point solver agrees on these well-scaled problems
    np.testing.assert_allclose(solve_qp(H, q, A, b, C, d, lo, hi).z, r.z, atol=1e-7)


@pytest.mark.parametrize("seed", [0, 1, 5])
def test_stiff_boxes_fall_back_to_the_interior_point_solver(seed):
    H, q, lo, hi = stiff_problem(seed)
    N = q.size
    e = (np.zeros((0, N)), np.zeros(0))
    alone = solve_qp_conic(H, q, *e, *e, lo, hi)
    r = solve_qp_clarabel_first(H, q, *e, *e, lo, hi)
    assert r.converged, r.message
    ref = solve_qp(H, q, *e, *e, lo, hi)
    if alone.converged:  # a newer Clarabel may manage: then it must be at least as good
        f = lambda z: 0.5 * z @ H @ z + q @ z  # noqa: E731
        assert f(r.z) <= f(ref.z) + 1e-9 * abs(f(ref.z))
    else:
        assert r.z.tobytes() == ref.z.tobytes() and "interior-point" in r.message
    assert np.all(r.z >= lo) and np.all(r.z <= hi)


def _elastic(seed, nu, n=120, me=20, box=5e-5):
    """The SQP's elastic QP (direction.qp_data) for B = 1e4 I, a trust box of 5e-5 and
    constraint rows up to ~3e3, with constraints c + J d = 0 that a d inside the box meets."""
    rng = np.random.default_rng(seed)
    J = rng.normal(size=(me, n)) * 10 ** rng.uniform(1, 3.5, size=(me, 1))
    c = -J @ (rng.uniform(-1, 1, size=n) * box * 0.5)
    N = n + 2 * me
    H = np.zeros((N, N))
    H[:n, :n] = 1e4 * np.eye(n)
    A = np.hstack([J, -np.eye(me), np.eye(me)])
    q = np.concatenate([rng.normal(size=n) * 1e2, np.full(2 * me, nu)])
    lo = np.concatenate([np.full(n, -box), np.zeros(2 * me)])
    hi = np.concatenate([np.full(n, box), np.full(2 * me, np.inf)])
    return H, q, A, -c, np.zeros((0, N)), np.zeros(0), lo, hi


@pytest.mark.parametrize("seed", [0, 3])
def test_elastic_qp_at_a_large_penalty(seed):
    f = {}
    for nu in (1e3, 1e7):
        data = _elastic(seed, nu)
        H, q = data[0], data[1]
        r = solve_qp_conic(*data)
        assert r.converged, r.message
        _kkt(r, *data, atol=1e-6 * nu)
        assert np.sum(r.z[120:]) <= 1e-12  # the linearisation is met: no elastic slack left
        f[nu] = q @ r.z + 0.5 * r.z @ H @ r.z
        ip = solve_qp(*data)
        f_ip = q @ ip.z + 0.5 * ip.z @ H @ ip.z
        assert f[nu] <= f_ip + 1e-9
        if nu == 1e7:
            # what this solver is for: qp.py "converges" to a markedly worse point here
            assert f_ip - f[nu] > 0.05 * abs(f[nu])
    # with the linearisation met, nu does not change the solution
    assert f[1e3] == pytest.approx(f[1e7], rel=1e-8)


def test_sqp_with_clarabel_reaches_hs071_optimum_bitwise_repeatably():
    cfg = opt.OptConfig(qp_solver="clarabel")
    a, b = run(HS071(), cfg), run(HS071(), cfg)
    r = opt.result(a)
    assert r.success, r.message
    assert abs(r.cost - F_STAR) / F_STAR < 1e-6
    np.testing.assert_allclose(r.x, X_STAR, atol=1e-3)
    assert fingerprint(a) == fingerprint(b)


def test_unknown_qp_solver_is_a_config_error():
    with pytest.raises(ConfigError, match="qp_solver"):
        opt.OptConfig(qp_solver="osqp").validate()


@pytest.mark.parametrize("solver", ["interior", "clarabel"])
def test_penalty_steering_stops_at_a_fraction_of_the_tolerances(solver):
    """min 1/2 B d^2 + nu |c + d| with B = 1e7, c = 5e-7, eq_tol 1e-3: at nu = 1 the step is
    -1e-7 and leaves |c + d| = 4e-7 = 4e-4 of the tolerance, within STEER_FRACTION; nu stays
    1. Without eq_tol the same data raise nu to 10, where the linearisation is met exactly
    (the absolute rule, kept for such problems)."""
    from coordinator.sqp import direction
    from model.api import ProblemSpec

    def state(eq_tol):
        spec = ProblemSpec(name="steer", n=1, n_eq=1, n_ineq=0, lower=np.array([-1.0]),
                           upper=np.array([1.0]), x0=np.array([0.0]), digest="steer",
                           eq_tol=np.array(eq_tol))
        st = opt.init(spec, opt.OptConfig(penalty_initial=1.0, hessian_initial=1e7, qp_solver=solver))
        import dataclasses
        return dataclasses.replace(st, have_base=True, c=np.array([5e-7]),
                                   jac_eq=np.array([[1.0]]), grad=np.array([0.0]))
    with_tol = direction.new_direction(state([1e-3]))
    assert with_tol.penalty == 1.0
    assert with_tol.d[0] == pytest.approx(-1e-7, rel=1e-3)
    assert abs(5e-7 + with_tol.d[0]) / 1e-3 <= direction.STEER_FRACTION
    without = direction.new_direction(state([]))
    assert without.penalty == 10.0
    assert abs(5e-7 + without.d[0]) <= 1e-12
