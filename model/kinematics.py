"""Forward kinematics of gait2354 in pure numpy, straight from the JSON (independent of PyBullet).

Frames: world = OpenSim ground, Y up, X forward, Z right. Every body frame has its origin at the
joint centre of its inbound joint (all child offset frames are at the child origin and all
offset-frame orientations are identity, data/GAIT2354_SUMMARY.md).

Each joint is an OpenSim CustomJoint; Simbody's ``MobilizedBody::FunctionBased`` gives the child
frame in the parent frame as (SUMMARY, "Kinematics of a CustomJoint")

    R = Rot(a1, f1(q)) @ Rot(a2, f2(q)) @ Rot(a3, f3(q))     (body-fixed successive rotations)
    p = location_in_parent + f4 a4 + f5 a5 + f6 a6             (translation in parent, unrotated)

with unit axes a_i (the JSON axes are unit to ~5e-9; Simbody normalises them, so do we).

Knee simplification (``knee="hinge"``, the default, and what model/body.py builds): gait2354's
knee slides, the tibia origin sitting at (tx(q), ty(q), 0) in the femur frame with tx, ty the
SimmSplines of translation1/translation2. PyBullet has no function-based joint, so gaitopt
freezes the translation at ``KNEE_REF_ANGLE`` = -0.35 rad (20 deg flexion, mid-range of the
stance/swing knee angles of walking). Over knee angles 0 .. -1.2 rad the splines give
tx in [-0.0045, +0.0044] m (8.9 mm peak to peak) and ty in [-0.4079, -0.3958] m (12.0 mm);
the hinge centre is therefore off from the exact one by at most 11.6 mm (at -1.2 rad; 3.9 mm
at 0 rad, 0 at -0.35 rad; see ``knee_hinge_error``). This moves the shank and foot by that much
relative to the femur (and muscle paths crossing the knee with it). ``knee="sliding"``
evaluates the exact splines for reporting that error.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from model.gait2354 import COORD_INDEX, N_DOF, bodies_json
from model.splines import SimmSpline

#: rad; knee angle at which the knee's sliding centre is frozen into a hinge (module docstring).
KNEE_REF_ANGLE = -0.35

_KNEES = ("tibia_r", "tibia_l")


def _unit(a) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    return a / np.linalg.norm(a)


def rot(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3,3) rotation by ``angle`` [rad] about the unit ``axis`` (3,) (Rodrigues)."""
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    v = 1.0 - c
    return np.array(
        [
            [c + x * x * v, x * y * v - z * s, x * z * v + y * s],
            [y * x * v + z * s, c + y * y * v, y * z * v - x * s],
            [z * x * v - y * s, z * y * v + x * s, c + z * z * v],
        ]
    )


def _function(f: dict, coords: list[str]):
    """(coordinate index or -1, callable value(qi)) for a JSON axis function."""
    kind = f["type"]
    if kind == "Constant":
        val = float(f["value"])
        return -1, (lambda qi, val=val: val)
    if len(coords) != 1:
        raise ValueError(f"transform axis driven by {coords!r}: gait2354 has exactly one coordinate per axis")
    ci = COORD_INDEX[coords[0]]
    if kind == "LinearFunction":
        a, b = (float(v) for v in f["coefficients"])
        if a == 1.0 and b == 0.0:
            return ci, (lambda qi: qi)
        return ci, (lambda qi, a=a, b=b: a * qi + b)
    if kind == "SimmSpline":
        sp = SimmSpline.from_json(f)
        return ci, (lambda qi, sp=sp: float(sp(qi)))
    raise ValueError(f"unsupported function type {kind!r}")


@lru_cache(maxsize=None)
def _joints() -> tuple:
    """Per body (JSON order): (name, parent index or -1, location (3,), rotations, translations).

    rotations / translations: tuples of (unit axis (3,), coordinate index or -1, value callable);
    axes whose function is Constant 0 are dropped (they contribute identity / zero).
    """
    bodies = bodies_json()["bodies"]
    names = [b["name"] for b in bodies]
    out = []
    for b in bodies:
        j = b["joint"]
        if any(v != 0.0 for v in j["parent_frame"]["orientation_in_parent"] + j["child_frame"]["orientation_in_child"] + j["child_frame"]["location_in_child"]):
            raise ValueError(f"{j['name']}: non-identity child/offset frames are not supported")
        parent = -1 if b["parent_body"] == "ground" else names.index(b["parent_body"])
        rots, trans = [], []
        for t in j["spatial_transform"]:
            f = t["function"]
            if f["type"] == "Constant" and float(f["value"]) == 0.0:
                continue
            ci, fn = _function(f, t["coordinates"])
            (rots if t["kind"] == "rotation" else trans).append((_unit(t["axis"]), ci, fn))
        loc = np.array(j["parent_frame"]["location_in_parent"], dtype=np.float64)
        out.append((b["name"], parent, loc, tuple(rots), tuple(trans)))
    return tuple(out)


@lru_cache(maxsize=None)
def body_names() -> tuple[str, ...]:
    """The 12 body names in JSON order (pelvis, right leg, left leg, torso)."""
    return tuple(j[0] for j in _joints())


def _body_index(name: str) -> int:
    try:
        return body_names().index(name)
    except ValueError:
        raise KeyError(f"gait2354 has no body {name!r}; bodies: {body_names()}") from None


def knee_translation(q_knee: float) -> np.ndarray:
    """(3,) m: exact (sliding) tibia origin in the femur frame at knee angle ``q_knee`` [rad]."""
    trans = _joints()[_body_index("tibia_r")][4]
    return sum(a * fn(q_knee) for a, _, fn in trans)


def knee_offset() -> np.ndarray:
    """(3,) m: the hinge knee's tibia origin in the femur frame, (tx, ty, 0) at KNEE_REF_ANGLE."""
    return knee_translation(KNEE_REF_ANGLE)


def knee_hinge_error(q_knee: float) -> float:
    """m: distance between the exact sliding knee centre and the hinge at ``q_knee`` [rad]."""
    return float(np.linalg.norm(knee_translation(q_knee) - knee_offset()))


def _check_q(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (N_DOF,):
        raise ValueError(f"q must have shape ({N_DOF},) in gait2354 coordinate order, got {q.shape}")
    return q


def _transform(k: int, q: np.ndarray, knee: str) -> tuple[np.ndarray, np.ndarray]:
    name, _, loc, rots, trans = _joints()[k]
    R = np.eye(3)
    for a, ci, fn in rots:
        R = R @ rot(a, fn(q[ci] if ci >= 0 else 0.0))
    p = loc.copy()
    if name in _KNEES and knee == "hinge":
        p += knee_offset()
    else:
        for a, ci, fn in trans:
            p += a * fn(q[ci] if ci >= 0 else 0.0)
    return R, p


def _check_knee(knee: str) -> None:
    if knee not in ("hinge", "sliding"):
        raise ValueError(f"knee must be 'hinge' or 'sliding', got {knee!r}")


def joint_transform(body_name: str, q, knee: str = "hinge") -> tuple[np.ndarray, np.ndarray]:
    """Child frame of the joint bringing in ``body_name``, in its parent's frame.

    q: (23,) gait2354 coordinates [rad, m]. Returns R (3,3) and p (3,) [m] such that a point x_c
    in the child frame is R @ x_c + p in the parent frame.
    """
    _check_knee(knee)
    return _transform(_body_index(body_name), _check_q(q), knee)


@lru_cache(maxsize=None)
def _tables() -> dict:
    """Vectorised form of _joints() for forward_kinematics_arrays (built once from the JSON).

    Every joint gets 3 rotation slots (unused: angle 0) with angle = ra * q[rc] + rb, and up to 3
    translation slots with value ta * q[tc] + tb (knee splines excluded: hinge offset in loc).
    """
    js = bodies_json()["bodies"]
    n = len(js)
    ra, rb, rc = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3), dtype=np.intp)
    tax, ta, tb, tc = np.zeros((n, 3, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3), dtype=np.intp)
    axes = np.tile(np.eye(3)[0], (n, 3, 1))  # padding slots: any unit axis, angle 0
    loc = np.zeros((n, 3))
    for k, b in enumerate(js):
        j = b["joint"]
        loc[k] = j["parent_frame"]["location_in_parent"]
        r = t = 0
        for x in j["spatial_transform"]:
            f = x["function"]
            if f["type"] == "Constant" and float(f["value"]) == 0.0:
                continue
            if x["kind"] == "rotation":
                if f["type"] != "LinearFunction":
                    raise ValueError(f"{j['name']}.{x['name']}: only linear rotations are supported")
                axes[k, r] = _unit(x["axis"])
                ra[k, r], rb[k, r] = f["coefficients"]
                rc[k, r] = COORD_INDEX[x["coordinates"][0]]
                r += 1
            elif b["name"] in _KNEES:
                continue  # hinge: constant offset added below; sliding handled separately
            elif f["type"] == "LinearFunction":
                tax[k, t] = _unit(x["axis"])
                ta[k, t], tb[k, t] = f["coefficients"]
                tc[k, t] = COORD_INDEX[x["coordinates"][0]]
                t += 1
            else:
                raise ValueError(f"{j['name']}.{x['name']}: unsupported translation {f['type']}")
        if b["name"] in _KNEES:
            loc[k] += knee_offset()
    names = [b["name"] for b in js]
    parent = np.array([-1 if b["parent_body"] == "ground" else names.index(b["parent_body"]) for b in js])
    depth = np.zeros(n, dtype=int)
    for k in range(n):  # parents precede children in the JSON order
        depth[k] = 0 if parent[k] < 0 else depth[parent[k]] + 1
    levels = [np.flatnonzero(depth == d) for d in range(1, depth.max() + 1)]
    cross = np.zeros((n, 3, 3, 3))  # [a]x per slot
    cross[..., 0, 1], cross[..., 0, 2], cross[..., 1, 2] = -axes[..., 2], axes[..., 1], -axes[..., 0]
    cross[..., 1, 0], cross[..., 2, 0], cross[..., 2, 1] = axes[..., 2], -axes[..., 1], axes[..., 0]
    outer = axes[..., :, None] * axes[..., None, :]
    return dict(ra=ra, rb=rb, rc=rc, tax=tax, ta=ta, tb=tb, tc=tc, loc=loc, cross=cross, outer=outer,
                roots=np.flatnonzero(depth == 0), levels=[(lv, parent[lv]) for lv in levels],
                knees=[names.index(nm) for nm in _KNEES])


def forward_kinematics_arrays(q, knee: str = "hinge") -> tuple[np.ndarray, np.ndarray]:
    """World rotations R (12,3,3) and origins p (12,3) [m] of the body frames, body_names() order.

    Same kinematics as joint_transform composed along the tree, batched over bodies (about 4x
    faster than a per-joint loop; the hot path for muscle paths).
    """
    _check_knee(knee)
    q = _check_q(q)
    T = _tables()
    ang = T["ra"] * q[T["rc"]] + T["rb"]  # (12,3)
    c, s = np.cos(ang)[..., None, None], np.sin(ang)[..., None, None]
    Rs = c * np.eye(3) + s * T["cross"] + (1.0 - c) * T["outer"]  # Rodrigues, (12,3,3,3)
    Rj = Rs[:, 0] @ Rs[:, 1] @ Rs[:, 2]
    pj = T["loc"] + np.einsum("kij,ki->kj", T["tax"], T["ta"] * q[T["tc"]] + T["tb"])
    if knee == "sliding":
        for k in T["knees"]:
            pj[k] = T["loc"][k] - knee_offset() + knee_translation(q[T["rc"][k, 0]])
    Rw, pw = Rj.copy(), pj.copy()  # roots (the pelvis) hang from ground = world
    for idx, par in T["levels"]:
        Rp = Rw[par]
        Rw[idx] = Rp @ Rj[idx]
        pw[idx] = (Rp @ pj[idx][..., None])[..., 0] + pw[par]
    return Rw, pw


def forward_kinematics(q, knee: str = "hinge") -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World pose (R (3,3), p (3,) m) of each of the 12 body frames, keyed by body name."""
    Rw, pw = forward_kinematics_arrays(q, knee)
    return {n: (Rw[k], pw[k]) for k, n in enumerate(body_names())}


def _forward_kinematics_loop(q, knee: str = "hinge") -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Reference: joint_transform composed body by body (tests compare it with the batch form)."""
    _check_knee(knee)
    q = _check_q(q)
    poses: list[tuple[np.ndarray, np.ndarray]] = []
    for k, (_, parent, *_rest) in enumerate(_joints()):
        R, p = _transform(k, q, knee)
        if parent >= 0:  # parents precede children in the JSON order
            Rp, pp = poses[parent]
            R, p = Rp @ R, Rp @ p + pp
        poses.append((R, p))
    return dict(zip(body_names(), poses))


def point_in_world(fk: dict, body: str, local_point) -> np.ndarray:
    """(3,) m: world position of ``local_point`` (3,) m given in ``body``'s frame."""
    if body not in fk:
        raise KeyError(f"no body {body!r} in the forward kinematics; bodies: {tuple(fk)}")
    R, p = fk[body]
    return R @ np.asarray(local_point, dtype=np.float64) + p


@lru_cache(maxsize=None)
def _mass_properties() -> tuple[np.ndarray, np.ndarray]:
    bodies = bodies_json()["bodies"]
    return (np.array([b["mass"] for b in bodies], dtype=np.float64),
            np.array([b["mass_center"] for b in bodies], dtype=np.float64))


def center_of_mass(q, knee: str = "hinge") -> np.ndarray:
    """(3,) m: whole-body centre of mass in the world (JSON masses and mass centres)."""
    fk = forward_kinematics(q, knee)
    m, c = _mass_properties()
    pts = np.array([point_in_world(fk, n, c[i]) for i, n in enumerate(body_names())])
    return m @ pts / m.sum()
