"""Bilateral symmetry of the half gait cycle (Anderson & Pandy 2001, "Constraints").

The mirror of a state swaps right and left. Bilateral pairs map with sign +1 (gait2354's left
hip adduction/rotation axes are already negated, and the oblique ankle/subtalar/mtp axes are
mirror images, so equal numbers mean equal anatomical motion). For the pelvis and the HAT
(lumbar joint) the paper's rule applies: angles about the x and y axes change sign (list,
rotation; lumbar bending, rotation), angles about z keep it (tilt; lumbar extension). The
lateral pelvis position pelvis_tz changes sign too (reflection in the sagittal plane).
"""
from __future__ import annotations

import numpy as np

from .gait2354 import COORD_INDEX, COORDINATES, N_DOF

#: Coordinates that change sign under the mirror (the paper's pelvis/HAT rule, plus pelvis_tz).
NEGATED_ON_MIRROR = frozenset({"pelvis_list", "pelvis_rotation", "pelvis_tz", "lumbar_bending", "lumbar_rotation"})


def _coordinate_mirror() -> tuple[np.ndarray, np.ndarray]:
    index = np.arange(N_DOF)
    sign = np.ones(N_DOF)
    for i, name in enumerate(COORDINATES):
        if name.endswith("_r"):
            index[i] = COORD_INDEX[name[:-2] + "_l"]
        elif name.endswith("_l"):
            index[i] = COORD_INDEX[name[:-2] + "_r"]
    for name in NEGATED_ON_MIRROR:
        sign[COORD_INDEX[name]] = -1.0
    return index, sign


#: (Mq)[i] = COORD_MIRROR_SIGN[i] * q[COORD_MIRROR_INDEX[i]]
COORD_MIRROR_INDEX, COORD_MIRROR_SIGN = _coordinate_mirror()

#: The 18 coordinates under terminal constraints: all but the pelvis translations and the mtps.
CONSTRAINED_COORDS: tuple[int, ...] = tuple(
    i for i, n in enumerate(COORDINATES)
    if n not in ("pelvis_tx", "pelvis_ty", "pelvis_tz", "mtp_angle_r", "mtp_angle_l"))


def mirror_coordinates(q: np.ndarray) -> np.ndarray:
    """Mirror (..., 23) coordinates or rates right <-> left."""
    q = np.asarray(q, dtype=np.float64)
    return q[..., COORD_MIRROR_INDEX] * COORD_MIRROR_SIGN


def constraint_names() -> list[str]:
    """Names of the 90 terminal constraints in the order of ``GaitProblem`` residuals."""
    from .gait2354 import MUSCLES
    names = [f"q[{COORDINATES[i]}]" for i in CONSTRAINED_COORDS]
    names += [f"qd[{COORDINATES[i]}]" for i in CONSTRAINED_COORDS]
    names += [f"a[{m}]" for m in MUSCLES]
    return names
