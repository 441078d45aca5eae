"""The Gauss-Newton / Levenberg-Marquardt Hessian option on a constrained least-squares problem
with a known answer (model/lsq.py), its checkpointing, and the BFGS default left unchanged."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from coordinator import checkpoint as ck
from coordinator import sqp as opt
from model.lsq import LsqConfig, LsqSphere
from model.registry import make_problem
from test_optimizer import fingerprint, run

GN = opt.OptConfig(hessian="gauss_newton", max_iterations=100, tol_optimality=1e-6,
                   tol_feasibility=1e-8, central=True, fd_step=1e-6)
BFGS = dataclasses.replace(GN, hessian="bfgs")


@pytest.mark.parametrize("rest", [True, False])
def test_gauss_newton_finds_the_known_answer(rest):
    p = LsqSphere(LsqConfig(n=20))
    x_star, f_star = p.solution()
    st = run(p, dataclasses.replace(GN, gn_bfgs_rest=rest))
    assert st.status == "converged", st.message
    np.testing.assert_allclose(st.x, x_star, atol=1e-6)
    assert st.f == pytest.approx(f_star, rel=1e-8)
    # J_r is the identity here: the finite-difference Jacobian of the residuals is exact
    np.testing.assert_allclose(st.jac_res, np.eye(20), atol=1e-8)
    assert st.n_res == 20 and st.res_weight == 1.0


def test_gauss_newton_beats_bfgs_from_scratch():
    """The point of the option: the residual curvature is known from the first iteration, so
    far fewer iterations (each a full finite-difference gradient) than BFGS from I."""
    p = LsqSphere(LsqConfig(n=40, weight=5.0, spread=0.5))
    gn, bf = run(p, GN), run(p, BFGS)
    assert gn.status == "converged" and bf.status == "converged"
    x_star, _ = p.solution()
    np.testing.assert_allclose(gn.x, x_star, atol=1e-6)
    np.testing.assert_allclose(bf.x, x_star, atol=1e-5)
    assert gn.iteration * 2 <= bf.iteration, (gn.iteration, bf.iteration)
    assert gn.f == pytest.approx(p.solution()[1], rel=1e-8)


def test_gauss_newton_state_is_deterministic_and_checkpointed():
    p = LsqSphere(LsqConfig(n=6))
    a, b = run(p, GN), run(p, GN)
    assert fingerprint(a) == fingerprint(b)
    # mid-run state (after a few batches) survives encode/decode bit for bit
    st = opt.init(p.spec, GN)
    for _ in range(5):
        batch = opt.ask(st)
        st = opt.tell(st, [opt.EvalResult.from_evaluation(p.evaluate(r.point(batch.base_x)))
                           for r in batch.requests])
    back, _ = ck.decode_state(ck.encode_state(st))
    assert fingerprint(back) == fingerprint(st)
    assert back.lm == st.lm and back.r.shape == (6,) and back.fd_rp.shape == (6, 6)


def test_residuals_of_the_wrong_size_are_unusable():
    p = LsqSphere(LsqConfig(n=4))
    st = opt.init(p.spec, GN)
    batch = opt.ask(st)
    res = [opt.EvalResult.from_evaluation(p.evaluate(r.point(batch.base_x))) for r in batch.requests]
    res[0] = dataclasses.replace(res[0], res=np.zeros(3))
    st = opt.tell(st, res)
    assert st.status == "failed" and "n_res" in st.message


def test_registry_and_config_check():
    assert make_problem("lsq_sphere", {"n": 5}).spec.n_res == 5
    from model.configtools import ConfigError
    with pytest.raises(ConfigError, match="hessian"):
        opt.OptConfig(hessian="newton").validate()


def test_gauss_newton_gradient_has_no_forward_difference_bias():
    """The forward quotient of w r^T r carries w h |J_i|^2 on top of the gradient; the
    Gauss-Newton option takes the least-squares part through the residuals' Jacobian instead,
    so even a coarse forward step gives the analytic gradient 2 w s_i^2 (x_i - t_i) here
    (residuals linear in x: their quotients are exact), while BFGS keeps the biased quotient."""
    p = LsqSphere(LsqConfig(n=8, weight=50.0, spread=0.5))
    h = 1e-2
    cfg = dataclasses.replace(GN, central=False, fd_step=h, max_iterations=1)
    x0 = p.spec.x0
    r0 = np.asarray(p.evaluate(x0).res)  # (8,) residuals at the start
    for hessian, biased in (("gauss_newton", False), ("bfgs", True)):
        st = opt.init(p.spec, dataclasses.replace(cfg, hessian=hessian))
        while True:  # the base point, then the gradient batch
            b = opt.ask(st)
            st = opt.tell(st, [opt.EvalResult.from_evaluation(p.evaluate(r.point(b.base_x)))
                               for r in b.requests])
            if st.grad.any():
                break
        J = st.jac_res  # exact: the residuals are linear
        exact = 2.0 * p.spec.res_weight * (J.T @ r0)
        err = np.abs(st.grad - exact)
        if biased:
            # the bias of each component is w h_i |J_i|^2 (> 0), h_i = the step actually taken
            assert np.all(err > 0.5 * 50.0 * h * np.min(np.sum(J ** 2, axis=0)))
        else:
            np.testing.assert_allclose(st.grad, exact, rtol=1e-9, atol=1e-9)


def test_residual_target_ends_a_least_squares_run_as_soon_as_it_is_met():
    """[optimizer] res_target: the run ends converged ("residual_target") at the first accepted
    iterate whose residuals are all within it, and its result says which test passed; off (0),
    the same run goes on to the KKT point."""
    p = LsqSphere(LsqConfig(n=10))
    # without target: the answer; its residuals are |x* - t| (t has |t| = 1.2, x* on the sphere)
    full = run(p, GN)
    assert full.status == "converged" and full.reason != "residual_target"
    r_star = float(np.max(np.abs(full.r)))
    target = 1.5 * r_star
    # a looser feasibility tolerance lets an iterate before the last one count (it must be
    # feasible too: the target is "done" only for a point that is a result)
    st = run(p, dataclasses.replace(GN, res_target=target, tol_feasibility=1e-3))
    res = opt.result(st)
    assert st.status == "converged" and st.reason == "residual_target", st.message
    assert float(np.max(np.abs(st.r))) <= target < float(np.max(np.abs(p.evaluate(p.spec.x0).res)))
    assert st.iteration < full.iteration
    assert res.success and res.stationarity_test == "residual_target"
    assert res.stationarity_limit == target
    with pytest.raises(Exception, match="res_target"):
        dataclasses.replace(GN, res_target=-1.0).validate()


class _Rosenbrock:
    """Extended Rosenbrock as least squares (More, Garbow & Hillstrom 1981, problem 21):
    r_2i = 10 (x_2i+1 - x_2i^2), r_2i+1 = 1 - x_2i; minimum 0 at x = 1. No constraints, cost =
    r^T r: the kind of problem a feasibility stage is."""

    def __init__(self, n: int = 20):
        from model.api import ProblemSpec
        x0 = np.tile([-1.2, 1.0], n // 2)
        self.spec = ProblemSpec(name="rosenbrock", n=n, n_eq=0, n_ineq=0, lower=np.full(n, -5.0),
                                upper=np.full(n, 5.0), x0=x0, digest="rosenbrock", n_res=n,
                                res_weight=1.0)

    def evaluate(self, x):
        from model.api import Evaluation
        x = np.asarray(x, dtype=np.float64)
        r = np.empty(self.spec.n)
        r[0::2] = 10.0 * (x[1::2] - x[0::2] ** 2)
        r[1::2] = 1.0 - x[0::2]
        return Evaluation(cost=float(r @ r), eq=np.zeros(0), ineq=np.zeros(0), res=r)


ROSEN = opt.OptConfig(hessian="gauss_newton", max_iterations=200, fd_step=1e-7, lm_initial=1e-3,
                      res_target=1e-6, stall_window=0)


def test_broyden_steps_reach_the_same_answer_with_fewer_evaluations():
    """[optimizer] broyden_steps: between finite-difference gradients (n + 1 = 21 evaluations
    each) the Jacobian is Broyden-updated, so a least-squares problem reaches the target on
    fewer evaluations; the answer is the problem's (x = 1)."""
    p = _Rosenbrock(20)
    plain = run(p, ROSEN)
    fast = run(p, dataclasses.replace(ROSEN, broyden_steps=4))
    for st in (plain, fast):
        assert st.status == "converged" and st.reason == "residual_target", st.message
        np.testing.assert_allclose(st.x, 1.0, atol=1e-5)
    assert fast.evaluations < plain.evaluations, (fast.evaluations, plain.evaluations)


def test_bfgs_broyden_steps_reach_hs071_and_pair_fresh_gradients():
    """bfgs + broyden_steps (the final walking stage's use: no residuals, constraints): the
    known hs071 optimum, bitwise repeatable; and every BFGS pair runs between two points with
    fresh derivatives: after an accepted Broyden step s_prev is the whole way from the anchor
    (the last point with finite-difference derivatives), with the anchor's multipliers kept.
    (Whether it saves gradients depends on what limits the steps: on hs071 plain BFGS is
    superlinear and needs 7 gradients against 8; the walking stage is measured in its run.)"""
    from model.hs071 import F_STAR, HS071, X_STAR
    cfg = opt.OptConfig(max_iterations=200, tol_optimality=1e-6, tol_feasibility=1e-8, central=True,
                        fd_step=1e-6, broyden_steps=2)
    p = HS071()
    st = opt.init(p.spec, cfg)
    anchor, checked, broyden_accepts = None, 0, 0
    for _ in range(500):
        batch = opt.ask(st)
        if batch is None:
            break
        before = st
        st = opt.tell(st, [opt.EvalResult.from_evaluation(p.evaluate(r.point(batch.base_x)))
                           for r in batch.requests])
        if st.iteration > before.iteration:  # a step was accepted
            if before.broyden_count == 0:
                anchor = (before.x, before.lam_ineq)
                assert np.array_equal(st.s_prev, st.x - before.x)
            else:
                broyden_accepts += 1
                np.testing.assert_allclose(st.s_prev, st.x - anchor[0], rtol=0, atol=1e-14)
                assert np.array_equal(st.lam_prev_ineq, anchor[1])
                checked += 1
    assert st.status == "converged", st.message
    np.testing.assert_allclose(st.x, X_STAR, atol=1e-3)
    assert st.f == pytest.approx(F_STAR, rel=1e-6)
    assert checked > 0 and broyden_accepts > 0
    assert fingerprint(run(HS071(), cfg)) == fingerprint(run(HS071(), cfg))


def test_broyden_state_is_deterministic_and_checkpointed():
    """A run with Broyden steps is bitwise repeatable, and a state caught between refreshes
    (broyden_count > 0) survives encode/decode bit for bit."""
    p = _Rosenbrock(6)
    cfg = dataclasses.replace(ROSEN, broyden_steps=3)
    assert fingerprint(run(p, cfg)) == fingerprint(run(p, cfg))
    st = opt.init(p.spec, cfg)
    seen = False
    for _ in range(60):
        batch = opt.ask(st)
        if batch is None:
            break
        st = opt.tell(st, [opt.EvalResult.from_evaluation(p.evaluate(r.point(batch.base_x)))
                           for r in batch.requests])
        if st.broyden_count > 0:
            seen = True
            back, _ = ck.decode_state(ck.encode_state(st))
            assert fingerprint(back) == fingerprint(st)
    assert seen
