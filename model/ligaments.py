"""Passive ("ligament") joint torques at the 17 rotational joint coordinates.

Anderson & Pandy (2001), Eq. (2) and text: "Ligament torques varied exponentially with angular
displacement and linearly with angular velocity of the joints (see [11] for details)", applied
"only at the rotational joints of the model" (j = 1..17). The form of Anderson & Pandy (1999,
CMBBE 2:201-231), after Davy & Audu (1987), written with signed coefficients:

    T(q, qd) = k1 exp(k2 (q - th2)) + k3 exp(k4 (q - th1)) - c qd                     (L1)

with k1 < 0, k2 > 0 (a torque that opposes q beyond the upper soft limit th2) and k3 > 0, k4 < 0
(opposes q below the lower soft limit th1). Coefficients: Falisse et al. (2019, J R Soc
Interface 16:20190402), repository antoinefalisse/3dpredictsim ``PassiveMoments/
PassiveMomentsData.m``, whose models use gait2354's coordinate conventions (knee flexion
negative, hip flexion, ankle dorsiflexion and lumbar extension positive; left hip adduction and
rotation axes mirrored so one set serves both sides). Damping c = 0.1 N m s/rad is the value of
the same code (``createCasadi`` passive moments, "- 0.1*qdotin_pass"). Anderson & Pandy's own
coefficients (Anderson 1999 thesis) were not available to us.

The torque is smooth (sums of exponentials, no switch). It is not zero at mid-range but small
(< 0.2 N m within the normal gait range, see tests), and grows by orders of magnitude within
~0.1-0.3 rad beyond the soft limits.

Symbols
-------
| symbol | meaning                                          | unit        |
|--------|--------------------------------------------------|-------------|
| q, qd  | joint coordinate and its rate (gait2354 sign)    | rad, rad/s  |
| k1, k3 | torque scales (signed)                           | N m         |
| k2, k4 | exponential rates (signed)                       | 1/rad       |
| th1    | lower soft limit                                 | rad         |
| th2    | upper soft limit                                 | rad         |
| c      | joint damping                                    | N m s/rad   |
| T      | torque on the coordinate, + in the + q direction | N m         |
"""
from __future__ import annotations

import numpy as np

#: Indices of the 17 joint coordinates into gait2354's 23 (hips, knees, ankles, subtalars,
#: mtps right then left, then the 3 lumbar coordinates): COORDINATES[6:23].
LIGAMENT_COORDS: tuple[int, ...] = tuple(range(6, 23))

# (k1, k2, k3, k4, th1, th2) per joint type, Falisse et al. 2019 (PassiveMomentsData.m).
_JOINT = {
    "hip_flexion": (-2.44, 5.05, 1.51, -21.88, -0.6981, 1.81),
    "hip_adduction": (-0.03, 14.94, 0.03, -14.94, -0.5, 0.5),
    "hip_rotation": (-0.03, 14.94, 0.03, -14.94, -0.92, 0.92),
    "knee_angle": (-6.09, 33.94, 11.03, -11.33, -2.4, 0.13),
    "ankle_angle": (-2.03, 38.11, 0.18, -12.12, -0.74, 0.52),
    "subtalar_angle": (-60.21, 16.32, 60.21, -16.32, -0.65, 0.65),
    "mtp_angle": (-0.9, 14.87, 0.18, -70.08, 0.0, 65.0 / 180.0 * np.pi),
    "lumbar_extension": (-0.35, 30.72, 0.25, -20.36, -0.5235987755982988, 0.17),
    "lumbar_bending": (-0.25, 20.36, 0.25, -20.36, -0.3490658503988659, 0.3490658503988659),
    "lumbar_rotation": (-0.25, 20.36, 0.25, -20.36, -0.3490658503988659, 0.3490658503988659),
}
#: Coordinate names in LIGAMENT_COORDS order (gait2354 ``dof_list`` 6..22).
LIGAMENT_NAMES: tuple[str, ...] = tuple(
    [f"{j}_{s}" for s in ("r", "l") for j in ("hip_flexion", "hip_adduction", "hip_rotation",
                                              "knee_angle", "ankle_angle", "subtalar_angle",
                                              "mtp_angle")]
    + ["lumbar_extension", "lumbar_bending", "lumbar_rotation"])
_ROWS = np.array([_JOINT[n[:-2] if n.endswith(("_r", "_l")) else n] for n in LIGAMENT_NAMES])
K1, K2, K3, K4, TH1, TH2 = (np.ascontiguousarray(_ROWS[:, i]) for i in range(6))
#: Joint damping, N m s/rad (Falisse et al. 2019 code).
DAMPING = 0.1
_K2_TH2 = K2 * TH2
_K4_TH1 = K4 * TH1


def ligament_torques(q17: np.ndarray, qd17: np.ndarray) -> np.ndarray:
    """Passive torques (17,) N m of Eq. (L1) at the joint coordinates LIGAMENT_COORDS.

    Args:
        q17: joint coordinates, (17,), rad, in LIGAMENT_NAMES order (gait2354 signs).
        qd17: their rates, (17,), rad/s.
    """
    return (K1 * np.exp(K2 * q17 - _K2_TH2) + K3 * np.exp(K4 * q17 - _K4_TH1)) - DAMPING * qd17
