"""The line-search and second-order-correction phases: trial points of a round, the Armijo
test on the L1 merit, accepting a point (history, BFGS data, the Levenberg-Marquardt update,
the trust radius), and what a failed round does (next round, B reset, smaller trust box,
stop)."""
from __future__ import annotations

import dataclasses

import numpy as np

from . import convergence, poll, restoration
from .bfgs import gauss_newton, lm_after_failure, lm_after_step, res_grad
from .direction import broyden_direction, broyden_update, new_direction, qp_data, solve_elastic
from .fd import fd_fresh
from .state import end, feas_ratio, feasible, max_violation, merit, ro, update_best
from .types import Batch, EvalResult, OptConfig, OptState, Phase, Status

#: Box trust radius adaptation (max_step > 0 only): quarter it when a line search fails even
#: after a B reset, double it back (up to max_step) after a full step; give up below
#: RADIUS_MIN_FRACTION * max_step. Conventional trust-region factors (Nocedal & Wright 2006,
#: Algorithm 4.1 uses 1/4 and 2).
RADIUS_SHRINK = 0.25
RADIUS_GROW = 2.0
RADIUS_MIN_FRACTION = 1e-3


def alphas(cfg: OptConfig, rnd: int) -> tuple[float, ...]:
    factor = (cfg.line_search_alphas[-1] * 0.5) ** rnd
    return tuple(a * factor for a in cfg.line_search_alphas)


def trial_point(st: OptState, alpha: float) -> np.ndarray:
    return np.clip(st.x + alpha * st.d, st.lower, st.upper)


def soc_point(st: OptState) -> np.ndarray:
    return np.clip(st.x + st.soc_d, st.lower, st.upper)


def acceptable(st: OptState, alpha: float, r: EvalResult) -> bool:
    phi = merit(r.cost, r.eq, r.ineq, st.penalty)
    return phi <= st.merit0 + st.config.armijo * alpha * min(st.dmerit, 0.0)


def accept(st: OptState, kw: dict, alpha: float, xn: np.ndarray, f: float, c, g, r) -> OptState:
    """Move to xn (values f, c, g, residuals r known): BFGS data, history row, next gradient
    phase; Gauss-Newton: lm by ``bfgs.lm_after_step``; then the tests of
    ``convergence.after_step``, and on Broyden updates the next direction at once."""
    cfg = st.config
    step = xn - st.x
    grad = st.grad - res_grad(st, st.jac_res, st.r) if gauss_newton(st) else st.grad
    if not gauss_newton(st) and st.broyden_count > 0:
        # bfgs on Broyden derivatives: the pair for the next update runs from the anchor (the
        # last fresh gradient) to the next fresh one; a Broyden "gradient" would put its error in y
        s_pair, lag_prev = st.s_prev + step, st.lag_grad_prev
        lam_prev = (st.lam_prev_eq, st.lam_prev_ineq)
    else:
        s_pair = step
        lag_prev = grad - st.jac_eq.T @ st.lam_eq - st.jac_ineq.T @ st.lam_ineq
        lam_prev = (st.lam_eq, st.lam_ineq)
    if gauss_newton(st):
        kw["lm"] = lm_after_step(st, alpha)
    elif st.broyden_count == 0 and alpha < cfg.bfgs_reset_below:
        # The model B predicted so poorly on fresh derivatives that only a short piece of its
        # step was acceptable: restart it (its pair for the next update still runs from here).
        # Measured on 08q (365.7 J/m, B's diagonal grown from 1e4 to a median 1.3e6, max
        # 2.8e10): the step of the learned B was accepted at alpha 1/64 and gained 5e-5 J/m in
        # 41 rollouts; from the same gradient, B = 1e4 I gave a full step of 1e-3 and 0.06 J/m
        # in 19 (cosine between the two directions 0.12). This step's pair still updates the new
        # B at the next gradient.
        kw.update(B=ro(cfg.hessian_initial * np.eye(st.n)), bfgs_updates=0)
    sn = float(np.max(np.abs(step), initial=0.0))
    it = st.iteration + 1
    row = np.array([[it, f, max_violation(c, g), sn, alpha]])
    history = np.vstack([st.history, row])
    feas = np.append(st.history_feas, feas_ratio(st, c, g))
    w = cfg.stall_window
    stall_range = float(np.ptp(history[-w:, 1])) if 0 < w <= len(history) else np.nan
    kw.update(history_feas=ro(feas), stall_range=stall_range)
    kw.update(x=ro(xn), have_base=True, f=float(f), c=ro(c), g=ro(g), r=ro(r), repairs=0,
              have_prev=True, s_prev=ro(s_pair), lag_grad_prev=ro(lag_prev), lam_prev_eq=lam_prev[0],
              lam_prev_ineq=lam_prev[1], iteration=it,
              phase=Phase.GRADIENT, ls_round=0, last_step_norm=sn, last_alpha=float(alpha),
              fb_have=False, history=ro(history),
              **fd_fresh(st.n, st.n_eq, st.n_ineq, st.n_res))
    if alpha == 1.0 and 0 < st.radius < cfg.max_step:
        kw["radius"] = min(cfg.max_step, st.radius * RADIUS_GROW)  # the model was trusted: widen
    elif cfg.radius_to_step and st.radius > 0 and alpha < RADIUS_SHRINK:
        # Only a short step along d was acceptable: the linear model holds at that distance,
        # not at the QP's. Next QP inside a box of twice the step taken (N&W Algorithm 4.1:
        # shrink to a fraction of the step when the model predicted poorly), so that it picks
        # the best direction there instead of a long one cut back by alpha (06i: alpha 1/128
        # on every iteration, |d| 2.5e-2, steps 2e-4).
        # radius_keep > 0: at most that much smaller (08g: the first step after each gradient
        # crossed the curvature limit at alpha 1/32, the box fell to 2.5e-5 from 8e-4 and took
        # four full steps to regrow, where the gains are)
        kw["radius"] = max(RADIUS_MIN_FRACTION * cfg.max_step, min(st.radius, max(2.0 * sn, cfg.radius_keep * st.radius)))
    new = dataclasses.replace(st, **kw)
    ended = convergence.after_step(new, c, g, r)
    if ended is not None:
        return ended
    # the limit is judged on what comes next (a Broyden step's direction, else a gradient),
    # which a stopped state keeps, so that extending it continues exactly there
    return convergence.at_limit(broyden_direction(st, new) if st.broyden_count < cfg.broyden_steps else new)


def tell_line_search(st: OptState, batch: Batch, results, usable, kw: dict) -> OptState:
    cfg = st.config
    if restoration.active(st):
        return _tell_feasible(st, batch, results, usable, kw)
    accepted = None
    for j, (a, req) in enumerate(zip(alphas(cfg, st.ls_round), batch.requests)):
        if not usable[j][0]:
            continue
        r = results[j]
        update_best(kw, st, req.x, r.cost, r.eq, r.ineq)
        if accepted is None and acceptable(st, a, r):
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
        q, d_soc, _ = solve_elastic(st, qp_data(st), st.penalty, r1.eq - st.jac_eq @ s1,
                                     r1.ineq - st.jac_ineq @ s1)
        kw["qp_iterations"] = st.qp_iterations + q.iterations
        if q.converged:
            fb = {}
            if accepted is not None:
                _, a, xa, ra = accepted
                fb = dict(fb_have=True, fb_alpha=float(a), fb_x=ro(xa), fb_f=ra.cost,
                          fb_c=ro(ra.eq), fb_g=ro(ra.ineq), fb_r=ro(ra.res))
            else:
                fb = dict(fb_have=False)
            return dataclasses.replace(st, phase=Phase.SOC, soc_d=ro(d_soc),
                                       soc_tried=st.soc_tried + 1, **fb, **kw)
    if accepted is not None:
        _, a, xn, r = accepted
        return accept(st, kw, a, xn, r.cost, r.eq, r.ineq, r.res)
    shortest = [(req.x, results[j]) for j, req in enumerate(batch.requests) if usable[j][0]]
    return line_search_failed(st, kw, shortest[-1] if shortest else None)


def _tell_feasible(st: OptState, batch: Batch, results, usable, kw: dict) -> OptState:
    """The feasible line search's first batch (restoration.py): the first trial point that is
    already acceptable, else corrections of the evaluable ones."""
    cands = []
    for j, (a, req) in enumerate(zip(alphas(st.config, st.ls_round), batch.requests)):
        if not usable[j][0]:
            continue
        r = results[j]
        update_best(kw, st, req.x, r.cost, r.eq, r.ineq)
        if restoration.acceptable(st, a, r.cost, r.eq, r.ineq):
            return accept(st, kw, a, req.x, r.cost, r.eq, r.ineq, r.res)
        cands.append((a, req.x, r))
    if cands:
        return restoration.start(st, kw, cands)
    return line_search_failed(st, kw)


def tell_soc(st: OptState, batch: Batch, results, usable, kw: dict) -> OptState:
    xs = batch.requests[0].x
    if usable[0][0]:
        r = results[0]
        update_best(kw, st, xs, r.cost, r.eq, r.ineq)
        if acceptable(st, 1.0, r):
            kw["soc_accepted"] = st.soc_accepted + 1
            return accept(st, kw, 1.0, xs, r.cost, r.eq, r.ineq, r.res)
    if st.fb_have:
        return accept(st, kw, st.fb_alpha, st.fb_x, st.fb_f, st.fb_c, st.fb_g, st.fb_r)
    return line_search_failed(dataclasses.replace(st, phase=Phase.LINE_SEARCH), kw)


def secant_repair(st: OptState, kw: dict, trial) -> OptState:
    """The derivatives corrected along the trial step s = x_t - x by Broyden's rank-one update
    (J + (dF - J s) s^T / s^T s for each constraint Jacobian, the same for grad with the cost
    change), then a new QP step from the same x with the same B, as round 0.

    Why: at 06h's end (349.6 J/m) the cost fell along the QP step as predicted (93 %) but the
    band constraints grew linearly, 6 rad per unit step where the finite-difference Jacobian
    said ~0: the step lies in the Jacobian's near-null space, where its 0.1-0.7 % error
    (measured along random directions) is all there is. The failed trial measured the true
    change along s, so the next QP knows it."""
    xt, r = trial
    s = np.asarray(xt) - st.x
    if not float(s @ s) > 0.0:
        return line_search_failed(st, kw)
    fixed = dataclasses.replace(
        st, jac_eq=broyden_update(st.jac_eq, s, r.eq - st.c),
        jac_ineq=broyden_update(st.jac_ineq, s, r.ineq - st.g),
        grad=broyden_update(st.grad[None, :], s, np.array([r.cost - st.f]))[0],
        repairs=st.repairs + 1, **kw)
    return new_direction(fixed)


def line_search_failed(st: OptState, kw: dict, trial=None) -> OptState:
    """No acceptable point in this round: a secant repair of the derivatives along the
    shortest evaluable trial step (``secant_repair``, while OptConfig.secant_repairs allows),
    else the next round, else one restart with B reset, else stop. On Broyden-updated Jacobians
    the first failed round sends for fresh finite differences at the same x instead (their
    model is the one that failed, not the point)."""
    cfg = st.config
    if st.broyden_count > 0:
        return dataclasses.replace(st, phase=Phase.GRADIENT, ls_round=0, broyden_count=0,
                                   **fd_fresh(st.n, st.n_eq, st.n_ineq, st.n_res), **kw)
    if trial is not None and st.repairs < cfg.secant_repairs and not gauss_newton(st):
        return secant_repair(st, kw, trial)
    if st.ls_round + 1 < cfg.line_search_rounds:
        return dataclasses.replace(st, phase=Phase.LINE_SEARCH, ls_round=st.ls_round + 1, **kw)
    if not st.b_reset:
        # The quasi-Newton model may be poor: restart from B = hessian_initial * I once.
        # Gauss-Newton: drop the BFGS of the rest and damp x LM_FAIL (a shorter, more
        # gradient-like step), the Levenberg-Marquardt answer to a rejected step.
        if gauss_newton(st):
            reset = dict(B=ro(np.zeros((st.n, st.n))), lm=lm_after_failure(st))
        else:
            reset = dict(B=ro(cfg.hessian_initial * np.eye(st.n)))
        fresh = dataclasses.replace(st, **reset, b_reset=True, bfgs_updates=0, **kw)
        fresh = new_direction(fresh)
        return dataclasses.replace(fresh, b_reset=True) if fresh.status == Status.RUNNING else fresh
    if st.radius > RADIUS_MIN_FRACTION * cfg.max_step:
        # A long solve should not end on one bad linearisation: shrink the box trust region
        # and try again from the same point (the B reset is allowed once more per radius).
        smaller = dataclasses.replace(st, radius=st.radius * RADIUS_SHRINK, b_reset=False, **kw)
        return new_direction(smaller)
    if cfg.poll_directions > 0 and feasible(st, st.c, st.g):
        return poll.start(st, kw)  # a derivative-free test of the point instead of a stop
    hint = ("; x is feasible, so this is likely the accuracy limit of the finite-difference "
            "derivatives" if feasible(st, st.c, st.g) else "")
    return end(st, Status.STOPPED, "line_search",
                f"iteration {st.iteration}: line search found no acceptable point "
                f"({cfg.line_search_rounds} rounds, also after resetting B); "
                f"merit {st.merit0:.6g}, directional derivative {st.dmerit:.3g}, KKT optimality "
                f"{st.kkt_optimality:.3g}{hint}", **kw)
