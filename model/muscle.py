"""Hill-type musculotendon dynamics (54 muscles at once), stable at dt = 1 ms.

Anderson & Pandy (2001): "Each actuator was modeled as a 3-element, Hill-type muscle in series
with an elastic tendon [Zajac 1989] ... maximum shortening velocity ... 10 optimal muscle fiber
lengths per second". Curves (all normalised by Fmax, lengths by lopt, velocities by vmax):

    fl(l~)  = sum_i b1i exp(-0.5 (l~ - b2i)^2 / (b3i + b4i l~)^2)      De Groote et al. 2016,
                                                                       Ann Biomed Eng 44:2922, Eq. 2
    fv(v~)  = d1 asinh(d2 v~ + d3) + d4                                De Groote 2016 Eq. 3, with d4
                                                                       shifted so fv(0) = 1 exactly
    g(l~)   = (exp(kpe (l~ - 1)/e0) - 1) / (exp(kpe) - 1)              Thelen 2003, J Biomech Eng
                                                                       125:70, Eq. 3 (kpe=4, e0=0.6,
                                                                       gait2354's constants)
    fp(l~)  = (g + sqrt(g^2 + dp^2))/2 - cc exp(-kc (l~ - lc))         smooth max(g, 0) (scale dp) plus
                                                                       a fibre-compressive element
                                                                       (Millard et al. 2013, J Biomech
                                                                       Eng 135:021005) below ~0.5 lopt
    ft(e)   = kT sT log(1 + exp((e - cT)/sT))                          softplus with Thelen 2003's
                                                                       linear stiffness kT = 1.712/e0T,
                                                                       e0T = 0.033 (gait2354); cT set
                                                                       so that ft(e0T) = 1 exactly

Pennation at constant thickness: l sin(alpha) = lopt sin(alpha0) = h, so cos(alpha) =
sqrt(1 - (h/l)^2) and the fibre's projection on the tendon is x = l cos(alpha); tendon length
lt = lmt - x, strain e = lt/lts - 1.

Fibre velocity (well-posed inverse of the force balance ft = (a fl fv + fp) cos(alpha)):
    y   = (ft / cos(alpha) - fp) / (a fl + eps)                           (M1)
    ys  = y - sq(y - yhi) + sq(ylo - y) + c0,  sq(x) = (x + sqrt(x^2 + sy^2))/2   (M2, clip)
    v~  = fv^-1(ys) + kappa (y - ys),  fv^-1(ys) = (sinh((ys - d4)/d1) - d3) / d2   (M3)
eps = 0.01 is an activation floor inside the inverse (like OpenSim's minimum activation 0.01):
it keeps (M1) finite at a = 0 and acts as an always-on fibre of strength eps Fmax obeying fv
(it adds eps fv Fmax to the fibre force even at a = 0, i.e. about 1 % Fmax isometric). The
smooth clip (M2) keeps sinh's argument bounded ([ylo, yhi] = [-0.2, 2.0] is v~ in [-1.9, 2.0];
sq is an algebraic ("squareplus") smooth max with scale sy, free of overflow; c0 makes ys(1) = 1
exactly; inside [0, 1.8] the clip moves y by < 5e-4). Beyond it the fibre behaves as a linear damper,
kappa (y - ys) with kappa = 6 ~ the slope of fv^-1 at the bounds: the excess force
(y - ys)(a fl + eps) Fmax is carried by a damper of coefficient (a fl + eps) Fmax / (kappa vmax).
So v~ is a smooth, strictly increasing function of y and the balance ft = fibre force x
cos(alpha) holds exactly at every state (the damper part is reported in passive_fiber_force).

Initial state (equilibrium_fiber_length): the fibre length at which the fibre velocity of
(M1)-(M3) takes up the whole musculotendon rate, v = vmt cos(alpha) (M4), so the tendon force
has zero rate at t = 0 (vmt = 0: static balance).

Time stepping (muscle_step): linearly implicit (Rosenbrock-) Euler on dl/dt = f(l, lmt(t)),
    l' = l + dt (f + dt (df/dlmt) vmt) / (1 - dt J),  J ~ df/dl <= 0,
with J from the stiff part of (M1)-(M3) (tendon and passive stiffness through dv/dy; the fl
and pennation derivatives are left out: a W-method, still consistent, and A-stable for the stiff
tendon mode whose time constant is ~35 us for a ~ 0 in the short-tendon trunk muscles).
J <= 0, so 1 - dt J >= 1 and the step is bounded for any activation and any dt. Accuracy:
first order; at dt = 1 ms the tendon force differs from a dt = 1e-5 explicit reference by
< 0.5 % Fmax on a 2 Hz +-0.3 lopt length oscillation (tests/sim/test_muscle.py).

Symbols
-------
| symbol  | meaning                                              | unit |
|---------|------------------------------------------------------|------|
| Fmax    | peak isometric force                                 | N    |
| lopt    | optimal fibre length                                 | m    |
| lts     | tendon slack length                                  | m    |
| alpha0  | pennation at optimal fibre length                    | rad  |
| vmax    | max shortening velocity, 10 lopt/s                   | m/s  |
| l, lm   | fibre length (state)                                 | m    |
| l~      | l / lopt                                             | -    |
| v, v~   | fibre velocity (+ lengthening), v~ = v / vmax        | m/s, - |
| lmt,vmt | musculotendon length and its rate                    | m, m/s |
| a       | activation                                           | -    |
| e       | tendon strain lt/lts - 1                             | -    |
| eps     | activation floor in the inverse (M1), 0.01           | -    |
| sT      | tendon softplus smoothing scale, 0.003 (strain)      | -    |
| dp      | passive smooth-max scale, 1e-3 (force / Fmax)        | -    |
| sy      | clip smoothing scale in (M2), 0.02 (force / Fmax)    | -    |
| kappa   | dv~/dy beyond the clip (damper continuation), 6      | -    |
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# --- curve constants -------------------------------------------------------------------------
#: De Groote et al. (2016) active force-length, three Gaussians (rows: b1, b2, b3, b4).
FL_B1 = np.array([0.815, 0.433, 0.100])
FL_B2 = np.array([1.055, 0.717, 1.000])
FL_B3 = np.array([0.162, -0.030, 0.354])
FL_B4 = np.array([0.063, 0.200, 0.000])
#: De Groote et al. (2016) force-velocity; D4 shifted from 0.886 so that fv(0) = 1 exactly.
FV_D1, FV_D2, FV_D3 = -0.318, -8.149, -0.374
FV_D4 = 1.0 - FV_D1 * np.arcsinh(FV_D3)  # 0.88365
#: Thelen (2003) passive fibre curve with gait2354's KshapePassive = 4, FmaxMuscleStrain = 0.6.
PE_KPE, PE_E0 = 4.0, 0.6
PE_DELTA = 1e-3  # smooth-max scale for max(g, 0), force/Fmax
#: Fibre-compressive element (Millard 2013 idea): -CC exp(-KC (l~ - LC)); ~0 above 0.7 lopt.
COMP_C, COMP_K, COMP_L = 0.01, 20.0, 0.5
#: Tendon: Thelen (2003) FmaxTendonStrain 0.033 (gait2354) and linear stiffness 1.712/0.033.
TENDON_STRAIN_FMAX = 0.033
TENDON_K = 1.712 / TENDON_STRAIN_FMAX  # 51.9 (force/Fmax per unit strain)
TENDON_S = 0.003  # softplus scale, strain units
TENDON_C = TENDON_STRAIN_FMAX - TENDON_S * np.log(np.expm1(1.0 / (TENDON_K * TENDON_S)))
#: Activation floor inside the force-velocity inverse, and the smooth clip of its argument.
EPS_ACT = 0.01
Y_LO, Y_HI, Y_S = -0.2, 2.0, 0.02
#: Slope dv~/dy beyond the clip (linear-damper continuation, (M3)); ~ the slope of fv^-1 at
#: the clip bounds (5.8 at ylo, 6.4 at yhi), so v~(y) is nearly C1 there.
KAPPA = 6.0

_PE_A = PE_KPE / PE_E0
_PE_C = 1.0 / np.expm1(PE_KPE)
_FL_B2 = FL_B2[:, None]
_FL_B3 = FL_B3[:, None]
_FL_B4 = FL_B4[:, None]
_DV_DY = 1.0 / (FV_D1 * FV_D2)  # dv~/dys = cosh(w) / (d1 d2)


# --- curves (public, normalised) --------------------------------------------------------------
def force_length_active(lm_norm: np.ndarray) -> np.ndarray:
    """Active force-length factor fl(l~) (De Groote 2016); any shape; ~1 at l~ = 1."""
    ln = np.asarray(lm_norm, dtype=float)
    r = (ln - _FL_B2.reshape((3,) + (1,) * ln.ndim)) / (
        _FL_B3.reshape((3,) + (1,) * ln.ndim) + _FL_B4.reshape((3,) + (1,) * ln.ndim) * ln)
    return np.tensordot(FL_B1, np.exp(-0.5 * r * r), axes=1)


def force_length_passive(lm_norm: np.ndarray) -> np.ndarray:
    """Passive fibre force fp(l~) / Fmax (smooth Thelen 2003 + compressive element); any shape."""
    ln = np.asarray(lm_norm, dtype=float)
    g = (np.exp(_PE_A * (ln - 1.0)) - 1.0) * _PE_C
    return 0.5 * (g + np.sqrt(g * g + PE_DELTA**2)) - COMP_C * np.exp(-COMP_K * (ln - COMP_L))


def force_velocity(v_norm: np.ndarray) -> np.ndarray:
    """Force-velocity factor fv(v~), v~ = v / vmax, positive = lengthening (De Groote 2016)."""
    return FV_D1 * np.arcsinh(FV_D2 * np.asarray(v_norm, dtype=float) + FV_D3) + FV_D4


def force_velocity_inverse(fv: np.ndarray) -> np.ndarray:
    """v~ such that force_velocity(v~) = fv (exact inverse, unbounded; see (M3))."""
    return (np.sinh((np.asarray(fv, dtype=float) - FV_D4) / FV_D1) - FV_D3) / FV_D2


def tendon_force(strain: np.ndarray) -> np.ndarray:
    """Tendon force / Fmax at strain e = lt/lts - 1; equals 1 at e = 0.033, ~0 when slack."""
    return (TENDON_K * TENDON_S) * np.logaddexp(0.0, (np.asarray(strain, dtype=float) - TENDON_C) / TENDON_S)


# --- muscle state -----------------------------------------------------------------------------
@dataclass(frozen=True)
class MuscleOutput:
    """Muscle quantities for one state, each shape (n,) in SI units.

    tendon_force: N, force the musculotendon applies along its path (what the skeleton sees).
    fiber_length: m.  fiber_velocity: m/s, + lengthening.
    active_fiber_force: N, a * fl * fv * Fmax along the fibre.
    passive_fiber_force: N, (fp + eps * fv) * Fmax along the fibre (elastic + compressive
        elements and the activation-floor fibre, see the module docstring).
    pennation: rad.  fl: active force-length factor.  fv: force-velocity factor.
    """

    tendon_force: np.ndarray
    fiber_length: np.ndarray
    fiber_velocity: np.ndarray
    active_fiber_force: np.ndarray
    passive_fiber_force: np.ndarray
    pennation: np.ndarray
    fl: np.ndarray
    fv: np.ndarray


@dataclass(frozen=True)
class _Derived:
    table: object
    fmax: np.ndarray
    vmax: np.ndarray
    h: np.ndarray  # lopt sin(alpha0), m
    h2: np.ndarray  # h^2, m^2
    inv_lopt: np.ndarray
    inv_lts: np.ndarray
    zt_scale: np.ndarray  # 1 / (lts sT): tendon softplus argument per metre of tendon
    dft_scale: np.ndarray  # kT / (2 lts): d ft / d lt = dft_scale (1 + tanh(zt/2))
    dvdy_scale: np.ndarray  # vmax / (d1 d2): d v / d ys = dvdy_scale cosh(w)


_CACHE: list[_Derived] = []


def _derived(table) -> _Derived:
    # Cache the per-table constants (identity check, not equality: tables are immutable).
    for d in _CACHE:
        if d.table is table:
            return d
    arrs = {}
    for name in ("fmax", "lopt", "lts", "alpha0", "vmax"):
        arr = np.asarray(getattr(table, name), dtype=float)
        if arr.ndim != 1 or not np.all(np.isfinite(arr)):
            raise ValueError(f"muscle table field {name!r} must be a finite 1-D array, got {arr!r}")
        arrs[name] = arr
    for name in ("fmax", "lopt", "lts", "vmax"):
        if np.any(arrs[name] <= 0):
            raise ValueError(f"muscle table field {name!r} must be > 0 everywhere")
    h = arrs["lopt"] * np.sin(arrs["alpha0"])
    d = _Derived(table=table, fmax=arrs["fmax"], vmax=arrs["vmax"], h=h, h2=h * h,
                 inv_lopt=1.0 / arrs["lopt"], inv_lts=1.0 / arrs["lts"],
                 zt_scale=1.0 / (arrs["lts"] * TENDON_S),
                 dft_scale=0.5 * TENDON_K / arrs["lts"],
                 dvdy_scale=_DV_DY * arrs["vmax"])
    _CACHE.append(d)
    if len(_CACHE) > 8:
        del _CACHE[0]
    return d


_ZT_OFF = (1.0 + TENDON_C) / TENDON_S
_KTS = TENDON_K * TENDON_S
_YS2 = Y_S * Y_S


def _squareplus(x):
    return 0.5 * (x + np.sqrt(x * x + _YS2))


# shift so that ys(1) = 1 exactly: static balance is exactly zero fibre velocity
_YS_SHIFT = _squareplus(1.0 - Y_HI) - _squareplus(Y_LO - 1.0)
_INV_D1 = 1.0 / FV_D1
_INV_D2 = 1.0 / FV_D2
_PE_SHIFT = -_PE_A  # exp(A (l~ - 1)) = exp(A l~ + shift)
_COMP_SHIFT = COMP_K * COMP_L


def _evaluate(d: _Derived, lm, a, lmt, want_jacobian: bool):
    """Core of (M1)-(M3): (ft, fl, a fl, ca, ft/ca, ys, v~, J, dv/dlmt); J = None unless asked."""
    ln = lm * d.inv_lopt
    ca = np.sqrt(1.0 - d.h2 / (lm * lm))  # cos(alpha)
    zt = (lmt - lm * ca) * d.zt_scale - _ZT_OFF  # (strain - cT) / sT
    ft = _KTS * np.logaddexp(0.0, zt)
    r = (ln - _FL_B2) / (_FL_B3 + _FL_B4 * ln)
    fl = FL_B1 @ np.exp(-0.5 * r * r)
    g = np.exp(_PE_A * ln + _PE_SHIFT) * _PE_C - _PE_C
    comp = COMP_C * np.exp(_COMP_SHIFT - COMP_K * ln)
    ftca = ft / ca
    afl = a * fl
    denom = afl + EPS_ACT
    y = (ftca - 0.5 * (g + np.sqrt(g * g + PE_DELTA**2)) + comp) / denom
    hi = y - Y_HI
    lo = Y_LO - y
    ys = y + 0.5 * (lo + np.sqrt(lo * lo + _YS2) - hi - np.sqrt(hi * hi + _YS2)) + _YS_SHIFT
    w = (ys - FV_D4) * _INV_D1
    vn = (np.sinh(w) - FV_D3) * _INV_D2 + KAPPA * (y - ys)
    if not want_jacobian:
        return ft, fl, afl, ca, ftca, ys, vn, None, None
    # dv/dy: the interior slope cosh(w)/(d1 d2) at the clipped ys; at the clip bounds it is
    # 5.8-6.4 ~ KAPPA, the true slope beyond them, so the clip's own slope can be left out
    # (that also keeps J from vanishing when saturated: no overshoot of a tendon that turns
    # from slack to taut within one step).
    dvdy = d.dvdy_scale * np.cosh(w) / denom  # d v / d(ft/ca - fp), m/s
    dft = d.dft_scale * (1.0 + np.tanh(0.5 * zt)) / (ca * ca)  # d(ft/ca)/d lm (stiff part), 1/m
    # d fp / d l~ without the smooth-max factor (an over-estimate below l~ = 1 of at most
    # A C = 0.12; a larger |J| only damps the step, the method stays consistent).
    dfp = (_PE_A * (g + _PE_C) + COMP_K * comp) * d.inv_lopt
    return ft, fl, afl, ca, ftca, ys, vn, -dvdy * (dft + dfp), dvdy * dft * ca


def _output(d: _Derived, lm, ft, fl, afl, ca, ftca, ys, vn) -> MuscleOutput:
    afv = afl * ys
    return MuscleOutput(
        tendon_force=ft * d.fmax,
        fiber_length=lm,
        fiber_velocity=vn * d.vmax,
        active_fiber_force=afv * d.fmax,
        # everything but a fl fv: elastic + compressive, floor fibre eps fv, damper beyond the
        # clip; the balance ft = (active + passive) cos(alpha) holds exactly by (M1)-(M3).
        passive_fiber_force=(ftca - afv) * d.fmax,
        pennation=np.arccos(ca),
        fl=fl,
        fv=ys,
    )


def muscle_output(table, lm: np.ndarray, a: np.ndarray, lmt: np.ndarray) -> MuscleOutput:
    """Forces and fibre velocity for the current state.

    Args:
        table: MuscleTable-like (fmax, lopt, lts, alpha0, vmax; each (n,)).
        lm: fibre lengths, (n,), m, > lopt sin(alpha0).
        a: activations, (n,), in [0, 1].
        lmt: musculotendon lengths, (n,), m.
    """
    d = _derived(table)
    return _output(d, lm, *_evaluate(d, lm, a, lmt, False)[:7])


def muscle_step(table, lm: np.ndarray, a: np.ndarray, lmt: np.ndarray, vmt: np.ndarray,
                dt: float) -> tuple[np.ndarray, MuscleOutput]:
    """One linearly implicit Euler step of the fibre lengths (module docstring).

    Args:
        table: MuscleTable-like, fields (n,).
        lm: fibre lengths at the start of the step, (n,), m.
        a: activations over the step, (n,), in [0, 1].
        lmt: musculotendon lengths at the start, (n,), m.
        vmt: musculotendon lengthening rates over the step, (n,), m/s.
        dt: step, s.

    Returns:
        (lm at the end of the step, MuscleOutput at the START of the step).
    """
    d = _derived(table)
    ft, fl, afl, ca, ftca, ys, vn, jac, dv_dlmt = _evaluate(d, lm, a, lmt, True)
    lm_next = lm + dt * (vn * d.vmax + dt * dv_dlmt * vmt) / (1.0 - dt * jac)
    return lm_next, _output(d, lm, ft, fl, afl, ca, ftca, ys, vn)


def _balance(d: _Derived, x, a, lmt, target=0.0):
    """Residual of (M4) at projected fibre length x: v~ - target cos(alpha), target = vmt / vmax.
    v~ is a strictly increasing function of y (zero exactly at static balance y = fv(0) = 1)
    and y falls as x grows (the tendon shortens), so the residual changes sign once where
    cos(alpha) = x / lm varies slowly."""
    lm = np.sqrt(x * x + d.h * d.h)
    return _evaluate(d, lm, a, lmt, False)[6] - target * (x / lm)


# Bracket and iteration count of equilibrium_fiber_length's bisection (numerical choices, not
# physiology): the compressive element (COMP_*) holds a fibre above ~0.5 lopt, so 0.3 lopt is
# safely short (never shorter than a 0.02 lopt projection, for strongly pennate fibres); the
# long end leaves the tendon 5 % slack (strain -0.05), where it carries no force.
EQ_SHORT_FRACTION = 0.3  # lopt, short end of the fibre-length bracket
EQ_MIN_PROJECTION = 0.02  # lopt, floor of the projected fibre length x at the short end
EQ_SLACK_TENDON = 0.95  # lts, tendon length at the long end of the bracket (5 % slack)
EQ_MIN_WIDTH = 1.001  # x_hi >= EQ_MIN_WIDTH x_lo: a non-empty bracket even for a short lmt
EQ_ITERATIONS = 80  # bisection halvings (an upper bound: it stops once nothing changes)
_EQ_MEMO: list[tuple] = []  # (derived constants, input key, result) of the last calls, newest last
_EQ_MEMO_SIZE = 8


def equilibrium_fiber_length(table, a: np.ndarray, lmt: np.ndarray, iterations: int = EQ_ITERATIONS,
                             vmt: np.ndarray | None = None) -> np.ndarray:
    """Fibre length (n,) m at which the muscle is in force-length-velocity balance.

    With vmt (n,) m/s, the musculotendon lengthening rate (-R qd in the rollout), the balance
    is the one at which the tendon force does not change at t = 0: the fibre takes up all of
    vmt, d(lm cos(alpha))/dt = vmt, i.e. (pennation at constant thickness, x dx = lm dlm)
        v(lm) = vmt cos(alpha(lm))                                                     (M4)
    where v is the fibre velocity of (M1)-(M3) at that state. Then dlt/dt = 0 and dFt/dt = 0
    at t = 0: no start-up transient in the force (Anderson & Pandy 2001: initial fibre
    lengths from equilibrium at the initial joint velocities). vmt None (or zeros) is static
    balance, v = 0.

    Vectorised bisection on the projected fibre length x = lm cos(alpha) between
    EQ_SHORT_FRACTION lopt and the length at which the tendon is EQ_SLACK_TENDON lts. Where the
    residual has no sign change (musculotendon too short for any taut state), returns the short
    end.

    Cost (~2 ms per bisection of 80 halvings, ~28 us per residual evaluation): the bisection
    stops at its fixed point, when a halving changes no bracket (from then on every further
    halving would repeat it exactly: the step is a function of the bracket alone), which is
    bitwise the result of all ``iterations`` halvings, after ~55 of them in double precision.
    The last results are memoised by the table's identity and the exact bytes of (a, lmt,
    iterations): a
    finite-difference sweep starts most rollouts from the same initial state. Fresh arrays.
    """
    d = _derived(table)
    a = np.broadcast_to(np.asarray(a, float), d.fmax.shape)
    lmt = np.broadcast_to(np.asarray(lmt, float), d.fmax.shape)
    target = np.zeros(d.fmax.shape) if vmt is None else np.broadcast_to(np.asarray(vmt, float), d.fmax.shape) / d.vmax
    key = (a.tobytes(), lmt.tobytes(), int(iterations), target.tobytes())
    for dk, k, lm in _EQ_MEMO:
        if dk is d and k == key:  # the memo keeps d alive: identity cannot be reused
            return lm.copy()
    lopt = 1.0 / d.inv_lopt
    x_lo = np.sqrt(np.maximum((EQ_SHORT_FRACTION * lopt) ** 2 - d.h**2, (EQ_MIN_PROJECTION * lopt) ** 2))
    x_hi = np.maximum(lmt - EQ_SLACK_TENDON / d.inv_lts, x_lo * EQ_MIN_WIDTH)
    r_lo = _balance(d, x_lo, a, lmt, target)
    lo, hi = x_lo.copy(), x_hi.copy()
    s_lo = np.sign(r_lo)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        same = np.sign(_balance(d, mid, a, lmt, target)) == s_lo
        lo_next = np.where(same, mid, lo)
        hi_next = np.where(same, hi, mid)
        if np.array_equal(lo_next, lo) and np.array_equal(hi_next, hi):
            break  # fixed point: the remaining halvings would change nothing
        lo, hi = lo_next, hi_next
    x = np.where(r_lo > 0, 0.5 * (lo + hi), x_lo)
    lm = np.sqrt(x * x + d.h * d.h)
    _EQ_MEMO.append((d, key, lm.copy()))
    if len(_EQ_MEMO) > _EQ_MEMO_SIZE:
        del _EQ_MEMO[0]
    return lm
