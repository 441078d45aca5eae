"""Foot-ground contact: 10 smooth spring-dampers (5 per foot), vectorised.

Anderson & Pandy (2001): "a series of spring-damper units distributed under the sole of each
foot. Four ground springs were located at the corners of the hind-foot segment, and one was
positioned at the distal end of the toes. ... The force acting in the vertical direction varied
exponentially with the height of the foot above the ground, while those applied in the fore-aft
and transverse directions varied linearly with the displacement of the foot in each of these
directions [Anderson & Pandy 1999]." The normal force follows the exponential spring that
F. C. Anderson later published in Simbody (``ExponentialSpringForce``, citing A&P 1999): an
exponential elastic force with load-dependent, saturating Hunt-Crossley damping. Ground is
y = 0, Y up; a point's height is h = pos_y.

    Fe    = F_ref exp(-(h - h_ref) / lam)                        elastic normal force   (C1)
    beta  = b_max Fe / (Fe + F_b)                                damping coefficient    (C2)
    Fy    = Fe * eps log(1 + exp((1 - beta vy / Fe) / eps))      smooth max(Fe - beta vy, 0) (C3)

The horizontal force is linear in the displacement z (x, z components) of a "bristle" between
the point and the ground (stick), and the bristle yields like a Dahl friction element; the
resulting bristle force Fb is then saturated smoothly by the Coulomb bound mu Fy of the normal
force actually applied (C3), so no tangential force exists without a normal one:

    Fb    = -(Fe / l_h) z - beta (v_xz - r_slip z),  r_slip = s(|v_xz|) / (mu l_h)         (C4)
    Fx,z  = Fb / (1 + (|Fb| / (mu Fy))^p)^(1/p)                                            (C6)
    dz/dt = v_xz - r z,  r = r_slip + k_air / (1 + Fe / F_air)^3                           (C5)
    s(v)  = sqrt(v^2 + v_eps^2) - v_eps            (smooth |v|, s(0) = 0: no creep at rest)

Why (C6): the bristle force of (C4) scales with the elastic force Fe, but the applied normal
force Fy of (C3) is Fe reduced by damping, and vanishes while a loaded point lifts off (vy > 0).
Without (C6) the left foot of the default controls, in the air at t = 0 (Fy = 0) but with Fe
> 0 from the toe-off posture, got 21.7 N of horizontal force decaying over ~35 ms. (C6) gives
|F_xz| < mu Fy at every point and step, strictly (the factor is a smooth function of
|Fb|^2 / (mu Fy)^2 for p = 4: no max/min/abs, so finite differences of a rollout stay smooth);
it is the identity to 1.5 % for |Fb| <= mu Fy / 2 and to 0.1 % for |Fb| <= mu Fy / 4 (walking
stance uses ~0.25 of the friction cone). Chosen over the alternative Fb Fy / Fe (load-scaled
bristle) because that bounds the force only if |Fb| <= mu Fe, which the damper term of (C4)
breaks in transients (up to beta |v|). Cost: a sliding point saturates at |Fb| = mu Fe, i.e.
|F_xz| = mu Fy 2^(-1/4) = 0.84 mu Fy when Fy = Fe (effective sliding coefficient 0.67 for
mu = 0.8); p is ``friction_sharpness`` (larger p: closer to mu, sharper knee).

While the point is still (v ~ 0) z is its displacement since touch-down and the force is a
linear spring of stiffness Fe / l_h (tangential stiffness ~ normal load). While it slides at
speed v the bristle settles at |z| = mu l_h, i.e. |F_h| = mu Fe: Coulomb friction, reached
smoothly over a slip of ~mu l_h. Off the ground (Fe << F_air) the air term relaxes z to 0 within
1 / k_air = 1 ms, so a foot touches down without memory. (C5) is integrated exactly over a step
with v and r frozen, so the stiff relaxation stays stable at any dt. An earlier anchor model
with damping on the absolute velocity produced horizontal forces of 10 mu Fy at light loads
and sensitivities of 1e6 N per unit control (it broke finite differences of a rollout).

Parameters (ContactParams) and why:
- F_ref = m g / 5 at h_ref = -1 cm: one of five points carries a fifth of the body weight
  (75.1646 kg, gait2354) at 1 cm penetration: the heel pad of an adult compresses ~1 cm under
  body weight (the contact points of model/body.py lie on the skin of the sole).
- lam = 4 mm: stiffness Fe / lam = 36.9 kN/m per point at the static load; the force falls
  below 1 N at 1 cm above ground and below 0.01 N at 3 cm (swing clearance).
- b_max = 400 N s/m, F_b = 50 N: damping ratio ~0.2 of the body-weight mode at the static load
  (beta = 298 N s/m vs critical 2 sqrt(36.9e3 * 15 kg) = 1488); beta dt / m < 2 for the toes at
  dt = 1 ms (explicit force application in PyBullet stays stable); at light load it acts as
  Hunt-Crossley with c = 8 s/m, so touch-down does not rebound. That bound holds per point but
  not for the loaded foot as a whole: its points share the hind foot and toes, whose
  point-space inverse inertia reaches 6.9 1/kg, so with several points near b_max the step
  is unstable (model.stability: spectral radius up to 1.9 per step in a flat-footed stance).
- l_h = 1 cm, mu = 0.8: horizontal stiffness 14.7 kN/m per point at the static load (Simbody's
  default friction spring is 20 kN/m); static friction coefficient of a shoe/foot on a floor.
- v_eps = 1 mm/s: smoothing of |v| in (C5); below it the bristle barely yields.
- p = 4: exponent of the smooth saturation (C6) (see above; |Fb|^4 = (|Fb|^2)^2 is a polynomial).

Symbols
-------
| symbol  | meaning                                          | unit   |
|---------|--------------------------------------------------|--------|
| p, v    | contact point position / velocity (world)        | m, m/s |
| h       | point height above ground (p_y)                  | m      |
| z       | bristle displacement (x, z) of the friction spring | m    |
| Fe      | elastic normal force                             | N      |
| F_ref   | Fe at h = h_ref                                  | N      |
| h_ref   | height at which Fe = F_ref                       | m      |
| lam     | exponential decay length                         | m      |
| beta    | damping coefficient (normal and tangential)      | N s/m  |
| b_max   | saturation of beta                               | N s/m  |
| F_b     | load at which beta = b_max / 2                   | N      |
| eps     | softplus smoothing scale of (C3) (dimensionless) | -      |
| l_h     | friction spring: displacement at which Fx = Fe   | m      |
| mu      | friction coefficient (|F_h| <= mu Fe in sliding) | -      |
| k_air   | bristle relaxation rate off the ground           | 1/s    |
| F_air   | load scale of the relaxation                     | N      |
| v_eps   | smoothing speed of |v| in (C5)                  | m/s    |
| Fb      | bristle force of (C4) before the saturation (C6) | N      |
| Fy      | applied normal force (C3)                        | N      |
| p       | exponent of the smooth saturation (C6)           | -      |
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .configtools import ConfigError, doc
from .gait2354 import GRAVITY

_BODY_MASS = 75.1646  # kg, gait2354 total (model/data/GAIT2354_SUMMARY.md)
N_POINTS = 10
#: 1/s, positive floor of the bristle yield rate r of (C5). A loaded point at rest has no slip
#: term and a vanishing air term (k_air (F_air / Fe)^3: 8e-6 1/s at Fe = 1 kN, 0 as Fe -> inf),
#: and the exact step divides by r; the floor changes z by r dt = 1e-12 relative per 1 ms step.
YIELD_RATE_FLOOR = 1e-9


@dataclass(frozen=True)
class ContactParams:
    """Constants of Eqs. (C1)-(C6) (TOML table [gait.contact]); reasons in the module doc."""

    f_ref: float = field(default=_BODY_MASS * GRAVITY / 5.0, metadata=doc(
        "elastic normal force F_ref at h_ref, N (default 147.4: a fifth of body weight)"))
    h_ref: float = field(default=-0.010, metadata=doc(
        "penetration at which Fe = F_ref, m (default -0.010: heel-pad compression ~1 cm)"))
    decay: float = field(default=0.004, metadata=doc("exponential decay length lam of (C1), m (default 0.004)"))
    b_max: float = field(default=400.0, metadata=doc(
        "damping saturation of (C2), N s/m (default 400; model.stability: explicit step unstable "
        "in a fully loaded foot above ~260 at dt 1 ms)"))
    f_b: float = field(default=50.0, metadata=doc("half-saturation load F_b of the damping (C2), N (default 50)"))
    eps: float = field(default=0.1, metadata=doc("softplus scale of the normal damping factor (C3), 1 (default 0.1)"))
    slip_length: float = field(default=0.010, metadata=doc("friction spring length l_h of (C4), m (default 0.010)"))
    mu: float = field(default=0.8, metadata=doc("friction coefficient (sliding force mu Fe), 1 (default 0.8)"))
    k_air: float = field(default=1000.0, metadata=doc("bristle relaxation rate off the ground (C5), 1/s (default 1000)"))
    f_air: float = field(default=2.0, metadata=doc("load scale F_air of that relaxation (C5), N (default 2)"))
    v_eps: float = field(default=0.001, metadata=doc("smoothing speed of |v| in the yield rate (C5), m/s (default 0.001)"))
    friction_sharpness: float = field(default=4.0, metadata=doc(
        "exponent p of the smooth Coulomb saturation (C6), 1 (default 4, in [1, 64])"))

    def __post_init__(self):
        for name in ("f_ref", "decay", "b_max", "f_b", "eps", "slip_length", "mu", "k_air",
                     "f_air", "v_eps", "friction_sharpness"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"contact.{name} must be finite and > 0, got {v!r}")
        # (|Fb|/(mu Fy))^p must not overflow where the saturation matters (ratio up to 1e9)
        if not 1.0 <= self.friction_sharpness <= 64.0:
            raise ConfigError(f"contact.friction_sharpness must be in [1, 64], got {self.friction_sharpness!r}")


def _check(name, arr, cols):
    if arr.shape != (N_POINTS, cols):
        raise ValueError(f"contact: {name} must have shape ({N_POINTS}, {cols}), got {arr.shape}")


def elastic_normal_force(params: ContactParams, height: np.ndarray) -> np.ndarray:
    """Fe of Eq. (C1), N, for heights (any shape) in m."""
    return params.f_ref * np.exp((params.h_ref - height) / params.decay)


def contact_forces(params: ContactParams, pos: np.ndarray, vel: np.ndarray,
                   z: np.ndarray) -> np.ndarray:
    """Ground forces on the 10 contact points, Eqs. (C1)-(C6).

    Args:
        params: ContactParams.
        pos: (10, 3) world positions, m (Y up, ground y = 0).
        vel: (10, 3) world velocities, m/s.
        z: (10, 2) bristle displacements (x, z), m.

    Returns:
        (10, 3) forces in N, world frame, acting on the points.
    """
    fe = params.f_ref * np.exp((params.h_ref - pos[:, 1]) * (1.0 / params.decay))
    c = params.b_max / (fe + params.f_b)  # s/m, beta / Fe
    out = np.empty((N_POINTS, 3))
    out[:, 1] = (params.eps * fe) * np.logaddexp(0.0, (1.0 - c * vel[:, 1]) * (1.0 / params.eps))
    beta = c * fe
    vxz = vel[:, 0::2]
    zdot = vxz - _slip_rate(params, vxz)[:, None] * z
    fb = -((fe * (1.0 / params.slip_length))[:, None] * z + beta[:, None] * zdot)
    out[:, 0::2] = fb * friction_saturation(params, fb[:, 0], fb[:, 1], out[:, 1])[:, None]
    return out


#: N^2, floor added to (mu Fy)^2 in (C6) so that a point whose Fy underflows to 0 (vy > ~9 m/s
#: into the air) gives 0, not 0/0; it loosens the bound by at most 1e-15 N.
FRICTION_FLOOR_N2 = 1e-30


def friction_saturation(params: ContactParams, fbx: np.ndarray, fbz: np.ndarray,
                        fy: np.ndarray) -> np.ndarray:
    """The factor of Eq. (C6), (1 + (|Fb|^2 / (mu Fy)^2)^(p/2))^(-1/p), in (0, 1]; same shapes
    as the inputs (N). A ratio that overflows gives 0 (no force), never NaN."""
    m2 = params.mu * params.mu * fy * fy + FRICTION_FLOOR_N2
    with np.errstate(over="ignore"):
        ratio = (fbx * fbx + fbz * fbz) / m2
        return (1.0 + ratio ** (0.5 * params.friction_sharpness)) ** (-1.0 / params.friction_sharpness)


def _slip_rate(params: ContactParams, vxz: np.ndarray) -> np.ndarray:
    """Sliding part of r in Eq. (C5), 1/s, shape (10,). The damping of (C4) acts on
    v - r_slip z only: zero in steady sliding, and the air relaxation makes no force."""
    e = params.v_eps
    speed = np.sqrt(vxz[:, 0] * vxz[:, 0] + vxz[:, 1] * vxz[:, 1] + e * e) - e
    return speed * (1.0 / (params.mu * params.slip_length))


def _yield_rate(params: ContactParams, fe: np.ndarray, vxz: np.ndarray) -> np.ndarray:
    """r of Eq. (C5), 1/s, shape (10,)."""
    air = 1.0 / (1.0 + fe * (1.0 / params.f_air))
    # YIELD_RATE_FLOOR keeps r > 0 where the air term underflows at rest (exact step divides by r)
    return _slip_rate(params, vxz) + params.k_air * (air * air * air) + YIELD_RATE_FLOOR


def bristle_step(params: ContactParams, pos: np.ndarray, vel: np.ndarray, z: np.ndarray,
                 dt: float) -> np.ndarray:
    """Bristle displacements after dt, Eq. (C5) integrated exactly with v and r frozen.

    Args:
        params: ContactParams.
        pos, vel: (10, 3) world positions and velocities at the start of the step, m, m/s.
        z: (10, 2) displacements at the start of the step, m.
        dt: step, s.

    Returns:
        (10, 2) displacements at the end of the step, m.
    """
    fe = params.f_ref * np.exp((params.h_ref - pos[:, 1]) * (1.0 / params.decay))
    vxz = vel[:, 0::2]
    r = _yield_rate(params, fe, vxz)
    decay = np.exp(-r * dt)
    gain = -np.expm1(-r * dt) / r  # (1 - exp(-r dt)) / r, -> dt as r -> 0
    return z * decay[:, None] + vxz * gain[:, None]


def initial_bristles(pos: np.ndarray) -> np.ndarray:
    """Bristle displacements (10, 2) at t = 0: zero (no initial friction-spring stretch)."""
    pos = np.asarray(pos, dtype=float)
    _check("pos", pos, 3)
    return np.zeros((N_POINTS, 2))
