"""[optimizer] fd_reuse_held: gradients that skip the perturbations of bound-held variables
(fd.reused_columns) reach the optimum an independent solver (scipy SLSQP) finds, with fewer
evaluations; the rule depends on the state alone (bitwise repeatable, through a checkpoint);
bad settings name the key."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import minimize

from coordinator import checkpoint as ck
from coordinator import sqp as opt
from coordinator.sqp.fd import reused_columns
from model.api import Evaluation, ProblemSpec
from model.configtools import ConfigError
from test_checkpoint import same_state


class BoundHeavy:
    """n = 60 in [0, 1], 6 nonlinear equalities; a third of the targets lie below 0, so about
    that many variables end on the lower bound (as most excitations of the walking stage do).
    f = |x - t|^2 + 0.5 sum x^4, c_j = a_j . x + 0.2 (b_j . x)^2 - e_j."""

    def __init__(self, n=60, me=6):
        rng = np.random.default_rng(3)
        self.t = np.where(np.arange(n) % 3 == 0, -0.3, rng.uniform(0.2, 0.9, n))
        self.A = rng.standard_normal((me, n)) / np.sqrt(n)
        self.Bm = rng.standard_normal((me, n)) / np.sqrt(n)
        x_feas = np.where(np.arange(n) % 3 == 0, 0.0, 0.5)
        self.e = self.A @ x_feas + 0.2 * (self.Bm @ x_feas) ** 2
        self.spec = ProblemSpec(name="boundheavy", n=n, n_eq=me, n_ineq=0, lower=np.zeros(n),
                                upper=np.ones(n), x0=np.full(n, 0.4), digest="boundheavy")

    def cost(self, x):
        return float(np.sum((x - self.t) ** 2) + 0.5 * np.sum(x ** 4))

    def eq(self, x):
        return self.A @ x + 0.2 * (self.Bm @ x) ** 2 - self.e

    def evaluate(self, x):
        return Evaluation(cost=self.cost(x), eq=self.eq(x), ineq=np.zeros(0))

    def reference(self):
        """The optimum by scipy's SLSQP with exact derivatives (an independent method)."""
        jac_eq = lambda x: self.A + 0.4 * (self.Bm @ x)[:, None] * self.Bm  # noqa: E731
        r = minimize(self.cost, self.spec.x0, jac=lambda x: 2 * (x - self.t) + 2 * x ** 3,
                     method="SLSQP", bounds=[(0, 1)] * self.spec.n,
                     constraints=[{"type": "eq", "fun": self.eq, "jac": jac_eq}],
                     options={"ftol": 1e-14, "maxiter": 500})
        assert r.success, r.message
        return r.x


BASE = opt.OptConfig(max_iterations=200, central=True, fd_step=1e-6, tol_optimality=1e-6,
                     tol_feasibility=1e-9)


def drive(st, p, watch=None):
    for _ in range(3000):
        b = opt.ask(st)
        if b is None:
            return st
        if watch is not None:
            watch(st, b)
        st = opt.tell(st, [opt.EvalResult.from_evaluation(p.evaluate(r.point(b.base_x)))
                           for r in b.requests])
    raise AssertionError("optimizer did not finish")


def test_reused_columns_reach_the_reference_optimum_with_fewer_evaluations():
    p = BoundHeavy()
    ref = p.reference()
    full = drive(opt.init(p.spec, BASE), p)
    skipped = []

    def watch(st, b):
        if st.phase == "gradient":
            skipped.append(int(reused_columns(st).sum()))

    fast = drive(opt.init(p.spec, dataclasses.replace(BASE, fd_reuse_held=4)), p, watch)
    for st in (full, fast):
        assert st.status == "converged", st.message
        np.testing.assert_allclose(st.x, ref, atol=1e-5)
        assert np.max(np.abs(p.eq(st.x))) < 1e-8
    on_bound = int(np.sum(ref <= 1e-9))
    assert on_bound >= 15  # the problem is what it says: many variables held on a bound
    # the steps are those of full gradients (the held columns do not enter them): the same
    # number of iterations, and each reusing gradient saves its held perturbations
    assert fast.iteration <= full.iteration
    assert max(skipped) >= on_bound - 2 and fast.evaluations <= full.evaluations - 5 * (on_bound - 2)
    # the first gradient and every 4th take all columns; the second reuses nothing either
    # (its held variables' columns were taken at x0, before they reached the bound)
    assert skipped[0] == 0 and skipped[1] == 0 and 0 <= fast.fd_since_full <= 3
    gaps = np.diff(np.flatnonzero(np.array(skipped) == 0))
    assert gaps.size and gaps.max() <= 4


def test_reuse_is_a_function_of_the_state_through_a_checkpoint():
    p = BoundHeavy()
    cfg = dataclasses.replace(BASE, fd_reuse_held=3)
    straight = drive(opt.init(p.spec, cfg), p)
    st = opt.init(p.spec, cfg)
    for i in range(12):  # part way, then through the checkpoint bytes
        b = opt.ask(st)
        st = opt.tell(st, [opt.EvalResult.from_evaluation(p.evaluate(r.point(b.base_x))) for r in b.requests])
    assert st.fd_since_full >= 0
    back, _ = ck.decode_state(ck.encode_state(st), "mid.bin")
    same_state(drive(back, p), straight)


def test_bad_settings_are_refused():
    with pytest.raises(ConfigError, match="fd_reuse_held must be 0"):
        opt.OptConfig(fd_reuse_held=1).validate()
    with pytest.raises(ConfigError, match="fd_reuse_held must be 0"):
        opt.OptConfig(fd_reuse_held=-2).validate()
    with pytest.raises(ConfigError, match="needs hessian"):
        opt.OptConfig(fd_reuse_held=3, hessian="gauss_newton").validate()


def test_bfgs_reset_below_restarts_b_after_a_short_step_on_fresh_derivatives():
    """[optimizer] bfgs_reset_below (in this file beside fd_reuse_held: the final stage's other
    per-gradient economy): a step on fresh derivatives accepted at an alpha below it leaves
    B = hessian_initial I for the directions after it; others leave B alone; the extended
    Rosenbrock function is still solved (to x = 1) with the reset on every short step."""
    from test_gauss_newton import _Rosenbrock
    p = _Rosenbrock(6)
    for thr in (0.0, 1.0):
        cfg = opt.OptConfig(max_iterations=500, tol_optimality=1e-8, central=True, fd_step=1e-6,
                            bfgs_reset_below=thr, stall_window=0)
        st, resets, kept = opt.init(p.spec, cfg), 0, 0
        eye = cfg.hessian_initial * np.eye(p.spec.n)
        while (b := opt.ask(st)) is not None:
            prev = st
            st = opt.tell(st, [opt.EvalResult.from_evaluation(p.evaluate(r.point(b.base_x))) for r in b.requests])
            if st.iteration > prev.iteration and prev.broyden_count == 0 and prev.iteration > 0:
                if st.last_alpha < thr:
                    assert np.array_equal(st.B, eye) and st.bfgs_updates == 0
                    resets += 1
                elif not prev.b_reset:
                    assert np.array_equal(st.B, prev.B)
                    kept += 1
        assert st.status == "converged", st.message
        np.testing.assert_allclose(st.x, np.ones(p.spec.n), atol=1e-6)
        assert (resets > 0) == (thr > 0) and kept > 0
    with pytest.raises(ConfigError, match="bfgs_reset_below must be in"):
        opt.OptConfig(bfgs_reset_below=1.5).validate()
