"""The step direction: the elastic QP at x (raising the penalty while that makes the
linearised constraints markedly more feasible), its multipliers, merit slope and KKT figures;
and the direction after an accepted step on Broyden-updated Jacobians instead of fresh finite
differences."""
from __future__ import annotations

import dataclasses

import numpy as np

from .bfgs import hessian, res_grad
from .qp import solve_qp
from .qp_conic import solve_qp_clarabel_first
from .qp_fixed import solve_held_first
from .state import end, feas_ratio, max_violation, merit, ro, viol1
from .types import OptState, Phase, Status


def qp_data(st: OptState) -> tuple:
    """H, A, C, lo, hi of the elastic QP at x (variables d, v, w, t; see the module doc)."""
    n, me, mi = st.n, st.n_eq, st.n_ineq
    N = n + 2 * me + mi
    H = np.zeros((N, N))
    H[:n, :n] = hessian(st)
    A = np.zeros((me, N))
    A[:, :n] = st.jac_eq
    A[:, n:n + me] = -np.eye(me)
    A[:, n + me:n + 2 * me] = np.eye(me)
    C = np.zeros((mi, N))
    C[:, :n] = st.jac_ineq
    C[:, n + 2 * me:] = np.eye(mi)
    lo_d, hi_d = st.lower - st.x, st.upper - st.x
    if st.radius > 0:
        lo_d, hi_d = np.maximum(lo_d, -st.radius), np.minimum(hi_d, st.radius)
    lo = np.concatenate([lo_d, np.zeros(2 * me + mi)])
    hi = np.concatenate([hi_d, np.full(2 * me + mi, np.inf)])
    return H, A, C, lo, hi


#: a control within this of its bound counts as on it (x is clipped into the bounds, but a
#: step's arithmetic leaves ~1e-17 there)
ON_BOUND = 1e-12


def held_guess(st: OptState, N: int) -> tuple[np.ndarray, np.ndarray]:
    """(hold_lo, hold_hi) (N,) bool for qp_fixed.solve_held_first: the step variables of
    controls on a bound that the last QP step left on it (d_i = 0 there; at a run's start d
    is 0, so every control on a bound is guessed). Slack variables are never held.
    Measured (08j, 383 J/m): 543 of 810 held, the guess right at once, QP 4.5 s -> 0.2 s CPU."""
    n = st.n
    d = np.asarray(st.d)
    lo, hi = np.zeros(N, dtype=bool), np.zeros(N, dtype=bool)
    lo[:n] = (st.x - st.lower <= ON_BOUND) & (d <= ON_BOUND)
    hi[:n] = (st.upper - st.x <= ON_BOUND) & (d >= -ON_BOUND)
    return lo, hi


def solve_elastic(st: OptState, data: tuple, nu: float, c: np.ndarray, g: np.ndarray):
    """(QPResult, step d (n,), L1 violation of the linearisation c + Jc d, g + Jg d)."""
    H, A, C, lo, hi = data
    n, k = st.n, 2 * st.n_eq + st.n_ineq
    q = np.concatenate([st.grad, np.full(k, nu)])
    solver = solve_qp_clarabel_first if st.config.qp_solver == "clarabel" else solve_qp
    if st.config.qp_hold_bounds:
        hold_lo, hold_hi = held_guess(st, q.shape[0])
        r = solve_held_first(solver, H, q, A, -c, C, -g, lo, hi, hold_lo, hold_hi,
                             st.config.qp_tol, st.config.qp_max_iterations)
    else:
        r = solver(H, q, A, -c, C, -g, lo, hi, tol=st.config.qp_tol,
                   max_iter=st.config.qp_max_iterations)
    d = np.clip(r.z[:n], lo[:n], hi[:n])
    return r, d, viol1(c + st.jac_eq @ d, g + st.jac_ineq @ d)


#: Steering stops raising nu once the linearised constraints are within this fraction of their
#: tolerances (problems with eq_tol only): further digits are below what the run is judged by,
#: and a merit with a huge nu weighs rounding-level constraint changes above real descent
#: (06d_paper_clarabel stopped at iteration 14 on a failed line search with nu = 1e9: merit
#: 2.3e4 = cost 360 J/m + 1e9 x |c|_1 2.3e-5, at a point feasible to 1e-4 of the tolerances).
STEER_FRACTION = 1e-3


def _met_to_a_fraction(st: OptState, d: np.ndarray) -> bool:
    if not st.eq_tol.size:
        return False  # runs without tolerances keep the absolute test above (and their bits)
    return feas_ratio(st, st.c + st.jac_eq @ d, st.g + st.jac_ineq @ d) <= STEER_FRACTION


def new_direction(st: OptState) -> OptState:
    """Solve the elastic QP at x (raising nu as needed); set d, multipliers, merit, KKT figures."""
    cfg = st.config
    data = qp_data(st)
    nu = st.penalty
    v1 = viol1(st.c, st.g)
    qp_its = st.qp_iterations

    def solve(nu_):
        return solve_elastic(st, data, nu_, st.c, st.g)

    r, d, lin = solve(nu)
    qp_its += r.iterations
    if not r.converged:
        return end(st, Status.FAILED, "qp_failed",
                    f"iteration {st.iteration}: QP subproblem not solved: {r.message}",
                    qp_iterations=qp_its)
    # Steering (after Byrd, Nocedal & Waltz 2008, Math. Program. 112:159): raise nu x10 only
    # while that makes the linearised constraints markedly more feasible; when they cannot be
    # met (e.g. saturated constraints) nu stays, instead of growing without bound.
    for _ in range(cfg.penalty_max_increases):
        if lin <= 1e-8 * max(1.0, v1) or _met_to_a_fraction(st, d):
            break
        r2, d2, lin2 = solve(10.0 * nu)
        qp_its += r2.iterations
        if not r2.converged or not lin2 < 0.9 * lin:
            break
        nu, r, d, lin = 10.0 * nu, r2, d2, lin2
    lam_eq, lam_ineq = r.y, r.lam
    # The elastic QP's multipliers are bounded by nu, and its step is a descent direction of
    # the L1 merit with the same nu (Fletcher 1985, S-l1-QP), so the merit uses this nu.
    dmerit = float(st.grad @ d) - nu * (v1 - lin)
    # KKT at x with the QP's multipliers; bound multipliers implied by the projection.
    rl = st.grad - st.jac_eq.T @ lam_eq - st.jac_ineq.T @ lam_ineq
    tol_b = cfg.active_bound_tol
    at_lo = st.x - st.lower <= tol_b
    at_hi = st.upper - st.x <= tol_b
    res = np.where(at_lo, np.maximum(0.0, -rl), np.where(at_hi, np.maximum(0.0, rl), np.abs(rl)))
    compl = float(np.max(np.abs(lam_ineq * st.g), initial=0.0))
    opt = max(float(np.max(res, initial=0.0)), compl)
    return dataclasses.replace(
        st, d=ro(d), lam_eq=ro(lam_eq), lam_ineq=ro(lam_ineq), penalty=float(nu),
        merit0=merit(st.f, st.c, st.g, nu), dmerit=dmerit, ls_round=0, phase=Phase.LINE_SEARCH,
        qp_iterations=qp_its, kkt_optimality=opt, kkt_feasibility=max_violation(st.c, st.g))


def broyden_update(J: np.ndarray, s: np.ndarray, d_f: np.ndarray) -> np.ndarray:
    """Broyden's rank-one update J + (dF - J s) s^T / (s^T s) (Broyden 1965, Math. Comp.
    19:577; Nocedal & Wright 2006, Eq. 11.27): J s = dF afterwards, J v unchanged for v
    orthogonal to s. J (m, n), s (n,) nonzero, d_f (m,); read-only result."""
    return ro(J + np.outer(d_f - J @ s, s) / float(s @ s))


def broyden_direction(old: OptState, new: OptState) -> OptState:
    """The next direction at new.x without a finite-difference gradient: each Jacobian J gets
    Broyden's rank-one update J + (dF - J s) s^T / (s^T s) (Broyden 1965, Math. Comp. 19:577;
    Nocedal & Wright 2006, Eq. 11.27), s = new.x - old.x, dF the change of the residuals /
    constraints along s, so that J s = dF holds exactly; the gradient is the rest's gradient
    of the last refresh plus 2 w J_r^T r. Why: in the walking feasibility stage a step is
    limited by the nonlinearity of the rollout (the linear model fails beyond |d| ~ 0.1), not
    by the accuracy of J, and a refresh costs n + 1 = 811 rollouts against 3 for a step."""
    s = np.asarray(new.x - old.x)
    if not float(s @ s) > 0.0:
        return new  # no move: the finite-difference gradient it was going to take anyway
    jac_res = broyden_update(old.jac_res, s, new.r - old.r)
    rest = old.grad - res_grad(old, old.jac_res, old.r)
    st = dataclasses.replace(
        new, jac_res=jac_res, jac_eq=broyden_update(old.jac_eq, s, new.c - old.c),
        jac_ineq=broyden_update(old.jac_ineq, s, new.g - old.g),
        grad=ro(rest + res_grad(old, jac_res, new.r)), broyden_count=old.broyden_count + 1)
    return new_direction(st)
