"""Dense convex QP by a primal-dual interior-point method (Mehrotra predictor-corrector).

Solves   min  q^T z + 1/2 z^T H z
         s.t. A z = b,  C z >= d,  lo <= z <= hi

Symbols (shapes): N variables, m_e equalities, m_i inequalities.
  H (N, N) symmetric positive semidefinite; q (N,); A (m_e, N) of full row rank; b (m_e,);
  C (m_i, N); d (m_i,); lo, hi (N,) (may be -inf / +inf; every variable without any bound
  must have positive curvature in H).
Multipliers (sign convention of the Lagrangian  q^T z + 1/2 z^T H z - y^T (A z - b)
  - lam^T (C z - d) - zl^T (z - lo) - zu^T (hi - z)):
  y (m_e,) free; lam (m_i,) >= 0; zl, zu (N,) >= 0, zero where the bound is infinite.

The method is the standard one of Mehrotra (1992, SIAM J. Optim. 2:575) as presented by
Nocedal & Wright, Numerical Optimization (2006), section 16.6 (algorithm 16.4), with the
inequality slack s (C z - s = d) kept as a variable and the bound slacks z - lo, hi - z kept
implicit (z stays strictly inside its bounds). Each iteration factors the reduced matrix
M = H + diag(zl/(z-lo) + zu/(hi-z)) + C^T diag(lam/s) C once (Cholesky) and the Schur
complement A M^-1 A^T once. Everything is dense, sequential and free of randomness, so the same
inputs give the same bits.
"""
from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import threading
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

_BLAS_LOCK = threading.RLock()
_BLAS_CONTROLS: list | None = None


def _blas_controls() -> list:
    """(get, set) thread-count functions of every OpenBLAS loaded in this process (numpy's and
    scipy's wheels each bundle one); [] where they cannot be found (non-Linux, other BLAS)."""
    global _BLAS_CONTROLS
    if _BLAS_CONTROLS is None:
        found = []
        try:
            with open("/proc/self/maps") as fh:
                paths = sorted({ln.split()[-1] for ln in fh
                                if "openblas" in ln.lower() and ln.split()[-1].startswith("/")})
        except OSError:
            paths = []
        for path in paths:
            try:
                lib = ctypes.CDLL(path)
            except OSError:
                continue
            for pattern in ("scipy_openblas_{}_num_threads64_", "scipy_openblas_{}_num_threads",
                            "openblas_{}_num_threads64_", "openblas_{}_num_threads"):
                try:
                    get, put = getattr(lib, pattern.format("get")), getattr(lib, pattern.format("set"))
                except AttributeError:
                    continue
                get.restype, get.argtypes = ctypes.c_int, []
                put.restype, put.argtypes = None, [ctypes.c_int]
                found.append((get, put))
                break
        _BLAS_CONTROLS = found
    return _BLAS_CONTROLS


@contextlib.contextmanager
def blas_single_thread():
    """Run the block with one OpenBLAS thread, then restore the previous counts.

    Why: multi-threaded OpenBLAS (dgemm/dpotrf at n ~ 1000) gives results whose last bits
    depend on the thread count (measured here: 810 variables, 1 vs 2 threads, different x after
    3 SQP iterations), and on a loaded 2-core machine it ran 20x slower than one thread. The
    optimizer's bits must not depend on how many cores the coordinator happens to have.
    """
    with _BLAS_LOCK:
        ctl = _blas_controls()
        old = [get() for get, _ in ctl]
        for _, put in ctl:
            put(1)
        try:
            yield
        finally:
            for (_, put), n in zip(ctl, old):
                put(n)


@dataclass(frozen=True, eq=False)
class QPResult:
    """Solution of ``solve_qp``; ``converged`` False means the tolerance was not reached within
    ``max_iter`` (the last iterate is returned, with ``message`` saying what was left)."""

    z: np.ndarray  # (N,)
    y: np.ndarray  # (m_e,)
    lam: np.ndarray  # (m_i,)
    zl: np.ndarray  # (N,)
    zu: np.ndarray  # (N,)
    converged: bool
    iterations: int
    message: str


def _max_step(v: np.ndarray, dv: np.ndarray) -> float:
    """Largest alpha in [0, 1] with v + alpha dv >= 0 (v > 0)."""
    neg = dv < 0
    if not np.any(neg):
        return 1.0
    return float(min(1.0, np.min(-v[neg] / dv[neg])))


#: Relative dual residual up to which a stalled interior-point run whose complementarity and
#: primal residuals have converged is taken as an (inexact) QP solution (06b_paper_band: 1.9e-3
#: at the first gradient; the SQP line search on the merit judges the step).
INEXACT_DUAL = 1e-2


def _factor(M: np.ndarray, A: np.ndarray, me: int):
    """((Cholesky of M, M^-1 A^T, Cholesky of A M^-1 A^T), "") or (None, why).

    M = H + C^T (lam / s) C + bound terms is positive definite in exact arithmetic, but with
    strongly active inequalities lam / s reaches ~1e16 and C^T (lam / s) C (rank <= the
    number of constraints) swamps H = 1e4 I in the other directions: the factorisation then
    fails on rounding alone (06b_paper_band, the first QP, iteration 16: "214-th leading minor
    not positive definite"). Then retry with M + delta I, delta = 1e-12, 1e-10, 1e-8 x max
    diag(M): a perturbed Newton step, which the interior-point iteration tolerates. A
    factorisation that succeeds the first time is used as it is (the same bits as before)."""
    diag_max = float(np.max(np.diag(M), initial=0.0))
    why = ""
    for k, delta in enumerate((0.0, 1e-12, 1e-10, 1e-8)):
        Mk = M if k == 0 else M + (delta * diag_max) * np.eye(M.shape[0])
        try:
            Mf = sla.cho_factor(Mk, lower=True, check_finite=False)
            MinvAT = sla.cho_solve(Mf, A.T, check_finite=False) if me else np.zeros((M.shape[0], 0))
            Sf = sla.cho_factor(A @ MinvAT, lower=True, check_finite=False) if me else None
            return (Mf, MinvAT, Sf), ""
        except (np.linalg.LinAlgError, sla.LinAlgError) as exc:
            why = str(exc)
    return None, why


def checked_qp(name: str, H, q, A, b, C, d, lo, hi) -> tuple[np.ndarray, ...]:
    """The QP's data as float64 arrays of the module doc's shapes (A, C as (m, N) even when
    empty), or ValueError naming ``name`` and what does not fit."""
    H = np.asarray(H, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    N = q.shape[0]
    A = np.asarray(A, dtype=np.float64).reshape(-1, N)
    C = np.asarray(C, dtype=np.float64).reshape(-1, N)
    b = np.asarray(b, dtype=np.float64).reshape(-1)
    d = np.asarray(d, dtype=np.float64).reshape(-1)
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    me, mi = A.shape[0], C.shape[0]
    if H.shape != (N, N) or b.shape != (me,) or d.shape != (mi,) or lo.shape != (N,) or hi.shape != (N,):
        raise ValueError(f"{name}: inconsistent shapes "
                         f"H{H.shape} q{q.shape} A{A.shape} b{b.shape} C{C.shape} d{d.shape} "
                         f"lo{lo.shape} hi{hi.shape}")
    if np.any(lo >= hi):
        raise ValueError(f"{name}: every lower bound must be below its upper bound")
    return H, q, A, b, C, d, lo, hi


def solve_qp(H: np.ndarray, q: np.ndarray, A: np.ndarray, b: np.ndarray,
             C: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             tol: float = 1e-10, max_iter: int = 100, polish: bool = True) -> QPResult:
    """Solve the QP above; see the module doc for shapes and signs. With ``polish`` the
    active set guessed from the interior-point solution is solved exactly (``_polish``)."""
    H, q, A, b, C, d, lo, hi = checked_qp("solve_qp", H, q, A, b, C, d, lo, hi)
    N = q.shape[0]
    me, mi = A.shape[0], C.shape[0]
    hasL = np.isfinite(lo)
    hasU = np.isfinite(hi)
    loF = np.where(hasL, lo, 0.0)
    hiF = np.where(hasU, hi, 0.0)
    m_total = mi + int(hasL.sum()) + int(hasU.sum())

    # Start: z strictly inside its box (a quarter of the width, at most 1, from each bound).
    width = np.where(hasL & hasU, hi - lo, np.inf)
    off = np.minimum(1.0, 0.25 * width)
    z = np.zeros(N)
    z = np.where(hasL, np.maximum(z, loF + off), z)
    z = np.where(hasU, np.minimum(z, hiF - off), z)
    # Bound multipliers that cancel the initial dual residual H z + q where they can (a
    # variable with cost nu on a lone lower bound starts with zl = nu), at least 1: starting
    # with zl = 1 against large costs made the complementarity explode before converging.
    r0 = H @ z + q
    zl = np.where(hasL, np.maximum(r0, 0.0) + 1.0, 0.0)
    zu = np.where(hasU, np.maximum(-r0, 0.0) + 1.0, 0.0)
    y = np.zeros(me)
    lam = np.ones(mi)
    s = np.maximum(C @ z - d, 1.0)

    scale_q = 1.0 + float(np.max(np.abs(q), initial=0.0))
    absH = np.abs(H)
    scale_b = 1.0 + float(np.max(np.abs(b), initial=0.0))
    scale_d = 1.0 + float(np.max(np.abs(d), initial=0.0))
    message = "iteration limit"
    converged = False
    it = 0
    # The bound slacks are iterates of their own (updated by the same step as z), not z - lo
    # recomputed: for a variable whose box side is ~1e-13 wide (an x that a clipped step left
    # that close to its bound) z - lo loses every digit once z's update is ~eps |dz|, reached
    # exactly 0 and made the Newton system NaN (04m_penalty, iteration 0: "dual residual nan");
    # s + alpha ds with alpha <= 0.995 x the step to the boundary stays positive.
    sL = np.where(hasL, z - loF, 1.0)
    sU = np.where(hasU, hiF - z, 1.0)
    for it in range(1, max_iter + 1):
        rd = H @ z + q - A.T @ y - C.T @ lam - zl + zu
        re = A @ z - b
        ri = C @ z - s - d
        comp = float(s @ lam + np.sum(sL * zl) + np.sum(sU * zu))
        mu = comp / m_total if m_total else 0.0
        # relative to what H z itself can resolve too: with Gauss-Newton Hessians of ~1e10
        # (stiff residuals) the rounding of H z alone exceeds tol x (1 + |q|), and the loop
        # ran to its limit with a dual residual it could never lower (tests/unit/test_qp.py)
        err_d = float(np.max(np.abs(rd), initial=0.0)) / (scale_q + float(np.max(absH @ np.abs(z), initial=0.0)))
        err_e = float(np.max(np.abs(re), initial=0.0)) / scale_b
        err_i = float(np.max(np.abs(ri), initial=0.0)) / scale_d
        if err_d <= tol and err_e <= tol and err_i <= tol and mu <= tol * scale_q:
            converged = True
            message = "converged"
            it -= 1
            break
        SL = np.where(hasL, zl / sL, 0.0)
        SU = np.where(hasU, zu / sU, 0.0)
        Sc = lam / s
        M = H + C.T @ (Sc[:, None] * C)
        M[np.diag_indices(N)] += SL + SU
        factors, why = _factor(M, A, me)
        if factors is None:
            message = f"factorization failed at iteration {it}: {why}"
            break
        Mf, MinvAT, Sf = factors

        def newton(r_lam, r_zl, r_zu):
            r1 = -rd + C.T @ ((r_lam - lam * ri) / s) + np.where(hasL, r_zl / sL, 0.0) \
                - np.where(hasU, r_zu / sU, 0.0)
            Minv_r1 = sla.cho_solve(Mf, r1, check_finite=False)
            if me:
                dy = sla.cho_solve(Sf, -re - A @ Minv_r1, check_finite=False)
                dz = Minv_r1 + MinvAT @ dy
            else:
                dy = np.zeros(0)
                dz = Minv_r1
            ds = C @ dz + ri
            dlam = (r_lam - lam * ds) / s
            dzl = np.where(hasL, (r_zl - zl * dz) / sL, 0.0)
            dzu = np.where(hasU, (r_zu + zu * dz) / sU, 0.0)
            return dz, dy, ds, dlam, dzl, dzu

        def step_len(dz, ds, dlam, dzl, dzu):
            return min(_max_step(s, ds), _max_step(lam, dlam),
                       _max_step(sL[hasL], dz[hasL]), _max_step(sU[hasU], -dz[hasU]),
                       _max_step(zl[hasL], dzl[hasL]), _max_step(zu[hasU], dzu[hasU]))

        # Predictor (affine scaling) step.
        aff = newton(-lam * s, -zl * sL, -zu * sU)
        dz_a, _, ds_a, dlam_a, dzl_a, dzu_a = aff
        a_aff = step_len(dz_a, ds_a, dlam_a, dzl_a, dzu_a)
        if m_total:
            mu_aff = float((s + a_aff * ds_a) @ (lam + a_aff * dlam_a)
                           + np.sum(np.where(hasL, (sL + a_aff * dz_a) * (zl + a_aff * dzl_a), 0.0))
                           + np.sum(np.where(hasU, (sU - a_aff * dz_a) * (zu + a_aff * dzu_a), 0.0))
                           ) / m_total
            sigma = (mu_aff / mu) ** 3 if mu > 0 else 0.0
        else:
            sigma = 0.0
        sm = sigma * mu
        # Corrector: centring plus the second-order term of the complementarity products.
        dz, dy, ds, dlam, dzl, dzu = newton(sm - lam * s - ds_a * dlam_a,
                                            np.where(hasL, sm - zl * sL - dz_a * dzl_a, 0.0),
                                            np.where(hasU, sm - zu * sU + dz_a * dzu_a, 0.0))
        alpha = min(1.0, 0.995 * step_len(dz, ds, dlam, dzl, dzu)) if m_total else 1.0
        z = z + alpha * dz
        sL = np.where(hasL, sL + alpha * dz, 1.0)
        sU = np.where(hasU, sU - alpha * dz, 1.0)
        y = y + alpha * dy
        s = s + alpha * ds
        lam = lam + alpha * dlam
        zl = zl + alpha * dzl
        zu = zu + alpha * dzu
        if m_total == 0:
            converged = True
            message = "converged (equality-constrained: one Newton step)"
            break
    else:
        message = (f"iteration limit {max_iter}: dual residual {err_d:.3g}, eq residual {err_e:.3g}, "
                   f"ineq residual {err_i:.3g}, complementarity {mu:.3g}")
    res = QPResult(z=z, y=y, lam=lam, zl=zl, zu=zu, converged=converged, iterations=it,
                   message=message)
    if converged and polish:
        res = _polish(res, H, q, A, b, C, d, lo, hi, hasL, hasU, s) or res
    elif m_total and mu <= tol * scale_q and err_e <= INEXACT_DUAL and err_i <= INEXACT_DUAL \
            and err_d <= INEXACT_DUAL:
        # complementarity and primal feasibility reached, only the dual residual stuck on
        # rounding (an ill-conditioned M, see _factor): the exact active-set solve if it checks
        # out, else this iterate as an inexact step (the SQP's line search judges it)
        polished = _polish(res, H, q, A, b, C, d, lo, hi, hasL, hasU, s) if polish else None
        res = dataclasses.replace(polished or res, converged=True, message=(
            f"converged inexactly (dual residual {err_d:.3g} <= {INEXACT_DUAL:g} after the "
            f"interior-point iteration stalled{', active set polished' if polished else ''})"))
    return res


def _polish(r: QPResult, H, q, A, b, C, d, lo, hi, hasL, hasU, s) -> QPResult | None:
    """Exact solution on the active set the interior-point iterate points to.

    Why: an interior-point iterate stays a distance ~ mu / multiplier inside active bounds;
    the SQP needs x exactly on its active bounds (KKT test, constraint residuals to rounding).
    Bounds whose multiplier exceeds the remaining gap are fixed, inequalities likewise are made
    equalities, and the equality-constrained QP on the rest is solved by one dense LU solve.
    The result is used only if it is primal and dual feasible (to 1e-9 relative); else None.
    """
    z, zl, zu = r.z, r.zl, r.zu
    fixL = hasL & (zl > z - np.where(hasL, lo, 0.0))
    fixU = hasU & (zu > np.where(hasU, hi, 0.0) - z) & ~fixL
    fixed = fixL | fixU
    act = r.lam > s
    zf = np.where(fixL, lo, np.where(fixU, hi, 0.0))
    F = np.flatnonzero(~fixed)
    Ca = C[act]
    me, ma, nf = A.shape[0], Ca.shape[0], F.size
    K = np.zeros((nf + me + ma, nf + me + ma))
    K[:nf, :nf] = H[np.ix_(F, F)]
    K[:nf, nf:nf + me] = -A[:, F].T
    K[:nf, nf + me:] = -Ca[:, F].T
    K[nf:nf + me, :nf] = A[:, F]
    K[nf + me:, :nf] = Ca[:, F]
    rhs = np.concatenate([-q[F] - H[np.ix_(F, np.flatnonzero(fixed))] @ zf[fixed],
                          b - A[:, fixed] @ zf[fixed], d[act] - Ca[:, fixed] @ zf[fixed]])
    try:
        sol = np.linalg.solve(K, rhs)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(sol)):
        return None
    zn = zf.copy()
    zn[F] = sol[:nf]
    y = sol[nf:nf + me]
    lam = np.zeros(C.shape[0])
    lam[act] = sol[nf + me:]
    g = H @ zn + q - A.T @ y - C.T @ lam  # = zl - zu at the solution
    zln = np.where(fixL, g, 0.0)
    zun = np.where(fixU, -g, 0.0)
    scale = 1e-9 * (1.0 + float(np.max(np.abs(q), initial=0.0)) + float(np.max(np.abs(zn), initial=0.0)))
    ok = (np.all(zn[F] >= np.where(hasL, lo, -np.inf)[F] - scale)
          and np.all(zn[F] <= np.where(hasU, hi, np.inf)[F] + scale)
          and np.all(C @ zn - d >= -scale) and np.all(lam >= -scale)
          and np.all(zln >= -scale) and np.all(zun >= -scale)
          and float(np.max(np.abs(g[F]), initial=0.0)) <= scale
          and float(np.max(np.abs(A @ zn - b), initial=0.0)) <= scale)
    if not ok:
        return None
    zn[F] = np.clip(zn[F], lo[F], hi[F])
    return QPResult(z=zn, y=y, lam=np.maximum(lam, 0.0), zl=np.maximum(zln, 0.0),
                    zu=np.maximum(zun, 0.0), converged=True, iterations=r.iterations,
                    message="converged (active set polished)")
