"""The recorded history of one rollout: what MCAP recording, OpenSim export and the report read.

All arrays share the leading time axis of length T (one sample per recorded step). Units are SI:
s, rad, m, N, W. Forces and positions are in the world frame (Y up, X forward, Z right).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

METABOLIC_TERMS = ("basal", "activation", "maintenance", "shortening", "work")


@dataclass(frozen=True)
class Trajectory:
    """One simulated half cycle (or any stretch of simulation).

    t: (T,) s, simulation time from the start of the rollout.
    q: (T, 23) coordinates in gait2354 order (rad; pelvis_tx/ty/tz in m).
    qd: (T, 23) their rates (rad/s, m/s).
    excitation, activation: (T, 54) in [0, 1], MUSCLES order.
    fiber_length: (T, 54) m. fiber_velocity: (T, 54) m/s (positive = lengthening).
    muscle_force: (T, 54) N, tendon force.
    contact_position: (T, 10, 3) m, the 10 foot contact points (5 right then 5 left).
    contact_force: (T, 10, 3) N, ground force on each contact point.
    grf: (T, 2, 3) N, summed ground force per foot (right, left).
    metabolic_rate: (T, 5) W, whole-body rates per term in METABOLIC_TERMS order.
    com: (T, 3) m, whole-body centre of mass. com_velocity: (T, 3) m/s.
    body_position: (T, B, 3) m and body_orientation: (T, B, 4) quaternion (x, y, z, w), world
        pose of each body frame (origin = joint centre) in ``body_names`` order.
    ligament_torque: (T, 17) N m at the 17 joint coordinates (gait2354 indices 6..22).
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    excitation: np.ndarray
    activation: np.ndarray
    fiber_length: np.ndarray
    fiber_velocity: np.ndarray
    muscle_force: np.ndarray
    contact_position: np.ndarray
    contact_force: np.ndarray
    grf: np.ndarray
    metabolic_rate: np.ndarray
    com: np.ndarray
    com_velocity: np.ndarray
    body_position: np.ndarray
    body_orientation: np.ndarray
    ligament_torque: np.ndarray
    coordinate_names: tuple[str, ...]
    muscle_names: tuple[str, ...]
    body_names: tuple[str, ...]
    metadata: Mapping[str, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t.shape[0])
