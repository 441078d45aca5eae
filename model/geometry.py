"""Musculotendon lengths and moment arms of the 54 gait2354 muscles.

Two implementations:

* exact (``path_length``, ``moment_arms_numeric``): straight segments through the active path
  points in the world frame, using ``model.kinematics.forward_kinematics`` with gait2354's sliding
  knee (``MUSCLE_KNEE``; the skeleton itself is simulated with a hinge knee). gait2354 has no wrapping surfaces (data/GAIT2354_SUMMARY.md, "Path
  details"); curvature comes from conditional points (active only while their coordinate is in
  range) and moving points (x/y/z SimmSplines of the knee angle, on the tibia).
* fitted (``MuscleGeometry``): per muscle a polynomial in the coordinates it crosses, fitted by
  ``model.geometry_fit`` and stored in data/muscle_geometry.json. Lengths and moment arms come
  from the same polynomial (moment arm = -dL/dq analytically), so muscle power
  F * v_mt = -F * r . qd equals the joint power r F . qd exactly (energy consistent). This is
  the version used in the 1 ms simulation step (~12 us per ``evaluate``).

Accuracy of the fit (validation report in the JSON, 600 fresh postures in the fitted box
``geometry_fit.FIT_RANGE_DEG``): muscles without a conditional point <= 0.2 mm in length and
<= 2.7 mm in moment arm. The exact length of iliacus, psoas, rect_fem, vas_int, grac and med_gas
jumps by up to 5.8 / 3.9 / 1.1 / 0.9 / 0.4 / 0.5 mm where a conditional point switches; the
smooth fit bridges the jump, with worst errors 2.7 / 2.0 / 0.7 / 0.6 / 0.2 / 0.2 mm (length) and
16.6 / 13.5 / 6.9 / 6.3 / 3.2 / 1.8 mm (moment arm). Over the walking range (the measured half
cycle +-5 deg) all muscles are within 0.33 mm and 2.7 mm. Outside the box the lengths continue
linearly (C1, still r = -dL/dq exactly, ``MuscleGeometry``), unvalidated.

Conventions: q (23,) in gait2354 ``COORDINATES`` order [rad, m]; muscles in ``MUSCLES`` order.
Moment arm r[m, j] = -dL_m/dq_j [m/rad]: muscle m with tension F_m > 0 applies torque
r[m, j] * F_m on coordinate j. Musculotendon velocity v_mt = dL/dt = -(r @ qd) [m/s].
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

from model import kinematics
from model.gait2354 import COORD_INDEX, MUSCLES, N_DOF, N_MUSCLES, bodies_json, muscles_json
from model.splines import SimmSpline

#: Tolerance [rad] of OpenSim's ConditionalPathPoint::isActive: active while
#: range[0] - 1e-5 <= q <= range[1] + 1e-5 (opensim-core Simulation/Model/ConditionalPathPoint.cpp).
CONDITIONAL_TOLERANCE = 1e-5
#: Central-difference step [rad] of ``moment_arms_numeric``: truncation ~h^2 L''' ~ 1e-13 m,
#: rounding ~1e-16 * 1 m / h ~ 1e-10 m.
FD_STEP = 1e-6
GEOMETRY_FILE = "muscle_geometry.json"


@lru_cache(maxsize=None)
def joint_coordinates() -> dict[str, tuple[int, ...]]:
    """Joint name -> indices of its coordinates (e.g. 'hip_r' -> (6, 7, 8))."""
    out = {}
    for b in bodies_json()["bodies"]:
        j = b["joint"]
        out[j["name"]] = tuple(COORD_INDEX[c["name"]] for c in j["coordinates"])
    return out


@lru_cache(maxsize=None)
def muscle_coordinates() -> tuple[tuple[int, ...], ...]:
    """Per muscle (54), the sorted coordinate indices its length depends on: the coordinates of
    ``joints_crossed`` plus those driving its conditional/moving points."""
    jc = joint_coordinates()
    out = []
    for m in muscles_json()["muscles"]:
        s = {i for j in m["joints_crossed"] for i in jc[j]}
        for p in m["path_points"]:
            if p["type"] == "ConditionalPathPoint":
                s.add(COORD_INDEX[p["conditional"]["coordinate"]])
            elif p["type"] == "MovingPathPoint":
                s.update(COORD_INDEX[p["moving"][a]["coordinate"]] for a in "xyz")
        out.append(tuple(sorted(s)))
    return tuple(out)


@dataclass(frozen=True)
class PathTables:
    """All 54 paths flattened into P points and S candidate segments.

    body (P,) int: index into ``kinematics.body_names()``; loc (P, 3) m: point in its body
    (moving points: 0, filled from ``moving``); cond (P,) int: coordinate index gating the point
    or -1; lo, hi (P,) rad: its active range (inclusive, with CONDITIONAL_TOLERANCE);
    moving: tuple of (point index, ((coord, SimmSpline) for x, y, z)).
    seg_a, seg_b (S,): segment end points; seg_between (S, B): points strictly between a and b
    (all conditional; padded with P, a virtual always-inactive point); seg_muscle (S,).
    A segment is used iff a and b are active and every point between is inactive.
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
    seg_muscle: np.ndarray


@lru_cache(maxsize=None)
def path_tables() -> PathTables:
    """The 54 paths of gait2354_muscles.json flattened into point and segment tables."""
    names = kinematics.body_names()
    body, loc, cond, lo, hi, moving, pm = [], [], [], [], [], [], []
    segs = []  # (a, b, between, muscle)
    for mi, m in enumerate(muscles_json()["muscles"]):
        first = len(body)
        for p in m["path_points"]:
            k = len(body)
            if p["body"] not in names:
                raise ValueError(f"{p['name']}: body {p['body']!r} not in the kinematic tree")
            body.append(names.index(p["body"]))
            pm.append(mi)
            c, a, b = -1, -np.inf, np.inf
            if p["type"] == "PathPoint":
                loc.append(p["location"])
            elif p["type"] == "ConditionalPathPoint":
                loc.append(p["location"])
                c = COORD_INDEX[p["conditional"]["coordinate"]]
                a, b = p["conditional"]["range"]
                a, b = a - CONDITIONAL_TOLERANCE, b + CONDITIONAL_TOLERANCE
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
        for a in range(first, last):
            for b in range(a + 1, last):
                between = list(range(a + 1, b))
                if all(cond[i] >= 0 for i in between):
                    segs.append((a, b, between, mi))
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
        seg_muscle=np.array([s[3] for s in segs], dtype=np.intp))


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


def path_points_world(q, knee: str = MUSCLE_KNEE) -> tuple[np.ndarray, np.ndarray]:
    """World positions (P, 3) m of all path points and their activity (P,) bool at posture q."""
    q = _check_q(q)
    t = path_tables()
    fk = kinematics.forward_kinematics(q, knee)
    poses = [fk[n] for n in kinematics.body_names()]
    R = np.array([r for r, _ in poses])[t.body]
    p = np.array([x for _, x in poses])[t.body]
    loc = t.loc.copy()
    for k, fns in t.moving:
        loc[k] = [float(sp(q[c])) for c, sp in fns]
    world = np.einsum("pij,pj->pi", R, loc) + p
    qc = q[np.maximum(t.cond, 0)]
    active = (t.cond < 0) | ((qc >= t.lo) & (qc <= t.hi))
    return world, active


def path_length(q, knee: str = MUSCLE_KNEE) -> np.ndarray:
    """(54,) m: exact musculotendon lengths at posture q (23,) [rad, m]."""
    world, active = path_points_world(q, knee)
    t = path_tables()
    act = np.append(active, False)  # index P = padding, never active
    used = act[t.seg_a] & act[t.seg_b] & ~act[t.seg_between].any(axis=1)
    seg = np.linalg.norm(world[t.seg_b] - world[t.seg_a], axis=1)
    return np.bincount(t.seg_muscle, weights=np.where(used, seg, 0.0), minlength=N_MUSCLES)


def moment_arms_numeric(q, coords=None, knee: str = MUSCLE_KNEE, step: float = FD_STEP) -> np.ndarray:
    """(54, 23) m/rad: r = -dL/dq by central differences of ``path_length`` (reference).

    coords: coordinate indices to differentiate (default all 23); other columns are 0.
    """
    q = _check_q(q)
    r = np.zeros((N_MUSCLES, N_DOF))
    for j in range(N_DOF) if coords is None else coords:
        qp, qm = q.copy(), q.copy()
        qp[j] += step
        qm[j] -= step
        r[:, j] = -(path_length(qp, knee) - path_length(qm, knee)) / (2.0 * step)
    return r


def switching_distance(q) -> np.ndarray:
    """(54,) rad: per muscle, distance of q from the nearest conditional-point switch (inf if none)."""
    q = _check_q(q)
    t = path_tables()
    d = np.full(N_MUSCLES, np.inf)
    for k in np.flatnonzero(t.cond >= 0):
        x = q[t.cond[k]]
        d[t.point_muscle[k]] = min(d[t.point_muscle[k]], abs(x - t.lo[k]), abs(x - t.hi[k]))
    return d


# ----------------------------------------------------------------------------------------------
# Fitted polynomial geometry (hot path)


def _blocks(groups: list[tuple[int, ...]]) -> list[tuple[int, ...]]:
    """Connected components of the coordinates linked by muscles (right leg, left leg, back)."""
    comps: list[set] = []
    for g in groups:
        hit = [c for c in comps if c & set(g)]
        new = set(g).union(*hit)
        comps = [c for c in comps if not (c & set(g))] + [new]
    return sorted(tuple(sorted(c)) for c in comps)


def _diff(poly: dict, v: int, scale: float) -> dict:
    """d/dq_v of a polynomial {exponents: coefficient} in u, with du_v/dq_v = scale."""
    out: dict = {}
    for e, c in poly.items():
        if e[v] > 0:
            lowered = e[:v] + (e[v] - 1,) + e[v + 1:]
            out[lowered] = out.get(lowered, 0.0) + c * e[v] * scale
    return out


@dataclass(frozen=True)
class MuscleGeometry:
    """Fitted lengths/moment arms of all 54 muscles, evaluated in one vectorised pass.

    Layout: muscles are grouped into nb blocks of coordinates (right leg, left leg, back),
    padded to nv variables and nk monomials per block; u = (q - center) * inv_half are the
    normalised coordinates (|u| <= 1 in the fitted range). The derivative of a monomial is a
    multiple of a lower monomial of the same (total-degree, hence downward-closed) set, so the
    moment arms -dL/dq are also linear in the monomial values: one batched matvec
    Y = W @ mon gives, per block, each muscle's length and its nonzero moment arms (rows).

    Outside the fitted box the length is continued linearly from the nearest box point c
    (clamped coordinates): L = P(c) - sum_j r_j(c) dq_j with dq = q - c. Its exact gradient
    needs the mixed second derivatives dr_j/dq_i (rows of W2, used only there), so the moment
    arms stay exactly -dL/dq; L is C1 across the box surface.
    """

    var: np.ndarray  # (nb, nv) int: coordinate index of each block variable (pad: 0)
    center: np.ndarray  # (nb, nv) rad
    inv_half: np.ndarray  # (nb, nv) 1/rad (pad: 0, so padded u = 0)
    lo: np.ndarray  # (nb, nv) rad: fitted box per block variable (pad: -inf)
    hi: np.ndarray  # (nb, nv) rad (pad: +inf)
    degree: int  # highest total degree d
    factors: np.ndarray  # (nf, nb, nk) int: flat index into the (d+1, nb, nv) power table
    W: np.ndarray  # (nb, nr, nk) rows: lengths [m] and moment arms [m/rad] per monomial
    len_idx: np.ndarray  # (54,) flat index into Y (nb, nr) of each muscle's length
    arm_src: np.ndarray  # (n_arm,) flat index into Y of each nonzero moment arm
    arm_dst: np.ndarray  # (n_arm,) flat index into the (54, 23) moment-arm matrix
    arm_var: np.ndarray  # (n_arm,) flat index into (nb, nv) of each moment arm's variable
    arm_muscle: np.ndarray  # (n_arm,) muscle of each moment arm
    W2: np.ndarray  # (nb, nh, nk) rows: dr_j/dq_i [m/rad^2] for the muscles' pairs i != j
    hess_src: np.ndarray  # (n_h,) flat index into Y2 (nb, nh) of each dr_j/dq_i
    hess_dst: np.ndarray  # (n_h,) flat index into (54, 23) of r_i
    hess_j: np.ndarray  # (n_h,) flat index into (nb, nv) of q_j
    hess_i: np.ndarray  # (n_h,) flat index into (nb, nv) of q_i
    lower: np.ndarray  # (23,) rad: fitted range (nan for coordinates no muscle crosses)
    upper: np.ndarray  # (23,)
    summary: dict

    @classmethod
    def load(cls, path=None) -> "MuscleGeometry":
        """From data/muscle_geometry.json (or ``path``), as written by ``model.geometry_fit``."""
        if path is None:
            text = resources.files("model.data").joinpath(GEOMETRY_FILE).read_text()
        else:
            with open(path) as f:
                text = f.read()
        return cls.from_dict(json.loads(text))

    @classmethod
    def from_dict(cls, d: dict) -> "MuscleGeometry":
        """From the JSON content: lower/upper (23,), fits[m] = coords, exponents, coefficients."""
        if tuple(d["muscles"]) != MUSCLES or len(d["fits"]) != N_MUSCLES:
            raise ValueError("muscle_geometry.json: muscle list differs from gait2354 MUSCLES")
        lower = np.array([np.nan if v is None else v for v in d["lower"]], dtype=np.float64)
        upper = np.array([np.nan if v is None else v for v in d["upper"]], dtype=np.float64)
        fits = d["fits"]
        blocks = _blocks([tuple(f["coords"]) for f in fits])
        nb, nv = len(blocks), max(len(b) for b in blocks)
        deg = max(sum(e) for f in fits for e in f["exponents"])
        block_of = [next(b for b, blk in enumerate(blocks) if set(f["coords"]) <= set(blk)) for f in fits]
        var = np.zeros((nb, nv), dtype=np.intp)
        center, inv_half = np.zeros((nb, nv)), np.zeros((nb, nv))
        lo, hi = np.full((nb, nv), -np.inf), np.full((nb, nv), np.inf)
        for b, blk in enumerate(blocks):
            c = list(blk)
            var[b, : len(c)] = c
            lo[b, : len(c)], hi[b, : len(c)] = lower[c], upper[c]
            center[b, : len(c)] = 0.5 * (lower[c] + upper[c])
            inv_half[b, : len(c)] = 2.0 / (upper[c] - lower[c])
        # Per muscle: polynomial over its block's variables, its moment arms, their derivatives.
        rows = [[] for _ in range(nb)]  # (kind, muscle, coordinate, poly)
        hrows = [[] for _ in range(nb)]  # (muscle, j, i, poly)
        for mi, (f, b) in enumerate(zip(fits, block_of)):
            poly: dict = {}
            for e, w in zip(f["exponents"], f["coefficients"]):
                full = [0] * nv
                for c, p in zip(f["coords"], e):
                    full[blocks[b].index(c)] = p
                poly[tuple(full)] = poly.get(tuple(full), 0.0) + w
            rows[b].append(("L", mi, -1, poly))
            for cj in f["coords"]:
                vj = blocks[b].index(cj)
                arm = {e: -w for e, w in _diff(poly, vj, inv_half[b, vj]).items()}  # r = -dL/dq
                rows[b].append(("r", mi, cj, arm))
                for ci in f["coords"]:
                    if ci != cj:
                        vi = blocks[b].index(ci)
                        hrows[b].append((mi, cj, ci, _diff(arm, vi, inv_half[b, vi])))
        mons = [sorted({e for r in rows[b] for e in r[3]}) for b in range(nb)]
        index = [{e: k for k, e in enumerate(m)} for m in mons]
        nk = max(len(m) for m in mons)
        nf = max(1, max(sum(p > 0 for p in e) for m in mons for e in m))
        factors = np.zeros((nf, nb, nk), dtype=np.intp)
        for b in range(nb):
            factors[:, b, :] = b * nv  # padding factor u_(b,0)^0 = 1
            for k, e in enumerate(mons[b]):
                for i, v in enumerate(v for v in range(nv) if e[v] > 0):
                    factors[i, b, k] = e[v] * (nb * nv) + b * nv + v
        nr, nh = max(len(r) for r in rows), max(1, max(len(h) for h in hrows))
        W, W2 = np.zeros((nb, nr, nk)), np.zeros((nb, nh, nk))
        len_idx = np.zeros(N_MUSCLES, dtype=np.intp)
        arm = {"src": [], "dst": [], "var": [], "muscle": []}
        hess = {"src": [], "dst": [], "j": [], "i": []}
        for b in range(nb):
            for row, (kind, mi, c, poly) in enumerate(rows[b]):
                for e, w in poly.items():
                    W[b, row, index[b][e]] = w
                if kind == "L":
                    len_idx[mi] = b * nr + row
                else:
                    arm["src"].append(b * nr + row)
                    arm["dst"].append(mi * N_DOF + c)
                    arm["var"].append(b * nv + blocks[b].index(c))
                    arm["muscle"].append(mi)
            for row, (mi, cj, ci, poly) in enumerate(hrows[b]):
                for e, w in poly.items():
                    W2[b, row, index[b][e]] = w
                hess["src"].append(b * nh + row)
                hess["dst"].append(mi * N_DOF + ci)
                hess["j"].append(b * nv + blocks[b].index(cj))
                hess["i"].append(b * nv + blocks[b].index(ci))
        ix = lambda x: np.array(x, dtype=np.intp)  # noqa: E731
        return cls(var=var, center=center, inv_half=inv_half, lo=lo, hi=hi, degree=int(deg),
                   factors=factors, W=W, len_idx=len_idx, arm_src=ix(arm["src"]),
                   arm_dst=ix(arm["dst"]), arm_var=ix(arm["var"]), arm_muscle=ix(arm["muscle"]),
                   W2=W2, hess_src=ix(hess["src"]), hess_dst=ix(hess["dst"]), hess_j=ix(hess["j"]), hess_i=ix(hess["i"]),
                   lower=lower, upper=upper, summary=d.get("summary", {}))

    def _monomials(self, u: np.ndarray) -> np.ndarray:
        pw = np.empty((self.degree + 1,) + u.shape)  # pw[p] = u**p by repeated products
        pw[0] = 1.0
        pw[1:] = u
        np.multiply.accumulate(pw, axis=0, out=pw)
        return np.take(pw, self.factors).prod(axis=0)  # (nb, nk)

    def evaluate(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Lengths (54,) m and moment arms (54, 23) m/rad = -dL/dq at posture q (23,).

        Outside [lower, upper] the lengths continue linearly (class docstring): smooth (C1),
        consistent, but no longer validated against the exact paths.
        """
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (N_DOF,):
            raise ValueError(f"q must have shape ({N_DOF},), got {q.shape}")
        qv = q[self.var]
        u = (qv - self.center) * self.inv_half  # (nb, nv)
        if np.abs(u).max() > 1.0:
            return self._evaluate_outside(qv)
        Y = np.matmul(self.W, self._monomials(u)[..., None]).ravel()  # (nb * nr,)
        r = np.zeros(N_MUSCLES * N_DOF)
        r[self.arm_dst] = Y[self.arm_src]
        return Y[self.len_idx], r.reshape(N_MUSCLES, N_DOF)

    def _evaluate_outside(self, qv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        qc = np.clip(qv, self.lo, self.hi)
        dq = (qv - qc).ravel()  # nonzero only for coordinates outside the box
        mon = self._monomials((qc - self.center) * self.inv_half)[..., None]
        Y = np.matmul(self.W, mon).ravel()
        Y2 = np.matmul(self.W2, mon).ravel()
        arms = Y[self.arm_src]
        lengths = Y[self.len_idx] - np.bincount(self.arm_muscle, arms * dq[self.arm_var], minlength=N_MUSCLES)
        # second-order mixed terms of the pairs of coordinates that are both outside:
        # L += sum_{j<i} d2L/dqj dqi dq_j dq_i = -1/2 sum_(j,i ordered) dr_j/dq_i dq_j dq_i
        h2 = Y2[self.hess_src] * dq[self.hess_j]
        lengths -= 0.5 * np.bincount(self.hess_dst // N_DOF, h2 * dq[self.hess_i], minlength=N_MUSCLES)
        r = np.zeros(N_MUSCLES * N_DOF)
        r[self.arm_dst] = arms
        # r_i gains sum_{j != i} dr_j/dq_i dq_j for EVERY i, inside the box or not: then r is
        # continuous when q_i crosses a face while q_j is outside (keeping the term only for
        # q_i inside made r jump there: 2.5 N m steps of the lumbar torque that broke finite
        # differences of whole rollouts). r = -dL/dq exactly while at most one coordinate of a
        # block is outside; with two or more, up to the third-order terms of L (not kept).
        r += np.bincount(self.hess_dst, h2, minlength=N_MUSCLES * N_DOF)
        return lengths, r.reshape(N_MUSCLES, N_DOF)

    def lengths(self, q) -> np.ndarray:
        """(54,) m: fitted musculotendon lengths at q (23,)."""
        return self.evaluate(q)[0]

    def velocities(self, q, qd) -> np.ndarray:
        """(54,) m/s: musculotendon velocities v_mt = -(moment_arms @ qd), qd (23,)."""
        return -(self.evaluate(q)[1] @ np.asarray(qd, dtype=np.float64))

    def in_range(self, q) -> bool:
        """True if every coordinate some muscle crosses is inside the fitted box."""
        q = np.asarray(q, dtype=np.float64)
        m = np.isfinite(self.lower)
        return bool(np.all((q[m] >= self.lower[m]) & (q[m] <= self.upper[m])))
