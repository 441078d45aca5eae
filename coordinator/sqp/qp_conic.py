"""The same dense convex QP as ``qp.solve_qp``, solved by Clarabel (Goulart & Chen 2024,
"Clarabel: An interior-point solver for conic programs with quadratic objectives",
arXiv:2405.12762), a homogeneous-embedding interior-point method with a sparse LDL^T of the
whole KKT system.

Why a second solver: on the paper's problem with its terminal constraints as tolerance bands
(06b_paper_band, iteration 4: 810 steps + 180 band rows, B ~ 1e4 I, Jacobian rows up to 3e3)
the Mehrotra iteration of ``qp.py`` drives the complementarity to 1e-18 while its dual residual
stays at 2e-2 and ends on its iteration limit (200 iterations, 13 s; 1000 iterations, 65 s, an
inexact exit); Clarabel solves the same data in 22 iterations and 0.2 s to a lower objective.

Problem and multiplier signs are those of ``qp.py`` (its module doc). In Clarabel's form
min 1/2 z^T P z + q^T z, K z + s = h, s in cones, the rows are [A; -C; -I_lo; I_hi] with
cones zero(m_e) x nonneg(rest), so its duals map as y = -z_eq, lam = z_C, zl = z_lo, zu = z_hi
(KKT: P z + q + K^T z_dual = 0, against ours H z + q - A^T y - C^T lam - zl + zu = 0).
Clarabel is single-threaded here (QDLDL, the default direct solver), so the same inputs give the
same bits. It is not better everywhere: on the stiff Gauss-Newton boxes of test_qp_stiff (H up
to ~1e11) it ends with InsufficientProgress after 3 iterations, where qp.py converges; so
``solve_qp_clarabel_first`` (the SQP's qp_solver = "clarabel") falls back to qp.py.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .qp import QPResult, _polish, checked_qp, solve_qp

#: Clarabel's statuses that mean a solution (AlmostSolved: met its reduced tolerances, which
#: are 1e-4-ish; the SQP's line search judges such a step like any other, and KKT figures are
#: computed from its multipliers) -- everything else (MaxIterations, NumericalError,
#: InsufficientProgress, infeasible) is a failed QP.
_SOLVED = ("Solved", "AlmostSolved")


def solve_qp_conic(H: np.ndarray, q: np.ndarray, A: np.ndarray, b: np.ndarray,
                   C: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                   tol: float = 1e-10, max_iter: int = 200, polish: bool = True) -> QPResult:
    """``qp.solve_qp`` by Clarabel: same arguments, shapes, signs and result; ``tol`` sets
    Clarabel's absolute and relative gap and feasibility tolerances, ``max_iter`` its limit."""
    import clarabel  # the one place; imported lazily so `import coordinator` stays light

    H, q, A, b, C, d, lo, hi = checked_qp("solve_qp_conic", H, q, A, b, C, d, lo, hi)
    N = q.shape[0]
    me, mi = A.shape[0], C.shape[0]
    hasL, hasU = np.isfinite(lo), np.isfinite(hi)
    iL, iU = np.flatnonzero(hasL), np.flatnonzero(hasU)
    eye = sp.identity(N, format="csr")
    K = sp.vstack([sp.csr_matrix(A), -sp.csr_matrix(C), -eye[iL], eye[iU]], format="csc")
    h = np.concatenate([b, -d, -lo[iL], hi[iU]])
    cones = ([clarabel.ZeroConeT(me)] if me else []) + [clarabel.NonnegativeConeT(mi + iL.size + iU.size)]
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.max_iter = int(max_iter)
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = float(tol)
    P = sp.triu(sp.csc_matrix(H), format="csc")
    sol = clarabel.DefaultSolver(P, q, K, h, cones, s).solve()
    status = str(sol.status)
    z = np.asarray(sol.x, dtype=np.float64)
    zd = np.asarray(sol.z, dtype=np.float64)
    if status not in _SOLVED or z.shape != (N,) or not np.all(np.isfinite(z)) \
            or not np.all(np.isfinite(zd)):
        return QPResult(z=np.nan_to_num(z) if z.shape == (N,) else np.zeros(N), y=np.zeros(me),
                        lam=np.zeros(mi), zl=np.zeros(N), zu=np.zeros(N), converged=False,
                        iterations=int(sol.iterations), message=f"clarabel: {status}")
    y = -zd[:me]
    lam = np.maximum(zd[me:me + mi], 0.0)
    zl = np.zeros(N)
    zu = np.zeros(N)
    zl[iL] = np.maximum(zd[me + mi:me + mi + iL.size], 0.0)
    zu[iU] = np.maximum(zd[me + mi + iL.size:], 0.0)
    res = QPResult(z=z, y=y, lam=lam, zl=zl, zu=zu, converged=True,
                   iterations=int(sol.iterations), message=f"converged (clarabel: {status})")
    if polish:
        slack = C @ z - d
        res = _polish(res, H, q, A, b, C, d, lo, hi, hasL, hasU, np.maximum(slack, 0.0)) or res
    return res


def solve_qp_clarabel_first(H, q, A, b, C, d, lo, hi, tol: float = 1e-10,
                            max_iter: int = 200) -> QPResult:
    """``solve_qp_conic``, and where it fails ``qp.solve_qp`` on the same data (its result,
    the iterations of both, a message naming both outcomes)."""
    r = solve_qp_conic(H, q, A, b, C, d, lo, hi, tol=tol, max_iter=max_iter)
    if r.converged:
        return r
    r2 = solve_qp(H, q, A, b, C, d, lo, hi, tol=tol, max_iter=max_iter)
    return QPResult(z=r2.z, y=r2.y, lam=r2.lam, zl=r2.zl, zu=r2.zu, converged=r2.converged,
                    iterations=r.iterations + r2.iterations,
                    message=f"{r.message}; then the interior-point solver: {r2.message}")
