"""The gradient phase: which perturbations to ask for (forward or central, with retries of a
failed one at other steps), storing their results, and once all are in, the derivatives by
difference quotients, the BFGS update, the next QP direction and the tests after it."""
from __future__ import annotations

import dataclasses

import numpy as np

from model.api import perturb

from . import convergence
from .bfgs import damped_bfgs, gauss_newton, res_grad
from .direction import held_guess, new_direction
from .state import end, ro, update_best
from .types import Batch, OptState, Status


def fd_fresh(n: int, me: int, mi: int, nr: int = 0) -> dict:
    z = np.zeros
    return dict(fd_done=ro(z(n, bool), bool), fd_attempt=ro(z(n, np.int64), np.int64),
                fd_hp=ro(z(n)), fd_hm=ro(z(n)), fd_fp=ro(z(n)), fd_cp=ro(z((n, me))),
                fd_gp=ro(z((n, mi))), fd_fm=ro(z(n)), fd_cm=ro(z((n, me))), fd_gm=ro(z((n, mi))),
                fd_rp=ro(z((n, nr))), fd_rm=ro(z((n, nr))))


def fd_plan(xi: float, li: float, ui: float, h: float, central: bool, attempt: int,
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


def reused_columns(st: OptState) -> np.ndarray:
    """(n,) bool: the variables whose derivative columns this gradient carries over instead of
    perturbing (OptConfig.fd_reuse_held): on a bound the last step left them on (the QP's
    held guess, direction.held_guess) with the Lagrangian gradient pushing against it (a
    positive bound multiplier), between full gradients. Why: in the final walking stage 551 of
    810 controls sit on a bound there (08n, 368 J/m: their perturbations are 551 of a
    gradient's 1063 rollouts) and the QP holds them at it, so their columns only enter through
    the check that they should stay; a full gradient every fd_reuse_held-th time renews them.
    Depends on the state alone, so ask and tell (and a resumed coordinator) agree."""
    k = st.config.fd_reuse_held
    if k <= 0 or not 0 <= st.fd_since_full < k - 1:
        return np.zeros(st.n, dtype=bool)
    lo, hi = held_guess(st, st.n)
    # einsum, not BLAS: the mask decides the batch itself, so its signs must not depend on a
    # BLAS library's threading or kernel choice (ask and tell also run on one BLAS thread)
    lag = (st.grad - np.einsum("ij,i->j", st.jac_eq, st.lam_eq)
           - np.einsum("ij,i->j", st.jac_ineq, st.lam_ineq))
    # only columns taken while the variable already sat on its bound (fd_col_held): a column
    # from before it got there is from a far point (tests/unit/test_fd_reuse.py: reusing those
    # took 15 iterations against 10)
    return ((lo & (lag > 0.0)) | (hi & (lag < 0.0))) & st.fd_col_held


def _on_bound(st: OptState) -> np.ndarray:
    """(n,) bool: on a bound that the last step left it on (direction.held_guess)."""
    lo, hi = held_guess(st, st.n)
    return lo | hi


def gradient_plan(st: OptState) -> list[tuple[int, float, float | None]]:
    cfg = st.config
    out = []
    for i in np.flatnonzero(~st.fd_done & ~reused_columns(st)).tolist():
        plan = fd_plan(float(st.x[i]), float(st.lower[i]), float(st.upper[i]), cfg.fd_step,
                        cfg.central, int(st.fd_attempt[i]), cfg.fd_max_retries)
        assert plan is not None  # exhausted variables end the run in tell
        out.append((i, plan[0], plan[1]))
    return out


def tell_gradient(st: OptState, batch: Batch, results, usable, kw: dict) -> OptState:
    k = 0
    if not st.have_base:
        ok, why = usable[0]
        if not ok:
            return end(st, Status.FAILED, "base_failed",
                        f"evaluation of x at iteration {st.iteration} failed: {why}", **kw)
        r = results[0]
        kw.update(have_base=True, f=r.cost, c=ro(r.eq), g=ro(r.ineq), r=ro(r.res))
        update_best(kw, st, st.x, r.cost, r.eq, r.ineq)
        k = 1
    done = np.array(st.fd_done)
    attempt = np.array(st.fd_attempt)
    hp, hm, fp, fm = (np.array(a) for a in (st.fd_hp, st.fd_hm, st.fd_fp, st.fd_fm))
    cp, cm, gp, gm = (np.array(a) for a in (st.fd_cp, st.fd_cm, st.fd_gp, st.fd_gm))
    rp_, rm_ = np.array(st.fd_rp), np.array(st.fd_rm)
    exhausted = []
    for i, sp, sm in gradient_plan(st):
        idx = [k] if sm is None else [k, k + 1]
        k += len(idx)
        bad = [usable[j][1] for j in idx if not usable[j][0]]
        if bad:
            attempt[i] += 1
            if fd_plan(float(st.x[i]), float(st.lower[i]), float(st.upper[i]), st.config.fd_step,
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
    kw.update(fd_done=ro(done, bool), fd_attempt=ro(attempt, np.int64), fd_hp=ro(hp),
              fd_hm=ro(hm), fd_fp=ro(fp), fd_fm=ro(fm), fd_cp=ro(cp), fd_cm=ro(cm),
              fd_gp=ro(gp), fd_gm=ro(gm), fd_rp=ro(rp_), fd_rm=ro(rm_))
    if exhausted:
        names = ", ".join(f"x[{i}] ({why})" for i, why in exhausted[:5])
        more = f" and {len(exhausted) - 5} more" if len(exhausted) > 5 else ""
        return end(st, Status.FAILED, "gradient_failed",
                    f"iteration {st.iteration}: finite difference failed for every step tried "
                    f"at {names}{more}", **kw)
    st = dataclasses.replace(st, **kw)
    if not np.all(done | reused_columns(st)):
        return st  # ask() now returns the retries
    return complete_gradient(st)


def exact_residual_gradient(st: OptState, grad: np.ndarray, den: np.ndarray, r0: np.ndarray,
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


def complete_gradient(st: OptState) -> OptState:
    """All perturbations are in: derivatives, BFGS update, QP step, then the tests of
    ``convergence.after_gradient``."""
    cfg = st.config
    central = st.fd_hm != 0.0
    reuse = reused_columns(st)
    den = np.where(reuse, 1.0, np.where(central, st.fd_hp - st.fd_hm, st.fd_hp))
    f0 = np.where(central, st.fd_fm, st.f)
    grad = (st.fd_fp - f0) / den
    c0 = np.where(central[:, None], st.fd_cm, st.c[None, :])
    g0 = np.where(central[:, None], st.fd_gm, st.g[None, :])
    jac_eq = ((st.fd_cp - c0) / den[:, None]).T.copy()
    jac_ineq = ((st.fd_gp - g0) / den[:, None]).T.copy()
    r0 = np.where(central[:, None], st.fd_rm, st.r[None, :])
    jac_res = ((st.fd_rp - r0) / den[:, None]).T.copy()
    if reuse.any():  # the columns not perturbed: those of the derivatives at hand
        grad = np.where(reuse, st.grad, grad)
        for new_j, old_j in ((jac_eq, st.jac_eq), (jac_ineq, st.jac_ineq), (jac_res, st.jac_res)):
            new_j[:, reuse] = old_j[:, reuse]
    B = np.array(st.B)
    updates = st.bfgs_updates
    gn = gauss_newton(st)
    if gn and st.n_res:
        grad = exact_residual_gradient(st, grad, den, r0, jac_res)
    if st.have_prev and (not gn or cfg.gn_bfgs_rest):
        # Gauss-Newton: B models only the rest of the Lagrangian, so the residual term's
        # gradient is taken out of y (it is in the Hessian exactly, as 2 w J_r^T J_r).
        rest = grad - res_grad(st, jac_res, st.r) if gn else grad
        # the multipliers lag_grad_prev was taken with (bfgs: the anchor's, which are st.lam
        # unless Broyden steps came between; gauss_newton keeps the latest QP's, as it did)
        lam_e, lam_i = (st.lam_eq, st.lam_ineq) if gn else (st.lam_prev_eq, st.lam_prev_ineq)
        y = rest - jac_eq.T @ lam_e - jac_ineq.T @ lam_i - st.lag_grad_prev
        B, did = damped_bfgs(B, st.s_prev, y, cfg.bfgs_damping,
                             first=(updates == 0 and cfg.bfgs_scaling == "shanno_phua"))
        updates += int(did)
    st = dataclasses.replace(st, grad=ro(grad), jac_eq=ro(jac_eq), jac_ineq=ro(jac_ineq),
                             jac_res=ro(jac_res), B=ro(B), bfgs_updates=updates, b_reset=False,
                             broyden_count=0, fd_since_full=st.fd_since_full + 1 if reuse.any() else 0,
                             fd_col_held=ro(reuse | _on_bound(st), bool))
    return convergence.after_gradient(new_direction(st))
