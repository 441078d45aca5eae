"""Muscle metabolic energy rates: the five terms of Anderson & Pandy (2001), Eq. (1).

    E_dot = B + sum_m (A_m + M_m + S_m + W_m)                          (paper Eq. 1)

Anderson & Pandy's own heat model (Anderson 1999 thesis) is not available to us. We implement
one published model exactly as named: Bhargava, Pandy & Anderson (2004, J Biomech 37:81-88) in
the form of OpenSim's ``Bhargava2004MuscleMetabolicsProbe`` (opensim-core,
OpenSim/Simulation/Model/Bhargava2004MuscleMetabolicsProbe.cpp, ``constructProperties`` and
``computeProbeInputs``) with that probe's default switches, so OpenSim users can check our
numbers. Per muscle, with u, a, F_CE scaled by the effort factor e (default 1):

    A  = m phi [r A_ST sin(pi u / 2) + (1 - r) A_FT (1 - cos(pi u / 2))]            (E1)
    M  = m L(l~) [r M_ST sin(pi u / 2) + (1 - r) M_FT (1 - cos(pi u / 2))]          (E2)
    S  = a_s P(v) - a_l N(v)     (OpenSim: S = -alpha v, alpha = a_s if v <= 0 else a_l) (E3)
         default (use_force_dependent_shortening_prop_constant = false):
             a_s = 0.25 F_tot,                      a_l = 0
         force dependent (true):
             a_s = 0.16 F_iso + 0.18 F_tot,         a_l = 0.157 F_tot
    W  = -F_CE v                 (include_negative_mechanical_work = true, default)  (E4)
       =  F_CE P(v)              (false: only positive work)
    S += Q(-(A + M + S + W))     (forbid_negative_total_power = true, default)        (E5)
    S += Q(h_min m - (A + M + S))  (enforce_minimum_heat_rate_per_muscle = true,     (E6)
                                 default; h_min = 1.0 W/kg; only when A, M, S are all on)
    B  = b_c (body mass)^b_e     (basal_coefficient, basal_exponent)                  (E7)

F_tot = F_CE + F_passive (OpenSim's fiber_force_total), F_iso = a fl Fmax, v the fibre velocity
(+ lengthening). Both A and M use the excitation u, as the probe computes them (the previous
version of this module used the activation for M, attributing that to Bhargava 2004, which we
could not check; we follow the probe we name). phi = 1 is the probe's
hard-coded "decay_function_value" ("as used by Anderson & Pandy (1999)"). L(l~) is the probe's
default PiecewiseLinearFunction (0, 0.5) (0.5, 0.5) (1, 1) (1.5, 0) (2, 0).

What the issue claimed, checked against that source: the constant coefficient 0.25 is the
default (true; it multiplies F_CE + F_passive, and lengthening heat is 0); forbid negative total
power is on by default and is done by raising S (true); the 1 W/kg minimum heat rate per muscle
is also in the Bhargava2004 probe, on by default (``enforce_minimum_heat_rate_per_muscle``,
"adapted from Umberger(2003), page 104"), not only in Umberger2010's probe. It clamps the heat
A + M + S (after E5), not the total.

Smooth versions (finite differences of whole rollouts must survive): every switch on a sign
is a squareplus with a stated scale, and each converges to the exact rule as its scale -> 0
(tests/sim/test_metabolics.py):
    P(v) = (q - v)(1 - vs/q) / 2 ~ max(-v, 0),  N(v) = P(-v) ~ max(v, 0),
           q = sqrt(v^2 + vs^2),  vs = 0.01 vmax
    Q(x) = (x + sqrt(x^2 + ps^2)) / 2 ~ max(x, 0),   ps = 0.5 W/kg x m
Why ps = 0.5 W/kg: the forbid floor (E5) acts every step on muscles stretched under load, and
a control step h moves their E by ~(dE/du) h per step; at ps = 0.05 W/kg the floor's curvature
showed in the cost's forward differences (the 1e-5 vs 1e-4 gap was 0.30 of the 1e-3 vs 1e-4
gap for excitation node 3 of muscle 21, where a smooth function gives 0.1; at 0.5 W/kg: 0.10).
Its bias is ps / 2 = 0.25 W/kg x m where E = 0 exactly, and ps^2 / (4 h_min) = 0.06 W/kg x m
for a resting muscle on the minimum-heat floor.
P is 0 with zero slope at v = 0 (an isometric muscle has no shortening heat, as in the probe),
~ -v - vs when shortening faster than a few vs and ~ vs^2 / (4 |v|) -> 0 when lengthening; so
|P - max(-v, 0)| <= vs. Q's bias is ps / 2 at x = 0 and -> 0 away from it.
The two floors (E5), (E6) and their corrections go into S, as OpenSim does for (E5); so the
four reported terms always add up to the muscle's total. Positive and negative muscle work are
reported separately, W+ = max(W, 0) and W- = W - W+ <= 0 per muscle, summed over muscles and
integrated (J per half cycle); they are only reported, never differentiated, so the split is
exact. The cost uses the net W = W+ + W- (both), and with (E5) on a muscle's negative work can
only cancel its own heat, never make its total negative.

Basal coefficient: default 1.2 W/kg, the probe's default ("for standing (Umberger, 2003,
p105)"): the model named here, checkable in OpenSim. Anderson & Pandy's Table 1 implies
107 J/s / 71.005 kg = 1.51 W/kg (``BASAL_ANDERSON_PANDY_W_PER_KG``); set basal_coefficient to it
to compare with the paper's basal row. We do not default to it because the paper's other heat
terms come from a model we do not have (Anderson 1999), so matching only B would not make the
totals comparable, while the probe's own default makes every term checkable.

Muscle mass m = Fmax / sigma * rho * lopt (the probe's default: sigma = 0.25 MPa, rho =
1059.7 kg/m^3); fibre types r = 0.5 in every muscle (probe default; no per-muscle data).

Symbols
-------
| symbol      | meaning                                             | unit  |
|-------------|-----------------------------------------------------|-------|
| m           | muscle mass                                         | kg    |
| u, a        | excitation, activation (x effort factor e)          | -     |
| r           | slow-twitch fibre ratio (0.5)                       | -     |
| A_ST, A_FT  | activation heat constants 40, 133                   | W/kg  |
| M_ST, M_FT  | maintenance heat constants 74, 111                  | W/kg  |
| phi         | activation-heat decay factor (1)                    | -     |
| l~          | fibre length / lopt                                 | -     |
| fl          | active force-length factor                          | -     |
| F_CE        | active (contractile) fibre force a fl fv Fmax (x e) | N     |
| F_passive   | passive fibre force (MuscleOutput)                  | N     |
| F_tot       | F_CE + F_passive                                    | N     |
| F_iso       | a fl Fmax (x e)                                     | N     |
| v           | fibre velocity, + lengthening                       | m/s   |
| vs          | velocity smoothing of P, N: 0.01 vmax               | m/s   |
| ps          | power smoothing of Q: 0.5 W/kg x m                  | W     |
| h_min       | minimum heat rate per muscle mass (1.0)             | W/kg  |
| b_c, b_e    | basal coefficient (1.2) and exponent (1)            | W/kg^b_e, - |
| A, M, S, W  | activation, maintenance, shortening heat, work rate | W     |
| W+, W-      | positive and negative part of W                     | W     |
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .configtools import ConfigError, doc

#: Anderson & Pandy (2001) Table 1: basal heat 107 J/s for a 71.005 kg model (1.507 W/kg).
BASAL_ANDERSON_PANDY_W_PER_KG = 107.0 / 71.005

_SRC = "OpenSim Bhargava2004MuscleMetabolicsProbe"


@dataclass(frozen=True)
class MetabolicParams:
    """Switches and constants of Eqs. (E1)-(E7) (TOML table [gait.metabolics]); every default
    is the default of OpenSim's Bhargava2004MuscleMetabolicsProbe (its constructProperties, its
    MetabolicMuscleParameter defaults and the constants of computeProbeInputs)."""

    # -- switches (probe properties) --
    activation_rate_on: bool = field(default=True, metadata=doc(f"include A (E1) (default true, {_SRC})"))
    maintenance_rate_on: bool = field(default=True, metadata=doc(f"include M (E2) (default true, {_SRC})"))
    shortening_rate_on: bool = field(default=True, metadata=doc(f"include S (E3) (default true, {_SRC})"))
    basal_rate_on: bool = field(default=True, metadata=doc(f"include B (E7) (default true, {_SRC})"))
    mechanical_work_rate_on: bool = field(default=True, metadata=doc(f"include W (E4) (default true, {_SRC})"))
    enforce_minimum_heat_rate_per_muscle: bool = field(default=True, metadata=doc(
        f"floor A + M + S at minimum_heat_rate_w_per_kg x m when A, M, S are on (E6) (default true, {_SRC})"))
    use_force_dependent_shortening_prop_constant: bool = field(default=False, metadata=doc(
        f"Bhargava's force-dependent alpha instead of the constant 0.25 F_tot (E3) (default false, {_SRC})"))
    include_negative_mechanical_work: bool = field(default=True, metadata=doc(
        f"W = -F_CE v also while lengthening (E4) (default true, {_SRC})"))
    forbid_negative_total_power: bool = field(default=True, metadata=doc(
        f"raise S so that A + M + S + W >= 0 per muscle (E5) (default true, {_SRC})"))
    # -- whole-body constants --
    basal_coefficient: float = field(default=1.2, metadata=doc(
        f"b_c of (E7), W/kg^basal_exponent (default 1.2, {_SRC}; 1.507 = Anderson & Pandy 2001 Table 1)"))
    basal_exponent: float = field(default=1.0, metadata=doc(f"b_e of (E7), 1 (default 1.0, {_SRC})"))
    muscle_effort_scaling_factor: float = field(default=1.0, metadata=doc(
        f"e: scales u, a and F_CE inside the probe, 1 (default 1.0, {_SRC})"))
    minimum_heat_rate_w_per_kg: float = field(default=1.0, metadata=doc(
        f"h_min of (E6), W/kg (default 1.0, {_SRC} computeProbeInputs, after Umberger 2003 p104)"))
    decay_function_value: float = field(default=1.0, metadata=doc(
        f"phi of (E1), 1 (default 1.0, hard-coded in {_SRC} 'as used by Anderson & Pandy (1999)')"))
    # -- shortening heat coefficients (computeProbeInputs; Bhargava 2004 for the force-dependent ones) --
    shortening_constant: float = field(default=0.25, metadata=doc(
        f"alpha / F_tot when shortening, constant form, 1 (default 0.25, {_SRC})"))
    lengthening_constant: float = field(default=0.0, metadata=doc(
        f"alpha / F_tot when lengthening, constant form, 1 (default 0.0, {_SRC})"))
    shortening_iso: float = field(default=0.16, metadata=doc(
        "coefficient of F_iso when shortening, force-dependent form, 1 (default 0.16, Bhargava 2004)"))
    shortening_ce: float = field(default=0.18, metadata=doc(
        "coefficient of F_tot when shortening, force-dependent form, 1 (default 0.18, Bhargava 2004)"))
    lengthening_ce: float = field(default=0.157, metadata=doc(
        "coefficient of F_tot when lengthening, force-dependent form, 1 (default 0.157, Bhargava 2004)"))
    # -- muscle constants (MetabolicMuscleParameter defaults, "from Bhargava et al (2004)") --
    slow_twitch_fraction: float = field(default=0.5, metadata=doc(f"r, every muscle, 1 (default 0.5, {_SRC})"))
    activation_slow: float = field(default=40.0, metadata=doc("A_ST, W/kg (default 40, Bhargava 2004)"))
    activation_fast: float = field(default=133.0, metadata=doc("A_FT, W/kg (default 133, Bhargava 2004)"))
    maintenance_slow: float = field(default=74.0, metadata=doc("M_ST, W/kg (default 74, Bhargava 2004)"))
    maintenance_fast: float = field(default=111.0, metadata=doc("M_FT, W/kg (default 111, Bhargava 2004)"))
    specific_tension: float = field(default=0.25e6, metadata=doc(f"sigma, Pa (default 0.25e6, {_SRC})"))
    density: float = field(default=1059.7, metadata=doc(f"rho, kg/m^3 (default 1059.7, {_SRC})"))
    # -- smoothing (ours: the probe's rules are exact switches) --
    velocity_smoothing: float = field(default=0.01, metadata=doc(
        "vs / vmax of P(v), N(v) in (E3), (E4), 1 (default 0.01)"))
    length_smoothing: float = field(default=0.02, metadata=doc(
        "squareplus scale of the corners of L(l~) in (E2), 1 (default 0.02)"))
    power_smoothing_w_per_kg: float = field(default=0.5, metadata=doc(
        "ps / m of Q in (E5), (E6), W/kg (default 0.5: forward differences of a rollout at steps "
        "1e-3..1e-5 stay first order; 0.05 did not)"))

    def __post_init__(self):
        if not 0.0 <= self.slow_twitch_fraction <= 1.0:
            raise ConfigError(f"MetabolicParams.slow_twitch_fraction must be in [0, 1], got {self.slow_twitch_fraction!r}")
        for name in ("velocity_smoothing", "length_smoothing", "power_smoothing_w_per_kg", "specific_tension",
                     "density"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"MetabolicParams.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("basal_coefficient", "muscle_effort_scaling_factor", "minimum_heat_rate_w_per_kg",
                     "decay_function_value"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"MetabolicParams.{name} must be >= 0, got {getattr(self, name)!r}")

    def validate(self) -> None:
        self.__post_init__()

    @property
    def heat_all_on(self) -> bool:
        """A, M and S all on: the probe then sums the (possibly floored) total heat (E6)."""
        return self.activation_rate_on and self.maintenance_rate_on and self.shortening_rate_on


def muscle_masses(table, params: MetabolicParams = MetabolicParams()) -> np.ndarray:
    """Muscle masses (n,) kg: m = Fmax / sigma * rho * lopt (PCSA x optimal length x density)."""
    return np.asarray(table.fmax, float) / params.specific_tension * params.density * np.asarray(table.lopt, float)


def basal_rate(body_mass_kg: float, params: MetabolicParams = MetabolicParams()) -> float:
    """Whole-body basal heat rate B, W (Eq. E7); 0 when basal_rate_on is false."""
    if not body_mass_kg > 0:
        raise ValueError(f"basal_rate: body mass must be > 0 kg, got {body_mass_kg!r}")
    if not params.basal_rate_on:
        return 0.0
    return params.basal_coefficient * float(body_mass_kg) ** params.basal_exponent


# Arguments of the four ramps of L: r(l~ - 0.5), r(l~ - 1), r(1.5 - l~), r(1 - l~).
_L_SIGN = np.array([[1.0], [1.0], [-1.0], [-1.0]])
_L_OFF = np.array([[-0.5], [-1.0], [1.5], [1.0]])
_HALF_PI = 0.5 * np.pi


def maintenance_length_factor(lm_norm: np.ndarray, params: MetabolicParams = MetabolicParams()) -> np.ndarray:
    """L(l~) (n,): smoothed OpenSim default length dependence of the maintenance heat, >= 0.

    L = 0.5 (1 + S1) (1 - S2) with smooth steps S1 (0 -> 1 over l~ in [0.5, 1]) and S2 (over
    [1, 1.5]) built from smooth ramps r(x) = (x + sqrt(x^2 + s^2)) / 2 ("squareplus", scale s,
    no overflow): S1 = (r(l~-0.5) - r(l~-1)) / 0.5 and 1 - S2 = (r(1.5-l~) - r(1-l~)) / 0.5. As
    differences of a monotone function both factors are >= 0 even in floating point.
    """
    s = params.length_smoothing
    x = np.asarray(lm_norm, dtype=float) * _L_SIGN + _L_OFF
    rr = x + np.sqrt(x * x + s * s)  # 2 r(x)
    return 0.5 * (1.0 + rr[0] - rr[1]) * (rr[2] - rr[3])


def switch_factors(params: MetabolicParams) -> np.ndarray:
    """The switches as numbers (read by the compiled kernel too), in this order: on_A, on_M,
    on_S, on_W, minimum heat applies (enforce and A, M, S on), forbid negative total power,
    include negative work, force-dependent shortening constant; each 0.0 or 1.0."""
    p = params
    return np.array([p.activation_rate_on, p.maintenance_rate_on, p.shortening_rate_on, p.mechanical_work_rate_on,
                     p.enforce_minimum_heat_rate_per_muscle and p.heat_all_on, p.forbid_negative_total_power,
                     p.include_negative_mechanical_work, p.use_force_dependent_shortening_prop_constant], dtype=float)


def metabolic_rates(params: MetabolicParams, masses: np.ndarray, table, u: np.ndarray, a: np.ndarray,
                    lm: np.ndarray, vm: np.ndarray, active_force: np.ndarray, passive_force: np.ndarray,
                    fl: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-muscle rates of Eqs. (E1)-(E6), each (n,) W.

    Args:
        params: MetabolicParams.
        masses: (n,) kg from muscle_masses.
        table: MuscleTable-like (fmax, lopt, vmax used), fields (n,).
        u, a: (n,) excitation and activation, in [0, 1].
        lm: (n,) fibre length, m.   vm: (n,) fibre velocity, m/s, + lengthening.
        active_force: (n,) N, a fl fv Fmax (MuscleOutput.active_fiber_force).
        passive_force: (n,) N (MuscleOutput.passive_fiber_force).
        fl: (n,) active force-length factor (MuscleOutput.fl).

    Returns:
        (activation A, maintenance M, shortening S, work W, positive work W+ = max(W, 0)),
        each (n,) W, switched-off terms 0; S includes the corrections of (E5), (E6);
        W- = W - W+ <= 0.
    """
    on_a, on_m, on_s, on_w, min_heat, forbid, neg_work, force_dep = switch_factors(params)
    e = params.muscle_effort_scaling_factor
    fst = params.slow_twitch_fraction
    fft = 1.0 - fst
    hu = (e * u) * _HALF_PI
    exc_slow, exc_fast = fst * np.sin(hu), fft * (1.0 - np.cos(hu))
    act = (masses * params.decay_function_value) * (params.activation_slow * exc_slow + params.activation_fast * exc_fast)
    maint = (masses * maintenance_length_factor(lm / table.lopt, params)) * (
        params.maintenance_slow * exc_slow + params.maintenance_fast * exc_fast)
    f_ce = e * active_force
    f_tot = f_ce + passive_force
    vs = params.velocity_smoothing * table.vmax
    root = np.sqrt(vm * vm + vs * vs)
    damp = 0.5 * (1.0 - vs / root)
    short_part = (root - vm) * damp  # P(v) ~ max(-v, 0), m/s
    length_part = (root + vm) * damp  # N(v) = P(-v) ~ max(v, 0), m/s
    if force_dep:
        a_s = params.shortening_iso * ((e * a) * fl * table.fmax) + params.shortening_ce * f_tot
        a_l = params.lengthening_ce * f_tot
    else:
        a_s = params.shortening_constant * f_tot
        a_l = params.lengthening_constant * f_tot
    short = a_s * short_part - a_l * length_part
    work = -f_ce * vm if neg_work else f_ce * short_part
    ps = params.power_smoothing_w_per_kg * masses
    ps2 = ps * ps
    if forbid:  # (E5): S += Q(-E)
        tot = act + maint + short + work
        short = short + 0.5 * (np.sqrt(tot * tot + ps2) - tot)
    if min_heat:  # (E6): S += Q(h_min m - H)
        gap = params.minimum_heat_rate_w_per_kg * masses - (act + maint + short)
        short = short + 0.5 * (gap + np.sqrt(gap * gap + ps2))
    work = work * on_w
    # reported only (never in the cost or constraints, so an exact split costs no smoothness)
    work_pos = np.maximum(work, 0.0)
    return act * on_a, maint * on_m, short * on_s, work, work_pos
