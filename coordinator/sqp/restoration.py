"""Feasible line search: trial points pulled back onto the constraints before they are judged
(OptConfig.restoration_steps > 0; problems with per-equality tolerances only).

Why: at a feasible point of the paper's problem (06e, 360 J/m, |c_i| <= 4e-5 of the
tolerances) the L1-merit line search rejected every step, although the tangent direction
-P grad (P: projector onto the null space of the constraint Jacobian) gives real descent: a
step of 3e-3 lowered the cost by 3.1 J/m and left the constraints at 4.9 tolerances; three
minimum-norm corrections dx = -J^+ c(x) with the same Jacobian brought them to 0.06
tolerances at the same cost gain (/tmp probe, 2026-12-16). The merit, with nu ~1e3 J/m per
constraint unit, priced those 0.06 tolerances above the gain. This is the restoration step of
feasible-direction methods (generalised reduced gradient: Lasdon, Waren, Jain & Ratner 1978,
ACM TOMS 4:34; the same idea as SQP's second-order correction, iterated).

A round: the trial points x + alpha d of the line search (its batch, as before) are judged by
``acceptable``: feasible to ``restoration_target`` (the feasibility ratio, 1 = the tolerances)
and the Lagrangian f - lam^T c below its value at x by the Armijo fraction of its predicted
change. If none is, each evaluable trial
point gets a correction dx = -J^+ c (lstsq minimum norm, J the Jacobian at x, clipped into the
bounds), all in one batch (phase "restore"), up to ``restoration_steps`` times; the first
acceptable point in the order of the alphas is taken. Otherwise the line search goes on as
when a round fails (smaller alphas, B reset, smaller trust box). So every accepted iterate is
feasible and the stall test (cost range over feasible iterates) can judge stationarity.
Used only while x itself meets restoration_target; else the L1-merit search runs as before.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .state import feas_ratio, ro, update_best
from .types import EvalResult, OptState, Phase


def active(st: OptState) -> bool:
    """Whether this line search restores: configured, tolerances known, x feasible enough."""
    cfg = st.config
    return (cfg.restoration_steps > 0 and st.eq_tol.size > 0
            and feas_ratio(st, st.c, st.g) <= cfg.restoration_target)


def multipliers(st: OptState) -> np.ndarray:
    """(n_eq,) least-squares multipliers argmin |grad - J^T lam| at x (not the QP's, which
    also carry the trust box: up to 1.3e5 against 672 at 06d's end)."""
    return np.linalg.lstsq(st.jac_eq.T, st.grad, rcond=None)[0]


def acceptable(st: OptState, alpha: float, f: float, c, g) -> bool:
    """Feasible to restoration_target, and the Lagrangian f - lam^T c (lam: ``multipliers``)
    lower by the Armijo fraction of its predicted change along d. Why the Lagrangian and not
    f: between two points that are both within the tolerances the cost still moves with the
    constraint values by ~lam^T dc; on a circle that is the whole difference near the optimum
    (tests/unit/test_restoration.py), and comparing f alone rejects every step back onto the
    constraint."""
    cfg = st.config
    if feas_ratio(st, c, g) > cfg.restoration_target:
        return False
    lam = multipliers(st)
    pred = float((st.grad - st.jac_eq.T @ lam) @ st.d)
    return f - float(lam @ c) <= st.f - float(lam @ st.c) + cfg.armijo * alpha * min(pred, 0.0)


def corrected(st: OptState, x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """x - J^+ c (minimum-norm least squares with the Jacobian at st.x), inside the bounds."""
    dx = np.linalg.lstsq(st.jac_eq, c, rcond=None)[0]
    return np.clip(x - dx, st.lower, st.upper)


def points(st: OptState) -> list[np.ndarray]:
    """The corrected points of the candidates in st.rs_* (phase "restore"), in order."""
    return [corrected(st, st.rs_x[j], st.rs_c[j]) for j in range(st.rs_alpha.size)]


def start(st: OptState, kw: dict, cands: list[tuple[float, np.ndarray, EvalResult]]) -> OptState:
    """Phase "restore" for the evaluable trial points (alpha, x, result) of a failed round."""
    k = len(cands)

    def rows(vals, width):
        return ro(np.array(vals, dtype=np.float64).reshape(k, width))
    return dataclasses.replace(
        st, phase=Phase.RESTORE, rs_step=0,
        rs_alpha=ro(np.array([a for a, _, _ in cands], dtype=np.float64)),
        rs_x=rows([x for _, x, _ in cands], st.n),
        rs_f=ro(np.array([r.cost for _, _, r in cands], dtype=np.float64)),
        rs_c=rows([r.eq for _, _, r in cands], st.n_eq),
        rs_g=rows([r.ineq for _, _, r in cands], st.n_ineq),
        rs_r=rows([r.res for _, _, r in cands], st.n_res), **kw)


def tell(st: OptState, batch, results, usable, kw: dict, accept, failed) -> OptState:
    """Results of the corrected points: accept the first acceptable one (``accept(st, kw,
    alpha, x, f, c, g, r)``), else another correction, else ``failed(st, kw)`` (the line
    search's failed round)."""
    cands = []
    for j, req in enumerate(batch.requests):
        if not usable[j][0]:
            continue  # a blown-up correction drops out of this round
        r, a = results[j], float(st.rs_alpha[j])
        update_best(kw, st, req.x, r.cost, r.eq, r.ineq)
        cands.append((a, req.x, r))
    for a, x, r in cands:
        if acceptable(st, a, r.cost, r.eq, r.ineq):
            done = dataclasses.replace(st, phase=Phase.LINE_SEARCH)
            return accept(done, kw, a, x, r.cost, r.eq, r.ineq, r.res)
    if cands and st.rs_step + 1 < st.config.restoration_steps:
        nxt = start(st, {}, cands)
        return dataclasses.replace(nxt, rs_step=st.rs_step + 1, **kw)
    return failed(dataclasses.replace(st, phase=Phase.LINE_SEARCH), kw)
