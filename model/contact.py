"""Foot-ground contact: 10 smooth spring-dampers (5 per foot), vectorised.

Anderson & Pandy (2001): "a series of spring-damper units distributed under the sole of each
foot. Four ground springs were located at the corners of the hind-foot segment, and one was
positioned at the distal end of the toes. ... The force acting in the vertical direction varied
exponentially with the height of the foot above the ground, while those applied in the fore-aft
and transverse directions varied linearly with the displacement of the foot in each of these
directions [Anderson & Pandy 1999]." The equations follow the exponential spring that F. C.
Anderson later published in Simbody (``ExponentialSpringForce``, citing A&P 1999): an
exponential normal force with Hunt-Crossley-type damping, and a damped linear friction spring
to a ground anchor ("spring zero") that sticks while loaded and is released when sliding.
Ground is y = 0, Y up; a point's height is h = pos_y.

    Fe    = F_ref exp(-(h - h_ref) / lam)                        elastic normal force   (C1)
    beta  = b_max Fe / (Fe + F_b)                                damping coefficient    (C2)
    Fy    = Fe * eps log(1 + exp((1 - beta vy / Fe) / eps))      smooth max(Fe - beta vy, 0) (C3)
    Fx,z  = -(Fe (p_xz - anchor) / l_h + beta v_xz)              friction spring        (C4)

(C3) is Fe (1 - c vy) of Hunt & Crossley with c = b_max / (Fe + F_b) (saturating so the damping
never exceeds b_max N s/m), passed through a softplus of scale eps so the ground never pulls.
(C4) is linear in the displacement from the anchor, with a stiffness Fe / l_h proportional to
the load (tangential stiffness ~ normal load), so it fades smoothly with the vertical load:
no Coulomb switch. The anchor obeys a smooth ODE, integrated exactly over a step:

    d anchor / dt = (p_xz - anchor) * rate,
    rate = k_air / (1 + Fe / F_air)^3 + k_slip (|p_xz - anchor| / (mu l_h))^32         (C5)

Off the ground (Fe << F_air) the anchor follows the point within 1 / k_air = 1 ms; loaded it
sticks (rate 0.0024 1/s at the static load); when the elastic friction ratio |d| / l_h
approaches mu the slip term releases it (rate 0.01 1/s at 0.7 mu, 34 1/s at 0.9 mu, 1000 1/s at
mu, 2e4 1/s at 1.1 mu): a smooth Coulomb limit (smoothing: the power 32, i.e. a transition
width of ~10 % of mu).

Parameters (ContactParams) and why:
- F_ref = m g / 5 at h_ref = -1 cm: one of five points carries a fifth of the body weight
  (75.1646 kg, gait2354) at 1 cm penetration: the heel pad of an adult compresses ~1 cm under
  body weight (the contact points of model/body.py lie on the skin of the sole).
- lam = 4 mm: stiffness Fe / lam = 36.9 kN/m per point at the static load; the force falls
  below 1 N at 1 cm above ground and below 0.01 N at 3 cm (swing clearance).
- b_max = 400 N s/m, F_b = 50 N: damping ratio ~0.2 of the body-weight mode at the static load
  (beta = 298 N s/m vs critical 2 sqrt(36.9e3 * 15 kg) = 1488), and beta dt / m < 2 for the
  0.22 kg toes at dt = 1 ms (explicit force application in PyBullet stays stable); at light
  load it acts as Hunt-Crossley with c = 8 s/m, so touch-down does not rebound.
- l_h = 1 cm, mu = 0.8: horizontal stiffness 14.7 kN/m per point at the static load (Simbody's
  default friction spring is 20 kN/m); static friction coefficient of a shoe/foot on a floor.

Symbols
-------
| symbol  | meaning                                          | unit   |
|---------|--------------------------------------------------|--------|
| p, v    | contact point position / velocity (world)        | m, m/s |
| h       | point height above ground (p_y)                  | m      |
| anchor  | ground anchor (x, z) of the friction spring      | m      |
| Fe      | elastic normal force                             | N      |
| F_ref   | Fe at h = h_ref                                  | N      |
| h_ref   | height at which Fe = F_ref                       | m      |
| lam     | exponential decay length                         | m      |
| beta    | damping coefficient (normal and tangential)      | N s/m  |
| b_max   | saturation of beta                               | N s/m  |
| F_b     | load at which beta = b_max / 2                   | N      |
| eps     | softplus smoothing scale of (C3) (dimensionless) | -      |
| l_h     | friction spring: displacement at which Fx = Fe   | m      |
| mu      | friction coefficient where the anchor slips      | -      |
| k_air   | anchor follow rate off the ground                | 1/s    |
| F_air   | load scale of the follow rate                    | N      |
| k_slip  | anchor release rate at the friction limit        | 1/s    |
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_G = 9.80665  # m/s^2, gait2354 gravity
_BODY_MASS = 75.1646  # kg, gait2354 total (model/data/GAIT2354_SUMMARY.md)
N_POINTS = 10


@dataclass(frozen=True)
class ContactParams:
    """Constants of Eqs. (C1)-(C5); units in the names' comments, reasons in the module doc."""

    f_ref: float = _BODY_MASS * _G / 5.0  # N, a fifth of body weight (147.4 N)
    h_ref: float = -0.010  # m, penetration at which Fe = f_ref (heel-pad compression ~1 cm)
    decay: float = 0.004  # m, exponential decay length lam
    b_max: float = 400.0  # N s/m, damping saturation (toe explicit stability at dt = 1 ms)
    f_b: float = 50.0  # N, half-saturation load of the damping
    eps: float = 0.1  # -, softplus scale of the normal damping factor (C3)
    slip_length: float = 0.010  # m, l_h
    mu: float = 0.8  # -, friction coefficient at which the anchor is released
    k_air: float = 1000.0  # 1/s, anchor follow rate off the ground
    f_air: float = 2.0  # N, load scale of the follow rate
    k_slip: float = 1000.0  # 1/s, anchor release rate at the friction limit

    def __post_init__(self):
        for name in ("f_ref", "decay", "b_max", "f_b", "eps", "slip_length", "mu", "k_air",
                     "f_air", "k_slip"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"ContactParams.{name} must be finite and > 0, got {v!r}")


def _check(name, arr, cols):
    if arr.shape != (N_POINTS, cols):
        raise ValueError(f"contact: {name} must have shape ({N_POINTS}, {cols}), got {arr.shape}")


def elastic_normal_force(params: ContactParams, height: np.ndarray) -> np.ndarray:
    """Fe of Eq. (C1), N, for heights (any shape) in m."""
    return params.f_ref * np.exp((params.h_ref - height) / params.decay)


def contact_forces(params: ContactParams, pos: np.ndarray, vel: np.ndarray,
                   anchor: np.ndarray) -> np.ndarray:
    """Ground forces on the 10 contact points, Eqs. (C1)-(C4).

    Args:
        params: ContactParams.
        pos: (10, 3) world positions, m (Y up, ground y = 0).
        vel: (10, 3) world velocities, m/s.
        anchor: (10, 2) anchors (x, z), m.

    Returns:
        (10, 3) forces in N, world frame, acting on the points.
    """
    fe = params.f_ref * np.exp((params.h_ref - pos[:, 1]) * (1.0 / params.decay))
    c = params.b_max / (fe + params.f_b)  # s/m, beta / Fe
    out = np.empty((N_POINTS, 3))
    out[:, 1] = (params.eps * fe) * np.logaddexp(0.0, (1.0 - c * vel[:, 1]) * (1.0 / params.eps))
    fe2 = fe[:, None]
    out[:, 0::2] = -(fe2 * ((pos[:, 0::2] - anchor) * (1.0 / params.slip_length) + c[:, None] * vel[:, 0::2]))
    return out


def anchor_step(params: ContactParams, pos: np.ndarray, anchor: np.ndarray, dt: float) -> np.ndarray:
    """Anchors after dt, Eq. (C5) integrated exactly with pos and the rate held over the step.

    Args:
        params: ContactParams.
        pos: (10, 3) world positions at the start of the step, m.
        anchor: (10, 2) anchors (x, z) at the start of the step, m.
        dt: step, s.

    Returns:
        (10, 2) anchors at the end of the step.
    """
    pxz = pos[:, 0::2]
    d = anchor - pxz
    u2 = np.einsum("ij,ij->i", d, d) * (1.0 / (params.mu * params.slip_length) ** 2)
    air = 1.0 + params.f_ref / params.f_air * np.exp((params.h_ref - pos[:, 1]) * (1.0 / params.decay))
    rate = params.k_air / (air * air * air) + params.k_slip * u2**16
    return pxz + d * np.exp(-dt * rate)[:, None]


def initial_anchor(pos: np.ndarray) -> np.ndarray:
    """Anchors (10, 2) directly under the points (no initial friction-spring stretch)."""
    pos = np.asarray(pos, dtype=float)
    _check("pos", pos, 3)
    return pos[:, 0::2].copy()
