"""The QP with a predicted set of variables held at their bounds: solve for the others, then
check the held ones' multipliers in the FULL problem's KKT conditions; a wrong guess is
released and the smaller QP solved again, and the full QP is the last resort. A convex QP's
KKT conditions are sufficient, so an accepted answer solves the full QP (to the solver's
tolerance), with fewer variables in the dense factorization.

Why: in the final walking stages (08g/08j, Broyden steps) the coordinator's tell took as much
CPU as all the workers' rollouts (08j: 0.17 h against 0.23 h), almost all of it one dense
Clarabel solve per step (810 steps + 180 slacks, ~20 interior-point iterations of ~0.12 s);
about 290 of the 810 controls sit at their lower bound 0 with the cost pushing them down, and
the step keeps them there.

Signs are those of ``qp.solve_qp``: H z + q - A^T y - C^T lam - zl + zu = 0, so for a variable
held at its lower bound zl = (H z + q - A^T y - C^T lam)_i must be >= 0, at its upper bound
zu = -(...)_i >= 0.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .qp import QPResult

#: rounds of releasing wrongly held variables before the full QP is solved instead
ROUNDS = 3


def solve_held_first(solver, H, q, A, b, C, d, lo, hi, hold_lo, hold_hi, tol: float,
                     max_iter: int) -> QPResult:
    """``solver`` (``qp.solve_qp`` or ``qp_conic.solve_qp_clarabel_first``, same arguments) on
    the QP with z_i = lo_i for hold_lo (N,) bool and z_i = hi_i for hold_hi, then the full KKT
    check; variables whose multiplier has the wrong sign (beyond tol x (1 + max |q|)) are
    released, up to ROUNDS times; then the full QP. Returns a QPResult of the full problem
    (z, zl, zu of size N; the held variables' multipliers from the KKT residual);
    ``iterations`` counts every solve, ``message`` says how many were held."""
    N = q.shape[0]
    hold_lo = np.asarray(hold_lo, dtype=bool) & np.isfinite(lo)
    hold_hi = np.asarray(hold_hi, dtype=bool) & np.isfinite(hi) & ~hold_lo
    eps = max(float(tol), 1e-12) * (1.0 + float(np.max(np.abs(q), initial=0.0)))
    its = 0
    for _ in range(ROUNDS):
        held = hold_lo | hold_hi
        if not held.any():
            break
        free = ~held
        z_held = np.where(hold_lo, lo, hi)[held]
        r = solver(H[np.ix_(free, free)], q[free] + H[np.ix_(free, held)] @ z_held,
                   A[:, free], b - A[:, held] @ z_held, C[:, free], d - C[:, held] @ z_held,
                   lo[free], hi[free], tol=tol, max_iter=max_iter)
        its += r.iterations
        if not r.converged:
            break
        z = np.empty(N)
        z[free], z[held] = r.z, z_held
        g = H @ z + q - A.T @ r.y - C.T @ r.lam  # = zl - zu of the full problem
        wrong_lo, wrong_hi = hold_lo & (g < -eps), hold_hi & (g > eps)
        if not (wrong_lo.any() or wrong_hi.any()):
            zl, zu = np.zeros(N), np.zeros(N)
            zl[free], zu[free] = r.zl, r.zu
            zl[hold_lo] = np.maximum(g[hold_lo], 0.0)
            zu[hold_hi] = np.maximum(-g[hold_hi], 0.0)
            return QPResult(z=z, y=r.y, lam=r.lam, zl=zl, zu=zu, converged=True, iterations=its,
                            message=f"{r.message}; {int(held.sum())} of {N} held at their bounds")
        hold_lo, hold_hi = hold_lo & ~wrong_lo, hold_hi & ~wrong_hi
    r = solver(H, q, A, b, C, d, lo, hi, tol=tol, max_iter=max_iter)
    return dataclasses.replace(r, iterations=r.iterations + its,
                               message=f"{r.message} (full QP; holding bounds did not settle)")


__all__ = ["solve_held_first", "ROUNDS"]
