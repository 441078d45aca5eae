"""The Python side of one 1 ms simulation step as one compiled (numba) kernel.

Why: the step's equations (model.paths' exact muscle paths, model.muscle, model.ligaments,
model.contact, model.metabolics, model.activation) are ~120 small numpy calls on arrays of 10-54
elements; their call overhead costs ~150 us per step, ~10x the arithmetic. Here the SAME equations
are written as scalar loops over muscles / points and compiled once (``cache=True``: the machine
code is kept in ``__pycache__`` and reused by later processes).

The numpy modules stay the readable reference: every constant is read from them at import time
(``_muscle_constants`` etc.) and passed into the compiled functions as arrays, so no number is
typed twice; each function below names the numpy function and equations it mirrors, in the same
order of floating-point operations where that is cheap. The results are NOT bitwise equal to the
numpy path (libm vs numpy's exp/sinh/..., and summation order of the
metabolic sums), but agree to ~1e-15 relative per function and ~1e-13 for a whole step (a 1e-16
difference in a musculotendon length moves the tendon strain of a short stiff tendon by ~1e-13
relative), and to ~1e-14 in a 0.56 s rollout's cost (tests/sim/test_fused.py). Deterministic:
no fastmath, no parallelism, fixed loop order; same inputs give the same bits.

Entry point: ``FusedStep`` (parameters packed once from a Simulator's table, contact and
metabolic parameters, masses and geometry; ``__call__`` runs one step into preallocated buffers).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from . import activation, contact, ligaments, metabolics, muscle, paths
from .gait2354 import N_DOF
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
 CC_V_EPS, CC_R_FLOOR, CC_SHARP, CC_F_FLOOR) = range(14)
N_CC = 14
# metabolic scalars (MetabolicParams, Eqs. E1-E7), the switches (metabolics.switch_factors)
(ME_FST, ME_A_ST, ME_A_FT, ME_M_ST, ME_M_FT, ME_PHI, ME_VSMOOTH, ME_LSMOOTH, ME_HALF_PI, ME_BASAL_W,
 ME_EFFORT, ME_SHORT_C, ME_LEN_C, ME_ISO, ME_CE, ME_LEN_CE, ME_HMIN, ME_PSMOOTH) = range(18)
ME_SW = 18  # eight entries: on_A, on_M, on_S, on_W, min heat, forbid, negative work, force-dependent
ME_LSIGN, ME_LOFF = 26, 30  # four entries each (metabolics._L_SIGN, _L_OFF)
N_ME = 34
N_PER_MUSCLE = 5  # metabolic_kernel rows: A, M, S, W, W+
# ligament rows (model.ligaments, Eq. L1) and the damping in LG_SCAL
(LG_K1, LG_K3, LG_K2, LG_K4, LG_K2TH2, LG_K4TH1) = range(6)
# accumulators acc: energy (5) J, ligament penalty N^2 m^2 s, min pelvis height m, positive and
# negative muscle work J
ACC_PENALTY, ACC_MIN_H, ACC_WORK_POS, ACC_WORK_NEG = 5, 6, 7, 8
N_ACC = 9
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
    c[CC_SHARP], c[CC_F_FLOOR] = cp.friction_sharpness, contact.FRICTION_FLOOR_N2  # (C6)
    return c


def _metabolic_constants(mp: metabolics.MetabolicParams, basal_w: float) -> np.ndarray:
    c = np.zeros(N_ME)
    c[ME_FST], c[ME_A_ST], c[ME_A_FT] = mp.slow_twitch_fraction, mp.activation_slow, mp.activation_fast
    c[ME_M_ST], c[ME_M_FT], c[ME_PHI] = mp.maintenance_slow, mp.maintenance_fast, mp.decay_function_value
    c[ME_VSMOOTH], c[ME_LSMOOTH], c[ME_HALF_PI] = mp.velocity_smoothing, mp.length_smoothing, metabolics._HALF_PI
    c[ME_BASAL_W], c[ME_EFFORT] = basal_w, mp.muscle_effort_scaling_factor
    c[ME_SHORT_C], c[ME_LEN_C] = mp.shortening_constant, mp.lengthening_constant
    c[ME_ISO], c[ME_CE], c[ME_LEN_CE] = mp.shortening_iso, mp.shortening_ce, mp.lengthening_ce
    c[ME_HMIN], c[ME_PSMOOTH] = mp.minimum_heat_rate_w_per_kg, mp.power_smoothing_w_per_kg
    c[ME_SW:ME_SW + 8] = metabolics.switch_factors(mp)
    c[ME_LSIGN:ME_LSIGN + 4] = metabolics._L_SIGN.ravel()
    c[ME_LOFF:ME_LOFF + 4] = metabolics._L_OFF.ravel()
    return c


def _ligament_rows() -> np.ndarray:
    lg = ligaments
    return np.ascontiguousarray(np.stack([lg.K1, lg.K3, lg.K2, lg.K4, lg._K2_TH2, lg._K4_TH1]), dtype=np.float64)


# ---- geometry: model.paths.path_kernel (exact paths, compiled there) -------------------------
#: positions of the (actuator, coordinate) arm layout in PathKernelTables.as_tuple()
GEO_ARM_MUSCLE = list(paths.PathKernelTables.__dataclass_fields__).index("arm_muscle")
GEO_ARM_COORD = list(paths.PathKernelTables.__dataclass_fields__).index("arm_coord")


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
    mo (8, 54) (rows in MuscleOutput field order), all but pennation: nothing in a step needs
    the angle itself, and its acos was ~1.8 us of a ~45 us step (fill_pennation gives it, as
    FusedStep.muscle_output does). lm and lm_next may be the same array."""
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


# ---- contact (model.contact.contact_forces / bristle_step, Eqs. C1-C6) -----------------------
@numba.njit(**_JIT)
def contact_kernel(dt, pos, vel, z, cc, forces, z_next):
    """Ground forces (10, 3) N on the points (contact_forces) and the bristles after dt
    (bristle_step) from the same start state; z and z_next may alias."""
    inv_decay, inv_eps = 1.0 / cc[CC_DECAY], 1.0 / cc[CC_EPS]
    inv_slip, inv_musl, inv_fair = 1.0 / cc[CC_SLIP], 1.0 / (cc[CC_MU] * cc[CC_SLIP]), 1.0 / cc[CC_F_AIR]
    e = cc[CC_V_EPS]
    mu, sharp = cc[CC_MU], cc[CC_SHARP]
    for p in range(pos.shape[0]):
        fe = cc[CC_F_REF] * math.exp((cc[CC_H_REF] - pos[p, 1]) * inv_decay)
        c = cc[CC_B_MAX] / (fe + cc[CC_F_B])
        forces[p, 1] = (cc[CC_EPS] * fe) * _logaddexp0((1.0 - c * vel[p, 1]) * inv_eps)
        beta = c * fe
        vx, vz = vel[p, 0], vel[p, 2]
        r_slip = (math.sqrt(vx * vx + vz * vz + e * e) - e) * inv_musl
        zx, zz = z[p, 0], z[p, 1]
        k = fe * inv_slip
        fbx = -(k * zx + beta * (vx - r_slip * zx))
        fbz = -(k * zz + beta * (vz - r_slip * zz))
        # (C6) contact.friction_saturation: |F_xz| < mu Fy; an overflowing ratio gives 0
        fy = forces[p, 1]
        m2 = mu * mu * fy * fy + cc[CC_F_FLOOR]
        ratio = (fbx * fbx + fbz * fbz) / m2
        sat = (1.0 + ratio ** (0.5 * sharp)) ** (-1.0 / sharp)
        forces[p, 0] = fbx * sat
        forces[p, 2] = fbz * sat
        air = 1.0 / (1.0 + fe * inv_fair)
        r = r_slip + cc[CC_K_AIR] * (air * air * air) + cc[CC_R_FLOOR]
        decay = math.exp(-r * dt)
        gain = -math.expm1(-r * dt) / r
        z_next[p, 0] = zx * decay + vx * gain
        z_next[p, 1] = zz * decay + vz * gain


# ---- metabolics (model.metabolics.metabolic_rates, Eqs. E1-E6) -------------------------------
@numba.njit(**_JIT)
def metabolic_kernel(u, a, lm, vm, active, passive, fl, me, mr, per_muscle):
    """Per-muscle rates (5, 54) W (activation, maintenance, shortening, work, positive work)
    into per_muscle, the same operations in the same order as metabolics.metabolic_rates."""
    fst = me[ME_FST]
    fft = 1.0 - fst
    e = me[ME_EFFORT]
    on_a, on_m, on_s, on_w = me[ME_SW], me[ME_SW + 1], me[ME_SW + 2], me[ME_SW + 3]
    min_heat, forbid = me[ME_SW + 4] != 0.0, me[ME_SW + 5] != 0.0
    neg_work, force_dep = me[ME_SW + 6] != 0.0, me[ME_SW + 7] != 0.0
    s2 = me[ME_LSMOOTH] * me[ME_LSMOOTH]
    for i in range(u.shape[0]):
        hu = (e * u[i]) * me[ME_HALF_PI]
        exc_slow, exc_fast = fst * math.sin(hu), fft * (1.0 - math.cos(hu))
        mass = mr[MR_MASS, i]
        act = (mass * me[ME_PHI]) * (me[ME_A_ST] * exc_slow + me[ME_A_FT] * exc_fast)
        ln = lm[i] / mr[MR_LOPT, i]
        x0 = ln * me[ME_LSIGN] + me[ME_LOFF]
        x1 = ln * me[ME_LSIGN + 1] + me[ME_LOFF + 1]
        x2 = ln * me[ME_LSIGN + 2] + me[ME_LOFF + 2]
        x3 = ln * me[ME_LSIGN + 3] + me[ME_LOFF + 3]
        rr0, rr1 = x0 + math.sqrt(x0 * x0 + s2), x1 + math.sqrt(x1 * x1 + s2)
        rr2, rr3 = x2 + math.sqrt(x2 * x2 + s2), x3 + math.sqrt(x3 * x3 + s2)
        length = 0.5 * (1.0 + rr0 - rr1) * (rr2 - rr3)
        maint = (mass * length) * (me[ME_M_ST] * exc_slow + me[ME_M_FT] * exc_fast)
        f_ce = e * active[i]
        f_tot = f_ce + passive[i]
        vs = me[ME_VSMOOTH] * mr[MR_VMAX, i]
        v = vm[i]
        root = math.sqrt(v * v + vs * vs)
        damp = 0.5 * (1.0 - vs / root)
        short_part = (root - v) * damp
        length_part = (root + v) * damp
        if force_dep:
            a_s = me[ME_ISO] * ((e * a[i]) * fl[i] * mr[MR_FMAX, i]) + me[ME_CE] * f_tot
            a_l = me[ME_LEN_CE] * f_tot
        else:
            a_s = me[ME_SHORT_C] * f_tot
            a_l = me[ME_LEN_C] * f_tot
        short = a_s * short_part - a_l * length_part
        work = -f_ce * v if neg_work else f_ce * short_part
        ps = me[ME_PSMOOTH] * mass
        ps2 = ps * ps
        if forbid:  # (E5)
            tot = act + maint + short + work
            short = short + 0.5 * (math.sqrt(tot * tot + ps2) - tot)
        if min_heat:  # (E6)
            gap = me[ME_HMIN] * mass - (act + maint + short)
            short = short + 0.5 * (gap + math.sqrt(gap * gap + ps2))
        work = work * on_w
        per_muscle[0, i] = act * on_a
        per_muscle[1, i] = maint * on_m
        per_muscle[2, i] = short * on_s
        per_muscle[3, i] = work
        per_muscle[4, i] = max(work, 0.0)


# ---- the whole step --------------------------------------------------------------------------
@numba.njit(**_JIT)
def step_kernel(dt, q, qd, pos, vel, u, lm, a, z, geo, gscratch, mc, mr, cc, me, lg, lig_damping,
                lm_next, a_next, z_next, mo, tau, forces, t_lig, rates, acc, lmt, arm, vmt, per_muscle):
    """Steps 2-6 of model.rollout's loop for the state (q, qd, pos, vel, lm, a, z) and
    excitation u. Writes lm_next, a_next, z_next (the state after dt), mo (8, 54) MuscleOutput
    rows at the start of the step, tau (23,) N m / N (R^T F + ligaments; tau[0:6] = 0),
    forces (10, 3) N, t_lig (17,) N m, rates (5,) W (basal, activation, maintenance,
    shortening, work totals), and accumulates acc (9,): energy (5) J += rates dt, ligament
    penalty += sum(t_lig^2) dt, min pelvis height = min(., q[4]), positive and negative muscle
    work J. lmt, arm, vmt, per_muscle: scratch ((54,), (n_arm,), (54,), (5, 54))."""
    paths.path_kernel(q, geo, gscratch, lmt, arm)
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
    metabolic_kernel(u, a, mo[MO_LM], mo[MO_VM], mo[MO_ACTIVE], mo[MO_PASSIVE], mo[MO_FL], me, mr, per_muscle)
    rates[0] = me[ME_BASAL_W]
    for t in range(4):
        s = 0.0
        for i in range(n_m):
            s += per_muscle[t, i]
        rates[t + 1] = s
    for t in range(5):
        acc[t] += rates[t] * dt
    s = 0.0
    for i in range(n_m):
        s += per_muscle[4, i]
    acc[ACC_WORK_POS] += s * dt
    acc[ACC_WORK_NEG] += (rates[4] - s) * dt
    acc[ACC_PENALTY] += ss * dt
    if q[4] < acc[ACC_MIN_H]:
        acc[ACC_MIN_H] = q[4]
    activation_kernel(dt, u, a, mc, a_next)


def fill_pennation(mo: np.ndarray, mr: np.ndarray) -> None:
    """mo[MO_PENN] (54,) rad from mo[MO_LM]: acos of the cosine muscle_kernel computes,
    sqrt(1 - h^2 / lm^2), the same operations (model.muscle's alpha)."""
    lm = mo[MO_LM]
    mo[MO_PENN] = np.arccos(np.sqrt(1.0 - mr[MR_H2] / (lm * lm)))


class FusedStep:
    """One simulation step (rollout steps 2-6) through ``step_kernel``, into reused buffers.

    Built once from the Simulator's parameters. ``__call__`` returns nothing; after it:
    ``lm_next, a_next, z_next`` hold the state after dt, ``tau`` (23,), ``forces`` (10, 3),
    ``t_lig`` (17,), ``rates`` (5,) and ``muscle_output`` (a MuscleOutput of views on ``mo``)
    describe the step, and ``acc`` (9,) has been accumulated (see step_kernel). The caller
    swaps state buffers (``swap``) and copies what it wants to keep: the buffers are reused.
    """

    def __init__(self, dt: float, table, contact_params, metabolic_params, masses, basal_w: float, geometry):
        self.dt = float(dt)
        self.geo = geometry.packed
        self.gscratch = paths.kernel_scratch(geometry.tables)
        self.mc = _muscle_constants()
        self.mr = _muscle_rows(table, masses)
        self.cc = _contact_constants(contact_params)
        self.me = _metabolic_constants(metabolic_params, basal_w)
        self.lg = _ligament_rows()
        self.lig_damping = float(ligaments.DAMPING)
        n_m, n_arm = self.mr.shape[1], self.geo[GEO_ARM_MUSCLE].shape[0]
        self.mo = np.zeros((len(MO_FIELDS), n_m))
        self._muscle_output = MuscleOutput(*self.mo)
        self.tau, self.forces = np.zeros(N_DOF), np.zeros((N_POINTS, 3))
        self.t_lig, self.rates, self.acc = np.zeros(N_LIG), np.zeros(5), np.zeros(N_ACC)
        self.lmt, self.arm, self.vmt = np.zeros(n_m), np.zeros(n_arm), np.zeros(n_m)
        self.per_muscle = np.zeros((N_PER_MUSCLE, n_m))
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

    @property
    def muscle_output(self) -> MuscleOutput:
        """The last step's MuscleOutput (views on ``mo``), its pennation filled now."""
        fill_pennation(self.mo, self.mr)
        return self._muscle_output

    def moment_arm_matrix(self) -> np.ndarray:
        """(54, 23) m/rad: the moment arms of the last step as a dense matrix (tests, debugging)."""
        r = np.zeros((self.mr.shape[1], N_DOF))
        r[self.geo[GEO_ARM_MUSCLE], self.geo[GEO_ARM_COORD]] = self.arm
        return r


__all__ = ["FusedStep", "step_kernel", "muscle_kernel", "fill_pennation", "activation_kernel",
           "ligament_kernel", "contact_kernel", "metabolic_kernel"]
