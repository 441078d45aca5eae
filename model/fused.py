"""The Python side of one 1 ms simulation step as one compiled (numba) kernel.

Why: the step's equations (model.geometry's fitted paths, model.muscle, model.ligaments,
model.contact, model.metabolics, model.activation) are ~120 small numpy calls on arrays of 10-54
elements; their call overhead costs ~150 us per step, ~10x the arithmetic. Here the SAME equations
are written as scalar loops over muscles / points and compiled once (``cache=True``: the machine
code is kept in ``__pycache__`` and reused by later processes).

The numpy modules stay the readable reference: every constant is read from them at import time
(``_muscle_constants`` etc.) and passed into the compiled functions as arrays, so no number is
typed twice; each function below names the numpy function and equations it mirrors, in the same
order of floating-point operations where that is cheap. The results are NOT bitwise equal to the
numpy path (libm vs numpy's exp/sinh/..., and summation order of the geometry matvec and the
metabolic sums), but agree to ~1e-15 relative per function and ~1e-13 for a whole step (a 1e-16
difference in a musculotendon length moves the tendon strain of a short stiff tendon by ~1e-13
relative), and to ~1e-14 in a 0.56 s rollout's cost (tests/test_fused.py). Deterministic:
no fastmath, no parallelism, fixed loop order; same inputs give the same bits.

Entry point: ``FusedStep`` (parameters packed once from a Simulator's table, contact and
metabolic parameters, masses and geometry; ``__call__`` runs one step into preallocated buffers).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from . import activation, contact, ligaments, metabolics, muscle
from .gait2354 import N_DOF, N_MUSCLES
from .muscle import MuscleOutput

_JIT = dict(cache=True, nogil=False, fastmath=False, error_model="numpy")
N_POINTS = contact.N_POINTS
N_LIG = len(ligaments.LIGAMENT_COORDS)
LIG0 = ligaments.LIGAMENT_COORDS[0]
if ligaments.LIGAMENT_COORDS != tuple(range(LIG0, LIG0 + N_LIG)):
    raise ImportError("model.fused assumes contiguous ligament coordinates")

# ---- packed constants: index names (layout only; the values come from the numpy modules) ----
# muscle scalars (model.muscle)
(MC_B1, MC_B2, MC_B3, MC_B4) = (0, 3, 6, 9)  # three entries each (FL_B1..FL_B4)
(MC_PE_A, MC_PE_C, MC_PE_SHIFT, MC_PD2, MC_COMP_C, MC_COMP_K, MC_COMP_SHIFT, MC_ZT_OFF, MC_KTS,
 MC_EPS, MC_YLO, MC_YHI, MC_YS2, MC_YS_SHIFT, MC_D3, MC_D4, MC_INV_D1, MC_INV_D2, MC_KAPPA,
 MC_INV_RISE, MC_INV_FALL, MC_A_MIN) = range(12, 34)
N_MC = 34
# per-muscle rows (model.muscle._derived, masses, table)
(MR_FMAX, MR_VMAX, MR_H2, MR_INV_LOPT, MR_ZT_SCALE, MR_DFT_SCALE, MR_DVDY_SCALE, MR_LOPT,
 MR_MASS) = range(9)
N_MR = 9
# contact scalars (ContactParams, Eqs. C1-C5)
(CC_F_REF, CC_H_REF, CC_DECAY, CC_B_MAX, CC_F_B, CC_EPS, CC_SLIP, CC_MU, CC_K_AIR, CC_F_AIR,
 CC_V_EPS, CC_R_FLOOR) = range(12)
N_CC = 12
# metabolic scalars (MetabolicParams, Eqs. E1-E5)
(ME_FST, ME_A_ST, ME_A_FT, ME_M_ST, ME_M_FT, ME_PHI, ME_ISO, ME_CE, ME_VSMOOTH, ME_LSMOOTH,
 ME_HALF_PI, ME_BASAL_W) = range(12)
ME_LSIGN, ME_LOFF = 12, 16  # four entries each (metabolics._L_SIGN, _L_OFF)
N_ME = 20
# ligament rows (model.ligaments, Eq. L1) and the damping in LG_SCAL
(LG_K1, LG_K3, LG_K2, LG_K4, LG_K2TH2, LG_K4TH1) = range(6)
# accumulators acc: energy (5) J, ligament penalty N^2 m^2 s, min pelvis height m
ACC_PENALTY, ACC_MIN_H = 5, 6
N_ACC = 7
# muscle outputs mo (8, 54): the MuscleOutput fields in their dataclass order
MO_FIELDS = tuple(MuscleOutput.__dataclass_fields__)
(MO_FT, MO_LM, MO_VM, MO_ACTIVE, MO_PASSIVE, MO_PENN, MO_FL, MO_FV) = range(8)
if MO_FIELDS != ("tendon_force", "fiber_length", "fiber_velocity", "active_fiber_force",
                 "passive_fiber_force", "pennation", "fl", "fv"):
    raise ImportError(f"model.fused: MuscleOutput fields changed to {MO_FIELDS}; update the MO_* rows")


def _muscle_constants() -> np.ndarray:
    m, act = muscle, activation
    c = np.zeros(N_MC)
    c[MC_B1:MC_B1 + 3], c[MC_B2:MC_B2 + 3] = m.FL_B1, m.FL_B2
    c[MC_B3:MC_B3 + 3], c[MC_B4:MC_B4 + 3] = m.FL_B3, m.FL_B4
    c[MC_PE_A], c[MC_PE_C], c[MC_PE_SHIFT], c[MC_PD2] = m._PE_A, m._PE_C, m._PE_SHIFT, m.PE_DELTA**2
    c[MC_COMP_C], c[MC_COMP_K], c[MC_COMP_SHIFT] = m.COMP_C, m.COMP_K, m._COMP_SHIFT
    c[MC_ZT_OFF], c[MC_KTS], c[MC_EPS] = m._ZT_OFF, m._KTS, m.EPS_ACT
    c[MC_YLO], c[MC_YHI], c[MC_YS2], c[MC_YS_SHIFT] = m.Y_LO, m.Y_HI, m._YS2, m._YS_SHIFT
    c[MC_D3], c[MC_D4], c[MC_INV_D1], c[MC_INV_D2], c[MC_KAPPA] = m.FV_D3, m.FV_D4, m._INV_D1, m._INV_D2, m.KAPPA
    c[MC_INV_RISE], c[MC_INV_FALL], c[MC_A_MIN] = act._INV_RISE, act._INV_FALL, act.A_MIN
    return c


def _muscle_rows(table, masses) -> np.ndarray:
    d = muscle._derived(table)  # validates the table and gives the per-muscle constants
    rows = np.zeros((N_MR, len(d.fmax)))
    rows[MR_FMAX], rows[MR_VMAX], rows[MR_H2], rows[MR_INV_LOPT] = d.fmax, d.vmax, d.h2, d.inv_lopt
    rows[MR_ZT_SCALE], rows[MR_DFT_SCALE], rows[MR_DVDY_SCALE] = d.zt_scale, d.dft_scale, d.dvdy_scale
    rows[MR_LOPT], rows[MR_MASS] = np.asarray(table.lopt, float), np.asarray(masses, float)
    return rows


def _contact_constants(cp: contact.ContactParams) -> np.ndarray:
    c = np.zeros(N_CC)
    c[CC_F_REF], c[CC_H_REF], c[CC_DECAY], c[CC_B_MAX], c[CC_F_B] = cp.f_ref, cp.h_ref, cp.decay, cp.b_max, cp.f_b
    c[CC_EPS], c[CC_SLIP], c[CC_MU], c[CC_K_AIR], c[CC_F_AIR], c[CC_V_EPS] = (
        cp.eps, cp.slip_length, cp.mu, cp.k_air, cp.f_air, cp.v_eps)
    c[CC_R_FLOOR] = contact.YIELD_RATE_FLOOR  # the positive floor of the yield rate r (C5)
    return c


def _metabolic_constants(mp: metabolics.MetabolicParams, basal_w: float) -> np.ndarray:
    c = np.zeros(N_ME)
    c[ME_FST], c[ME_A_ST], c[ME_A_FT] = mp.slow_twitch_fraction, mp.activation_slow, mp.activation_fast
    c[ME_M_ST], c[ME_M_FT], c[ME_PHI] = mp.maintenance_slow, mp.maintenance_fast, mp.decay_factor
    c[ME_ISO], c[ME_CE], c[ME_VSMOOTH] = mp.shortening_iso, mp.shortening_ce, mp.velocity_smoothing
    c[ME_LSMOOTH], c[ME_HALF_PI], c[ME_BASAL_W] = mp.length_smoothing, metabolics._HALF_PI, basal_w
    c[ME_LSIGN:ME_LSIGN + 4] = metabolics._L_SIGN.ravel()
    c[ME_LOFF:ME_LOFF + 4] = metabolics._L_OFF.ravel()
    return c


def _ligament_rows() -> np.ndarray:
    lg = ligaments
    return np.ascontiguousarray(np.stack([lg.K1, lg.K3, lg.K2, lg.K4, lg._K2_TH2, lg._K4_TH1]), dtype=np.float64)


# ---- geometry (model.geometry.MuscleGeometry.evaluate) ---------------------------------------
def _row_chunks(Wflat: np.ndarray, rows: np.ndarray, nr: int, nk: int):
    """The used rows of W (nb * nr, nk) as chunks of 4 rows with one sparsity pattern.

    A muscle's length and its moment arms use the monomials of its coordinates (33 patterns
    for the 212 rows); rows of one pattern are cut into chunks of 4 (the last one padded with
    zero rows, slot -1). Per chunk: the flat monomial indices it uses (cols, between
    col_ptr[c] and col_ptr[c + 1]), the output slots (4 per chunk) and the weights as
    (n_cols, 4) row-major blocks, w[4 col_ptr[c]:4 col_ptr[c + 1]].
    """
    groups: dict = {}
    for slot, r in enumerate(rows):
        nz = np.flatnonzero(Wflat[r])
        groups.setdefault((r // nr, tuple(nz)), []).append(slot)
    col_ptr, cols, slots, w = [0], [], [], []
    for (b, nz), members in groups.items():
        nz = np.array(nz, dtype=np.int64)
        for i in range(0, len(members), 4):
            chunk = members[i:i + 4]
            block = np.zeros((len(nz), 4))
            block[:, :len(chunk)] = Wflat[rows[chunk]][:, nz].T
            cols.extend(b * nk + nz)
            col_ptr.append(len(cols))
            slots.extend(chunk + [-1] * (4 - len(chunk)))
            w.extend(block.ravel())
    i64 = lambda x: np.array(x, dtype=np.int64)  # noqa: E731
    return i64(col_ptr), i64(cols), i64(slots), np.array(w, dtype=np.float64)


def pack_geometry(geom) -> tuple:
    """MuscleGeometry -> the tuple ``geometry_kernel`` reads, in this order (flat (nb * nv,)
    block variables, see MuscleGeometry's docstring):

    var (int), center, inv_half, lo, hi: the block variables' coordinate, centre, 1/half-width
        and box; degree: int; factors (nf, nb * nk) int: flat index into the power table;
    chunks: ``_row_chunks`` of the used rows of Y = W mon (54 lengths, then n_arm moment arms);
    arm_muscle, arm_coord, arm_var (n_arm,) int: each moment arm's muscle, coordinate, variable;
    chunks2: the rows of Y2 = W2 mon (second derivatives; used outside the box only);
    hess_arm, hess_j, hess_i (n_h,) int: the moment arm each second derivative adds to, and
        the variables j (of dq_j) and i (that must be inside the box); n_rows, n_h: ints.
    """
    nb, nr, nk = geom.W.shape
    rows = np.concatenate([geom.len_idx, geom.arm_src])
    g1 = _row_chunks(geom.W.reshape(-1, nk), rows, nr, nk)
    g2 = _row_chunks(geom.W2.reshape(-1, nk), np.asarray(geom.hess_src), geom.W2.shape[1], nk)
    dst_to_arm = {int(d): k for k, d in enumerate(geom.arm_dst)}
    if len(dst_to_arm) != len(geom.arm_dst) or not all(int(d) in dst_to_arm for d in geom.hess_dst):
        raise ValueError("MuscleGeometry: second-derivative rows must target moment arms of the same muscle")
    hess_arm = np.array([dst_to_arm[int(d)] for d in geom.hess_dst], np.int64)
    f64 = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731
    i64 = lambda x: np.ascontiguousarray(x, dtype=np.int64)  # noqa: E731
    return (i64(geom.var.ravel()), f64(geom.center.ravel()), f64(geom.inv_half.ravel()),
            f64(geom.lo.ravel()), f64(geom.hi.ravel()), int(geom.degree), i64(geom.factors.reshape(-1, nb * nk)),
            g1, i64(geom.arm_muscle), i64(np.asarray(geom.arm_dst) % N_DOF), i64(geom.arm_var),
            g2, hess_arm, i64(geom.hess_j), i64(geom.hess_i), len(rows), len(geom.hess_src))


#: positions in the pack_geometry tuple used outside geometry_kernel
GEO_ARM_MUSCLE, GEO_ARM_COORD = 8, 9


def geometry_scratch(geo: tuple) -> tuple:
    """Work arrays for ``geometry_kernel`` (allocated once, reused every step): qv, dq (nb nv,),
    power table ((degree + 1) nb nv,), monomials (nb nk,), Y (n_rows,), Y2 (n_h,), per-muscle
    and per-moment-arm accumulators."""
    var, _, _, _, _, deg, factors, _, arm_muscle, _, _, _, _, _, _, n_rows, n_h = geo
    nbv, nbk = var.shape[0], factors.shape[1]
    return (np.zeros(nbv), np.zeros(nbv), np.zeros((deg + 1) * nbv), np.zeros(nbk), np.zeros(n_rows),
            np.zeros(n_h), np.zeros(N_MUSCLES), np.zeros(arm_muscle.shape[0]))


@numba.njit(**_JIT)
def _chunked_matvec(chunks, x, y):
    """y[slot] = sum_c W[slot, c] x[c] over the row chunks of ``_row_chunks``. Each y is
    summed over its pattern's columns in order (deterministic). Four rows at a time with four
    independent sums: a single sum per row is add-latency-bound (5 us instead of 2.7 us for
    the 10k terms)."""
    col_ptr, cols, slots, w = chunks
    for ch in range(col_ptr.shape[0] - 1):
        s0 = s1 = s2 = s3 = 0.0
        o = 4 * col_ptr[ch]
        for c in range(col_ptr[ch], col_ptr[ch + 1]):
            xc = x[cols[c]]
            s0 += w[o] * xc
            s1 += w[o + 1] * xc
            s2 += w[o + 2] * xc
            s3 += w[o + 3] * xc
            o += 4
        b = 4 * ch
        y[slots[b]] = s0
        if slots[b + 1] >= 0:
            y[slots[b + 1]] = s1
        if slots[b + 2] >= 0:
            y[slots[b + 2]] = s2
        if slots[b + 3] >= 0:
            y[slots[b + 3]] = s3


@numba.njit(**_JIT)
def geometry_kernel(q, geo, scratch, lmt, arm):
    """Fitted lengths lmt (54,) m and the nonzero moment arms arm (n_arm,) m/rad at q (23,),
    written in place; arm[k] is r[arm_muscle[k], arm_coord[k]]. MuscleGeometry.evaluate with
    its linear continuation outside the fitted box (_evaluate_outside)."""
    (var, center, inv_half, lo, hi, deg, factors, chunks, arm_muscle, arm_coord, arm_var,
     chunks2, hess_arm, hess_j, hess_i, _, n_h) = geo
    qv, dq, pw, mon, Y, Y2, acc, acc_arm = scratch
    nbv = var.shape[0]
    outside = False
    for i in range(nbv):
        qv[i] = q[var[i]]
        if abs((qv[i] - center[i]) * inv_half[i]) > 1.0:
            outside = True
    for i in range(nbv):  # dq = q - clip(q, lo, hi): zero inside the box
        qc = qv[i]
        if outside:
            qc = min(max(qc, lo[i]), hi[i])
        dq[i] = qv[i] - qc
        pw[i] = 1.0
        pw[nbv + i] = (qc - center[i]) * inv_half[i]
    for p in range(2, deg + 1):  # pw[p] = u**p by repeated products
        for i in range(nbv):
            pw[p * nbv + i] = pw[(p - 1) * nbv + i] * pw[nbv + i]
    nf, nbk = factors.shape
    for k in range(nbk):
        m = pw[factors[0, k]]
        for f in range(1, nf):
            m *= pw[factors[f, k]]
        mon[k] = m
    n_m = lmt.shape[0]
    _chunked_matvec(chunks, mon, Y)
    n_arm = arm.shape[0]
    for k in range(n_arm):
        arm[k] = Y[n_m + k]
    if not outside:
        for i in range(n_m):
            lmt[i] = Y[i]
        return
    for i in range(n_m):
        acc[i] = 0.0
    for k in range(n_arm):
        acc[arm_muscle[k]] += arm[k] * dq[arm_var[k]]
    # r_i gains sum_{j != i} dr_j/dq_i dq_j for every i, and L the mixed second-order terms of
    # pairs outside the box (MuscleGeometry._evaluate_outside: r continuous across faces)
    _chunked_matvec(chunks2, mon, Y2)
    for k in range(n_arm):
        acc_arm[k] = 0.0
    for h in range(n_h):
        t = Y2[h] * dq[hess_j[h]]
        acc_arm[hess_arm[h]] += t
        acc[arm_muscle[hess_arm[h]]] += 0.5 * t * dq[hess_i[h]]
    for i in range(n_m):
        lmt[i] = Y[i] - acc[i]
    for k in range(n_arm):
        arm[k] += acc_arm[k]


# ---- muscle (model.muscle._evaluate / muscle_step / _output) -------------------------------
@numba.njit(**_JIT)
def _logaddexp0(x):
    """log(1 + exp(x)) as numpy.logaddexp(0, x) computes it (overflow-free)."""
    if x == 0.0:
        return math.log(2.0)
    if x < 0.0:
        return math.log1p(math.exp(x))
    return x + math.log1p(math.exp(-x))


@numba.njit(**_JIT)
def muscle_kernel(dt, lm, a, lmt, vmt, mc, mr, lm_next, mo):
    """One linearly implicit Euler step of the fibre lengths, model.muscle.muscle_step
    ((M1)-(M3)): lm_next (54,) m and the MuscleOutput fields at the START of the step into
    mo (8, 54) (rows in MuscleOutput field order). lm and lm_next may be the same array."""
    for i in range(lm.shape[0]):
        l = lm[i]
        ln = l * mr[MR_INV_LOPT, i]
        ca = math.sqrt(1.0 - mr[MR_H2, i] / (l * l))
        zt = (lmt[i] - l * ca) * mr[MR_ZT_SCALE, i] - mc[MC_ZT_OFF]
        ft = mc[MC_KTS] * _logaddexp0(zt)
        fl = 0.0
        for j in range(3):
            r = (ln - mc[MC_B2 + j]) / (mc[MC_B3 + j] + mc[MC_B4 + j] * ln)
            fl += mc[MC_B1 + j] * math.exp(-0.5 * r * r)
        g = math.exp(mc[MC_PE_A] * ln + mc[MC_PE_SHIFT]) * mc[MC_PE_C] - mc[MC_PE_C]
        comp = mc[MC_COMP_C] * math.exp(mc[MC_COMP_SHIFT] - mc[MC_COMP_K] * ln)
        ftca = ft / ca
        afl = a[i] * fl
        denom = afl + mc[MC_EPS]
        y = (ftca - 0.5 * (g + math.sqrt(g * g + mc[MC_PD2])) + comp) / denom
        hi = y - mc[MC_YHI]
        lo = mc[MC_YLO] - y
        ys = y + 0.5 * (lo + math.sqrt(lo * lo + mc[MC_YS2]) - hi - math.sqrt(hi * hi + mc[MC_YS2])) + mc[MC_YS_SHIFT]
        w = (ys - mc[MC_D4]) * mc[MC_INV_D1]
        vn = (math.sinh(w) - mc[MC_D3]) * mc[MC_INV_D2] + mc[MC_KAPPA] * (y - ys)
        dvdy = mr[MR_DVDY_SCALE, i] * math.cosh(w) / denom
        dft = mr[MR_DFT_SCALE, i] * (1.0 + math.tanh(0.5 * zt)) / (ca * ca)
        dfp = (mc[MC_PE_A] * (g + mc[MC_PE_C]) + mc[MC_COMP_K] * comp) * mr[MR_INV_LOPT, i]
        jac = -dvdy * (dft + dfp)
        dv_dlmt = dvdy * dft * ca
        vmax, fmax = mr[MR_VMAX, i], mr[MR_FMAX, i]
        afv = afl * ys
        mo[MO_FT, i] = ft * fmax
        mo[MO_LM, i] = l
        mo[MO_VM, i] = vn * vmax
        mo[MO_ACTIVE, i] = afv * fmax
        mo[MO_PASSIVE, i] = (ftca - afv) * fmax
        mo[MO_PENN, i] = math.acos(ca)
        mo[MO_FL, i] = fl
        mo[MO_FV, i] = ys
        lm_next[i] = l + dt * (vn * vmax + dt * dv_dlmt * vmt[i]) / (1.0 - dt * jac)


@numba.njit(**_JIT)
def activation_kernel(dt, u, a, mc, a_next):
    """model.activation.activation_step (exact solution (A3)); a and a_next may alias."""
    inv_rise, inv_fall = mc[MC_INV_RISE], mc[MC_INV_FALL]
    for i in range(u.shape[0]):
        q = u[i] * (inv_rise - inv_fall) + inv_fall
        a_inf = (u[i] * inv_rise + mc[MC_A_MIN] * inv_fall * (1.0 - u[i])) / q
        a_next[i] = a_inf + (a[i] - a_inf) * math.exp(-q * dt)


# ---- ligaments (model.ligaments.ligament_torques, Eq. L1) ------------------------------------
@numba.njit(**_JIT)
def ligament_kernel(q17, qd17, lg, damping, out):
    """Passive torques (17,) N m into out; returns sum(out**2) (the penalty integrand)."""
    ss = 0.0
    for j in range(q17.shape[0]):
        t = (lg[LG_K1, j] * math.exp(lg[LG_K2, j] * q17[j] - lg[LG_K2TH2, j])
             + lg[LG_K3, j] * math.exp(lg[LG_K4, j] * q17[j] - lg[LG_K4TH1, j])) - damping * qd17[j]
        out[j] = t
        ss += t * t
    return ss


# ---- contact (model.contact.contact_forces / bristle_step, Eqs. C1-C5) -----------------------
@numba.njit(**_JIT)
def contact_kernel(dt, pos, vel, z, cc, forces, z_next):
    """Ground forces (10, 3) N on the points (contact_forces) and the bristles after dt
    (bristle_step) from the same start state; z and z_next may alias."""
    inv_decay, inv_eps = 1.0 / cc[CC_DECAY], 1.0 / cc[CC_EPS]
    inv_slip, inv_musl, inv_fair = 1.0 / cc[CC_SLIP], 1.0 / (cc[CC_MU] * cc[CC_SLIP]), 1.0 / cc[CC_F_AIR]
    e = cc[CC_V_EPS]
    for p in range(pos.shape[0]):
        fe = cc[CC_F_REF] * math.exp((cc[CC_H_REF] - pos[p, 1]) * inv_decay)
        c = cc[CC_B_MAX] / (fe + cc[CC_F_B])
        forces[p, 1] = (cc[CC_EPS] * fe) * _logaddexp0((1.0 - c * vel[p, 1]) * inv_eps)
        beta = c * fe
        vx, vz = vel[p, 0], vel[p, 2]
        r_slip = (math.sqrt(vx * vx + vz * vz + e * e) - e) * inv_musl
        zx, zz = z[p, 0], z[p, 1]
        k = fe * inv_slip
        forces[p, 0] = -(k * zx + beta * (vx - r_slip * zx))
        forces[p, 2] = -(k * zz + beta * (vz - r_slip * zz))
        air = 1.0 / (1.0 + fe * inv_fair)
        r = r_slip + cc[CC_K_AIR] * (air * air * air) + cc[CC_R_FLOOR]
        decay = math.exp(-r * dt)
        gain = -math.expm1(-r * dt) / r
        z_next[p, 0] = zx * decay + vx * gain
        z_next[p, 1] = zz * decay + vz * gain


# ---- metabolics (model.metabolics.metabolic_rates, Eqs. E1-E4) -------------------------------
@numba.njit(**_JIT)
def metabolic_kernel(u, a, lm, vm, active, fl, me, mr, per_muscle):
    """Per-muscle rates (4, 54) W (activation, maintenance, shortening, work) into per_muscle."""
    fst = me[ME_FST]
    fft = 1.0 - fst
    c_as, c_af = me[ME_PHI] * fst * me[ME_A_ST], me[ME_PHI] * fft * me[ME_A_FT]
    c_ms, c_mf = fst * me[ME_M_ST], fft * me[ME_M_FT]
    s2 = me[ME_LSMOOTH] * me[ME_LSMOOTH]
    for i in range(u.shape[0]):
        hu = u[i] * me[ME_HALF_PI]
        ha = a[i] * me[ME_HALF_PI]
        mass = mr[MR_MASS, i]
        per_muscle[0, i] = mass * (c_as * math.sin(hu) + c_af * (1.0 - math.cos(hu)))
        ln = lm[i] / mr[MR_LOPT, i]
        x0 = ln * me[ME_LSIGN] + me[ME_LOFF]
        x1 = ln * me[ME_LSIGN + 1] + me[ME_LOFF + 1]
        x2 = ln * me[ME_LSIGN + 2] + me[ME_LOFF + 2]
        x3 = ln * me[ME_LSIGN + 3] + me[ME_LOFF + 3]
        rr0, rr1 = x0 + math.sqrt(x0 * x0 + s2), x1 + math.sqrt(x1 * x1 + s2)
        rr2, rr3 = x2 + math.sqrt(x2 * x2 + s2), x3 + math.sqrt(x3 * x3 + s2)
        length = 0.5 * (1.0 + rr0 - rr1) * (rr2 - rr3)
        per_muscle[1, i] = (mass * length) * (c_ms * math.sin(ha) + c_mf * (1.0 - math.cos(ha)))
        vs = me[ME_VSMOOTH] * mr[MR_VMAX, i]
        v = vm[i]
        q = math.sqrt(v * v + vs * vs)
        per_muscle[2, i] = ((me[ME_ISO] * mr[MR_FMAX, i]) * (a[i] * fl[i]) + me[ME_CE] * active[i]) * (
            0.5 * (q - v) * (1.0 - vs / q))
        per_muscle[3, i] = -active[i] * v


# ---- the whole step --------------------------------------------------------------------------
@numba.njit(**_JIT)
def step_kernel(dt, q, qd, pos, vel, u, lm, a, z, geo, gscratch, mc, mr, cc, me, lg, lig_damping,
                lm_next, a_next, z_next, mo, tau, forces, t_lig, rates, acc, lmt, arm, vmt, per_muscle):
    """Steps 2-6 of model.rollout's loop for the state (q, qd, pos, vel, lm, a, z) and
    excitation u. Writes lm_next, a_next, z_next (the state after dt), mo (8, 54) MuscleOutput
    rows at the start of the step, tau (23,) N m / N (R^T F + ligaments; tau[0:6] = 0),
    forces (10, 3) N, t_lig (17,) N m, rates (5,) W (basal, activation, maintenance,
    shortening, work totals), and accumulates acc (7,): energy (5) J += rates dt, ligament
    penalty += sum(t_lig^2) dt, min pelvis height = min(., q[4]). lmt, arm, vmt, per_muscle:
    scratch ((54,), (n_arm,), (54,), (4, 54))."""
    geometry_kernel(q, geo, gscratch, lmt, arm)
    arm_muscle, arm_coord = geo[GEO_ARM_MUSCLE], geo[GEO_ARM_COORD]
    n_m = lm.shape[0]
    for i in range(n_m):
        vmt[i] = 0.0
    for k in range(arm.shape[0]):
        vmt[arm_muscle[k]] += arm[k] * qd[arm_coord[k]]
    for i in range(n_m):
        vmt[i] = -vmt[i]
    muscle_kernel(dt, lm, a, lmt, vmt, mc, mr, lm_next, mo)
    for j in range(tau.shape[0]):
        tau[j] = 0.0
    for k in range(arm.shape[0]):
        tau[arm_coord[k]] += arm[k] * mo[MO_FT, arm_muscle[k]]
    ss = ligament_kernel(q[LIG0:LIG0 + N_LIG], qd[LIG0:LIG0 + N_LIG], lg, lig_damping, t_lig)
    for j in range(N_LIG):
        tau[LIG0 + j] += t_lig[j]
    contact_kernel(dt, pos, vel, z, cc, forces, z_next)
    metabolic_kernel(u, a, mo[MO_LM], mo[MO_VM], mo[MO_ACTIVE], mo[MO_FL], me, mr, per_muscle)
    rates[0] = me[ME_BASAL_W]
    for t in range(4):
        s = 0.0
        for i in range(n_m):
            s += per_muscle[t, i]
        rates[t + 1] = s
    for t in range(5):
        acc[t] += rates[t] * dt
    acc[ACC_PENALTY] += ss * dt
    if q[4] < acc[ACC_MIN_H]:
        acc[ACC_MIN_H] = q[4]
    activation_kernel(dt, u, a, mc, a_next)


class FusedStep:
    """One simulation step (rollout steps 2-6) through ``step_kernel``, into reused buffers.

    Built once from the Simulator's parameters. ``__call__`` returns nothing; after it:
    ``lm_next, a_next, z_next`` hold the state after dt, ``tau`` (23,), ``forces`` (10, 3),
    ``t_lig`` (17,), ``rates`` (5,) and ``muscle_output`` (a MuscleOutput of views on ``mo``)
    describe the step, and ``acc`` (7,) has been accumulated (see step_kernel). The caller
    swaps state buffers (``swap``) and copies what it wants to keep: the buffers are reused.
    """

    def __init__(self, dt: float, table, contact_params, metabolic_params, masses, basal_w: float, geometry):
        self.dt = float(dt)
        self.geo = pack_geometry(geometry)
        self.gscratch = geometry_scratch(self.geo)
        self.mc = _muscle_constants()
        self.mr = _muscle_rows(table, masses)
        self.cc = _contact_constants(contact_params)
        self.me = _metabolic_constants(metabolic_params, basal_w)
        self.lg = _ligament_rows()
        self.lig_damping = float(ligaments.DAMPING)
        n_m, n_arm = self.mr.shape[1], self.geo[GEO_ARM_MUSCLE].shape[0]
        self.mo = np.zeros((len(MO_FIELDS), n_m))
        self.muscle_output = MuscleOutput(*self.mo)
        self.tau, self.forces = np.zeros(N_DOF), np.zeros((N_POINTS, 3))
        self.t_lig, self.rates, self.acc = np.zeros(N_LIG), np.zeros(5), np.zeros(N_ACC)
        self.lmt, self.arm, self.vmt = np.zeros(n_m), np.zeros(n_arm), np.zeros(n_m)
        self.per_muscle = np.zeros((4, n_m))
        self.lm_next, self.a_next, self.z_next = np.zeros(n_m), np.zeros(n_m), np.zeros((N_POINTS, 2))
        # step_kernel's arguments after (dt, q, qd, pos, vel, u, lm, a, z): the constants, then
        # (after lm_next, a_next, z_next) the output and scratch buffers. One place for both
        # __call__ and model.stepper, which passes them on unchanged (step_kernel(..., *consts,
        # lm_next, a_next, z_next, *outputs)), so a new parameter needs no change there.
        self.consts = (self.geo, self.gscratch, self.mc, self.mr, self.cc, self.me, self.lg, self.lig_damping)
        self.outputs = (self.mo, self.tau, self.forces, self.t_lig, self.rates, self.acc, self.lmt, self.arm,
                        self.vmt, self.per_muscle)

    def __call__(self, q, qd, pos, vel, u, lm, a, z, lm_next=None, a_next=None, z_next=None) -> None:
        """One step. q, qd (23,); pos, vel (10, 3) (any strides); u, lm, a (54,) and z (10, 2)
        float64 C-contiguous. The state after dt goes to lm_next, a_next, z_next if given (they
        must not be lm, a, z), else to the attributes of the same names."""
        step_kernel(self.dt, q, qd, np.ascontiguousarray(pos), np.ascontiguousarray(vel), u, lm, a, z,
                    *self.consts,
                    self.lm_next if lm_next is None else lm_next, self.a_next if a_next is None else a_next,
                    self.z_next if z_next is None else z_next, *self.outputs)

    def moment_arm_matrix(self) -> np.ndarray:
        """(54, 23) m/rad: the moment arms of the last step as a dense matrix (tests, debugging)."""
        r = np.zeros((self.mr.shape[1], N_DOF))
        r[self.geo[GEO_ARM_MUSCLE], self.geo[GEO_ARM_COORD]] = self.arm
        return r


__all__ = ["FusedStep", "step_kernel", "geometry_kernel", "muscle_kernel", "activation_kernel",
           "ligament_kernel", "contact_kernel", "metabolic_kernel", "pack_geometry", "geometry_scratch"]
