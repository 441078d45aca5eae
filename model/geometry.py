"""Musculotendon paths of the 54 actuators: the exact reference (numpy), and ranges of motion.

Straight segments through the path points of each member (model.actuators) in the world
frame, using ``model.kinematics.forward_kinematics`` with gait2354's sliding knee
(``MUSCLE_KNEE``; the skeleton itself is simulated with a hinge knee). gait2392 has no wrapping
surfaces; curvature comes from conditional points (in the path only while their coordinate is in
range; smoothed here over +-CONDITIONAL_BLEND) and moving points (x/y/z SimmSplines of the knee
angle, on the tibia). An actuator's length is the Fmax-weighted mean of its members'.

This module is the readable, independent reference (``path_length``, ``moment_arms_numeric`` by
central differences). The simulation step uses ``model.paths``, the same paths compiled with
analytic moment arms, held to this reference in tests/test_paths.py. (gaitopt used to fit
polynomials to these lengths; over the full range of motion no fit came near the accuracy
targets, worst 6.9 mm / 72 mm, while the exact paths cost less per step than the fit did.)

Conventions: q (23,) in gait2354 ``COORDINATES`` order [rad, m]; muscles in ``MUSCLES`` order.
Moment arm r[m, j] = -dL_m/dq_j [m/rad]: muscle m with tension F_m > 0 applies torque
r[m, j] * F_m on coordinate j. Musculotendon velocity v_mt = dL/dt = -(r @ qd) [m/s].
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from model import actuators, kinematics
from model.gait2354 import COORD_INDEX, N_DOF, N_MUSCLES, bodies_json
from model.splines import SimmSpline

#: Half-width [rad] of the blend of a conditional path point (10 deg). OpenSim switches such a
#: point in or out of the path at its range bound (ConditionalPathPoint::isActive), which makes
#: L(q) jump (iliacus / psoas by ~6 mm at 45 deg hip flexion) and gives no usable moment arm
#: there. Here its activity s rises smoothly from 0 to 1 over bound -+ CONDITIONAL_BLEND
#: (C1 smoothstep, s = 1/2 at the bound), and the path length is the exact expectation over
#: the points' activities (``member_lengths``); away from a bound the path is OpenSim's.
CONDITIONAL_BLEND = np.deg2rad(10.0)
#: Central-difference step [rad] of ``moment_arms_numeric``: truncation ~h^2 L''' ~ 1e-13 m,
#: rounding ~1e-16 * 1 m / h ~ 1e-10 m.
FD_STEP = 1e-6


@lru_cache(maxsize=None)
def joint_coordinates() -> dict[str, tuple[int, ...]]:
    """Joint name -> indices of its coordinates (e.g. 'hip_r' -> (6, 7, 8))."""
    out = {}
    for b in bodies_json()["bodies"]:
        j = b["joint"]
        out[j["name"]] = tuple(COORD_INDEX[c["name"]] for c in j["coordinates"])
    return out


def _member_coordinates(m: actuators.Member) -> set[int]:
    jc = joint_coordinates()
    s = {i for j in m.joints_crossed for i in jc[j]}
    for p in m.path_points:
        if p["type"] == "ConditionalPathPoint":
            s.add(COORD_INDEX[p["conditional"]["coordinate"]])
        elif p["type"] == "MovingPathPoint":
            s.update(COORD_INDEX[p["moving"][a]["coordinate"]] for a in "xyz")
    return s


@lru_cache(maxsize=None)
def muscle_coordinates() -> tuple[tuple[int, ...], ...]:
    """Per actuator (54), the sorted coordinate indices its length depends on: the coordinates
    of its members' ``joints_crossed`` plus those driving their conditional/moving points."""
    out: list[set] = [set() for _ in range(N_MUSCLES)]
    for m in actuators.members():
        out[m.actuator] |= _member_coordinates(m)
    return tuple(tuple(sorted(s)) for s in out)


@dataclass(frozen=True)
class PathTables:
    """All member paths flattened into P points and S candidate segments.

    body (P,) int: index into ``kinematics.body_names()``; loc (P, 3) m: point in its body
    (moving points: 0, filled from ``moving``); cond (P,) int: coordinate index gating the point
    or -1; lo, hi (P,) rad: its range; moving: tuple of (point index, ((coord, SimmSpline) for
    x, y, z)). seg_a, seg_b (S,): segment end points; seg_between (S, B): points strictly
    between a and b (all conditional; padded with P, a virtual never-active point);
    seg_member (S,): member index (model.actuators.members order). A segment is in the path
    with probability s_a s_b prod(1 - s_between) for point activities s (1 for fixed and
    moving points), the exact rule when every s is 0 or 1.
    """

    body: np.ndarray
    loc: np.ndarray
    cond: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    moving: tuple
    point_muscle: np.ndarray
    seg_a: np.ndarray
    seg_b: np.ndarray
    seg_between: np.ndarray
    seg_member: np.ndarray
    n_members: int


@lru_cache(maxsize=None)
def path_tables() -> PathTables:
    """The member paths of model.actuators flattened into point and segment tables."""
    names = kinematics.body_names()
    body, loc, cond, lo, hi, moving, pm = [], [], [], [], [], [], []
    segs = []  # (a, b, between, member)
    ms = actuators.members()
    for k_m, m in enumerate(ms):
        first = len(body)
        for p in m.path_points:
            k = len(body)
            if p["body"] not in names:
                raise ValueError(f"{p['name']}: body {p['body']!r} not in the kinematic tree")
            body.append(names.index(p["body"]))
            pm.append(m.actuator)
            c, a, b = -1, -np.inf, np.inf
            if p["type"] == "PathPoint":
                loc.append(p["location"])
            elif p["type"] == "ConditionalPathPoint":
                loc.append(p["location"])
                c = COORD_INDEX[p["conditional"]["coordinate"]]
                a, b = p["conditional"]["range"]
            elif p["type"] == "MovingPathPoint":
                loc.append([0.0, 0.0, 0.0])
                fns = tuple((COORD_INDEX[p["moving"][ax]["coordinate"]],
                             SimmSpline.from_json(p["moving"][ax]["function"])) for ax in "xyz")
                moving.append((k, fns))
            else:
                raise ValueError(f"{p['name']}: unsupported path point type {p['type']!r}")
            cond.append(c)
            lo.append(a)
            hi.append(b)
        last = len(body)
        if cond[first] >= 0 or cond[last - 1] >= 0:
            raise ValueError(f"{m.muscle} {m.part}: a path must start and end at fixed points")
        for a in range(first, last):
            for b in range(a + 1, last):
                between = list(range(a + 1, b))
                if all(cond[i] >= 0 for i in between):
                    segs.append((a, b, between, k_m))
                if cond[b] < 0:
                    break  # a fixed/moving point is always active: no segment can skip it
    npts = len(body)
    width = max(1, max(len(s[2]) for s in segs))
    between = np.full((len(segs), width), npts, dtype=np.intp)
    for i, s in enumerate(segs):
        between[i, : len(s[2])] = s[2]
    return PathTables(
        body=np.array(body, dtype=np.intp), loc=np.array(loc, dtype=np.float64),
        cond=np.array(cond, dtype=np.intp), lo=np.array(lo), hi=np.array(hi),
        moving=tuple(moving), point_muscle=np.array(pm, dtype=np.intp),
        seg_a=np.array([s[0] for s in segs], dtype=np.intp),
        seg_b=np.array([s[1] for s in segs], dtype=np.intp), seg_between=between,
        seg_member=np.array([s[3] for s in segs], dtype=np.intp), n_members=len(ms))


def _check_q(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (N_DOF,):
        raise ValueError(f"q must have shape ({N_DOF},) in gait2354 coordinate order, got {q.shape}")
    return q


#: Knee used for the MUSCLE PATHS: gait2354's sliding knee, so the muscles keep the moment arms
#: of the published model (the hinge of the simulated skeleton, model/kinematics.py, would cut
#: the vasti knee moment arm at 60 deg flexion from 37 to 23 mm). Lengths and moment arms stay
#: one smooth function L(q) with r = -dL/dq, so muscle and joint power agree exactly; the tibia
#: attachment points differ from the simulated tibia by at most the hinge error (<= 12 mm).
MUSCLE_KNEE = "sliding"


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def point_activity(q, blend: float = CONDITIONAL_BLEND) -> np.ndarray:
    """(P,) in [0, 1]: activity of every path point at q (1 for fixed and moving points).

    blend: half-width [rad] of the smoothed switch; 0 gives OpenSim's hard switch (active
    while range[0] <= q <= range[1]).
    """
    t = path_tables()
    qc = np.asarray(q, dtype=np.float64)[np.maximum(t.cond, 0)]
    if blend == 0.0:
        s = ((qc >= t.lo) & (qc <= t.hi)).astype(np.float64)
    else:
        with np.errstate(invalid="ignore"):
            s = _smoothstep((qc - t.lo) / (2.0 * blend) + 0.5) * _smoothstep((t.hi - qc) / (2.0 * blend) + 0.5)
    return np.where(t.cond < 0, 1.0, s)


def path_points_world(q, knee: str = MUSCLE_KNEE) -> np.ndarray:
    """World positions (P, 3) m of all path points at posture q."""
    q = _check_q(q)
    t = path_tables()
    fk = kinematics.forward_kinematics(q, knee)
    poses = [fk[n] for n in kinematics.body_names()]
    R = np.array([r for r, _ in poses])[t.body]
    p = np.array([x for _, x in poses])[t.body]
    loc = t.loc.copy()
    for k, fns in t.moving:
        loc[k] = [float(sp(q[c])) for c, sp in fns]
    return np.einsum("pij,pj->pi", R, loc) + p


def member_lengths(q, knee: str = MUSCLE_KNEE, blend: float = CONDITIONAL_BLEND) -> np.ndarray:
    """(n_members,) m: path length of every member (model.actuators.members order) at q."""
    q = _check_q(q)
    t = path_tables()
    world = path_points_world(q, knee)
    s = np.append(point_activity(q, blend), 0.0)  # index P = padding, never active
    used = s[t.seg_a] * s[t.seg_b] * np.prod(1.0 - s[t.seg_between], axis=1)
    seg = np.linalg.norm(world[t.seg_b] - world[t.seg_a], axis=1)
    return np.bincount(t.seg_member, weights=used * seg, minlength=t.n_members)


def path_length(q, knee: str = MUSCLE_KNEE, blend: float = CONDITIONAL_BLEND) -> np.ndarray:
    """(54,) m: actuator lengths at posture q (23,) [rad, m], the Fmax-weighted means of their
    members' path lengths (model.actuators); ``blend`` as in ``point_activity``."""
    return actuators.lumped(member_lengths(q, knee, blend))


def moment_arms_numeric(q, coords=None, knee: str = MUSCLE_KNEE, step: float = FD_STEP,
                        blend: float = CONDITIONAL_BLEND) -> np.ndarray:
    """(54, 23) m/rad: r = -dL/dq by central differences of ``path_length`` (reference).

    coords: coordinate indices to differentiate (default all 23); other columns are 0.
    """
    q = _check_q(q)
    r = np.zeros((N_MUSCLES, N_DOF))
    for j in range(N_DOF) if coords is None else coords:
        qp, qm = q.copy(), q.copy()
        qp[j] += step
        qm[j] -= step
        r[:, j] = -(path_length(qp, knee, blend) - path_length(qm, knee, blend)) / (2.0 * step)
    return r


# ----------------------------------------------------------------------------------------------
# Ranges of motion and posture samples (validation of model.paths, tests)

#: Torque [N m] of a coordinate's ligament (model.ligaments) that ends the "full range": every
#: coordinate up to where its passive torque reaches this value or to the model's own range
#: (gait2354 ``range``), whichever is smaller (e.g. subtalar -36.6..36.6 deg, hip rotation
#: -81..81 deg, hip flexion -49..120 deg, knee -120..10 deg).
LIGAMENT_LIMIT_NM = 50.0
#: Walking range: per coordinate the measured half cycle's range (both sides pooled, data/
#: reference_half_cycle.json) widened by WALK_MARGIN_DEG, clipped to the full range.
WALK_MARGIN_DEG = 5.0


def full_range(limit_nm: float = LIGAMENT_LIMIT_NM) -> tuple[np.ndarray, np.ndarray]:
    """lower, upper (23,) rad: where each joint coordinate's ligament torque (at rest) reaches
    limit_nm, clipped to the model's coordinate range; nan for the six pelvis coordinates.

    Solves |k1| exp(k2 (q - th2)) = limit (upper) and k3 exp(k4 (q - th1)) = limit (lower) of
    model.ligaments Eq. (L1); the other exponential is negligible there."""
    from . import ligaments
    model_range = {c["name"]: c["range"] for b in bodies_json()["bodies"] for c in b["joint"]["coordinates"]}
    lo, hi = np.full(N_DOF, np.nan), np.full(N_DOF, np.nan)
    for k, name in enumerate(ligaments.LIGAMENT_NAMES):
        i = ligaments.LIGAMENT_COORDS[k]
        up = ligaments.TH2[k] + np.log(limit_nm / abs(ligaments.K1[k])) / ligaments.K2[k]
        dn = ligaments.TH1[k] + np.log(limit_nm / abs(ligaments.K3[k])) / ligaments.K4[k]
        r = model_range[name]
        lo[i], hi[i] = max(dn, r[0]), min(up, r[1])
    return lo, hi


def walking_range() -> tuple[np.ndarray, np.ndarray]:
    """lower, upper (23,) rad: the measured half cycle's range (left and right pooled) widened
    by WALK_MARGIN_DEG and clipped to ``full_range`` (mtp, not measured: 0 +- the margin)."""
    from .gait2354 import reference_half_cycle_json
    ref = reference_half_cycle_json()["coordinates"]  # degrees
    flo, fhi = full_range()
    lo, hi = flo.copy(), fhi.copy()
    for name, i in COORD_INDEX.items():
        if np.isnan(flo[i]):
            continue
        base = name[:-2] if name.endswith(("_r", "_l")) else name
        vals = [ref[n] for n in (base + "_r", base + "_l", base) if n in ref]
        vals = np.concatenate(vals) if vals else np.zeros(1)
        lo[i] = max(flo[i], np.deg2rad(vals.min() - WALK_MARGIN_DEG))
        hi[i] = min(fhi[i], np.deg2rad(vals.max() + WALK_MARGIN_DEG))
    return lo, hi


def sample_postures(n: int, seed: int, box=None) -> np.ndarray:
    """(n, 23) postures uniform in ``box`` = (lower, upper) (23,) rad (default ``full_range``);
    pelvis coordinates 0 except pelvis_ty 0.95 m (lengths do not depend on them)."""
    lo, hi = full_range() if box is None else box
    m = np.isfinite(lo)
    u = np.random.default_rng(seed).random((n, int(m.sum())))
    Q = np.zeros((n, N_DOF))
    Q[:, COORD_INDEX["pelvis_ty"]] = 0.95
    Q[:, m] = lo[m] + (hi[m] - lo[m]) * u
    return Q
