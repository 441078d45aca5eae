"""The initial state at left toe-off (Anderson & Pandy 2001, "Initial States").

All coordinates come from the measured toe-off posture (model/data/initial_state_left_toe_off
.json) except pelvis height, pelvic tilt and the right subtalar angle, which are solved so
that the model's vertical ground force at t = 0 approximates the measured one: 1.06 body
weights under the right foot and 0.028 under the left (753.5 N and 19.9 N for a 72.6 kg
subject). Velocities are the measured ones scaled by ``velocity_scale`` (the subject's half
cycle was 0.62 s, ours 0.56 s); the forward pelvis velocity is ``speed_m_s`` because the
trial was walked on a treadmill (its pelvis_tx velocity is not the walking speed).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from . import contact
from .gait2354 import COORD_INDEX, COORDINATES, GRAVITY, N_DOF, initial_state_json


@dataclass(frozen=True)
class InitialState:
    """q, qd: (23,) coordinates and rates at t = 0; com: (3,) m; grf_body_weights: (2,) the
    solved vertical force per foot (right, left) in body weights; target: the same, measured."""

    q: np.ndarray
    qd: np.ndarray
    com: np.ndarray
    grf_body_weights: np.ndarray
    target: np.ndarray


def measured_state(speed_m_s: float, velocity_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(q, qd) from the toe-off data in gait2354 units (rad, m)."""
    coords = initial_state_json()["coordinates"]
    q = np.zeros(N_DOF)
    qd = np.zeros(N_DOF)
    for i, name in enumerate(COORDINATES):
        rec = coords[name]
        if "value_deg" in rec:
            q[i] = np.deg2rad(rec["value_deg"])
            qd[i] = np.deg2rad(rec["velocity_deg_per_s"]) * velocity_scale
        else:
            q[i] = rec["value_m"]
            qd[i] = rec["velocity_m_per_s"] * velocity_scale
    q[COORD_INDEX["pelvis_tx"]] = 0.0  # start at the origin; only displacement matters
    qd[COORD_INDEX["pelvis_tx"]] = speed_m_s
    return q, qd


def solve_initial_state(sim, config) -> InitialState:
    """Solve pelvis_ty, pelvis_tilt, subtalar_angle_r for the measured vertical ground force.

    Soft priors keep tilt and subtalar near the measured values (weight 0.1 per 0.1 rad);
    least squares with a fixed start is deterministic.
    """
    data = initial_state_json()
    vg = data["vertical_ground_force_at_left_toe_off"]
    weight = data["subject_mass_kg"] * GRAVITY
    target = np.array([vg["right_foot_N"], vg["left_foot_N"]]) / weight
    q_meas, qd = measured_state(config.speed_m_s, config.velocity_scale)
    body = sim.body
    bw = body.mass * GRAVITY
    free = [COORD_INDEX["pelvis_ty"], COORD_INDEX["pelvis_tilt"], COORD_INDEX["subtalar_angle_r"]]
    params = sim.contact_params

    def grf(z: np.ndarray) -> np.ndarray:
        q = q_meas.copy()
        q[free] = z
        body.set_state(q, qd)
        pos, vel = body.contact_kinematics()
        f = contact.contact_forces(params, pos, vel, contact.initial_bristles(pos))
        return np.array([f[:5, 1].sum(), f[5:, 1].sum()]) / bw

    def residual(z: np.ndarray) -> np.ndarray:
        prior = 0.1 * (z[1:] - q_meas[free[1:]]) / 0.1
        return np.concatenate([grf(z) - target, prior])

    z0 = q_meas[free].copy()
    # Start the height search from where the lowest right-foot point just touches the ground.
    body.set_state(q_meas, qd)
    pos, _ = body.contact_kinematics()
    z0[0] = q_meas[free[0]] - pos[:5, 1].min()
    sol = least_squares(residual, z0, x_scale=np.array([0.01, 0.05, 0.05]), xtol=1e-12, ftol=1e-12,
                        gtol=1e-12, max_nfev=400)
    q = q_meas.copy()
    q[free] = sol.x
    achieved = grf(sol.x)
    body.set_state(q, qd)
    com, _ = body.com()
    return InitialState(q=q, qd=qd, com=com, grf_body_weights=achieved, target=target)
