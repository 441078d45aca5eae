"""Muscle metabolic energy rates: the five terms of Anderson & Pandy (2001), Eq. (1).

    E_dot = B + sum_m (A_m + M_m + S_m + W_m)                          (paper Eq. 1)

Anderson & Pandy's own heat model (Anderson 1999 thesis) is not available to us; we use
Bhargava, Pandy & Anderson (2004, J Biomech 37:81-88), a descendant of it with exactly these
terms (activation, maintenance, shortening heat, mechanical work, basal), in the form and with
the defaults of OpenSim's Bhargava2004MuscleMetabolicsProbe:

    A = m phi [f_ST A_ST sin(pi u / 2) + f_FT A_FT (1 - cos(pi u / 2))]             (E1)
    M = m L(l~) [f_ST M_ST sin(pi a / 2) + f_FT M_FT (1 - cos(pi a / 2))]           (E2)
    S = (0.16 F_iso + 0.18 F_ce) g(v),   F_iso = a fl Fmax                          (E3)
    W = -F_ce v                                                                      (E4)
    B = 1.2 W/kg x body mass                                                         (E5)

- Activation heat uses the excitation u, maintenance the activation a (Bhargava 2004).
  phi = 1 (the stimulation-decay factor off, as in OpenSim and PredSim).
- L(l~): OpenSim's default piecewise-linear maintenance length dependence, points
  (0, 0.5) (0.5, 0.5) (1, 1) (1.5, 0) (2, 0), with its corners rounded by smooth ramps of
  scale 0.02 (in l~); see ``maintenance_length_factor``.
- Shortening heat (E3): Bhargava's force-dependent coefficient for shortening. g(v) is a smooth
  max(-v, 0) that is 0 with zero slope at v = 0 and never negative:
      g(v) = (q - v)(1 - vs/q) / 2,  q = sqrt(v^2 + vs^2),  vs = 0.01 vmax
  (g ~ -v - vs when shortening faster than a few vs, ~ v^2/(4 vs) near 0, ~ vs^2/(4 v) -> 0 when
  lengthening). Bhargava's lengthening coefficient (0.157 F_ce, a negative heat) is NOT used:
  every heat term here is >= 0, so the total heat of each muscle is >= 0 by construction.
- Mechanical work (E4), v positive = lengthening: positive when shortening; negative work
  (lengthening under load) IS counted, as in Bhargava 2004 / OpenSim's default
  include_negative_mechanical_work. So A + M + S + W of a muscle can be negative while it is
  stretched; ``muscle_total_rate`` offers OpenSim's "forbid negative total power" rule as a
  smooth floor for callers that want it; Eq. (1) itself sums the raw terms.
- Muscle mass m = Fmax / sigma * rho * lopt with sigma = 0.25 MPa (Bhargava) and
  rho = 1059.7 kg/m^3; fibre types 50 % slow-twitch in every muscle (no per-muscle data).
- Basal: 1.2 W/kg (Bhargava 2004 / OpenSim default). Anderson & Pandy (2001, Table 1) report
  107 J/s for their 71.005 kg model, i.e. 1.51 W/kg (``BASAL_ANDERSON_PANDY_W_PER_KG``).

Symbols
-------
| symbol      | meaning                                             | unit  |
|-------------|-----------------------------------------------------|-------|
| m           | muscle mass                                         | kg    |
| u, a        | excitation, activation                              | -     |
| f_ST, f_FT  | slow / fast-twitch fibre fractions (0.5, 0.5)       | -     |
| A_ST, A_FT  | activation heat constants 40, 133                   | W/kg  |
| M_ST, M_FT  | maintenance heat constants 74, 111                  | W/kg  |
| phi         | activation-heat decay factor (1)                    | -     |
| l~          | fibre length / lopt                                 | -     |
| fl          | active force-length factor                          | -     |
| F_ce        | active (contractile) fibre force a fl fv Fmax       | N     |
| v           | fibre velocity, + lengthening                       | m/s   |
| vs          | smoothing velocity of g, 0.01 vmax                  | m/s   |
| A, M, S, W  | activation, maintenance, shortening heat, work rate | W     |
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Anderson & Pandy (2001) Table 1: basal heat 107 J/s for a 71.005 kg model.
BASAL_ANDERSON_PANDY_W_PER_KG = 107.0 / 71.005


@dataclass(frozen=True)
class MetabolicParams:
    """Constants of Eqs. (E1)-(E5), Bhargava et al. (2004) / OpenSim defaults."""

    slow_twitch_fraction: float = 0.5  # -, assumed for every muscle
    activation_slow: float = 40.0  # W/kg, A_ST
    activation_fast: float = 133.0  # W/kg, A_FT
    maintenance_slow: float = 74.0  # W/kg, M_ST
    maintenance_fast: float = 111.0  # W/kg, M_FT
    decay_factor: float = 1.0  # -, phi
    shortening_iso: float = 0.16  # -, coefficient of F_iso in (E3)
    shortening_ce: float = 0.18  # -, coefficient of F_ce in (E3)
    velocity_smoothing: float = 0.01  # -, vs / vmax in g(v)
    length_smoothing: float = 0.02  # -, squareplus scale of the corners of L(l~)
    specific_tension: float = 0.25e6  # Pa, sigma
    density: float = 1059.7  # kg/m^3, rho
    basal_w_per_kg: float = 1.2  # W/kg

    def __post_init__(self):
        if not 0.0 <= self.slow_twitch_fraction <= 1.0:
            raise ValueError(f"MetabolicParams.slow_twitch_fraction must be in [0, 1], got {self.slow_twitch_fraction!r}")
        for name in ("velocity_smoothing", "length_smoothing", "specific_tension", "density"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MetabolicParams.{name} must be > 0, got {getattr(self, name)!r}")


def muscle_masses(table, params: MetabolicParams = MetabolicParams()) -> np.ndarray:
    """Muscle masses (n,) kg: m = Fmax / sigma * rho * lopt (PCSA x optimal length x density)."""
    return np.asarray(table.fmax, float) / params.specific_tension * params.density * np.asarray(table.lopt, float)


def basal_rate(body_mass_kg: float, params: MetabolicParams = MetabolicParams()) -> float:
    """Whole-body basal heat rate B, W (Eq. E5)."""
    if not body_mass_kg > 0:
        raise ValueError(f"basal_rate: body mass must be > 0 kg, got {body_mass_kg!r}")
    return params.basal_w_per_kg * float(body_mass_kg)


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


def metabolic_rates(params: MetabolicParams, masses: np.ndarray, table, u: np.ndarray, a: np.ndarray,
                    lm: np.ndarray, vm: np.ndarray, active_force: np.ndarray,
                    fl: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-muscle rates of Eqs. (E1)-(E4), each (n,) W.

    Args:
        params: MetabolicParams.
        masses: (n,) kg from muscle_masses.
        table: MuscleTable-like (fmax, lopt, vmax used), fields (n,).
        u, a: (n,) excitation and activation, in [0, 1].
        lm: (n,) fibre length, m.   vm: (n,) fibre velocity, m/s, + lengthening.
        active_force: (n,) N, a fl fv Fmax (MuscleOutput.active_fiber_force).
        fl: (n,) active force-length factor (MuscleOutput.fl).

    Returns:
        (activation A, maintenance M, shortening S, work W), each (n,) W; A, M, S >= 0.
    """
    fst = params.slow_twitch_fraction
    fft = 1.0 - fst
    hu = u * _HALF_PI
    ha = a * _HALF_PI
    c_as, c_af = params.decay_factor * fst * params.activation_slow, params.decay_factor * fft * params.activation_fast
    act = masses * (c_as * np.sin(hu) + c_af * (1.0 - np.cos(hu)))
    c_ms, c_mf = fst * params.maintenance_slow, fft * params.maintenance_fast
    maint = (masses * maintenance_length_factor(lm / table.lopt, params)) * (
        c_ms * np.sin(ha) + c_mf * (1.0 - np.cos(ha)))
    vs = params.velocity_smoothing * table.vmax
    q = np.sqrt(vm * vm + vs * vs)
    short = ((params.shortening_iso * table.fmax) * (a * fl) + params.shortening_ce * active_force) * (
        0.5 * (q - vm) * (1.0 - vs / q))
    return act, maint, short, -active_force * vm


def muscle_total_rate(act, maint, short, work, scale_w: float = 0.1) -> np.ndarray:
    """A + M + S + W per muscle with OpenSim's 'forbid negative total power' as a smooth floor.

    Returns 0.5 (E + sqrt(E^2 + scale^2)) in W: always > 0, ~E for E >> scale, scale/2 at E = 0,
    -> 0 for E << -scale. Not used by Eq. (1) unless the caller chooses to.
    """
    e = act + maint + short + work
    return 0.5 * (e + np.sqrt(e * e + scale_w * scale_w))
