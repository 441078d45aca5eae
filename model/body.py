"""gait2354 as a PyBullet multibody: the ONLY module in gaitopt that imports pybullet.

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
(tests/test_body.py). Per step: ~29 us for get_state + contact_kinematics + step (was ~45).
"""
from __future__ import annotations

import operator
import time

import numpy as np
import pybullet as p

from model import kinematics as K
from model.body_kernels import _SKEW, _rotations, chain_kinematics, joint_forces, quat_to_matrix
from model.gait2354 import COORD_INDEX, N_DOF, bodies_json

GRAVITY = (0.0, -9.80665, 0.0)  # m/s^2, gait2354 file
_TINY_MASS = 1e-4  # kg, intermediate links of 3-DOF chains
_TINY_INERTIA = 1e-6  # kg m^2
_MAX_JOINT_VELOCITY = 1.0e4  # rad/s or m/s; Bullet's default clamp of 100 is lifted
# Numerical regularisation, measured: the toes (0.2166 kg, I = 1e-4..2e-4 kg m^2 about their COM,
# ~3.7e-4 about the mtp axis) are so light that the foot springs and the mtp ligament make their
# rotation stiffer than an explicit 1 ms step can follow; a swing toe touching down blew the
# simulation up (mtp rate > 100 rad/s within 5 steps at t ~ 0.1 s) while 0.25 ms steps did not.
# Raising the toes' principal inertias to 1e-3 kg m^2 (about 3x their inertia about the mtp axis)
# keeps 1 ms stable; the toes' angular momentum is negligible for the whole body (their mass and
# COM are unchanged), and a collapse run at 1 ms then tracks the 0.25 ms run (pelvis height at
# 0.54 s: 0.169 vs 0.157 m with the default weak controls).
# The talus (0.1 kg, 1e-3 kg m^2) between the ankle and subtalar hinges has the same problem: a
# held foot under load after a 5 cm drop grew a period-2 (step-to-step sign flip) ankle/subtalar
# oscillation; 3e-3 kg m^2 removes it (tests/test_gait_problem.py::test_passive_drop_settles).
TOE_INERTIA_FLOOR = 1.0e-3  # kg m^2
TALUS_INERTIA_FLOOR = 3.0e-3  # kg m^2
INERTIA_FLOOR = {"toes_r": TOE_INERTIA_FLOOR, "toes_l": TOE_INERTIA_FLOOR,
                 "talus_r": TALUS_INERTIA_FLOOR, "talus_l": TALUS_INERTIA_FLOOR}

# Pelvis chain: prismatic X, Y, Z then the CustomJoint's rotations (tilt Z, list X, rotation Y).
_PELVIS_COORDS = ("pelvis_tx", "pelvis_ty", "pelvis_tz", "pelvis_tilt", "pelvis_list", "pelvis_rotation")
#: PB_JOINT[i] = PyBullet joint index holding gait2354 coordinate i.
PB_JOINT: tuple[int, ...] = tuple(
    [_PELVIS_COORDS.index(c) for c in ("pelvis_tilt", "pelvis_list", "pelvis_rotation", "pelvis_tx", "pelvis_ty", "pelvis_tz")]
    + list(range(6, N_DOF))
)
_TORQUE_JOINTS = list(range(6, N_DOF))
_G0, _G1 = operator.itemgetter(0), operator.itemgetter(1)

# ---- contact points (body frames; right foot; left = z mirrored) --------------------------
# The sole: at q = 0 and pelvis_ty = 0.95 the calcn origin is 0.0143 m above ground and the
# ankle (talus origin) 0.0563 m (kinematics). A sole 0.025 m below the calcn origin puts it
# 0.067 m below the ankle centre (typical 0.065-0.08 m for a 1.8 m adult), so the foot stands
# flat at pelvis_ty = 0.95 + 0.0107 (STANDING_PELVIS_TY). calcn and toes frames are parallel at
# q = 0 and the toes origin (mtp centre) is 0.002 m below the calcn origin, hence toe y -0.023.
_SOLE_Y = -0.025  # m, in calcn
_CALCN_POINTS = (
    # heel: 1 cm ahead of the calcn origin (which sits at the back of the calcaneus), heel pad
    # about 4 cm wide; +z is lateral on the right foot.
    (0.010, _SOLE_Y, -0.018),  # heel medial
    (0.010, _SOLE_Y, 0.022),  # heel lateral
    # metatarsal heads: just behind the oblique mtp axis, which runs through (0.1788, -0.002,
    # 0.00108) along (-0.581, 0, 0.814): at z = -0.03 (1st met head) it is at x = 0.201, at
    # z = +0.035 (5th) at x = 0.154; 1.5 cm behind each keeps the points on the calcn.
    (0.186, _SOLE_Y, -0.030),  # forefoot medial
    (0.139, _SOLE_Y, 0.035),  # forefoot lateral
)
# toe tip: 0.055 m ahead of the mtp centre, on the medial (hallux) side where the toes' COM is
# (z = -0.0175); heel (calcn x ~ -0.015 with the heel pad) to toe tip = 0.1788 + 0.055 + 0.015
# = 0.25 m, the foot length of a 1.8 m adult (~0.26 m, 15 % of height).
_TOE_POINT = (0.055, _SOLE_Y + 0.002, -0.015)


def _mirror(pt):
    return (pt[0], pt[1], -pt[2])


#: The 10 contact points: (body name, (x, y, z) m in that body's frame): right heel-med,
#: heel-lat, fore-med, fore-lat, toe, then the same on the left (z mirrored).
CONTACT_POINTS: tuple[tuple[str, tuple[float, float, float]], ...] = tuple(
    [("calcn_r", pt) for pt in _CALCN_POINTS] + [("toes_r", _TOE_POINT)]
    + [("calcn_l", _mirror(pt)) for pt in _CALCN_POINTS] + [("toes_l", _mirror(_TOE_POINT))]
)


def _standing_pelvis_ty() -> float:
    q = np.zeros(N_DOF)
    q[COORD_INDEX["pelvis_ty"]] = 0.95
    fk = K.forward_kinematics(q)
    y = [K.point_in_world(fk, b, pt)[1] for b, pt in CONTACT_POINTS]
    return 0.95 - float(np.mean(y))


#: m: pelvis_ty at which the neutral (q = 0) posture has its contact points at y = 0.
STANDING_PELVIS_TY = _standing_pelvis_ty()


def _links() -> list[dict]:
    """The 23 links in index order: joint type, parent link (-1 base), position in parent link
    frame, axis, mass, COM, inertia diagonal, and the body it completes (or None)."""
    bodies = bodies_json()["bodies"]
    names = [b["name"] for b in bodies]
    links: list[dict] = []
    body_link: dict[str, int] = {}

    def add(jtype, parent, pos, axis, coord, body=None):
        links.append(dict(type=jtype, parent=parent, pos=np.asarray(pos, float), axis=K._unit(axis),
                          coord=coord, body=body, mass=_TINY_MASS, com=np.zeros(3),
                          inertia=np.full(3, _TINY_INERTIA)))
        return len(links) - 1

    order = ["pelvis"] + [n for n in names if n != "pelvis"]  # pelvis, legs, torso (JSON order)
    for name in order:
        b = bodies[names.index(name)]
        j = b["joint"]
        parent = -1 if b["parent_body"] == "ground" else body_link[b["parent_body"]]
        loc = np.array(j["parent_frame"]["location_in_parent"], float)
        if name in ("tibia_r", "tibia_l"):
            loc = loc + K.knee_offset()
        chain = []
        for t in j["spatial_transform"]:  # translations first: they act along the parent's axes
            if t["kind"] == "translation" and t["function"]["type"] == "LinearFunction" and name == "pelvis":
                chain.append((p.JOINT_PRISMATIC, t["axis"], t["coordinates"][0]))
        for t in j["spatial_transform"]:
            if t["kind"] == "rotation" and t["function"]["type"] == "LinearFunction":
                f = t["function"]["coefficients"]
                if f != [1.0, 0.0]:
                    raise ValueError(f"{j['name']}.{t['name']}: only identity LinearFunctions map to joints")
                chain.append((p.JOINT_REVOLUTE, t["axis"], t["coordinates"][0]))
        for k, (jtype, axis, coord) in enumerate(chain):
            last = k == len(chain) - 1
            parent = add(jtype, parent, loc if k == 0 else np.zeros(3), axis, coord, name if last else None)
        body_link[name] = parent
        # the chain (n - 1 tiny links + body link) keeps the body's JSON mass and COM
        lk = links[parent]
        m, c = float(b["mass"]), np.array(b["mass_center"], float)
        m_body = m - _TINY_MASS * (len(chain) - 1)
        lk["mass"], lk["com"] = m_body, c * (m / m_body)
        it = b["inertia"]
        lk["inertia"] = np.array([it["Ixx"], it["Iyy"], it["Izz"]], float)
        if name in INERTIA_FLOOR:
            lk["inertia"] = np.maximum(lk["inertia"], INERTIA_FLOOR[name])
        if any(it[k] != 0.0 for k in ("Ixy", "Ixz", "Iyz")):
            raise ValueError(f"{name}: products of inertia are not supported")
    for i, lk in enumerate(links):
        if lk["coord"] is not None and i >= 6 and COORD_INDEX[lk["coord"]] != i:
            raise AssertionError(f"link {i} holds {lk['coord']}, expected coordinate {i}")
    return links


_LINKS = _links()
BODY_LINK: dict[str, int] = {lk["body"]: i for i, lk in enumerate(_LINKS) if lk["body"]}
_BODY_NAMES = K.body_names()
_BODY_LINKS = [BODY_LINK[n] for n in _BODY_NAMES]
_FOOT_LINKS = [BODY_LINK[n] for n in ("calcn_r", "toes_r", "calcn_l", "toes_l")]
# contact point i lives on foot link _CP_FOOT[i] (index into _FOOT_LINKS)
_CP_FOOT = np.array([0, 0, 0, 0, 1, 2, 2, 2, 2, 3])
_CP_LINK = [_FOOT_LINKS[k] for k in _CP_FOOT]  # PyBullet link of each contact point
_CP_LOCAL = np.array([pt for _, pt in CONTACT_POINTS], float)  # (10, 3)
_BODY_MASS = np.array([b["mass"] for b in bodies_json()["bodies"]], float)  # JSON order
_BODY_COM = np.array([b["mass_center"] for b in bodies_json()["bodies"]], float)
# link inertial-frame offsets (the rescaled COMs PyBullet holds) of the body links / contact links
_BODY_LINK_COM = np.array([_LINKS[i]["com"] for i in _BODY_LINKS])
_CP_LINK_COM = np.array([_LINKS[_FOOT_LINKS[k]]["com"] for k in _CP_FOOT])


# Contact points grouped per foot link: (4 links, 3, 4 slots) offsets from the link COM in the
# link frame, unused slots 0; _CP_SLOT[i] = 4 * foot link + slot of contact point i.
_FOOT_OFFSETS = np.zeros((4, 3, 4))
_CP_SLOT = np.zeros(10, dtype=np.intp)
_used = [0, 0, 0, 0]
for _i, (_k, _pt) in enumerate(zip(_CP_FOOT, _CP_LOCAL)):
    _FOOT_OFFSETS[_k, :, _used[_k]] = _pt - _LINKS[_FOOT_LINKS[_k]]["com"]
    _CP_SLOT[_i] = 4 * _k + _used[_k]
    _used[_k] += 1
_FOOT_OFFSETS_H = np.concatenate((_FOOT_OFFSETS, np.ones((4, 1, 4))), axis=1)  # homogeneous

# ---- own kinematics of the joint chain (hot path) -------------------------------------------
# The link tree as arrays for the compiled kernels (model/body_kernels.py): parent link (-1 base),
# prismatic flag, joint pivot in the parent link frame (m) and unit joint axis (in the parent
# frame, which is also the link's own frame: every offset frame is identity-oriented at q = 0).
_PARENT = np.array([lk["parent"] for lk in _LINKS], dtype=np.intp)
_PRISMATIC = np.array([lk["type"] == p.JOINT_PRISMATIC for lk in _LINKS], dtype=np.bool_)
_PIVOT = np.array([lk["pos"] for lk in _LINKS], dtype=np.float64)  # (23, 3)
_AXIS = np.array([lk["axis"] for lk in _LINKS], dtype=np.float64)  # (23, 3)
_CP_LINK_ARR = np.array(_CP_LINK, dtype=np.intp)  # (10,)
_PB_JOINT_ARR = np.array(PB_JOINT, dtype=np.intp)  # (23,)
_PB_JOINT_LIST = list(PB_JOINT)
if not all(_PARENT[i] < i for i in range(len(_LINKS))):
    raise AssertionError("body: links must come after their parents (the kernels rely on it)")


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
        (tests/test_body.py)."""
        if not (dt > 0.0):
            raise ValueError(f"Body: dt must be > 0 s, got {dt!r}")
        if contact_path not in ("joint_torques", "external_forces"):
            raise ValueError(f"Body: contact_path must be 'joint_torques' or 'external_forces', got {contact_path!r}")
        self.contact_path = contact_path
        self.dt = float(dt)
        self.body_names = _BODY_NAMES
        self._cid = cid = p.connect(p.DIRECT)
        if cid < 0:
            raise RuntimeError("Body: pybullet.connect(DIRECT) failed")
        # Deterministic fixed step; there are no contacts or constraints for the solver to iterate.
        p.setPhysicsEngineParameter(fixedTimeStep=self.dt, numSubSteps=0, deterministicOverlappingPairs=1,
                                    physicsClientId=cid)
        p.setGravity(*GRAVITY, physicsClientId=cid)
        L = _LINKS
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
            linkJointTypes=[lk["type"] for lk in L], linkJointAxis=[lk["axis"].tolist() for lk in L],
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
        base = p.getDynamicsInfo(bid, -1, physicsClientId=cid)
        if base[0] != 0.0:
            raise RuntimeError(f"Body: the base must stay fixed (mass 0), got mass {base[0]}")
        p.setJointMotorControlArray(bid, list(range(n)), p.VELOCITY_CONTROL, forces=[0.0] * n,
                                    physicsClientId=cid)
        info = [p.getDynamicsInfo(bid, i, physicsClientId=cid) for i in range(n)]
        self._link_mass = np.array([d[0] for d in info])
        self._link_inertia = np.array([d[2] for d in info])
        #: kg, total simulated mass (all links, as PyBullet holds it)
        self.mass = float(self._link_mass.sum())
        self._cp_cache = None  # contact point world positions (10 x 3 list) of the current state
        self._T = np.zeros((4, 6, 4))  # scratch for contact_kinematics
        # joint_torques path: the joint state last read (None: read again) and the kinematics
        # of that state (valid while self._fk_valid); invalidated by everything that moves the body
        self._q = self._qd = None
        self._fk_valid = False
        self._origin = np.zeros((n, 3))
        self._rot = np.zeros((n, 3, 3))
        self._axis_w = np.zeros((n, 3))
        self._pos = np.zeros((10, 3))
        self._vel = np.zeros((10, 3))
        self._tau_total = np.zeros(N_DOF)

    # ---- state ------------------------------------------------------------------------------
    def set_state(self, q, qd) -> None:
        """Reset all 23 coordinates q (23,) and speeds qd (23,) (gait2354 order)."""
        q = np.asarray(q, dtype=np.float64)
        qd = np.asarray(qd, dtype=np.float64)
        if q.shape != (N_DOF,) or qd.shape != (N_DOF,):
            raise ValueError(f"Body.set_state: q and qd must have shape ({N_DOF},), got {q.shape}, {qd.shape}")
        bid, cid = self._bid, self._cid
        for i, j in enumerate(PB_JOINT):
            p.resetJointState(bid, j, float(q[i]), float(qd[i]), physicsClientId=cid)
        self._invalidate()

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
        qs, qds, _, _ = zip(*p.getJointStates(self._bid, _PB_JOINT_LIST, physicsClientId=self._cid))
        q[:] = qs
        qd[:] = qds

    def kernel_tables(self) -> tuple:
        """The link tree for model.body_kernels / model.stepper: (pb_joint (23,) int, parent (23,)
        int (-1 base), prismatic (23,) bool, pivot (23, 3) m, axis (23, 3), cp_link (10,) int,
        cp_local (10, 3) m). Read-only by convention (module constants)."""
        return _PB_JOINT_ARR, _PARENT, _PRISMATIC, _PIVOT, _AXIS, _CP_LINK_ARR, _CP_LOCAL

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
        p.setJointMotorControlArray(self._bid, _PB_JOINT_LIST, p.TORQUE_CONTROL, forces=tau_total.tolist(),
                                    physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
        self._invalidate()

    def _chain_kinematics(self) -> None:
        if self._q is None:
            self._read_state()
        chain_kinematics(self._q, self._qd, _PB_JOINT_ARR, _PARENT, _PRISMATIC, _PIVOT, _AXIS, _CP_LINK_ARR,
                         _CP_LOCAL, self._origin, self._rot, self._axis_w, self._pos, self._vel)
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
        order = np.argsort(_PB_JOINT_ARR)  # coordinate of PyBullet joint j
        out = p.calculateInverseDynamics(self._bid, q[order].tolist(), qd[order].tolist(), qdd[order].tolist(),
                                         physicsClientId=self._cid)
        return np.asarray(out, dtype=np.float64)[_PB_JOINT_ARR]

    def contact_generalized_forces(self, contact_forces) -> np.ndarray:
        """(23,) [N m, N]: J^T F of forces (10, 3) N at the contact points of the current state."""
        f = np.asarray(contact_forces, dtype=np.float64)
        if f.shape != (10, 3):
            raise ValueError(f"Body.contact_generalized_forces: forces must be (10, 3), got {f.shape}")
        if not self._fk_valid:
            self._chain_kinematics()
        out = np.zeros(N_DOF)
        joint_forces(np.zeros(N_DOF), f, self._pos, self._origin, self._axis_w, _PB_JOINT_ARR, _PARENT,
                     _PRISMATIC, _CP_LINK_ARR, out)
        return out

    def contact_kinematics_pybullet(self) -> tuple[np.ndarray, np.ndarray]:
        """contact_kinematics from PyBullet's link states (the reference; also refreshes the
        link-frame cache that applyExternalForce takes its lever arms from)."""
        ls = self._link_states(_FOOT_LINKS)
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
        out = (T @ _FOOT_OFFSETS_H).transpose(0, 2, 1).reshape(16, 6)[_CP_SLOT]  # (10,6)
        pos = out[:, 0:3]
        self._cp_cache = pos.tolist()  # a copy: callers may modify what they get back
        return pos, out[:, 3:6]

    def com(self) -> tuple[np.ndarray, np.ndarray]:
        """Whole-body centre of mass (3,) [m] and its velocity (3,) [m/s] (JSON masses/COMs)."""
        ls = self._link_states(_BODY_LINKS)
        a = np.array([s[0] + s[1] + s[6] + s[7] for s in ls])  # (12, 13)
        R = quat_to_matrix(a[:, 3:7])
        r = np.einsum("nij,nj->ni", R, _BODY_COM - _BODY_LINK_COM)  # link COM -> body COM
        c = a[:, 0:3] + r
        v = a[:, 7:10] + np.cross(a[:, 10:13], r)
        m = _BODY_MASS
        return m @ c / m.sum(), m @ v / m.sum()

    def momentum(self, about=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
        """Linear (3,) [kg m/s] and angular momentum (3,) [kg m^2/s] about the world point
        ``about`` (3,) [m], over ALL links with PyBullet's own masses and inertias (diagnostics
        and tests: independent of the JSON bookkeeping in com())."""
        ls = self._link_states(list(range(len(_LINKS))))
        a = np.array([s[0] + s[1] + s[6] + s[7] for s in ls])
        R = _rotations(a[:, 3:7])
        r = a[:, 0:3] - np.asarray(about, dtype=np.float64)
        mv = self._link_mass[:, None] * a[:, 7:10]
        Iw = R @ (self._link_inertia[:, :, None] * np.swapaxes(R, 1, 2) @ a[:, 10:13, None])
        return mv.sum(axis=0), (np.cross(r, mv) + Iw[:, :, 0]).sum(axis=0)

    def body_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the 12 body frames (JSON order): pos (12,3) [m], quat (12,4) xyzw."""
        ls = p.getLinkStates(self._bid, _BODY_LINKS, computeForwardKinematics=1, physicsClientId=self._cid)
        a = np.array([s[0] + s[1] for s in ls])  # double-precision COM pose (see above)
        quat = a[:, 3:7]
        pos = a[:, 0:3] - np.einsum("nij,nj->ni", quat_to_matrix(quat), _BODY_LINK_COM)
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
        if joint_forces(tau, f, self._pos, self._origin, self._axis_w, _PB_JOINT_ARR, _PARENT, _PRISMATIC,
                        _CP_LINK_ARR, out):  # the kernel tests tau[0:6] (nothing is applied yet)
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
                p.applyExternalForce(bid, _CP_LINK[i], fi, pos[i], p.WORLD_FRAME, physicsClientId=cid)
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

    def __enter__(self) -> "Body":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def benchmark_step(n: int = 1000) -> dict:
    """Time the hot-path sequence get_state, contact_kinematics, step (zero torques, heel forces
    holding the body up) on a standing body; returns microseconds per step and parts."""
    with Body() as b:
        q = np.zeros(N_DOF)
        q[COORD_INDEX["pelvis_ty"]] = STANDING_PELVIS_TY
        b.set_state(q, np.zeros(N_DOF))
        tau = np.zeros(N_DOF)
        f = np.zeros((10, 3))
        f[[0, 1, 5, 6], 1] = b.mass * 9.80665 / 4
        b.get_state()  # warm-up, untimed: the first calls load the compiled kernels (numba cache)
        b.contact_kinematics()
        b.step(tau, f)
        t_get = t_ck = t_step = 0.0
        for _ in range(n):
            t0 = time.perf_counter()
            b.get_state()
            t1 = time.perf_counter()
            b.contact_kinematics()
            t2 = time.perf_counter()
            b.step(tau, f)
            t3 = time.perf_counter()
            t_get += t1 - t0
            t_ck += t2 - t1
            t_step += t3 - t2
        k = 1e6 / n
        return {"n": n, "us_per_step": (t_get + t_ck + t_step) * k, "get_state_us": t_get * k,
                "contact_kinematics_us": t_ck * k, "step_us": t_step * k}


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
        p.setGravity(0, -9.80665, 0, physicsClientId=c)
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


def engine_floor_ms(steps: int = 560, repeats: int = 5) -> float:
    """The shared tool's figure: best of ``repeats`` CPU ms of ``steps`` bare steps."""
    f = EngineFloor()
    try:
        return min(f.cpu_ms(steps) for _ in range(repeats))
    finally:
        f.close()


def engine_step_cpu_us(body: "Body", steps: int = 560) -> float:
    """CPU us per bare stepSimulation of ``body`` itself (the torques last set, no reads, no
    kernels): the engine's share of a rollout step. The state is saved and restored, so the
    body is where it was."""
    sid = body.save()
    try:
        c = body._cid
        t0 = time.process_time()
        for _ in range(steps):
            p.stepSimulation(physicsClientId=c)
        return 1e6 * (time.process_time() - t0) / steps
    finally:
        body.restore(sid)
        body.remove(sid)
