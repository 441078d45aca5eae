"""gait2354 as a PyBullet multibody: the ONLY module in gaitopt that imports pybullet.
(model/body_direct.py drives the same shared library, ENGINE_LIBRARY below, through its C API
with the same commands, for the compiled rollout loop; Body's methods that talk to the engine are
grouped under "the engine" so that DirectBody overrides exactly those.)

Structure (link index == PyBullet joint index):

    fixed base at the world origin (mass 0, no shapes)
     0..2  prismatic along world X, Y, Z  (pelvis_tx, pelvis_ty, pelvis_tz)
     3..5  revolute Z, X, Y               (pelvis_tilt, pelvis_list, pelvis_rotation); 5 = pelvis
     6..8  hip_r: revolute Z, X, Y        (8 = femur_r)
     9     knee_r hinge at kinematics.knee_offset()    (tibia_r)
    10..12 ankle_r, subtalar_r, mtp_r: oblique hinges  (talus_r, calcn_r, toes_r)
    13..19 the same for the left leg (hip_l adduction/rotation axes negated, as in the JSON)
    20..22 back: revolute Z, X, Y        (22 = torso)

This is gait2354's CustomJoint kinematics exactly (model/kinematics.py): R = Rot(a1) Rot(a2)
Rot(a3) as a chain of revolute joints whose axes are fixed in the preceding link, translations
along ground axes first (they are not rotated), every offset frame identity-oriented; except the
knee, a hinge (kinematics.KNEE_REF_ANGLE). So joint positions read back ARE gait2354 coordinates:
PyBullet joint j holds coordinate j for j >= 6; joints 0..5 hold (tx, ty, tz, tilt, list,
rotation) = coordinates (3, 4, 5, 0, 1, 2), permuted by one jointIndices list (``PB_JOINT``).

The 9 intermediate links of the 3-DOF chains (0..4, 6, 7, 13, 14, 20, 21) carry 1e-4 kg and
1e-6 kg m^2 (Featherstone needs non-singular link inertias); their mass is taken from the body
that ends the chain (COM rescaled so the chain keeps the JSON mass and COM: exact for the links at
the joint centre, i.e. all except pelvis links 0 and 1, whose 2e-4 kg ride 1-2 translations behind
the pelvis), so the total is the JSON 75.1646 kg. Rotational inertias are the JSON ones (the
point masses change them by < 1e-5 kg m^2, < 0.03 %).

Only our physics: no collision shapes at all (feet touch the ground through the contact model,
whose forces are applied as their generalized forces, see below), default velocity motors off (torque control), and Bullet's own
linear/angular damping (default 0.04 /s) and joint damping set to 0; createMultiBody makes no
joint limits (getJointInfo: lower 1 > upper -1, i.e. none) and the joint velocity clamp
(btMultiBody default 100 rad/s) is raised far above walking velocities. Gravity (0, -9.80665, 0)
(gait2354, Y up). Determinism: fixed step, numSubSteps=0, deterministicOverlappingPairs; with no
contacts or constraints the iterative solver has nothing to do, so a step is a pure function of
the state and inputs (tests: save/restore and two bodies bitwise identical).

PyBullet facts measured here (pybullet 3.2.7), beyond shared/design/notes-pybullet.md:
- getLinkStates returns the COM pose (items 0, 1) and velocities in double precision but the
  link-frame pose (items 4, 5) rounded to float32 (1.2e-8 m at 0.95 m); frames are therefore
  rebuilt here from the COM pose.
- Without computeForwardKinematics=1 the link frames lag ONE STEP behind after stepSimulation
  (the cache holds the pre-integration pose), and applyExternalForce takes its lever arm from
  that cache; the reference path's step() therefore always refreshes it (through
  contact_kinematics_pybullet) before applying forces.
- changeDynamics(link, mass=..., localInertiaDiagonal=..., linearDamping=...) in ONE call also
  writes the link's mass and inertia into the (fixed, mass 0) base, which then floats (the body
  fell with joint readings frozen); damping is therefore set on the base only, in its own call.
- Per-call costs (2-core machine, us): stepSimulation ~13, getJointStates ~5, getLinkStates of 4
  links with velocities ~3.6, setJointMotorControlArray ~1.6-1.9 (17 or 23 joints),
  applyExternalForce ~0.4 and applyExternalTorque ~0.36 each; numSolverIterations and the other
  engine parameters do not change the cost of a step here.

Hot path (contact_path="joint_torques", the default): one getJointStates per state (kept until
the state changes); the 10 contact points' positions and velocities from the compiled forward
kinematics of the link tree (chain_kinematics: the same pivots and axes PyBullet was given, so
the same kinematics to rounding, ~1e-16 m); the contact forces enter the step as generalized
forces J^T F added to the joint torques (joint_forces), all 23 joints in one
setJointMotorControlArray (pelvis joints included: they receive only contact terms). That is
exactly what an external force does in the equations of motion M qdd + C = tau + J^T F, with no
dependence on Bullet's link-frame cache; it agrees with the applyExternalForce path (kept as
contact_path="external_forces", the reference) to ~1e-13 per step and ~1e-14 in a rollout's cost
(tests/sim/test_body.py). Per step: ~29 us for get_state + contact_kinematics + step (was ~45).
"""
from __future__ import annotations

import operator
import time

import numpy as np
import pybullet as p

from model.body_kernels import _SKEW, _rotations, chain_kinematics, joint_forces, quat_to_matrix
from model.body_links import (
    AXIS,
    BODY_COM,
    BODY_LINK_COM,
    BODY_LINKS,
    BODY_MASS,
    BODY_NAMES,
    CP_LINK,
    CP_LINK_ARR,
    CP_LOCAL,
    CP_SLOT,
    FOOT_LINKS,
    FOOT_OFFSETS_H,
    LINKS,
    PARENT,
    PB_JOINT,
    PB_JOINT_ARR,
    PB_JOINT_LIST,
    PIVOT,
    PRISMATIC,
)
from model.gait2354 import GRAVITY, N_DOF

_GRAVITY_WORLD = (0.0, -GRAVITY, 0.0)  # m/s^2, Y up
_MAX_JOINT_VELOCITY = 1.0e4  # rad/s or m/s; Bullet's default clamp of 100 is lifted
_TORQUE_JOINTS = list(range(6, N_DOF))
_JOINT_TYPE = {"prismatic": p.JOINT_PRISMATIC, "revolute": p.JOINT_REVOLUTE}
#: the shared library behind the pybullet module, whose C API (PhysicsClientC_API.h) model.body_direct
#: calls: the same engine, reached without the Python layer (pybullet itself is imported only here)
ENGINE_LIBRARY: str = p.__file__
VELOCITY_CONTROL, TORQUE_CONTROL = p.VELOCITY_CONTROL, p.TORQUE_CONTROL
_G0, _G1 = operator.itemgetter(0), operator.itemgetter(1)


class Body:
    """One gait2354 multibody in its own PyBullet DIRECT client.

    State vectors are in gait2354 coordinate order (model.gait2354.COORDINATES): q (23,) [rad, m],
    qd (23,) [rad/s, m/s]. World frame = ground, Y up.
    """

    n_dof = N_DOF

    def __init__(self, dt: float = 0.001, contact_path: str = "joint_torques"):
        """dt: fixed step, s. contact_path: how contact points are measured and their forces
        applied. "joint_torques" (default, fast): the points' kinematics from the joint state
        with the compiled forward kinematics (body_kernels.py), and the forces as their generalized
        forces J^T F added to the joint torques (one setJointMotorControlArray). "external_forces"
        (the reference, ~25 us/step slower): the points from getLinkStates and one
        applyExternalForce per point. The two are the same physics and agree to rounding
        (tests/sim/test_body.py)."""
        if not (dt > 0.0):
            raise ValueError(f"Body: dt must be > 0 s, got {dt!r}")
        if contact_path not in ("joint_torques", "external_forces"):
            raise ValueError(f"Body: contact_path must be 'joint_torques' or 'external_forces', got {contact_path!r}")
        self.contact_path = contact_path
        self.dt = float(dt)
        self.body_names = BODY_NAMES
        self._cid = self._bid = None
        self._build()
        base_mass = self._dynamics_info(-1)[0]
        if base_mass != 0.0:
            raise RuntimeError(f"{type(self).__name__}: the base must stay fixed (mass 0), got mass {base_mass}")
        info = [self._dynamics_info(i) for i in range(len(LINKS))]
        self._link_mass = np.array([d[0] for d in info])
        self._link_inertia = np.array([d[1] for d in info])
        #: kg, total simulated mass (all links, as PyBullet holds it)
        self.mass = float(self._link_mass.sum())
        self._cp_cache = None  # contact point world positions (10 x 3 list) of the current state
        self._T = np.zeros((4, 6, 4))  # scratch for contact_kinematics
        # joint_torques path: the joint state last read (None: read again) and the kinematics
        # of that state (valid while self._fk_valid); invalidated by everything that moves the body
        self._q = self._qd = None
        self._fk_valid = False
        n = len(LINKS)
        self._origin = np.zeros((n, 3))
        self._rot = np.zeros((n, 3, 3))
        self._axis_w = np.zeros((n, 3))
        self._pos = np.zeros((10, 3))
        self._vel = np.zeros((10, 3))
        self._tau_total = np.zeros(N_DOF)

    # ---- the engine: every pybullet call of Body goes through the methods below (model.body_direct
    # overrides them with the same calls through pybullet's C API) ------------------------------
    def _build(self) -> None:
        """Connect a DIRECT client and create the multibody (sets _cid, _bid): fixed step,
        gravity, LINKS as links without shapes, damping 0, velocity motors off."""
        self._cid = cid = p.connect(p.DIRECT)
        if cid < 0:
            raise RuntimeError("Body: pybullet.connect(DIRECT) failed")
        # Deterministic fixed step; there are no contacts or constraints for the solver to iterate.
        p.setPhysicsEngineParameter(fixedTimeStep=self.dt, numSubSteps=0, deterministicOverlappingPairs=1,
                                    physicsClientId=cid)
        p.setGravity(*_GRAVITY_WORLD, physicsClientId=cid)
        L = LINKS
        n = len(L)
        self._bid = bid = p.createMultiBody(
            baseMass=0.0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=-1,
            basePosition=[0, 0, 0], baseOrientation=[0, 0, 0, 1],
            linkMasses=[lk["mass"] for lk in L],
            linkCollisionShapeIndices=[-1] * n, linkVisualShapeIndices=[-1] * n,
            linkPositions=[lk["pos"].tolist() for lk in L], linkOrientations=[[0, 0, 0, 1]] * n,
            linkInertialFramePositions=[lk["com"].tolist() for lk in L],
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
            linkParentIndices=[lk["parent"] + 1 for lk in L],  # 0 = base, i + 1 = link i
            linkJointTypes=[_JOINT_TYPE[lk["type"]] for lk in L], linkJointAxis=[lk["axis"].tolist() for lk in L],
            physicsClientId=cid)
        if bid < 0:
            raise RuntimeError("Body: createMultiBody failed")
        # Bullet's linear/angular damping is one per-multibody setting, set through the base.
        # (Measured pitfall, pybullet 3.2.7: passing linearDamping together with mass/inertia to a
        # LINK also writes that link's mass and inertia into the base, which then floats.)
        p.changeDynamics(bid, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=cid)
        for i, lk in enumerate(L):
            p.changeDynamics(bid, i, mass=lk["mass"], localInertiaDiagonal=lk["inertia"].tolist(),
                             physicsClientId=cid)
            p.changeDynamics(bid, i, jointDamping=0.0, maxJointVelocity=_MAX_JOINT_VELOCITY,
                             physicsClientId=cid)
        p.setJointMotorControlArray(bid, list(range(n)), p.VELOCITY_CONTROL, forces=[0.0] * n,
                                    physicsClientId=cid)

    def _dynamics_info(self, link: int) -> tuple[float, np.ndarray]:
        """(mass kg, local inertia diagonal (3,) kg m^2) of ``link`` (-1 = base) as PyBullet holds it."""
        d = p.getDynamicsInfo(self._bid, link, physicsClientId=self._cid)
        return float(d[0]), np.asarray(d[2], dtype=np.float64)

    # ---- state ------------------------------------------------------------------------------
    def set_state(self, q, qd) -> None:
        """Reset all 23 coordinates q (23,) and speeds qd (23,) (gait2354 order)."""
        q = np.asarray(q, dtype=np.float64)
        qd = np.asarray(qd, dtype=np.float64)
        if q.shape != (N_DOF,) or qd.shape != (N_DOF,):
            raise ValueError(f"Body.set_state: q and qd must have shape ({N_DOF},), got {q.shape}, {qd.shape}")
        self._reset_joints(q, qd)
        self._invalidate()

    def _reset_joints(self, q: np.ndarray, qd: np.ndarray) -> None:
        bid, cid = self._bid, self._cid
        for i, j in enumerate(PB_JOINT):
            p.resetJointState(bid, j, float(q[i]), float(qd[i]), physicsClientId=cid)

    def _invalidate(self) -> None:
        """Forget everything derived from the current state (it changed)."""
        self._cp_cache = None
        self._q = self._qd = None
        self._fk_valid = False

    def get_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(q (23,), qd (23,)) in gait2354 order, from one getJointStates call (kept until the
        state changes, so contact_kinematics and step need no second read); fresh copies."""
        if self._q is None:
            self._read_state()
        return self._q.copy(), self._qd.copy()

    def _read_state(self) -> None:
        js = p.getJointStates(self._bid, PB_JOINT, physicsClientId=self._cid)
        self._q = np.fromiter(map(_G0, js), np.float64, N_DOF)
        self._qd = np.fromiter(map(_G1, js), np.float64, N_DOF)

    def read_state_into(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Write the current q (23,) [rad, m] and qd (23,) [rad/s, m/s] (gait2354 order) into
        the given float64 arrays: one getJointStates, no new arrays (the rollout's hot path;
        get_state() makes fresh copies and caches them for contact_kinematics instead)."""
        qs, qds, _, _ = zip(*p.getJointStates(self._bid, PB_JOINT_LIST, physicsClientId=self._cid))
        q[:] = qs
        qd[:] = qds

    def kernel_tables(self) -> tuple:
        """The link tree for model.body_kernels / model.stepper: (pb_joint (23,) int, parent (23,)
        int (-1 base), prismatic (23,) bool, pivot (23, 3) m, axis (23, 3), cp_link (10,) int,
        cp_local (10, 3) m). Read-only by convention (module constants)."""
        return PB_JOINT_ARR, PARENT, PRISMATIC, PIVOT, AXIS, CP_LINK_ARR, CP_LOCAL

    def kernel_buffers(self) -> tuple:
        """This body's kinematics scratch (origin (23, 3) m, rot (23, 3, 3), axis_w (23, 3),
        pos (10, 3) m, vel (10, 3) m/s, tau_total (23,) N m / N), which model.stepper writes
        in place; the body forgets its own cached kinematics whenever it steps or is reset."""
        return self._origin, self._rot, self._axis_w, self._pos, self._vel, self._tau_total

    def step_generalized(self, tau_total: np.ndarray) -> None:
        """Advance one dt with the generalized forces tau_total (23,) [N m, N] (gait2354 order,
        all 23 joints, pelvis included) = muscle and ligament torques + J^T F of the contact
        forces, as body_kernels.joint_forces computes them (that kernel also refuses actuated
        pelvis torques). The hot path of model.stepper: step() = joint_forces + this."""
        cid = self._cid
        p.setJointMotorControlArray(self._bid, PB_JOINT_LIST, p.TORQUE_CONTROL, forces=tau_total.tolist(),
                                    physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
        self._invalidate()

    def _chain_kinematics(self) -> None:
        if self._q is None:
            self._read_state()
        chain_kinematics(self._q, self._qd, PB_JOINT_ARR, PARENT, PRISMATIC, PIVOT, AXIS, CP_LINK_ARR,
                         CP_LOCAL, self._origin, self._rot, self._axis_w, self._pos, self._vel)
        self._fk_valid = True

    # ---- kinematics ---------------------------------------------------------------------------
    def _link_states(self, links):
        # computeForwardKinematics=1 is required: the cached link frames are stale otherwise (one
        # step behind after stepSimulation, measured; after restoreState per
        # shared/design/notes-pybullet.md), and it also refreshes the cache that
        # applyExternalForce takes its lever arms from.
        return p.getLinkStates(self._bid, links, computeLinkVelocity=1, computeForwardKinematics=1,
                               physicsClientId=self._cid)

    def contact_kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """World position (10,3) [m] and velocity (10,3) [m/s] of the CONTACT_POINTS (fresh
        arrays). joint_torques path: from the joint state through chain_kinematics;
        external_forces path: from PyBullet's link states (contact_kinematics_pybullet)."""
        if self.contact_path == "external_forces":
            return self.contact_kinematics_pybullet()
        if not self._fk_valid:
            self._chain_kinematics()
        return self._pos.copy(), self._vel.copy()

    def inverse_dynamics(self, q, qd, qdd) -> np.ndarray:
        """Generalized forces (23,) [N m, N], gait2354 order, that give the accelerations qdd
        (23,) at the state (q, qd) (23,) with no ground contact (PyBullet's recursive Newton-Euler,
        calculateInverseDynamics, on this multibody: gravity included, damping 0). Leaves the
        body's own state unchanged."""
        q, qd, qdd = (np.asarray(v, dtype=np.float64) for v in (q, qd, qdd))
        if q.shape != (N_DOF,) or qd.shape != (N_DOF,) or qdd.shape != (N_DOF,):
            raise ValueError(f"Body.inverse_dynamics: q, qd, qdd must have shape ({N_DOF},)")
        order = np.argsort(PB_JOINT_ARR)  # coordinate of PyBullet joint j
        out = p.calculateInverseDynamics(self._bid, q[order].tolist(), qd[order].tolist(), qdd[order].tolist(),
                                         physicsClientId=self._cid)
        return np.asarray(out, dtype=np.float64)[PB_JOINT_ARR]

    def contact_generalized_forces(self, contact_forces) -> np.ndarray:
        """(23,) [N m, N]: J^T F of forces (10, 3) N at the contact points of the current state."""
        f = np.asarray(contact_forces, dtype=np.float64)
        if f.shape != (10, 3):
            raise ValueError(f"Body.contact_generalized_forces: forces must be (10, 3), got {f.shape}")
        if not self._fk_valid:
            self._chain_kinematics()
        out = np.zeros(N_DOF)
        joint_forces(np.zeros(N_DOF), f, self._pos, self._origin, self._axis_w, PB_JOINT_ARR, PARENT,
                     PRISMATIC, CP_LINK_ARR, out)
        return out

    def contact_kinematics_pybullet(self) -> tuple[np.ndarray, np.ndarray]:
        """contact_kinematics from PyBullet's link states (the reference; also refreshes the
        link-frame cache that applyExternalForce takes its lever arms from)."""
        ls = self._link_states(FOOT_LINKS)
        # Only the COM pose (items 0, 1) and velocities (6, 7) are doubles; the link-frame pose
        # (items 4, 5) comes back rounded to float32 (measured: 1.2e-8 m at 0.95 m), so points
        # are placed from the COM pose with offsets (point - inertial offset). Hot path: a few
        # batched numpy ops over the 4 foot links (np.cross / einsum cost ~10 us each here).
        a = np.array([s[0] + s[1] + s[6] + s[7] for s in ls])  # (4, 13): p_com, quat, v, w
        R = _rotations(a[:, 3:7])  # (4,3,3)
        T = self._T  # (4,6,4) = [[R, p_com], [[w]x R, v_com]] acting on homogeneous offsets
        T[:, 0:3, 0:3] = R
        T[:, 3:6, 0:3] = (a[:, 10:13] @ _SKEW).reshape(4, 3, 3) @ R
        T[:, 0:3, 3] = a[:, 0:3]
        T[:, 3:6, 3] = a[:, 7:10]
        out = (T @ FOOT_OFFSETS_H).transpose(0, 2, 1).reshape(16, 6)[CP_SLOT]  # (10,6)
        pos = out[:, 0:3]
        self._cp_cache = pos.tolist()  # a copy: callers may modify what they get back
        return pos, out[:, 3:6]

    def com(self) -> tuple[np.ndarray, np.ndarray]:
        """Whole-body centre of mass (3,) [m] and its velocity (3,) [m/s] (JSON masses/COMs)."""
        ls = self._link_states(BODY_LINKS)
        a = np.array([s[0] + s[1] + s[6] + s[7] for s in ls])  # (12, 13)
        R = quat_to_matrix(a[:, 3:7])
        r = np.einsum("nij,nj->ni", R, BODY_COM - BODY_LINK_COM)  # link COM -> body COM
        c = a[:, 0:3] + r
        v = a[:, 7:10] + np.cross(a[:, 10:13], r)
        m = BODY_MASS
        return m @ c / m.sum(), m @ v / m.sum()

    def momentum(self, about=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
        """Linear (3,) [kg m/s] and angular momentum (3,) [kg m^2/s] about the world point
        ``about`` (3,) [m], over ALL links with PyBullet's own masses and inertias (diagnostics
        and tests: independent of the JSON bookkeeping in com())."""
        ls = self._link_states(list(range(len(LINKS))))
        a = np.array([s[0] + s[1] + s[6] + s[7] for s in ls])
        R = _rotations(a[:, 3:7])
        r = a[:, 0:3] - np.asarray(about, dtype=np.float64)
        mv = self._link_mass[:, None] * a[:, 7:10]
        Iw = R @ (self._link_inertia[:, :, None] * np.swapaxes(R, 1, 2) @ a[:, 10:13, None])
        return mv.sum(axis=0), (np.cross(r, mv) + Iw[:, :, 0]).sum(axis=0)

    def body_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the 12 body frames (JSON order): pos (12,3) [m], quat (12,4) xyzw."""
        ls = self._link_states(BODY_LINKS)
        a = np.array([s[0] + s[1] for s in ls])  # double-precision COM pose (see above)
        quat = a[:, 3:7]
        pos = a[:, 0:3] - np.einsum("nij,nj->ni", quat_to_matrix(quat), BODY_LINK_COM)
        return pos, quat.copy()

    # ---- dynamics -----------------------------------------------------------------------------
    def step(self, tau, contact_forces) -> None:
        """Advance one dt with joint torques tau (23,) [N m, N] and contact forces (10,3) [N].

        tau[0:6] (pelvis) must be 0: the pelvis is unactuated (paper: the body moves only through
        muscles and the ground). Forces act at the contact points' current world positions.
        """
        tau = np.asarray(tau, dtype=np.float64)
        f = np.asarray(contact_forces, dtype=np.float64)
        if tau.shape != (N_DOF,) or f.shape != (10, 3):
            raise ValueError(f"Body.step: tau must be ({N_DOF},), contact_forces (10, 3); got {tau.shape}, {f.shape}")
        if self.contact_path == "external_forces":
            return self._step_external_forces(tau, f)
        if not self._fk_valid:  # the contact points of the CURRENT state (not a stale cache)
            self._chain_kinematics()
        out = self._tau_total
        if joint_forces(tau, f, self._pos, self._origin, self._axis_w, PB_JOINT_ARR, PARENT, PRISMATIC,
                        CP_LINK_ARR, out):  # the kernel tests tau[0:6] (nothing is applied yet)
            raise ValueError(f"Body.step: tau[0:6] (pelvis) must be 0, got {tau[0:6].tolist()}")
        self.step_generalized(out)

    def _step_external_forces(self, tau: np.ndarray, f: np.ndarray) -> None:
        """step() of the reference path: one applyExternalForce per nonzero contact force."""
        tl = tau.tolist()  # python floats: cheaper to test and pass than numpy scalars
        if any(tl[0:6]):
            raise ValueError(f"Body.step: tau[0:6] (pelvis) must be 0, got {tl[0:6]}")
        bid, cid = self._bid, self._cid
        p.setJointMotorControlArray(bid, _TORQUE_JOINTS, p.TORQUE_CONTROL, forces=tl[6:], physicsClientId=cid)
        pos = None
        for i, fi in enumerate(f.tolist()):
            if fi[0] or fi[1] or fi[2]:  # zero rows are skipped (adding 0 changes nothing)
                if pos is None:
                    if self._cp_cache is None:
                        self.contact_kinematics_pybullet()
                    pos = self._cp_cache
                p.applyExternalForce(bid, CP_LINK[i], fi, pos[i], p.WORLD_FRAME, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
        self._invalidate()

    # ---- snapshots ----------------------------------------------------------------------------
    def save(self) -> int:
        """Snapshot the simulation state in memory; returns its id."""
        return p.saveState(physicsClientId=self._cid)

    def restore(self, state_id: int) -> None:
        p.restoreState(stateId=state_id, physicsClientId=self._cid)
        self._invalidate()

    def remove(self, state_id: int) -> None:
        p.removeState(state_id, physicsClientId=self._cid)

    def close(self) -> None:
        if self._cid is not None:
            p.disconnect(physicsClientId=self._cid)
            self._cid = None

    def bare_steps(self, steps: int) -> None:
        """``steps`` stepSimulation calls with the torques last set (benchmarks: the engine alone)."""
        c = self._cid
        for _ in range(steps):
            p.stepSimulation(physicsClientId=c)

    def __enter__(self) -> "Body":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---- the engine floor ------------------------------------------------------------------------
# Copied from the team's shared tools (../shared/tools/engine_floor.py, "machine-speed yardstick
# for rollout benchmarks"; see NOTICE) so `gaitopt bench rollout` can measure it in the same run
# as the rollout: the same reference body and the same measure, only split into build / time /
# close so a benchmark can interleave it with rollouts (a ratio from one run is robust on a noisy
# shared machine, absolute times are not).
class EngineFloor:
    """The reference body of the shared engine_floor tool: a free base (11.8 kg) plus 17 revolute
    joints with gait2354-like segment masses (3-DOF hips and back as chains through 1e-3 kg
    links), no collision shapes, default velocity motors off, gravity (0, -9.80665, 0), 1 ms.
    ``cpu_ms(steps)`` = CPU ms of ``steps`` bare stepSimulation calls: a 0.56 s rollout at 1 ms
    cannot beat 560 of them."""

    def __init__(self):
        self._cid = c = p.connect(p.DIRECT)
        if c < 0:
            raise RuntimeError("EngineFloor: pybullet.connect(DIRECT) failed")
        p.setGravity(0, -GRAVITY, 0, physicsClientId=c)
        p.setTimeStep(0.001, physicsClientId=c)
        masses, parents, axes, pos = [], [], [], []

        def add(parent, axis, m, offset):
            masses.append(m)
            parents.append(parent)
            axes.append(axis)
            pos.append(offset)
            return len(masses)  # link index (1-based for parent refs)

        for side in (+1, -1):
            h1 = add(0, [0, 0, 1], 0.001, [-0.07, -0.066, 0.083 * side])
            h2 = add(h1, [1, 0, 0], 0.001, [0, 0, 0])
            fem = add(h2, [0, 1, 0], 9.3, [0, 0, 0])
            tib = add(fem, [0, 0, 1], 3.7, [0, -0.4, 0])
            tal = add(tib, [0, 0, 1], 0.1, [0, -0.43, 0])
            cal = add(tal, [1, 0, 0], 1.25, [-0.05, -0.04, 0])
            add(cal, [0, 0, 1], 0.22, [0.18, 0, 0])
        b1 = add(0, [0, 0, 1], 0.001, [-0.1, 0.08, 0])
        b2 = add(b1, [1, 0, 0], 0.001, [0, 0, 0])
        add(b2, [0, 1, 0], 34.2, [0, 0, 0])
        n = len(masses)
        self._bid = bid = p.createMultiBody(
            baseMass=11.8, baseCollisionShapeIndex=-1, baseVisualShapeIndex=-1, basePosition=[0, 1, 0],
            linkMasses=masses, linkCollisionShapeIndices=[-1] * n, linkVisualShapeIndices=[-1] * n,
            linkPositions=pos, linkOrientations=[[0, 0, 0, 1]] * n, linkInertialFramePositions=[[0, 0, 0]] * n,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * n, linkParentIndices=parents,
            linkJointTypes=[p.JOINT_REVOLUTE] * n, linkJointAxis=axes, physicsClientId=c)
        p.setJointMotorControlArray(bid, list(range(n)), p.VELOCITY_CONTROL, forces=[0] * n, physicsClientId=c)

    def cpu_ms(self, steps: int = 560) -> float:
        """CPU ms (process time) of ``steps`` bare stepSimulation calls from where the body is."""
        c = self._cid
        t0 = time.process_time()
        for _ in range(steps):
            p.stepSimulation(physicsClientId=c)
        return 1e3 * (time.process_time() - t0)

    def close(self) -> None:
        if self._cid is not None:
            p.disconnect(self._cid)
            self._cid = None


def engine_step_cpu_us(body: "Body", steps: int = 560, **options) -> float:
    """CPU us per bare stepSimulation of ``body`` itself (the torques last set, no reads, no
    kernels): the engine's share of a rollout step. ``options`` go to ``body.bare_steps``
    (DirectBody: io=True adds a compiled step's state read and torque command). The state is
    saved and restored, so the body is where it was."""
    sid = body.save()
    try:
        body.bare_steps(1, **options)  # warm-up (DirectBody: loads or compiles its loop)
        t0 = time.process_time()
        body.bare_steps(steps, **options)
        return 1e6 * (time.process_time() - t0) / steps
    finally:
        body.restore(sid)
        body.remove(sid)
