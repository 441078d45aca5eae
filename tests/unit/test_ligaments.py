"""Passive joint torques (model/ligaments.py): indices, signs, hand values, gait mid-range."""
import json
from importlib import resources

import numpy as np

from model.gait2354 import COORDINATES
from model.ligaments import LIGAMENT_COORDS, LIGAMENT_NAMES, TH1, TH2, ligament_torques


def _one(name, q, qd=0.0):
    q17, qd17 = np.zeros(17), np.zeros(17)
    i = LIGAMENT_NAMES.index(name)
    q17[i], qd17[i] = q, qd
    return ligament_torques(q17, qd17)[i]


def test_coordinates_are_the_17_rotational_joints():
    assert len(LIGAMENT_COORDS) == 17
    assert tuple(COORDINATES[i] for i in LIGAMENT_COORDS) == LIGAMENT_NAMES


def test_hand_values():
    # Eq. (L1) with Falisse et al. 2019 coefficients, evaluated by hand.
    knee = -6.09 * np.exp(33.94 * (0.2 - 0.13)) + 11.03 * np.exp(-11.33 * (0.2 + 2.4))
    assert abs(_one("knee_angle_r", 0.2) - knee) < 1e-9 and knee < -60.0  # hyperextension
    ankle = -2.03 * np.exp(38.11 * (0.6 - 0.52)) + 0.18 * np.exp(-12.12 * (0.6 + 0.74)) - 0.1 * 1.0
    assert abs(_one("ankle_angle_l", 0.6, 1.0) - ankle) < 1e-9
    hip = -2.44 * np.exp(5.05 * (-1.0 - 1.81)) + 1.51 * np.exp(-21.88 * (-1.0 + 0.6981))
    assert abs(_one("hip_flexion_r", -1.0) - hip) < 1e-9 and hip > 1000.0  # hyperextended hip


def test_strongly_opposing_beyond_the_soft_limits():
    for i, name in enumerate(LIGAMENT_NAMES):
        assert _one(name, TH2[i] + 0.3) < -1.0, name
        assert _one(name, TH1[i] - 0.3) > 1.0, name
        # monotone: further out, more torque
        assert _one(name, TH2[i] + 0.4) < _one(name, TH2[i] + 0.3), name
        assert _one(name, TH1[i] - 0.4) > _one(name, TH1[i] - 0.3), name
    # gait2354 signs: knee flexion is negative, so -100 deg flexion is fine, +20 deg is resisted
    assert abs(_one("knee_angle_l", np.radians(-100))) < 0.1
    assert _one("knee_angle_l", np.radians(20)) < -100.0
    assert _one("ankle_angle_r", np.radians(45)) < -100.0  # extreme dorsiflexion resisted


def test_small_over_a_measured_half_cycle():
    ref = json.loads(resources.files("model.data").joinpath("reference_half_cycle.json").read_text())
    q = np.radians(np.array([ref["coordinates"][n] for n in LIGAMENT_NAMES]))
    torques = np.array([ligament_torques(q[:, k], np.zeros(17)) for k in range(q.shape[1])])
    assert np.max(np.abs(torques)) < 0.25  # N m; the mtp at 0 rad (its lower soft limit) gives 0.18


def test_damping_is_linear_in_velocity():
    q = np.full(17, 0.05)
    t0 = ligament_torques(q, np.zeros(17))
    t1 = ligament_torques(q, np.full(17, 2.0))
    assert np.allclose(t1 - t0, -0.2, atol=1e-12)
