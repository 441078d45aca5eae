"""The pybullet-free array kernels of model.body: rotation helpers and the compiled (numba)
forward kinematics / generalized contact forces of the link tree.

Pure numpy / numba on arrays (shapes and units in each docstring); model/body.py builds the link
tables they take (parent, prismatic flag, pivots, axes) and calls them from Body. No pybullet
here: model/body.py is the only module that uses it.
"""
from __future__ import annotations

import numba
import numpy as np


def quat_to_matrix(qs: np.ndarray) -> np.ndarray:
    """(n,3,3) rotation matrices from (n,4) unit quaternions (x, y, z, w)."""
    x, y, z, w = qs[:, 0], qs[:, 1], qs[:, 2], qs[:, 3]
    R = np.empty((len(qs), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


# quaternion (x, y, z, w) -> flattened R = C + (q q^T flattened) @ _QM, the standard formula
_QM = np.zeros((16, 9))
_QC = np.array([1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])
for _e, _terms in enumerate([
    [(1, 1, -2), (2, 2, -2)], [(0, 1, 2), (2, 3, -2)], [(0, 2, 2), (1, 3, 2)],
    [(0, 1, 2), (2, 3, 2)], [(0, 0, -2), (2, 2, -2)], [(1, 2, 2), (0, 3, -2)],
    [(0, 2, 2), (1, 3, -2)], [(1, 2, 2), (0, 3, 2)], [(0, 0, -2), (1, 1, -2)],
]):
    for _i, _j, _c in _terms:
        _QM[4 * _i + _j, _e] += _c
# w (3,) -> flattened skew matrix [w]x (9,)
_SKEW = np.zeros((3, 9))
_SKEW[2, 1], _SKEW[1, 2], _SKEW[2, 3], _SKEW[0, 5], _SKEW[1, 6], _SKEW[0, 7] = -1, 1, 1, -1, -1, 1


def _rotations(quats: np.ndarray) -> np.ndarray:
    """(n,3,3) from (n,4) xyzw unit quaternions, in 2 numpy ops (hot path)."""
    n = len(quats)
    return (_QC + (quats[:, :, None] * quats[:, None, :]).reshape(n, 16) @ _QM).reshape(n, 3, 3)


_JIT = dict(cache=True, nogil=False, fastmath=False, error_model="numpy")


@numba.njit(**_JIT)
def rodrigues(x, y, z, angle):
    """The 9 entries (row-major) of the rotation by ``angle`` [rad] about the unit axis
    (x, y, z): Rodrigues' formula, as model.kinematics.rot."""
    cs, sn = np.cos(angle), np.sin(angle)
    v = 1.0 - cs
    return (cs + x * x * v, x * y * v - z * sn, x * z * v + y * sn,
            y * x * v + z * sn, cs + y * y * v, y * z * v - x * sn,
            z * x * v - y * sn, z * y * v + x * sn, cs + z * z * v)


@numba.njit(**_JIT)
def chain_kinematics(q, qd, pb_joint, parent, prismatic, pivot, axis, cp_link, cp_local,
                     origin, rot, axis_w, pos, vel):
    """Forward kinematics of the link tree and the contact points' world kinematics.

    q, qd (23,) gait2354 order; PyBullet joint pb_joint[i] holds coordinate i. Writes: origin
    (23, 3) m link frame origins (= joint pivots), rot (23, 3, 3) link orientations, axis_w
    (23, 3) world joint axes, pos / vel (10, 3) m, m/s of the points cp_local (10, 3) m on links
    cp_link (10,). Same kinematics as PyBullet's btMultiBody (pivot offset in the parent frame,
    then the joint's translation along / rotation about its axis), evaluated as rotation matrices
    (Rodrigues) instead of quaternions: agreement to rounding (tests/sim/test_body.py). Point
    velocity v = sum over the point's ancestor joints j of qd_j a_j (prismatic) or
    qd_j a_j x (p - o_j) (revolute).
    """
    n = parent.shape[0]
    qj = np.empty(n)
    qdj = np.empty(n)
    for i in range(n):
        qj[pb_joint[i]] = q[i]
        qdj[pb_joint[i]] = qd[i]
    Rp = np.empty((3, 3))
    op = np.empty(3)
    for i in range(n):
        par = parent[i]
        if par < 0:
            for r in range(3):
                op[r] = 0.0
                for c in range(3):
                    Rp[r, c] = 1.0 if r == c else 0.0
        else:
            for r in range(3):
                op[r] = origin[par, r]
                for c in range(3):
                    Rp[r, c] = rot[par, r, c]
        x, y, z = axis[i, 0], axis[i, 1], axis[i, 2]
        for r in range(3):
            axis_w[i, r] = Rp[r, 0] * x + Rp[r, 1] * y + Rp[r, 2] * z
            origin[i, r] = op[r] + (Rp[r, 0] * pivot[i, 0] + Rp[r, 1] * pivot[i, 1] + Rp[r, 2] * pivot[i, 2])
        if prismatic[i]:
            for r in range(3):
                origin[i, r] += axis_w[i, r] * qj[i]
                for c in range(3):
                    rot[i, r, c] = Rp[r, c]
        else:
            J00, J01, J02, J10, J11, J12, J20, J21, J22 = rodrigues(x, y, z, qj[i])
            for r in range(3):
                a0, a1, a2 = Rp[r, 0], Rp[r, 1], Rp[r, 2]
                rot[i, r, 0] = a0 * J00 + a1 * J10 + a2 * J20
                rot[i, r, 1] = a0 * J01 + a1 * J11 + a2 * J21
                rot[i, r, 2] = a0 * J02 + a1 * J12 + a2 * J22
    for k in range(cp_link.shape[0]):
        L = cp_link[k]
        for r in range(3):
            pos[k, r] = origin[L, r] + (rot[L, r, 0] * cp_local[k, 0] + rot[L, r, 1] * cp_local[k, 1]
                                        + rot[L, r, 2] * cp_local[k, 2])
            vel[k, r] = 0.0
        j = L
        while j >= 0:
            w = qdj[j]
            a0, a1, a2 = axis_w[j, 0], axis_w[j, 1], axis_w[j, 2]
            if prismatic[j]:
                vel[k, 0] += w * a0
                vel[k, 1] += w * a1
                vel[k, 2] += w * a2
            else:
                d0, d1, d2 = pos[k, 0] - origin[j, 0], pos[k, 1] - origin[j, 1], pos[k, 2] - origin[j, 2]
                vel[k, 0] += w * (a1 * d2 - a2 * d1)
                vel[k, 1] += w * (a2 * d0 - a0 * d2)
                vel[k, 2] += w * (a0 * d1 - a1 * d0)
            j = parent[j]


@numba.njit(**_JIT)
def joint_forces(tau, forces, pos, origin, axis_w, pb_joint, parent, prismatic, cp_link, out):
    """out (23,) [N m, N], gait2354 order = tau (23,) + J^T F: the generalized forces of the
    contact forces (10, 3) N acting at the points pos (10, 3) m, i.e. for every ancestor joint j
    of a point's link a_j . F (prismatic) or a_j . ((p - o_j) x F) (revolute). Returns True if
    any of tau[0:6] (the unactuated pelvis) is nonzero or NaN: the caller refuses the step.

    Why it is the same physics as PyBullet's applyExternalForce: the equations of motion of a
    tree, M qdd + C = tau + sum_k J_k^T F_k, take an external force only through J_k^T F_k
    (virtual work); Featherstone's articulated-body algorithm (Bullet) evaluates the same term
    by propagating the link's spatial force down the chain. Results agree to rounding
    (tests/sim/test_body.py: one step, momentum, a rollout's cost)."""
    n = parent.shape[0]
    gen = np.zeros(n)
    for k in range(cp_link.shape[0]):
        f0, f1, f2 = forces[k, 0], forces[k, 1], forces[k, 2]
        j = cp_link[k]
        while j >= 0:
            a0, a1, a2 = axis_w[j, 0], axis_w[j, 1], axis_w[j, 2]
            if prismatic[j]:
                gen[j] += a0 * f0 + a1 * f1 + a2 * f2
            else:
                d0, d1, d2 = pos[k, 0] - origin[j, 0], pos[k, 1] - origin[j, 1], pos[k, 2] - origin[j, 2]
                gen[j] += a0 * (d1 * f2 - d2 * f1) + a1 * (d2 * f0 - d0 * f2) + a2 * (d0 * f1 - d1 * f0)
            j = parent[j]
    for i in range(n):
        out[i] = tau[i] + gen[pb_joint[i]]
    bad = False
    for i in range(6):
        if tau[i] != 0.0:  # also True for NaN
            bad = True
    return bad
