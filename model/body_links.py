"""gait2354's link tree as PyBullet is given it, and the foot contact points: pure tables
(numpy, no pybullet), built once from the model data. model/body.py makes the multibody
from them; the compiled kinematics (body_kernels.py, stepper.py) take the kernel arrays.

Links are in PyBullet joint-index order (the structure is drawn in model/body.py's module
doc); ``type`` is "prismatic" or "revolute", mapped to PyBullet's joint types by body.py.
"""
from __future__ import annotations

import numpy as np

from model import kinematics as K
from model.gait2354 import COORD_INDEX, N_DOF, bodies_json

_TINY_MASS = 1e-4  # kg, intermediate links of 3-DOF chains
_TINY_INERTIA = 1e-6  # kg m^2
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
# oscillation; 3e-3 kg m^2 removes it (tests/sim/test_gait_problem.py::test_passive_drop_settles).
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
                chain.append(("prismatic", t["axis"], t["coordinates"][0]))
        for t in j["spatial_transform"]:
            if t["kind"] == "rotation" and t["function"]["type"] == "LinearFunction":
                f = t["function"]["coefficients"]
                if f != [1.0, 0.0]:
                    raise ValueError(f"{j['name']}.{t['name']}: only identity LinearFunctions map to joints")
                chain.append(("revolute", t["axis"], t["coordinates"][0]))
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


LINKS = _links()
BODY_LINK: dict[str, int] = {lk["body"]: i for i, lk in enumerate(LINKS) if lk["body"]}
BODY_NAMES = K.body_names()
BODY_LINKS = [BODY_LINK[n] for n in BODY_NAMES]
FOOT_LINKS = [BODY_LINK[n] for n in ("calcn_r", "toes_r", "calcn_l", "toes_l")]
# contact point i lives on foot link CP_FOOT[i] (index into FOOT_LINKS)
CP_FOOT = np.array([0, 0, 0, 0, 1, 2, 2, 2, 2, 3])
CP_LINK = [FOOT_LINKS[k] for k in CP_FOOT]  # PyBullet link of each contact point
CP_LOCAL = np.array([pt for _, pt in CONTACT_POINTS], float)  # (10, 3)
BODY_MASS = np.array([b["mass"] for b in bodies_json()["bodies"]], float)  # JSON order
BODY_COM = np.array([b["mass_center"] for b in bodies_json()["bodies"]], float)
# link inertial-frame offsets (the rescaled COMs PyBullet holds) of the body links / contact links
BODY_LINK_COM = np.array([LINKS[i]["com"] for i in BODY_LINKS])


# Contact points grouped per foot link: (4 links, 3, 4 slots) offsets from the link COM in the
# link frame, unused slots 0; CP_SLOT[i] = 4 * foot link + slot of contact point i.
FOOT_OFFSETS = np.zeros((4, 3, 4))
CP_SLOT = np.zeros(10, dtype=np.intp)
_used = [0, 0, 0, 0]
for _i, (_k, _pt) in enumerate(zip(CP_FOOT, CP_LOCAL)):
    FOOT_OFFSETS[_k, :, _used[_k]] = _pt - LINKS[FOOT_LINKS[_k]]["com"]
    CP_SLOT[_i] = 4 * _k + _used[_k]
    _used[_k] += 1
FOOT_OFFSETS_H = np.concatenate((FOOT_OFFSETS, np.ones((4, 1, 4))), axis=1)  # homogeneous

# ---- own kinematics of the joint chain (hot path) -------------------------------------------
# The link tree as arrays for the compiled kernels (model/body_kernels.py): parent link (-1 base),
# prismatic flag, joint pivot in the parent link frame (m) and unit joint axis (in the parent
# frame, which is also the link's own frame: every offset frame is identity-oriented at q = 0).
PARENT = np.array([lk["parent"] for lk in LINKS], dtype=np.intp)
PRISMATIC = np.array([lk["type"] == "prismatic" for lk in LINKS], dtype=np.bool_)
PIVOT = np.array([lk["pos"] for lk in LINKS], dtype=np.float64)  # (23, 3)
AXIS = np.array([lk["axis"] for lk in LINKS], dtype=np.float64)  # (23, 3)
CP_LINK_ARR = np.array(CP_LINK, dtype=np.intp)  # (10,)
PB_JOINT_ARR = np.array(PB_JOINT, dtype=np.intp)  # (23,)
PB_JOINT_LIST = list(PB_JOINT)
if not all(PARENT[i] < i for i in range(len(LINKS))):
    raise AssertionError("body: links must come after their parents (the kernels rely on it)")
