"""The SQP phase handlers behind ``coordinator.optimizer.tell``: finite-difference planning
and gradient assembly, the damped BFGS update, the elastic QP direction with its KKT figures,
and acceptance of line-search / second-order-corrected trial points.

Split out of ``coordinator.optimizer`` (which keeps the public types and init/ask/tell/result/
summary; the method is described in its module docstring) to keep modules small; the code is
moved unchanged. Every function here is pure: it takes an ``OptState`` and returns a new one
(or plain values); ``kw`` dicts collect field updates for ``dataclasses.replace``.
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from model.api import perturb

from .qp import solve_qp

if TYPE_CHECKING:  # annotations only: coordinator.optimizer imports this module
    from .optimizer import Batch, EvalResult, OptConfig, OptState


# ------------------------------------------------------------------------ state primitives
#: Box trust radius adaptation (max_step > 0 only): quarter it when a line search fails even
#: after a B reset, double it back (up to max_step) after a full step; give up below
#: RADIUS_MIN_FRACTION * max_step. Conventional trust-region factors (Nocedal & Wright 2006,
#: Algorithm 4.1 uses 1/4 and 2).
RADIUS_SHRINK = 0.25
RADIUS_GROW = 2.0
RADIUS_MIN_FRACTION = 1e-3
#: Levenberg-Marquardt damping updates (hessian "gauss_newton"): divided by LM_DECREASE after
#: an accepted full step, multiplied by LM_INCREASE after a step accepted only at alpha <
#: LM_KEEP_ALPHA on fresh finite differences, and by LM_FAIL when a line search found nothing.
#: Factors of the usual LM schedules (Nielsen 1999, "Damping parameter in Marquardt's method",
#: IMM-REP-1999-05, uses 1/3 and 2; Marquardt 1963 uses 10). Why the keep band: the walking
#: feasibility stage accepts most steps at alpha 0.25-0.5 (the rollout's nonlinearity), and
#: doubling lm on each of them took it from 1 to 101 in 17 iterations, which damps away the
#: weakly controllable directions (2 w s^2 ~ 0.02 there) the stage has to move along.
LM_DECREASE = 3.0
LM_INCREASE = 2.0
LM_FAIL = 10.0
LM_KEEP_ALPHA = 0.25


def _ro(a, dtype=np.float64) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


def _max_violation(c: np.ndarray, g: np.ndarray) -> float:
    return max(float(np.max(np.abs(c), initial=0.0)), float(np.max(-g, initial=0.0)), 0.0)


def _feas_ratio(st: OptState, c: np.ndarray, g: np.ndarray) -> float:
    """max over max_i |c_i| / eq_tol_i (|c_i| / tol_feasibility without eq_tol) and
    max(0, -g_j) / tol_feasibility: <= 1 means feasible for convergence, in any units."""
    tol = st.config.tol_feasibility
    if st.eq_tol.size:
        ce = float(np.max(np.abs(c) / st.eq_tol, initial=0.0))
    else:
        ce = float(np.max(np.abs(c), initial=0.0)) / tol
    return max(ce, float(np.max(-g, initial=0.0)) / tol, 0.0)


def _feasible(st: OptState, c: np.ndarray, g: np.ndarray) -> bool:
    """Feasible for convergence (and for the best point). Without eq_tol this is exactly the
    comparison used before eq_tol existed (max violation <= tol_feasibility), so those runs
    keep their bits; with it, every |c_i| <= eq_tol_i and max(0, -g) <= tol_feasibility."""
    if not st.eq_tol.size:
        return _max_violation(c, g) <= st.config.tol_feasibility
    return _feas_ratio(st, c, g) <= 1.0


def _rel(value: float, scale: float) -> float:
    """value / |scale| for the relative stationarity tests (0/0 = 0, x/0 = inf)."""
    scale = abs(scale)
    if scale > 0:
        return value / scale
    return 0.0 if value == 0 else np.inf


def _viol1(c: np.ndarray, g: np.ndarray) -> float:
    return float(np.sum(np.abs(c)) + np.sum(np.maximum(0.0, -g)))


def _merit(f: float, c: np.ndarray, g: np.ndarray, nu: float) -> float:
    return f + nu * _viol1(c, g)


def _fd_fresh(n: int, me: int, mi: int, nr: int = 0) -> dict:
    z = np.zeros
    return dict(fd_done=_ro(z(n, bool), bool), fd_attempt=_ro(z(n, np.int64), np.int64),
                fd_hp=_ro(z(n)), fd_hm=_ro(z(n)), fd_fp=_ro(z(n)), fd_cp=_ro(z((n, me))),
                fd_gp=_ro(z((n, mi))), fd_fm=_ro(z(n)), fd_cm=_ro(z((n, me))), fd_gm=_ro(z((n, mi))),
                fd_rp=_ro(z((n, nr))), fd_rm=_ro(z((n, nr))))


def _gauss_newton(st: OptState) -> bool:
    return st.config.hessian == "gauss_newton"


def _res_grad(st: OptState, jac_res: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Gradient of the least-squares part res_weight r^T r: 2 w J_r^T r (n,)."""
    return 2.0 * st.res_weight * (jac_res.T @ r)


def _hessian(st: OptState) -> np.ndarray:
    """The QP's Hessian: B (BFGS), or for Gauss-Newton 2 w J_r^T J_r + B_rest + lm I
    (Levenberg 1944 / Marquardt 1963 damping; N&W 2006 section 10.3)."""
    if not _gauss_newton(st):
        return st.B
    H = 2.0 * st.res_weight * (st.jac_res.T @ st.jac_res)
    if st.config.gn_bfgs_rest:
        H = H + st.B
    H[np.diag_indices_from(H)] += st.lm
    return 0.5 * (H + H.T)



# ------------------------------------------------------------------------ finite differences
def _fd_plan(xi: float, li: float, ui: float, h: float, central: bool, attempt: int,
             max_retries: int) -> tuple[float, float | None] | None:
    """(plus step, minus step or None) of attempt ``attempt`` for one variable, or None when
    the attempts are exhausted. Attempt 0: central (h, -h) if asked and both fit in the bounds,
    else forward h (or -h when x + h > upper). Retries: forward -s0, s0/10, -s0/10 inside bounds."""
    s0 = h if xi + h <= ui else -h
    if attempt == 0:
        if central and xi + h <= ui and xi - h >= li:
            return (h, -h)
        return (s0, None)
    cands = [s for s in (-s0, 0.1 * s0, -0.1 * s0)[:max_retries] if li <= xi + s <= ui]
    return (cands[attempt - 1], None) if attempt - 1 < len(cands) else None


def _gradient_plan(st: OptState) -> list[tuple[int, float, float | None]]:
    cfg = st.config
    out = []
    for i in np.flatnonzero(~st.fd_done).tolist():
        plan = _fd_plan(float(st.x[i]), float(st.lower[i]), float(st.upper[i]), cfg.fd_step,
                        cfg.central, int(st.fd_attempt[i]), cfg.fd_max_retries)
        assert plan is not None  # exhausted variables end the run in tell
        out.append((i, plan[0], plan[1]))
    return out


def _alphas(cfg: OptConfig, rnd: int) -> tuple[float, ...]:
    factor = (cfg.line_search_alphas[-1] * 0.5) ** rnd
    return tuple(a * factor for a in cfg.line_search_alphas)


def _end(st: OptState, status: str, reason: str, message: str, **kw) -> OptState:
    return dataclasses.replace(st, status=status, reason=reason, message=message, phase="done", **kw)


def _update_best(kw: dict, st: OptState, x, f: float, c, g) -> None:
    """Keep the best point seen: feasible (``_feasible``) with lowest cost, else least
    violation (the feasibility ratio with eq_tol, the max violation without)."""
    v = _max_violation(c, g)
    q = _feas_ratio(st, c, g)
    have = kw.get("have_best", st.have_best)
    bc, bv = kw.get("best_cost", st.best_cost), kw.get("best_violation", st.best_violation)
    bq = kw.get("best_feas", st.best_feas)
    if have:
        if st.eq_tol.size:
            better = (q <= 1.0 and f < bc) if bq <= 1.0 else q < bq
        else:  # the rule before eq_tol, comparison for comparison
            tol = st.config.tol_feasibility
            better = (v <= tol and f < bc) if bv <= tol else v < bv
        if not better:
            return
    kw.update(have_best=True, best_x=_ro(x), best_cost=float(f), best_violation=v, best_feas=q)


# ------------------------------------------------------------------------- phase handlers
def _tell_gradient(st: OptState, batch: Batch, results, usable, kw: dict) -> OptState:
    k = 0
    if not st.have_base:
        ok, why = usable[0]
        if not ok:
            return _end(st, "failed", "base_failed",
                        f"evaluation of x at iteration {st.iteration} failed: {why}", **kw)
        r = results[0]
        kw.update(have_base=True, f=r.cost, c=_ro(r.eq), g=_ro(r.ineq), r=_ro(r.res))
        _update_best(kw, st, st.x, r.cost, r.eq, r.ineq)
        k = 1
    done = np.array(st.fd_done)
    attempt = np.array(st.fd_attempt)
    hp, hm, fp, fm = (np.array(a) for a in (st.fd_hp, st.fd_hm, st.fd_fp, st.fd_fm))
    cp, cm, gp, gm = (np.array(a) for a in (st.fd_cp, st.fd_cm, st.fd_gp, st.fd_gm))
    rp_, rm_ = np.array(st.fd_rp), np.array(st.fd_rm)
    exhausted = []
    for i, sp, sm in _gradient_plan(st):
        idx = [k] if sm is None else [k, k + 1]
        k += len(idx)
        bad = [usable[j][1] for j in idx if not usable[j][0]]
        if bad:
            attempt[i] += 1
            if _fd_plan(float(st.x[i]), float(st.lower[i]), float(st.upper[i]), st.config.fd_step,
                        st.config.central, int(attempt[i]), st.config.fd_max_retries) is None:
                exhausted.append((i, bad[-1]))
            continue
        rp = results[idx[0]]
        hp[i] = perturb(st.x, i, sp)[i] - st.x[i]  # the step actually taken, exact in floats
        fp[i], cp[i], gp[i], rp_[i] = rp.cost, rp.eq, rp.ineq, rp.res
        if sm is not None:
            rm = results[idx[1]]
            hm[i] = perturb(st.x, i, sm)[i] - st.x[i]
            fm[i], cm[i], gm[i], rm_[i] = rm.cost, rm.eq, rm.ineq, rm.res
        else:
            hm[i] = 0.0
        done[i] = True
    kw.update(fd_done=_ro(done, bool), fd_attempt=_ro(attempt, np.int64), fd_hp=_ro(hp),
              fd_hm=_ro(hm), fd_fp=_ro(fp), fd_fm=_ro(fm), fd_cp=_ro(cp), fd_cm=_ro(cm),
              fd_gp=_ro(gp), fd_gm=_ro(gm), fd_rp=_ro(rp_), fd_rm=_ro(rm_))
    if exhausted:
        names = ", ".join(f"x[{i}] ({why})" for i, why in exhausted[:5])
        more = f" and {len(exhausted) - 5} more" if len(exhausted) > 5 else ""
        return _end(st, "failed", "gradient_failed",
                    f"iteration {st.iteration}: finite difference failed for every step tried "
                    f"at {names}{more}", **kw)
    st = dataclasses.replace(st, **kw)
    if not np.all(done):
        return st  # ask() now returns the retries
    return _complete_gradient(st)


def _exact_residual_gradient(st: OptState, grad: np.ndarray, den: np.ndarray, r0: np.ndarray,
                             jac_res: np.ndarray) -> np.ndarray:
    """grad (n,) with the least-squares part's difference quotient replaced by 2 w J_r^T r.

    Why: the forward quotient of w r^T r is exactly 2 w J_i . r + w h_i |J_i|^2 (J_i the
    quotient of the residuals themselves), a bias that is always positive and grows with the
    residuals' curvature. Measured on the walking feasibility stage (90 residuals, weight 100,
    h = 1e-5): |bias| 157 against |2 w J^T r| 113, cosine -0.55 between the quotient gradient
    and the true one, so the line search was handed an uphill direction and stalled. The
    chain rule through the residuals' own Jacobian has no such term; the rest of the cost
    keeps its quotient. den (n,), r0 (n, n_res): the base points of the quotients."""
    rp = st.fd_rp
    quotient = st.res_weight * (np.einsum("ij,ij->i", rp, rp) - np.einsum("ij,ij->i", r0, r0)) / den
    return grad - quotient + 2.0 * st.res_weight * (jac_res.T @ st.r)


def _complete_gradient(st: OptState) -> OptState:
    """All perturbations are in: derivatives, BFGS update, QP step, KKT test."""
    cfg = st.config
    central = st.fd_hm != 0.0
    den = np.where(central, st.fd_hp - st.fd_hm, st.fd_hp)
    f0 = np.where(central, st.fd_fm, st.f)
    grad = (st.fd_fp - f0) / den
    c0 = np.where(central[:, None], st.fd_cm, st.c[None, :])
    g0 = np.where(central[:, None], st.fd_gm, st.g[None, :])
    jac_eq = ((st.fd_cp - c0) / den[:, None]).T.copy()
    jac_ineq = ((st.fd_gp - g0) / den[:, None]).T.copy()
    r0 = np.where(central[:, None], st.fd_rm, st.r[None, :])
    jac_res = ((st.fd_rp - r0) / den[:, None]).T.copy()
    B = np.array(st.B)
    updates = st.bfgs_updates
    gn = _gauss_newton(st)
    if gn and st.n_res:
        grad = _exact_residual_gradient(st, grad, den, r0, jac_res)
    if st.have_prev and (not gn or cfg.gn_bfgs_rest):
        # Gauss-Newton: B models only the rest of the Lagrangian, so the residual term's
        # gradient is taken out of y (it is in the Hessian exactly, as 2 w J_r^T J_r).
        rest = grad - _res_grad(st, jac_res, st.r) if gn else grad
        y = rest - jac_eq.T @ st.lam_eq - jac_ineq.T @ st.lam_ineq - st.lag_grad_prev
        B, did = _damped_bfgs(B, st.s_prev, y, cfg.bfgs_damping, first=(updates == 0))
        updates += int(did)
    st = dataclasses.replace(st, grad=_ro(grad), jac_eq=_ro(jac_eq), jac_ineq=_ro(jac_ineq),
                             jac_res=_ro(jac_res), B=_ro(B), bfgs_updates=updates, b_reset=False,
                             broyden_count=0)
    st = _new_direction(st)
    if st.status != "running":
        return st
    feasible = _feasible(st, st.c, st.g)
    feas_txt = (f"feasibility {st.kkt_feasibility:.3g} <= {cfg.tol_feasibility:g}" if not st.eq_tol.size
                else f"feasibility ratio {_feas_ratio(st, st.c, st.g):.3g} <= 1 (|c_i| / eq_tol_i)")
    if feasible and st.kkt_optimality <= cfg.tol_optimality:
        return _end(st, "converged", "kkt",
                    f"KKT conditions met at iteration {st.iteration}: optimality "
                    f"{st.kkt_optimality:.3g} <= {cfg.tol_optimality:g}, {feas_txt}")
    if cfg.tol_optimality_rel > 0 and feasible:
        gmax = float(np.max(np.abs(st.grad), initial=0.0))
        rel = _rel(st.kkt_optimality, gmax)
        if rel <= cfg.tol_optimality_rel:
            return _end(st, "converged", "kkt_relative",
                        f"relative KKT test met at iteration {st.iteration}: optimality "
                        f"{st.kkt_optimality:.3g} = {rel:.3g} x max |cost gradient| {gmax:.3g} "
                        f"<= {cfg.tol_optimality_rel:g} x; {feas_txt}")
    dn = float(np.max(np.abs(st.d), initial=0.0))
    if dn <= cfg.tol_step * (1.0 + float(np.max(np.abs(st.x), initial=0.0))):
        if feasible:
            return _end(st, "converged", "small_step",
                        f"QP step {dn:.3g} below tol_step at a feasible point (optimality "
                        f"{st.kkt_optimality:.3g})")
        return _end(st, "stopped", "small_step",
                    f"QP step {dn:.3g} below tol_step but infeasible ({st.kkt_feasibility:.3g})")
    if st.iteration >= cfg.max_iterations:
        return _end(st, "stopped", "max_iterations", f"max_iterations = {cfg.max_iterations} reached")
    return st


def _damped_bfgs(B: np.ndarray, s: np.ndarray, y: np.ndarray, theta: float,
                 first: bool) -> tuple[np.ndarray, bool]:
    """Powell-damped BFGS update of B (n, n) with step s and Lagrangian gradient change y."""
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(y))) or not np.any(s):
        return B, False
    sy = float(s @ y)
    if first and sy > 0:
        B = (float(y @ y) / sy) * np.eye(B.shape[0])  # Shanno-Phua scaling of B0 (N&W eq. 6.20)
    Bs = B @ s
    sBs = float(s @ Bs)
    if not sBs > 0:
        return B, False
    if sy >= theta * sBs:
        r = y
    else:
        phi = (1.0 - theta) * sBs / (sBs - sy)
        r = phi * y + (1.0 - phi) * Bs
    sr = float(s @ r)
    if not sr > 0:
        return B, False
    B = B - np.outer(Bs, Bs) / sBs + np.outer(r, r) / sr
    return 0.5 * (B + B.T), True


def _qp_data(st: OptState) -> tuple:
    """H, A, C, lo, hi of the elastic QP at x (variables d, v, w, t; see the module doc)."""
    cfg = st.config
    n, me, mi = st.n, st.n_eq, st.n_ineq
    N = n + 2 * me + mi
    H = np.zeros((N, N))
    H[:n, :n] = _hessian(st)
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


def _solve_elastic(st: OptState, data: tuple, nu: float, c: np.ndarray, g: np.ndarray):
    """(QPResult, step d (n,), L1 violation of the linearisation c + Jc d, g + Jg d)."""
    H, A, C, lo, hi = data
    n, k = st.n, 2 * st.n_eq + st.n_ineq
    q = np.concatenate([st.grad, np.full(k, nu)])
    r = solve_qp(H, q, A, -c, C, -g, lo, hi, tol=st.config.qp_tol,
                 max_iter=st.config.qp_max_iterations)
    d = np.clip(r.z[:n], lo[:n], hi[:n])
    return r, d, _viol1(c + st.jac_eq @ d, g + st.jac_ineq @ d)


def _new_direction(st: OptState) -> OptState:
    """Solve the elastic QP at x (raising nu as needed); set d, multipliers, merit, KKT figures."""
    cfg = st.config
    data = _qp_data(st)
    nu = st.penalty
    v1 = _viol1(st.c, st.g)
    qp_its = st.qp_iterations

    def solve(nu_):
        return _solve_elastic(st, data, nu_, st.c, st.g)

    r, d, lin = solve(nu)
    qp_its += r.iterations
    if not r.converged:
        return _end(st, "failed", "qp_failed",
                    f"iteration {st.iteration}: QP subproblem not solved: {r.message}",
                    qp_iterations=qp_its)
    # Steering (after Byrd, Nocedal & Waltz 2008, Math. Program. 112:159): raise nu x10 only
    # while that makes the linearised constraints markedly more feasible; when they cannot be
    # met (e.g. saturated constraints) nu stays, instead of growing without bound.
    for _ in range(cfg.penalty_max_increases):
        if lin <= 1e-8 * max(1.0, v1):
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
        st, d=_ro(d), lam_eq=_ro(lam_eq), lam_ineq=_ro(lam_ineq), penalty=float(nu),
        merit0=_merit(st.f, st.c, st.g, nu), dmerit=dmerit, ls_round=0, phase="line_search",
        qp_iterations=qp_its, kkt_optimality=opt, kkt_feasibility=_max_violation(st.c, st.g))


def _accept(st: OptState, kw: dict, alpha: float, xn: np.ndarray, f: float, c, g,
            r) -> OptState:
    """Move to xn (values f, c, g, residuals r known): BFGS data, history row, next gradient
    phase; Gauss-Newton: lm / LM_DECREASE after a full step, x LM_INCREASE after a much
    shorter one (LM_KEEP_ALPHA)."""
    cfg = st.config
    step = xn - st.x
    grad = st.grad - _res_grad(st, st.jac_res, st.r) if _gauss_newton(st) else st.grad
    lag_prev = grad - st.jac_eq.T @ st.lam_eq - st.jac_ineq.T @ st.lam_ineq
    if _gauss_newton(st):
        if alpha == 1.0:
            lm = st.lm / LM_DECREASE
        elif alpha < LM_KEEP_ALPHA and st.broyden_count == 0:
            lm = st.lm * LM_INCREASE
        else:  # a fair step, or one on Broyden updates (their model, not lm, was off)
            lm = st.lm
        kw["lm"] = float(min(cfg.lm_max, max(cfg.lm_min, lm)))
    sn = float(np.max(np.abs(step), initial=0.0))
    it = st.iteration + 1
    row = np.array([[it, f, _max_violation(c, g), sn, alpha]])
    history = np.vstack([st.history, row])
    feas = np.append(st.history_feas, _feas_ratio(st, c, g))
    w = cfg.stall_window
    stall_range = float(np.ptp(history[-w:, 1])) if 0 < w <= len(history) else np.nan
    kw.update(history_feas=_ro(feas), stall_range=stall_range)
    kw.update(x=_ro(xn), have_base=True, f=float(f), c=_ro(c), g=_ro(g), r=_ro(r),
              have_prev=True, s_prev=_ro(step), lag_grad_prev=_ro(lag_prev), iteration=it,
              phase="gradient", ls_round=0, last_step_norm=sn, last_alpha=float(alpha),
              fb_have=False, history=_ro(history),
              **_fd_fresh(st.n, st.n_eq, st.n_ineq, st.n_res))
    if alpha == 1.0 and 0 < st.radius < cfg.max_step:
        kw["radius"] = min(cfg.max_step, st.radius * RADIUS_GROW)  # the model was trusted: widen
    new = dataclasses.replace(st, **kw)
    # Stationarity for noisy finite differences (issue 8: "cost change < 0.1 % over the last 20
    # feasible iterations"): the KKT figures of a finite-difference gradient may never get
    # small, but a cost that no longer moves over a window of feasible iterates is the
    # practical optimum. Checked before max_iterations: a test that passed is a convergence.
    if w > 0 and len(history) >= w and bool(np.all(feas[-w:] <= 1.0)) and _feasible(new, c, g):
        rel = _rel(stall_range, f)
        if rel <= cfg.stall_rel_change:
            return _end(new, "converged", "stall",
                        f"cost stalled at iteration {it}: max - min over the last {w} accepted "
                        f"iterates {stall_range:.3g} = {rel:.3g} x |cost| <= "
                        f"{cfg.stall_rel_change:g}, all of them feasible (largest feasibility "
                        f"ratio {float(np.max(feas[-w:])):.3g} <= 1)")
    rmax = float(np.max(np.abs(r), initial=0.0))
    if cfg.res_target > 0 and st.n_res and rmax <= cfg.res_target and _feasible(new, c, g):
        return _end(new, "converged", "residual_target",
                    f"residual target met at iteration {it}: max |r_i| {rmax:.3g} <= "
                    f"res_target {cfg.res_target:g}")
    if it >= cfg.max_iterations:
        return _end(new, "stopped", "max_iterations", f"max_iterations = {cfg.max_iterations} reached")
    if _gauss_newton(st) and st.broyden_count < cfg.broyden_steps:
        return _broyden_direction(st, new)
    return new


def _broyden_direction(old: OptState, new: OptState) -> OptState:
    """The next direction at new.x without a finite-difference gradient: each Jacobian J gets
    Broyden's rank-one update J + (dF - J s) s^T / (s^T s) (Broyden 1965, Math. Comp. 19:577;
    Nocedal & Wright 2006, Eq. 11.27), s = new.x - old.x, dF the change of the residuals /
    constraints along s, so that J s = dF holds exactly; the gradient is the rest's gradient
    of the last refresh plus 2 w J_r^T r. Why: in the walking feasibility stage a step is
    limited by the nonlinearity of the rollout (the linear model fails beyond |d| ~ 0.1), not
    by the accuracy of J, and a refresh costs n + 1 = 811 rollouts against 3 for a step."""
    s = np.asarray(new.x - old.x)
    ss = float(s @ s)
    if not ss > 0.0:
        return new  # no move: the finite-difference gradient it was going to take anyway

    def update(J, d_f):
        return _ro(J + np.outer(d_f - J @ s, s) / ss)

    jac_res = update(old.jac_res, new.r - old.r)
    rest = old.grad - _res_grad(old, old.jac_res, old.r)
    st = dataclasses.replace(
        new, jac_res=jac_res, jac_eq=update(old.jac_eq, new.c - old.c),
        jac_ineq=update(old.jac_ineq, new.g - old.g),
        grad=_ro(rest + _res_grad(old, jac_res, new.r)), broyden_count=old.broyden_count + 1)
    return _new_direction(st)


def _acceptable(st: OptState, alpha: float, r: EvalResult) -> bool:
    phi = _merit(r.cost, r.eq, r.ineq, st.penalty)
    return phi <= st.merit0 + st.config.armijo * alpha * min(st.dmerit, 0.0)


def _tell_line_search(st: OptState, batch: Batch, results, usable, kw: dict) -> OptState:
    cfg = st.config
    alphas = _alphas(cfg, st.ls_round)
    accepted = None
    for j, (a, req) in enumerate(zip(alphas, batch.requests)):
        if not usable[j][0]:
            continue
        r = results[j]
        _update_best(kw, st, req.x, r.cost, r.eq, r.ineq)
        if accepted is None and _acceptable(st, a, r):
            accepted = (j, a, req.x, r)
    full_rejected = st.ls_round == 0 and usable[0][0] and (accepted is None or accepted[0] != 0)
    # without constraints a correction has nothing to correct (its step is the same QP's):
    # skip the extra batch (seen as "soc" rounds in the walking feasibility stage)
    if cfg.second_order_correction and full_rejected and st.n_eq + st.n_ineq > 0:
        # Full step rejected although it could be evaluated (Maratos effect, or curvature of
        # the constraints): re-solve the QP with the constraint values at the trial point,
        # c~ = c(x + s) - Jc s (N&W eq. 18.51), and try that point before backtracking.
        s1 = batch.requests[0].x - st.x
        r1 = results[0]
        q, d_soc, _ = _solve_elastic(st, _qp_data(st), st.penalty, r1.eq - st.jac_eq @ s1,
                                     r1.ineq - st.jac_ineq @ s1)
        kw["qp_iterations"] = st.qp_iterations + q.iterations
        if q.converged:
            fb = {}
            if accepted is not None:
                _, a, xa, ra = accepted
                fb = dict(fb_have=True, fb_alpha=float(a), fb_x=_ro(xa), fb_f=ra.cost,
                          fb_c=_ro(ra.eq), fb_g=_ro(ra.ineq), fb_r=_ro(ra.res))
            else:
                fb = dict(fb_have=False)
            return dataclasses.replace(st, phase="soc", soc_d=_ro(d_soc),
                                       soc_tried=st.soc_tried + 1, **fb, **kw)
    if accepted is not None:
        _, a, xn, r = accepted
        return _accept(st, kw, a, xn, r.cost, r.eq, r.ineq, r.res)
    return _line_search_failed(st, kw)


def _tell_soc(st: OptState, batch: Batch, results, usable, kw: dict) -> OptState:
    xs = batch.requests[0].x
    if usable[0][0]:
        r = results[0]
        _update_best(kw, st, xs, r.cost, r.eq, r.ineq)
        if _acceptable(st, 1.0, r):
            kw["soc_accepted"] = st.soc_accepted + 1
            return _accept(st, kw, 1.0, xs, r.cost, r.eq, r.ineq, r.res)
    if st.fb_have:
        return _accept(st, kw, st.fb_alpha, st.fb_x, st.fb_f, st.fb_c, st.fb_g, st.fb_r)
    return _line_search_failed(dataclasses.replace(st, phase="line_search"), kw)


def _line_search_failed(st: OptState, kw: dict) -> OptState:
    """No acceptable point in this round: next round, else one restart with B reset, else stop.
    On Broyden-updated Jacobians the first failed round sends for fresh finite differences at
    the same x instead (their model is the one that failed, not the point)."""
    cfg = st.config
    if st.broyden_count > 0:
        return dataclasses.replace(st, phase="gradient", ls_round=0, broyden_count=0,
                                   **_fd_fresh(st.n, st.n_eq, st.n_ineq, st.n_res), **kw)
    if st.ls_round + 1 < cfg.line_search_rounds:
        return dataclasses.replace(st, phase="line_search", ls_round=st.ls_round + 1, **kw)
    if not st.b_reset:
        # The quasi-Newton model may be poor: restart from B = hessian_initial * I once.
        # Gauss-Newton: drop the BFGS of the rest and damp x LM_FAIL (a shorter, more
        # gradient-like step), the Levenberg-Marquardt answer to a rejected step.
        if _gauss_newton(st):
            reset = dict(B=_ro(np.zeros((st.n, st.n))),
                         lm=float(min(cfg.lm_max, max(cfg.lm_min, st.lm * LM_FAIL))))
        else:
            reset = dict(B=_ro(cfg.hessian_initial * np.eye(st.n)))
        fresh = dataclasses.replace(st, **reset, b_reset=True, bfgs_updates=0, **kw)
        fresh = _new_direction(fresh)
        return dataclasses.replace(fresh, b_reset=True) if fresh.status == "running" else fresh
    if st.radius > RADIUS_MIN_FRACTION * cfg.max_step:
        # A long solve should not end on one bad linearisation: shrink the box trust region
        # and try again from the same point (the B reset is allowed once more per radius).
        smaller = dataclasses.replace(st, radius=st.radius * RADIUS_SHRINK, b_reset=False, **kw)
        return _new_direction(smaller)
    hint = ("; x is feasible, so this is likely the accuracy limit of the finite-difference "
            "derivatives" if _feasible(st, st.c, st.g) else "")
    return _end(st, "stopped", "line_search",
                f"iteration {st.iteration}: line search found no acceptable point "
                f"({cfg.line_search_rounds} rounds, also after resetting B); "
                f"merit {st.merit0:.6g}, directional derivative {st.dmerit:.3g}, KKT optimality "
                f"{st.kkt_optimality:.3g}{hint}", **kw)
