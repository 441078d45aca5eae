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

from .gait2354 import COORDINATES, mirror_name

#: Coordinates that change sign under the mirror (the paper's pelvis/HAT rule, plus pelvis_tz).
NEGATED_ON_MIRROR = frozenset({"pelvis_list", "pelvis_rotation", "pelvis_tz", "lumbar_bending", "lumbar_rotation"})


def mirror_permutation(names) -> np.ndarray:
    """perm (len(names),) int: mirrored[..., i] = values[..., perm[i]] swaps every right/left
    pair of ``names`` (coordinates, muscles, bodies: gait2354.mirror_name); ValueError naming
    a sided name without its partner."""
    idx = {n: i for i, n in enumerate(names)}
    try:
        return np.array([idx[mirror_name(n)] for n in names], dtype=int)
    except KeyError as exc:
        raise ValueError(f"cannot mirror: {exc.args[0]!r} has no left/right partner") from None


def coordinate_mirror(names) -> tuple[np.ndarray, np.ndarray]:
    """(perm, sign) for coordinate ``names``: mirrored[:, i] = sign[i] * values[:, perm[i]],
    sign -1 on NEGATED_ON_MIRROR (the same rule for any subset or order of gait2354's)."""
    return mirror_permutation(names), np.array([-1.0 if n in NEGATED_ON_MIRROR else 1.0 for n in names])


#: (Mq)[i] = COORD_MIRROR_SIGN[i] * q[COORD_MIRROR_INDEX[i]]
COORD_MIRROR_INDEX, COORD_MIRROR_SIGN = coordinate_mirror(COORDINATES)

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
