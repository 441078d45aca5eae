"""The QP's Hessian: the damped BFGS model of the Lagrangian's (Powell 1978; N&W procedure
18.2), or for hessian "gauss_newton" 2 w J_r^T J_r of the residuals plus BFGS of the rest plus
Levenberg-Marquardt damping lm I, with lm's schedule."""
from __future__ import annotations

import numpy as np

from .types import OptState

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


def gauss_newton(st: OptState) -> bool:
    return st.config.hessian == "gauss_newton"


def res_grad(st: OptState, jac_res: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Gradient of the least-squares part res_weight r^T r: 2 w J_r^T r (n,)."""
    return 2.0 * st.res_weight * (jac_res.T @ r)


def hessian(st: OptState) -> np.ndarray:
    """The QP's Hessian: B (BFGS), or for Gauss-Newton 2 w J_r^T J_r + B_rest + lm I
    (Levenberg 1944 / Marquardt 1963 damping; N&W 2006 section 10.3)."""
    if not gauss_newton(st):
        return st.B
    H = 2.0 * st.res_weight * (st.jac_res.T @ st.jac_res)
    if st.config.gn_bfgs_rest:
        H = H + st.B
    H[np.diag_indices_from(H)] += st.lm
    return 0.5 * (H + H.T)


def damped_bfgs(B: np.ndarray, s: np.ndarray, y: np.ndarray, theta: float,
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


def lm_after_step(st: OptState, alpha: float) -> float:
    """lm after a step accepted at ``alpha``: / LM_DECREASE after a full step, x LM_INCREASE
    after one accepted only below LM_KEEP_ALPHA on fresh finite differences, else kept (a
    fair step, or one on Broyden updates: their model, not lm, was off); within [lm_min, lm_max]."""
    cfg = st.config
    if alpha == 1.0:
        lm = st.lm / LM_DECREASE
    elif alpha < LM_KEEP_ALPHA and st.broyden_count == 0:
        lm = st.lm * LM_INCREASE
    else:
        lm = st.lm
    return float(min(cfg.lm_max, max(cfg.lm_min, lm)))


def lm_after_failure(st: OptState) -> float:
    """lm after a line search that found nothing: x LM_FAIL (a shorter, more gradient-like
    step), within [lm_min, lm_max]."""
    cfg = st.config
    return float(min(cfg.lm_max, max(cfg.lm_min, st.lm * LM_FAIL)))
