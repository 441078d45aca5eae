"""SQP ask/tell: hs071 optimum, agreement with scipy SLSQP, determinism, purity, failures as data."""
from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest
from scipy.optimize import minimize

from coordinator import sqp as opt
from coordinator.sqp.qp import solve_qp
from model.api import Evaluation, ProblemSpec, perturb
from model.configtools import ConfigError
from model.hs071 import F_STAR, HS071, X_STAR


def run(problem, config=opt.OptConfig(), x0=None, fail=None, max_batches=2000):
    """Evaluate every batch serially; ``fail(batch, request) -> bool`` injects ok=False."""
    st = opt.init(problem.spec, config, x0)
    for _ in range(max_batches):
        b = opt.ask(st)
        if b is None:
            return st
        res = []
        for r in b.requests:
            if fail is not None and fail(st, b, r):
                res.append(opt.EvalResult(0.0, np.zeros(problem.spec.n_eq), np.zeros(problem.spec.n_ineq),
                                          ok=False, reason="injected"))
            else:
                res.append(opt.EvalResult.from_evaluation(problem.evaluate(r.point(b.base_x))))
        st = opt.tell(st, res)
    raise AssertionError("optimizer did not finish")


def fingerprint(st: opt.OptState) -> str:
    h = hashlib.sha256()
    for f in dataclasses.fields(st):
        v = getattr(st, f.name)
        h.update(f.name.encode())
        if isinstance(v, np.ndarray):
            h.update(str(v.dtype).encode() + str(v.shape).encode() + v.tobytes())
        elif isinstance(v, float):
            h.update(v.hex().encode())
        else:
            h.update(repr(v).encode())
    return h.hexdigest()


class ConvexProblem:
    """f = 1/2 x^T Q x + p^T x + 1/4 sum x^4, c = A x - b (linear), g = r^2 - |x - m|^2 >= 0,
    box bounds: convex, smooth, with a unique solution that scipy's SLSQP finds too."""

    def __init__(self, n=7, me=2, seed=3):
        rng = np.random.default_rng(seed)
        G = rng.standard_normal((n, n))
        self.Q = G @ G.T / n + 0.5 * np.eye(n)
        self.p = rng.standard_normal(n) * 2.0
        self.A = rng.standard_normal((me, n))
        self.b = rng.standard_normal(me) * 0.3
        self.m = rng.standard_normal(n) * 0.2
        self.r2 = 1.5
        lower = np.full(n, -0.6)
        upper = np.full(n, 0.4)
        self.spec = ProblemSpec(name="convex", n=n, n_eq=me, n_ineq=1, lower=lower, upper=upper,
                                x0=np.zeros(n), digest="convex-test")

    def evaluate(self, x):
        f = 0.5 * x @ self.Q @ x + self.p @ x + 0.25 * np.sum(x ** 4)
        return Evaluation(cost=float(f), eq=self.A @ x - self.b,
                          ineq=np.array([self.r2 - np.sum((x - self.m) ** 2)]))

    def scipy_solution(self):
        res = minimize(lambda x: self.evaluate(x).cost, self.spec.x0,
                       jac=lambda x: self.Q @ x + self.p + x ** 3, method="SLSQP",
                       bounds=list(zip(self.spec.lower, self.spec.upper)),
                       constraints=[{"type": "eq", "fun": lambda x: self.A @ x - self.b, "jac": lambda x: self.A},
                                    {"type": "ineq", "fun": lambda x: self.evaluate(x).ineq,
                                     "jac": lambda x: (-2 * (x - self.m))[None, :]}],
                       options={"ftol": 1e-14, "maxiter": 500})
        assert res.success, res.message
        return res.x


def test_hs071_reaches_known_optimum():
    st = run(HS071())
    r = opt.result(st)
    assert r.status == "converged" and r.success, r.message
    assert abs(r.cost - F_STAR) / F_STAR < 1e-6
    np.testing.assert_allclose(r.x, X_STAR, atol=1e-3)
    assert r.max_violation < 1e-6
    assert r.evaluations == st.evaluations > 0
    s = opt.summary(st)
    assert s["status"] == "converged" and s["iteration"] == r.iterations


@pytest.mark.parametrize("central,atol", [(True, 2e-6), (False, 1e-3)])
def test_convex_problem_matches_scipy_slsqp(central, atol):
    p = ConvexProblem()
    ref = p.scipy_solution()
    st = run(p, opt.OptConfig(central=central, tol_optimality=1e-8 if central else 1e-6))
    r = opt.result(st)
    assert r.success, r.message
    np.testing.assert_allclose(r.x, ref, atol=atol)
    # some bound is active at the solution, so the test exercises the bound handling
    assert np.any(np.isclose(ref, p.spec.lower) | np.isclose(ref, p.spec.upper))


def test_runs_are_bitwise_deterministic():
    a, b = run(HS071()), run(HS071())
    assert fingerprint(a) == fingerprint(b)
    assert hashlib.sha256(a.x.tobytes()).hexdigest() == hashlib.sha256(b.x.tobytes()).hexdigest()


def test_ask_and_tell_are_pure():
    p = HS071()
    st = opt.init(p.spec, opt.OptConfig())
    for _ in range(5):  # a few batches in, so B, multipliers and history are non-trivial
        b = opt.ask(st)
        st = opt.tell(st, [opt.EvalResult.from_evaluation(p.evaluate(r.point(b.base_x))) for r in b.requests])
    before = fingerprint(st)
    b1, b2 = opt.ask(st), opt.ask(st)
    assert b1.key() == b2.key()
    res = [opt.EvalResult.from_evaluation(p.evaluate(r.point(b1.base_x))) for r in b1.requests]
    n1, n2 = opt.tell(st, res), opt.tell(st, res)
    assert fingerprint(st) == before
    assert fingerprint(n1) == fingerprint(n2) != before
    assert not st.x.flags.writeable and not st.B.flags.writeable


def test_gradient_batch_layout_and_bound_side_steps():
    p = HS071()  # x0 = (1, 5, 5, 1): x2 and x3 sit on their upper bound 5
    st = opt.init(p.spec, opt.OptConfig(fd_step=1e-4))
    b = opt.ask(st)
    assert b.phase == "gradient" and b.iteration == 0
    assert [r.kind for r in b.requests] == ["base"] + ["perturb"] * 4
    assert [r.index for r in b.requests] == list(range(5))
    assert [r.var for r in b.requests[1:]] == [0, 1, 2, 3]
    assert [r.step for r in b.requests[1:]] == [1e-4, -1e-4, -1e-4, 1e-4]
    for r in b.requests[1:]:
        assert r.point(b.base_x).tobytes() == perturb(b.base_x, r.var, r.step).tobytes()
    with pytest.raises(ValueError, match="5 requests but 4 results"):
        opt.tell(st, [opt.EvalResult(0.0, [0.0], [0.0])] * 4)


def test_failed_perturbation_is_retried_with_the_opposite_step():
    calls = []

    def fail(st, b, r):
        hit = b.iteration == 1 and r.kind == "perturb" and r.var == 1 and r.step > 0
        calls.append(hit)
        return hit

    st = run(HS071(), fail=fail)
    assert st.status == "converged", st.message
    assert sum(calls) == 1 and st.failed_evaluations == 1
    assert abs(st.f - F_STAR) / F_STAR < 1e-6


def test_gradient_failure_ends_run_with_a_clear_message():
    st = run(HS071(), fail=lambda st, b, r: r.kind == "perturb" and r.var == 3 and b.iteration == 2)
    r = opt.result(st)
    assert r.status == "failed" and r.reason == "gradient_failed" and not r.success
    assert "x[3]" in r.message and "injected" in r.message and "iteration 2" in r.message
    assert opt.ask(st) is None
    with pytest.raises(ValueError, match="run has ended"):
        opt.tell(st, [])


def test_failed_base_point_and_failed_trial_points_are_data():
    st = run(HS071(), fail=lambda st, b, r: r.kind == "base")
    assert st.status == "failed" and st.reason == "base_failed" and "injected" in st.message
    # the full step's trial point always fails: the line search takes the next alpha
    st = run(HS071(), fail=lambda st, b, r: r.kind == "point" and r.index == 0)
    assert st.status == "converged", st.message
    assert np.all(st.history[:, 4] < 1.0)
    # non-finite numbers in an "ok" result count as a failure too
    p = HS071()
    st0 = opt.init(p.spec)
    b = opt.ask(st0)
    res = [opt.EvalResult.from_evaluation(p.evaluate(r.point(b.base_x))) for r in b.requests]
    res[0] = opt.EvalResult(float("nan"), res[0].eq, res[0].ineq)
    st1 = opt.tell(st0, res)
    assert st1.status == "failed" and "non-finite" in st1.message
    res[0] = opt.EvalResult(1.0, np.zeros(3), res[0].ineq)  # a result of another problem
    st2 = opt.tell(st0, res)
    assert st2.status == "failed" and "shape mismatch" in st2.message


def test_max_iterations_stops():
    st = run(HS071(), opt.OptConfig(max_iterations=3))
    assert st.status == "stopped" and st.reason == "max_iterations" and st.iteration == 3
    assert st.history.shape == (3, 5)


class GaitSizedQuadratic:
    """n = 810 in [0, 1], 90 linear equalities: f = 1/2 |x - t|^2, so B = I is exact and
    central differences are exact: one SQP step must land on the solution."""

    def __init__(self, n=810, me=90):
        rng = np.random.default_rng(7)
        self.t = rng.uniform(-0.2, 1.2, n)  # some targets outside [0, 1]: active bounds
        self.A = rng.standard_normal((me, n)) / np.sqrt(n)
        self.b = self.A @ rng.uniform(0.2, 0.8, n)
        self.spec = ProblemSpec(name="gaitsized", n=n, n_eq=me, n_ineq=0, lower=np.zeros(n),
                                upper=np.ones(n), x0=np.full(n, 0.5), digest="gaitsized")

    def evaluate(self, x):
        return Evaluation(cost=float(0.5 * np.sum((x - self.t) ** 2)), eq=self.A @ x - self.b,
                          ineq=np.zeros(0))


def test_gait_sized_problem_solved_in_one_step():
    p = GaitSizedQuadratic()
    cfg = opt.OptConfig(central=True, fd_step=1e-3, tol_optimality=1e-6, tol_feasibility=1e-8)
    st = run(p, cfg)
    assert st.status == "converged", st.message
    assert st.iteration == 1
    assert np.max(np.abs(p.A @ st.x - p.b)) < 1e-8
    assert np.all((st.x >= 0) & (st.x <= 1)) and np.sum(st.x == 0) + np.sum(st.x == 1) > 10


def test_qp_solver_matches_scipy_on_random_qp():
    rng = np.random.default_rng(11)
    N, me, mi = 12, 3, 2
    G = rng.standard_normal((N, N))
    H = G @ G.T + 0.1 * np.eye(N)
    q = rng.standard_normal(N)
    A, b = rng.standard_normal((me, N)), rng.standard_normal(me) * 0.1
    C, d = rng.standard_normal((mi, N)), rng.standard_normal(mi) * 0.1 - 0.5
    lo, hi = np.full(N, -0.5), np.full(N, 0.5)
    r = solve_qp(H, q, A, b, C, d, lo, hi)
    assert r.converged, r.message
    ref = minimize(lambda z: q @ z + 0.5 * z @ H @ z, np.zeros(N), jac=lambda z: q + H @ z, method="SLSQP",
                   bounds=list(zip(lo, hi)),
                   constraints=[{"type": "eq", "fun": lambda z: A @ z - b, "jac": lambda z: A},
                                {"type": "ineq", "fun": lambda z: C @ z - d, "jac": lambda z: C}],
                   options={"ftol": 1e-15, "maxiter": 500})
    np.testing.assert_allclose(r.z, ref.x, atol=1e-6)
    # KKT: stationarity with the returned multipliers
    np.testing.assert_allclose(H @ r.z + q - A.T @ r.y - C.T @ r.lam - r.zl + r.zu, 0, atol=1e-8)
    assert np.all(r.lam >= 0) and np.all(r.zl >= 0) and np.all(r.zu >= 0)


def test_second_order_correction_saves_iterations_and_failures_fall_back():
    with_soc = run(HS071())
    plain = run(HS071(), opt.OptConfig(second_order_correction=False))
    assert with_soc.status == plain.status == "converged"
    assert with_soc.soc_accepted >= 1 and plain.soc_tried == 0
    assert with_soc.iteration < plain.iteration  # 6 vs 11 on hs071 (Maratos effect avoided)
    assert abs(plain.f - F_STAR) / F_STAR < 1e-6
    # every corrected point fails: the line search falls back to its own acceptable alpha
    st = run(HS071(), fail=lambda st, b, r: st.phase == "soc")
    assert st.status == "converged" and st.soc_tried >= 1 and st.soc_accepted == 0
    assert abs(st.f - F_STAR) / F_STAR < 1e-6


THREADS_SCRIPT = """
import hashlib, sys
import numpy as np
sys.path.insert(0, {root!r})
from coordinator import sqp as opt
from model.api import Evaluation, ProblemSpec
n, me = 810, 90
rng = np.random.default_rng(5)
W = rng.standard_normal((me, n)) / np.sqrt(n)
t = rng.uniform(0, 1, n)
spec = ProblemSpec(name="nl", n=n, n_eq=me, n_ineq=0, lower=np.zeros(n), upper=np.ones(n),
                   x0=np.full(n, 0.5), digest="nl")
st = opt.init(spec, opt.OptConfig(max_iterations=2, max_step=0.05))
while (b := opt.ask(st)) is not None:
    res = []
    for r in b.requests:
        x = r.point(b.base_x)
        res.append(opt.EvalResult(float(np.sum((x - t) ** 2) + np.sum(np.sin(3 * x))),
                                  np.tanh(W @ x) - 0.05, np.zeros(0)))
    st = opt.tell(st, res)
print(hashlib.sha256(st.x.tobytes() + st.B.tobytes()).hexdigest())
"""


def test_bits_do_not_depend_on_the_blas_thread_count():
    import os
    import subprocess
    import sys
    from pathlib import Path

    from coordinator.sqp.qp import _blas_controls
    assert _blas_controls(), "no OpenBLAS thread control found (numpy/scipy wheels bundle OpenBLAS)"
    code = THREADS_SCRIPT.format(root=str(Path(__file__).resolve().parents[2]))
    out = []
    for threads in ("1", "2"):
        env = dict(os.environ, OPENBLAS_NUM_THREADS=threads, OMP_NUM_THREADS=threads)
        p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        out.append(p.stdout.strip())
    assert out[0] == out[1] and len(out[0]) == 64


def test_failed_line_search_shrinks_the_trust_box_instead_of_stopping():
    """With max_step > 0, a line search whose every point fails (also after the B reset)
    quarters the box trust radius and tries again from the same x; the run goes on, and the
    radius grows back after a full step."""
    prob = HS071()
    cfg = opt.OptConfig(max_step=0.5, max_iterations=20)
    st = opt.init(prob.spec, cfg)
    assert st.radius == 0.5
    failures_left = 4  # fail the first 4 line-search batches (2 rounds x (B, reset B))
    shrunk = []
    while (b := opt.ask(st)) is not None:
        if b.phase == "line_search" and failures_left > 0:
            failures_left -= 1
            res = [opt.EvalResult(0.0, np.zeros(1), np.zeros(1), ok=False, reason="test: forced") for _ in b.requests]
        else:
            res = [opt.EvalResult.from_evaluation(prob.evaluate(r.point(b.base_x))) for r in b.requests]
        before = st.radius
        st = opt.tell(st, res)
        if st.radius < before:
            shrunk.append((before, st.radius))
    r = opt.result(st)
    assert shrunk and shrunk[0] == (0.5, 0.125)
    assert r.status == "converged", r.message
    assert abs(r.cost - F_STAR) < 1e-6 * F_STAR


# ------------------------------------------------------------- success rule (issue 8)
class Drift:
    """f = 1 + slope (x0 + x1) (no minimum inside the box, so the KKT test never passes with
    slope > tol_optimality), c = x2 + offset with 0 <= x2: |c| can get no smaller than
    offset (at x2 = 0), which is within eq_tol (1e-3) for offset 5e-4 but far above the default
    tol_feasibility. max_step 0.01 makes x2 reach 0 only after 5 iterations and x0, x1 drift
    slowly: slope 1e-5 gives a cost that is feasible and stationary to 0.1 %, slope 1 one that
    keeps moving."""

    def __init__(self, slope: float, offset: float, eq_tol=(1e-3,)):
        self.slope, self.offset = slope, offset
        self.spec = ProblemSpec(name="drift", n=3, n_eq=1, n_ineq=0,
                                lower=np.array([-5.0, -5.0, 0.0]), upper=np.full(3, 5.0),
                                x0=np.array([0.0, 0.0, 0.05]), digest="drift",
                                eq_tol=np.array(eq_tol, dtype=np.float64))

    def evaluate(self, x):
        return Evaluation(cost=float(1.0 + self.slope * (x[0] + x[1])),
                          eq=np.array([x[2] + self.offset]), ineq=np.zeros(0))


DRIFT_CFG = opt.OptConfig(max_step=0.01, max_iterations=40)


def test_stall_test_converges_a_feasible_stationary_run():
    st = run(Drift(1e-5, 5e-4), DRIFT_CFG)
    r = opt.result(st)
    assert st.status == "converged" and st.reason == "stall", st.message
    assert r.success and r.feasible and r.stationarity_test == "stall"
    assert r.stationarity_value <= r.stationarity_limit == 1e-3
    assert r.feasibility_ratio == pytest.approx(0.5)
    # the window counts feasible iterates only: the first (x2 still > eq_tol) are not in it,
    # so the test passes later than at iteration stall_window although the cost is flat
    w = DRIFT_CFG.stall_window
    assert st.iteration > w and np.all(st.history_feas[-w:] <= 1) and np.any(st.history_feas > 1)
    assert st.history_feas.shape == (st.iteration,)
    assert np.ptp(st.history[-w:, 1]) == st.stall_range
    # the KKT test did not pass (the gradient is 1e-5 > tol_optimality): stall is the reason
    assert st.kkt_optimality > DRIFT_CFG.tol_optimality


def test_without_eq_tol_the_same_run_is_not_feasible_and_not_success():
    st = run(Drift(1e-5, 5e-4, eq_tol=()), DRIFT_CFG)
    r = opt.result(st)
    assert st.reason == "max_iterations" and not r.success and not r.feasible
    assert r.feasibility_ratio == pytest.approx(5e-4 / DRIFT_CFG.tol_feasibility)
    assert r.stationarity_test == ""


def test_feasible_but_moving_run_is_not_success():
    st = run(Drift(1.0, 5e-4), DRIFT_CFG)
    r = opt.result(st)
    assert r.feasible and np.all(st.history_feas[-20:] <= 1)
    assert st.status == "stopped" and st.reason == "max_iterations" and not r.success
    assert st.stall_range > DRIFT_CFG.stall_rel_change * abs(st.f)  # still moving
    assert r.stationarity_test == ""


def test_stationary_but_infeasible_run_is_not_success():
    st = run(Drift(1e-5, 0.05), DRIFT_CFG)  # |c| >= 0.05 = 50 x eq_tol
    r = opt.result(st)
    assert st.stall_range <= DRIFT_CFG.stall_rel_change * abs(st.f)  # the cost does not move
    assert st.status != "converged" and not r.success and not r.feasible
    assert r.feasibility_ratio > 49


def test_stall_test_off_and_config_checks():
    st = run(Drift(1e-5, 5e-4), dataclasses.replace(DRIFT_CFG, stall_window=0))
    assert st.reason == "max_iterations" and not opt.result(st).success
    assert np.isnan(st.stall_range)
    for bad in (dict(stall_window=1), dict(stall_window=-1), dict(stall_rel_change=-1.0),
                dict(tol_optimality_rel=1.0)):
        with pytest.raises(ConfigError):
            opt.OptConfig(**bad).validate()
    p = Drift(1e-5, 5e-4, eq_tol=(1e-3, 1e-3))  # wrong shape
    with pytest.raises(ValueError, match="eq_tol"):
        opt.init(p.spec)
    with pytest.raises(ValueError, match="eq_tol"):
        opt.init(Drift(1e-5, 5e-4, eq_tol=(0.0,)).spec)


def test_relative_kkt_test_and_its_numbers():
    cfg = opt.OptConfig(tol_optimality=1e-300, tol_optimality_rel=1e-3)
    st = run(HS071(), cfg)
    r = opt.result(st)
    assert st.reason == "kkt_relative" and r.success and r.stationarity_test == "kkt_relative"
    assert r.stationarity_value == st.kkt_optimality / np.max(np.abs(st.grad)) <= 1e-3
    ref = opt.result(run(HS071()))  # the plain KKT test, as before
    assert ref.success and ref.stationarity_test == "kkt"
    assert ref.stationarity_value == ref.kkt_optimality <= ref.stationarity_limit == 1e-6
    stopped = opt.result(run(HS071(), opt.OptConfig(max_iterations=3)))
    assert not stopped.success and stopped.stationarity_test == "" and stopped.reason == "max_iterations"


def test_bfgs_scaling_none_keeps_the_initial_hessian_scale():
    """[optimizer] bfgs_scaling = "none": the first BFGS update is a rank-2 change of
    hessian_initial * I (the default "shanno_phua" replaces B by y'y / s'y * I first: on the
    walking final stage that put 2.7e7 on all 810 directions); hs071 still converges."""
    from model.configtools import ConfigError
    cfg = opt.OptConfig(hessian_initial=3.0, bfgs_scaling="none", max_iterations=200, tol_optimality=1e-6)
    p = HS071()
    st = opt.init(p.spec, cfg)
    while st.bfgs_updates == 0 and st.status == "running":
        b = opt.ask(st)
        st = opt.tell(st, [opt.EvalResult.from_evaluation(p.evaluate(r.point(b.base_x))) for r in b.requests])
    w = np.linalg.eigvalsh(st.B)
    assert np.sum(np.isclose(w, 3.0, rtol=1e-12)) >= st.n - 2  # a rank-2 change of 3 I
    sp = dataclasses.replace(cfg, bfgs_scaling="shanno_phua")
    st2 = opt.init(p.spec, sp)
    while st2.bfgs_updates == 0 and st2.status == "running":
        b = opt.ask(st2)
        st2 = opt.tell(st2, [opt.EvalResult.from_evaluation(p.evaluate(r.point(b.base_x))) for r in b.requests])
    assert not np.any(np.isclose(np.linalg.eigvalsh(st2.B), 3.0, rtol=1e-9))  # rescaled first
    done = run(p, cfg)
    assert done.status == "converged" and done.f == pytest.approx(F_STAR, rel=1e-6)
    with pytest.raises(ConfigError, match="bfgs_scaling"):
        opt.OptConfig(bfgs_scaling="oren").validate()
