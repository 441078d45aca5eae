"""State primitives every phase handler uses: read-only copies, the feasibility measures the
success rule is judged with, the L1 merit, ending a run, keeping the best point.

Every function here is pure: it takes an ``OptState`` and returns a new one or plain values;
``kw`` dicts collect field updates for ``dataclasses.replace``.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .types import OptState, Phase, Status


def ro(a, dtype=np.float64) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


def max_violation(c: np.ndarray, g: np.ndarray) -> float:
    return max(float(np.max(np.abs(c), initial=0.0)), float(np.max(-g, initial=0.0)), 0.0)


def feas_ratio(st: OptState, c: np.ndarray, g: np.ndarray) -> float:
    """max over max_i |c_i| / eq_tol_i (|c_i| / tol_feasibility without eq_tol) and
    max(0, -g_j) / tol_feasibility: <= 1 means feasible for convergence, in any units."""
    tol = st.config.tol_feasibility
    if st.eq_tol.size:
        ce = float(np.max(np.abs(c) / st.eq_tol, initial=0.0))
    else:
        ce = float(np.max(np.abs(c), initial=0.0)) / tol
    return max(ce, float(np.max(-g, initial=0.0)) / tol, 0.0)


def feasible(st: OptState, c: np.ndarray, g: np.ndarray) -> bool:
    """Feasible for convergence (and for the best point). Without eq_tol this is exactly the
    comparison used before eq_tol existed (max violation <= tol_feasibility), so those runs
    keep their bits; with it, every |c_i| <= eq_tol_i and max(0, -g) <= tol_feasibility."""
    if not st.eq_tol.size:
        return max_violation(c, g) <= st.config.tol_feasibility
    return feas_ratio(st, c, g) <= 1.0


def rel(value: float, scale: float) -> float:
    """value / |scale| for the relative stationarity tests (0/0 = 0, x/0 = inf)."""
    scale = abs(scale)
    if scale > 0:
        return value / scale
    return 0.0 if value == 0 else np.inf


def viol1(c: np.ndarray, g: np.ndarray) -> float:
    return float(np.sum(np.abs(c)) + np.sum(np.maximum(0.0, -g)))


def merit(f: float, c: np.ndarray, g: np.ndarray, nu: float) -> float:
    return f + nu * viol1(c, g)


def end(st: OptState, status: Status, reason: str, message: str, **kw) -> OptState:
    """The run ends here: ``status`` for ``reason`` (a STATIONARITY_TESTS name when converged)."""
    return dataclasses.replace(st, status=status, reason=reason, message=message, phase=Phase.DONE, **kw)


def update_best(kw: dict, st: OptState, x, f: float, c, g) -> None:
    """Keep the best point seen: feasible (``feasible``) with lowest cost, else least
    violation (the feasibility ratio with eq_tol, the max violation without)."""
    v = max_violation(c, g)
    q = feas_ratio(st, c, g)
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
    kw.update(have_best=True, best_x=ro(x), best_cost=float(f), best_violation=v, best_feas=q)
