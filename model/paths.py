"""Exact musculotendon paths at run time: lengths and moment arms of the 54 actuators from the
path points themselves, every step (no fitted surface, so no region where it is wrong).

Per step, for posture q (23,):
 1. body frames of gait2354's CustomJoints with the SLIDING knee (model.geometry.MUSCLE_KNEE):
    R_b = R_P Rot(a1, q1) Rot(a2, q2) Rot(a3, q3), o_b = o_P + R_P (loc + sum_k f_k(q) t_k)
    (model.kinematics); while walking down the chain, each rotation's world axis w and centre
    o_b and each translation's world direction R_P t_k f_k'(q) are recorded ("dof records");
 2. path points x = o_b + R_b p (moving points: p = spline(q_knee)), and for every coordinate c
    of the point's actuator dx/dq_c = sum of its ancestor records: w x (x - o) (rotation) or
    R_P t f' (translation), plus R_b dp/dq (moving point);
 3. member lengths L = sum_seg P_seg |x_b - x_a| with the segment probabilities of
    model.geometry.path_tables (smoothed conditional points, model.geometry.point_activity), and
    dL/dq_c = sum_seg P_seg e . (dx_b/dq_c - dx_a/dq_c) + dP_seg/dq_c |x_b - x_a|;
 4. actuator length = Fmax-weighted mean of its members' (model.actuators), moment arm
    r = -dL/dq, returned in the sparse (actuator, coordinate) layout of the fused step.

This is the same function as model.geometry.path_length (tests hold lengths to 1e-12 m and the
moment arms to central differences of it); the kernel is compiled with numba and also callable
interpreted (``path_kernel.py_func``), the same source either way.

Symbols: q (23,) rad/m; x (P, 3) m world path points; w (3,) unit world axis; L (n_members,)
m; r (n_arm,) m/rad; s in [0, 1] point activity; P_seg in [0, 1] segment probability.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np

from . import actuators, geometry
from .body_kernels import rodrigues
from .gait2354 import COORD_INDEX, N_DOF, N_MUSCLES, bodies_json
from .splines import SimmSpline

_JIT = dict(cache=True, nogil=False, fastmath=False, error_model="numpy")
#: kinds of dof records
_ROT, _TRANS = 0, 1
#: translation kinds
_T_LINEAR, _T_SPLINE = 0, 1


@dataclass(frozen=True)
class PathKernelTables:
    """Everything ``path_kernel`` reads, as flat arrays (built once by ``kernel_tables``).

    Bodies (12, JSON order, parents first): b_parent, b_loc (12, 3), b_rot0/b_nrot (rotation
    rows), b_tr0/b_ntr (translation rows); rot_axis (nr, 3), rot_coord (nr,); tr_axis (nt, 3),
    tr_coord (nt,), tr_kind (nt,), tr_spline (nt,). Splines: sp_off (ns + 1,), sp_x, sp_y, sp_b,
    sp_c, sp_d (knots and SimmSpline coefficients). Dof records: one per rotation row and per
    non-constant translation row, rec_of_rot (nr,), rec_of_tr (nt,) their index. Points (P):
    pt_body, pt_loc (P, 3), pt_move (P, 3) spline index per axis or -1, pt_move_coord (P,),
    pt_cond, pt_lo, pt_hi (the gating coordinate and range; -1 none), pt_slot0 (P,) offset of
    the point's actuator slots in the arm layout. Point-record pairs: pr_ptr (P + 1,) into
    pr_rec, pr_slot (the record and the slot of its coordinate). Segments (S): seg_a, seg_b,
    seg_between (S, W) (pad = P), seg_member; members: mem_weight, mem_actuator, mem_slot0;
    slots: arm_muscle, arm_coord (n_arm,), act_slot0 (54 + 1,); blend: rad.
    """

    b_parent: np.ndarray
    b_loc: np.ndarray
    b_rot0: np.ndarray
    b_nrot: np.ndarray
    b_tr0: np.ndarray
    b_ntr: np.ndarray
    rot_axis: np.ndarray
    rot_coord: np.ndarray
    tr_axis: np.ndarray
    tr_coord: np.ndarray
    tr_kind: np.ndarray
    tr_spline: np.ndarray
    sp_off: np.ndarray
    sp_x: np.ndarray
    sp_y: np.ndarray
    sp_b: np.ndarray
    sp_c: np.ndarray
    sp_d: np.ndarray
    rec_body: np.ndarray
    rec_coord: np.ndarray
    rec_kind: np.ndarray
    rec_of_rot: np.ndarray
    rec_of_tr: np.ndarray
    pt_body: np.ndarray
    pt_loc: np.ndarray
    pt_move: np.ndarray
    pt_move_coord: np.ndarray
    pt_cond: np.ndarray
    pt_lo: np.ndarray
    pt_hi: np.ndarray
    pr_ptr: np.ndarray
    pr_rec: np.ndarray
    pr_slot: np.ndarray
    pt_move_slot: np.ndarray
    seg_a: np.ndarray
    seg_b: np.ndarray
    seg_between: np.ndarray
    seg_member: np.ndarray
    mem_weight: np.ndarray
    mem_actuator: np.ndarray
    arm_muscle: np.ndarray
    arm_coord: np.ndarray
    act_slot0: np.ndarray
    blend: float

    def as_tuple(self) -> tuple:
        return tuple(getattr(self, f) for f in self.__dataclass_fields__)


def _spline_tables(splines: list[SimmSpline]):
    off = np.zeros(len(splines) + 1, dtype=np.int64)
    for i, s in enumerate(splines):
        off[i + 1] = off[i] + len(s.x)
    cat = lambda name: np.concatenate([getattr(s, name) for s in splines]) if splines else np.zeros(0)  # noqa: E731
    return off, cat("x"), cat("y"), cat("b"), cat("c"), cat("d")


@lru_cache(maxsize=None)
def kernel_tables(blend: float = geometry.CONDITIONAL_BLEND) -> PathKernelTables:
    """The tables of ``path_kernel`` from the model data (gait2354 joints, actuator paths)."""
    bodies = bodies_json()["bodies"]
    names = [b["name"] for b in bodies]
    splines: list[SimmSpline] = []
    b_parent, b_loc, b_rot0, b_nrot, b_tr0, b_ntr = [], [], [], [], [], []
    rot_axis, rot_coord, tr_axis, tr_coord, tr_kind, tr_spline = [], [], [], [], [], []
    rec_body, rec_coord, rec_kind, rec_of_rot, rec_of_tr = [], [], [], [], []
    for bi, b in enumerate(bodies):
        j = b["joint"]
        b_parent.append(-1 if b["parent_body"] == "ground" else names.index(b["parent_body"]))
        loc = np.array(j["parent_frame"]["location_in_parent"], dtype=np.float64)
        b_rot0.append(len(rot_axis))
        b_tr0.append(len(tr_axis))
        for t in j["spatial_transform"]:
            f = t["function"]
            axis = np.asarray(t["axis"], dtype=np.float64)
            axis = axis / np.linalg.norm(axis)
            if f["type"] == "Constant":
                if t["kind"] == "translation":
                    loc = loc + axis * float(f["value"])
                elif float(f["value"]) != 0.0:
                    raise ValueError(f"{j['name']}.{t['name']}: constant rotations are not supported")
                continue
            ci = COORD_INDEX[t["coordinates"][0]]
            if t["kind"] == "rotation":
                if f["type"] != "LinearFunction" or list(f["coefficients"]) != [1.0, 0.0]:
                    raise ValueError(f"{j['name']}.{t['name']}: only identity rotations are supported")
                rec_of_rot.append(len(rec_body))
                rec_kind.append(_ROT)
                rot_axis.append(axis)
                rot_coord.append(ci)
            else:
                if f["type"] == "LinearFunction":
                    if list(f["coefficients"]) != [1.0, 0.0]:
                        raise ValueError(f"{j['name']}.{t['name']}: only identity linear translations")
                    tr_kind.append(_T_LINEAR)
                    tr_spline.append(-1)
                elif f["type"] == "SimmSpline":
                    tr_kind.append(_T_SPLINE)
                    tr_spline.append(len(splines))
                    splines.append(SimmSpline.from_json(f))
                else:
                    raise ValueError(f"{j['name']}.{t['name']}: unsupported function {f['type']!r}")
                rec_of_tr.append(len(rec_body))
                rec_kind.append(_TRANS)
                tr_axis.append(axis)
                tr_coord.append(ci)
            rec_body.append(bi)
            rec_coord.append(ci)
        b_nrot.append(len(rot_axis) - b_rot0[-1])
        b_ntr.append(len(tr_axis) - b_tr0[-1])
        b_loc.append(loc)
    if any(p >= i for i, p in enumerate(b_parent)):
        raise ValueError("bodies must come after their parents")

    # actuator slots: the coordinates each actuator's length depends on
    coords = geometry.muscle_coordinates()
    act_slot0 = np.zeros(N_MUSCLES + 1, dtype=np.int64)
    arm_muscle, arm_coord = [], []
    for a in range(N_MUSCLES):
        act_slot0[a + 1] = act_slot0[a] + len(coords[a])
        arm_muscle += [a] * len(coords[a])
        arm_coord += list(coords[a])

    t = geometry.path_tables()
    kin_names = geometry.kinematics.body_names()
    ancestors = []
    for bi in range(len(bodies)):
        chain, k = [], bi
        while k >= 0:
            chain.append(k)
            k = b_parent[k]
        ancestors.append(set(chain))
    P = len(t.body)
    pt_body = np.array([names.index(kin_names[k]) for k in t.body], dtype=np.int64)
    pt_move = np.full((P, 3), -1, dtype=np.int64)
    pt_move_coord = np.full(P, -1, dtype=np.int64)
    for k, fns in t.moving:
        cs = {c for c, _ in fns}
        if len(cs) != 1:
            raise ValueError("a moving path point must follow one coordinate")
        pt_move_coord[k] = cs.pop()
        for ax, (_, sp) in enumerate(fns):
            pt_move[k, ax] = len(splines)
            splines.append(sp)
    pr_ptr, pr_rec, pr_slot = [0], [], []
    pt_move_slot = np.full(P, -1, dtype=np.int64)
    for k in range(P):
        a = int(t.point_muscle[k])
        slots = {c: int(act_slot0[a]) + i for i, c in enumerate(coords[a])}
        for r, (rb, rc) in enumerate(zip(rec_body, rec_coord)):
            if rb in ancestors[pt_body[k]] and rc in slots:
                pr_rec.append(r)
                pr_slot.append(slots[rc])
        pr_ptr.append(len(pr_rec))
        if pt_move_coord[k] >= 0:
            pt_move_slot[k] = slots[int(pt_move_coord[k])]
    ms = actuators.members()
    off, sx, sy, sb, sc, sd = _spline_tables(splines)
    i64 = lambda x: np.ascontiguousarray(x, dtype=np.int64)  # noqa: E731
    f64 = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731
    return PathKernelTables(
        b_parent=i64(b_parent), b_loc=f64(b_loc), b_rot0=i64(b_rot0), b_nrot=i64(b_nrot), b_tr0=i64(b_tr0),
        b_ntr=i64(b_ntr), rot_axis=f64(np.reshape(rot_axis, (-1, 3))), rot_coord=i64(rot_coord),
        tr_axis=f64(np.reshape(tr_axis, (-1, 3))), tr_coord=i64(tr_coord), tr_kind=i64(tr_kind),
        tr_spline=i64(tr_spline), sp_off=off, sp_x=f64(sx), sp_y=f64(sy), sp_b=f64(sb), sp_c=f64(sc), sp_d=f64(sd),
        rec_body=i64(rec_body), rec_coord=i64(rec_coord), rec_kind=i64(rec_kind), rec_of_rot=i64(rec_of_rot), rec_of_tr=i64(rec_of_tr),
        pt_body=pt_body, pt_loc=f64(t.loc), pt_move=pt_move, pt_move_coord=pt_move_coord,
        pt_cond=i64(t.cond), pt_lo=f64(t.lo), pt_hi=f64(t.hi), pr_ptr=i64(pr_ptr), pr_rec=i64(pr_rec),
        pr_slot=i64(pr_slot), pt_move_slot=pt_move_slot, seg_a=i64(t.seg_a), seg_b=i64(t.seg_b),
        seg_between=i64(t.seg_between), seg_member=i64(t.seg_member),
        mem_weight=f64([m.weight for m in ms]), mem_actuator=i64([m.actuator for m in ms]),
        arm_muscle=i64(arm_muscle), arm_coord=i64(arm_coord), act_slot0=act_slot0, blend=float(blend))


def kernel_scratch(tabs: PathKernelTables) -> tuple:
    """Work arrays of ``path_kernel`` (allocated once): body frames R (12, 3, 3), o (12, 3);
    dof records' world vectors and centres (n_rec, 3) each; points x (P, 3) and their moving-point
    derivatives (P, 3); activities and their derivatives (P + 1,) each (the last: the never-active
    padding point); member lengths (n_members,); weighted member length derivatives per
    actuator slot (n_arm,)."""
    nb, P = tabs.b_parent.shape[0], tabs.pt_body.shape[0]
    n_rec, n_arm = tabs.rec_body.shape[0], tabs.arm_muscle.shape[0]
    return (np.zeros((nb, 3, 3)), np.zeros((nb, 3)), np.zeros((n_rec, 3)), np.zeros((n_rec, 3)),
            np.zeros((P, 3)), np.zeros((P, 3)), np.zeros(P + 1), np.zeros(P + 1),
            np.zeros(tabs.mem_weight.shape[0]), np.zeros(n_arm))


@numba.njit(**_JIT)
def _spline(k, q, off, sx, sy, sb, sc, sd):
    """(value, derivative) of spline k at q: SimmSpline, linear outside the knots."""
    lo, hi = off[k], off[k + 1] - 1
    if q < sx[lo]:
        return sy[lo] + sb[lo] * (q - sx[lo]), sb[lo]
    if q > sx[hi]:
        return sy[hi] + sb[hi] * (q - sx[hi]), sb[hi]
    i = lo
    while i < hi - 1 and q >= sx[i + 1]:
        i += 1
    dx = q - sx[i]
    return (sy[i] + dx * (sb[i] + dx * (sc[i] + dx * sd[i])), sb[i] + dx * (2.0 * sc[i] + 3.0 * dx * sd[i]))


@numba.njit(**_JIT)
def _smoothstep(t):
    """(value, derivative) of the C1 smoothstep 3t^2 - 2t^3 clipped to [0, 1]."""
    if t <= 0.0:
        return 0.0, 0.0
    if t >= 1.0:
        return 1.0, 0.0
    return t * t * (3.0 - 2.0 * t), 6.0 * t * (1.0 - t)


@numba.njit(**_JIT)
def path_kernel(q, tabs, scratch, lmt, arm):
    """Actuator lengths lmt (54,) m and moment arms arm (n_arm,) m/rad at q (23,), in place;
    arm[k] = r[arm_muscle[k], arm_coord[k]] = -dL/dq. ``tabs`` is PathKernelTables.as_tuple()."""
    (b_parent, b_loc, b_rot0, b_nrot, b_tr0, b_ntr, rot_axis, rot_coord, tr_axis, tr_coord, tr_kind,
     tr_spline, sp_off, sp_x, sp_y, sp_b, sp_c, sp_d, rec_body, rec_coord, rec_kind, rec_of_rot, rec_of_tr,
     pt_body, pt_loc, pt_move, pt_move_coord, pt_cond, pt_lo, pt_hi, pr_ptr, pr_rec, pr_slot, pt_move_slot,
     seg_a, seg_b, seg_between, seg_member, mem_weight, mem_actuator, arm_muscle, arm_coord, act_slot0,
     blend) = tabs
    R, o, rw, rc, x, dmove, s, ds, mlen, marm = scratch
    nb = b_parent.shape[0]
    Rt = np.empty((3, 3))
    # 1. body frames and dof records
    for b in range(nb):
        par = b_parent[b]
        t0, t1, t2 = b_loc[b, 0], b_loc[b, 1], b_loc[b, 2]
        for k in range(b_tr0[b], b_tr0[b] + b_ntr[b]):
            qc = q[tr_coord[k]]
            if tr_kind[k] == 1:  # _T_SPLINE
                f, fd = _spline(tr_spline[k], qc, sp_off, sp_x, sp_y, sp_b, sp_c, sp_d)
            else:
                f, fd = qc, 1.0
            t0 += tr_axis[k, 0] * f
            t1 += tr_axis[k, 1] * f
            t2 += tr_axis[k, 2] * f
            r = rec_of_tr[k]
            for i in range(3):  # world direction of this translation, times f'(q)
                if par < 0:
                    rw[r, i] = tr_axis[k, i] * fd
                else:
                    rw[r, i] = (R[par, i, 0] * tr_axis[k, 0] + R[par, i, 1] * tr_axis[k, 1]
                                + R[par, i, 2] * tr_axis[k, 2]) * fd
        if par < 0:
            o[b, 0], o[b, 1], o[b, 2] = t0, t1, t2
            for i in range(3):
                for j in range(3):
                    Rt[i, j] = 1.0 if i == j else 0.0
        else:
            for i in range(3):
                o[b, i] = o[par, i] + R[par, i, 0] * t0 + R[par, i, 1] * t1 + R[par, i, 2] * t2
                for j in range(3):
                    Rt[i, j] = R[par, i, j]
        for k in range(b_rot0[b], b_rot0[b] + b_nrot[b]):
            ax, ay, az = rot_axis[k, 0], rot_axis[k, 1], rot_axis[k, 2]
            r = rec_of_rot[k]
            for i in range(3):
                rw[r, i] = Rt[i, 0] * ax + Rt[i, 1] * ay + Rt[i, 2] * az
                rc[r, i] = o[b, i]
            J00, J01, J02, J10, J11, J12, J20, J21, J22 = rodrigues(ax, ay, az, q[rot_coord[k]])
            for i in range(3):
                a0, a1, a2 = Rt[i, 0], Rt[i, 1], Rt[i, 2]
                Rt[i, 0] = a0 * J00 + a1 * J10 + a2 * J20
                Rt[i, 1] = a0 * J01 + a1 * J11 + a2 * J21
                Rt[i, 2] = a0 * J02 + a1 * J12 + a2 * J22
        for i in range(3):
            for j in range(3):
                R[b, i, j] = Rt[i, j]
    # 2. points, activities
    P = pt_body.shape[0]
    for p in range(P):
        b = pt_body[p]
        l0, l1, l2 = pt_loc[p, 0], pt_loc[p, 1], pt_loc[p, 2]
        d0 = d1 = d2 = 0.0
        if pt_move_coord[p] >= 0:
            qm = q[pt_move_coord[p]]
            l0, d0 = _spline(pt_move[p, 0], qm, sp_off, sp_x, sp_y, sp_b, sp_c, sp_d)
            l1, d1 = _spline(pt_move[p, 1], qm, sp_off, sp_x, sp_y, sp_b, sp_c, sp_d)
            l2, d2 = _spline(pt_move[p, 2], qm, sp_off, sp_x, sp_y, sp_b, sp_c, sp_d)
        for i in range(3):
            x[p, i] = o[b, i] + R[b, i, 0] * l0 + R[b, i, 1] * l1 + R[b, i, 2] * l2
            dmove[p, i] = R[b, i, 0] * d0 + R[b, i, 1] * d1 + R[b, i, 2] * d2
        c = pt_cond[p]
        if c < 0:
            s[p], ds[p] = 1.0, 0.0
        else:
            qc = q[c]
            inv = 0.5 / blend
            s1, d1s = _smoothstep((qc - pt_lo[p]) * inv + 0.5)
            s2, d2s = _smoothstep((pt_hi[p] - qc) * inv + 0.5)
            s[p] = s1 * s2
            ds[p] = (d1s * s2 - s1 * d2s) * inv
    s[P], ds[P] = 0.0, 0.0  # padding point: never active
    # 3. member lengths and their derivatives per actuator slot
    nm = mem_weight.shape[0]
    for m in range(nm):
        mlen[m] = 0.0
    for k in range(marm.shape[0]):
        marm[k] = 0.0
    W = seg_between.shape[1]
    for g in range(seg_a.shape[0]):
        a, b = seg_a[g], seg_b[g]
        prob = s[a] * s[b]
        for w in range(W):
            prob *= 1.0 - s[seg_between[g, w]]
        e0, e1, e2 = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
        ln = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        m = seg_member[g]
        wgt = mem_weight[m]
        mlen[m] += prob * ln
        # derivative of the probability: each factor's activity depends on one coordinate
        if pt_cond[a] >= 0 or pt_cond[b] >= 0 or seg_between[g, 0] < P:
            for f in range(W + 2):
                pf = a if f == 0 else (b if f == 1 else seg_between[g, f - 2])
                if pf >= P or pt_cond[pf] < 0:
                    continue
                other = 1.0
                for h in range(W + 2):
                    if h == f:
                        continue
                    ph = a if h == 0 else (b if h == 1 else seg_between[g, h - 2])
                    other *= s[ph] if h < 2 else 1.0 - s[ph]
                dprob = other * (ds[pf] if f < 2 else -ds[pf])
                act = mem_actuator[m]
                for k in range(act_slot0[act], act_slot0[act + 1]):
                    if arm_coord[k] == pt_cond[pf]:
                        marm[k] += wgt * dprob * ln
        if prob == 0.0 or ln == 0.0:
            continue
        inv = prob * wgt / ln
        e0, e1, e2 = e0 * inv, e1 * inv, e2 * inv  # P w e
        for side in range(2):
            p = b if side == 0 else a
            sg = 1.0 if side == 0 else -1.0
            for k in range(pr_ptr[p], pr_ptr[p + 1]):
                r = pr_rec[k]
                if rec_kind[r] == 0:  # rotation: w x (x - o)
                    v0 = x[p, 0] - rc[r, 0]
                    v1 = x[p, 1] - rc[r, 1]
                    v2 = x[p, 2] - rc[r, 2]
                    g0 = rw[r, 1] * v2 - rw[r, 2] * v1
                    g1 = rw[r, 2] * v0 - rw[r, 0] * v2
                    g2 = rw[r, 0] * v1 - rw[r, 1] * v0
                else:
                    g0, g1, g2 = rw[r, 0], rw[r, 1], rw[r, 2]
                marm[pr_slot[k]] += sg * (e0 * g0 + e1 * g1 + e2 * g2)
            if pt_move_slot[p] >= 0:
                marm[pt_move_slot[p]] += sg * (e0 * dmove[p, 0] + e1 * dmove[p, 1] + e2 * dmove[p, 2])
    # 4. actuators
    for i in range(lmt.shape[0]):
        lmt[i] = 0.0
    for m in range(nm):
        lmt[mem_actuator[m]] += mem_weight[m] * mlen[m]
    for k in range(arm.shape[0]):
        arm[k] = -marm[k]


class ExactGeometry:
    """Lengths and moment arms of the 54 actuators from their exact paths (``path_kernel``).

    ``evaluate(q)`` has the interface of the fitted geometry it replaces: (lengths (54,) m,
    moment arms (54, 23) m/rad = -dL/dq)."""

    def __init__(self, blend: float = geometry.CONDITIONAL_BLEND):
        self.tables = kernel_tables(blend)
        self.packed = self.tables.as_tuple()
        self.scratch = kernel_scratch(self.tables)
        self.arm_muscle, self.arm_coord = self.tables.arm_muscle, self.tables.arm_coord

    @classmethod
    def load(cls) -> "ExactGeometry":
        return cls()

    def evaluate_sparse(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(lengths (54,) m, moment arms (n_arm,) m/rad in the (arm_muscle, arm_coord) layout)."""
        q = np.ascontiguousarray(q, dtype=np.float64)
        if q.shape != (N_DOF,):
            raise ValueError(f"q must have shape ({N_DOF},), got {q.shape}")
        lmt, arm = np.zeros(N_MUSCLES), np.zeros(self.arm_muscle.shape[0])
        path_kernel(q, self.packed, self.scratch, lmt, arm)
        return lmt, arm

    def evaluate(self, q) -> tuple[np.ndarray, np.ndarray]:
        lmt, arm = self.evaluate_sparse(q)
        r = np.zeros((N_MUSCLES, N_DOF))
        r[self.arm_muscle, self.arm_coord] = arm
        return lmt, r

    def lengths(self, q) -> np.ndarray:
        return self.evaluate_sparse(q)[0]

    def velocities(self, q, qd) -> np.ndarray:
        """(54,) m/s: v_mt = -(r @ qd)."""
        return -(self.evaluate(q)[1] @ np.asarray(qd, dtype=np.float64))


__all__ = ["ExactGeometry", "path_kernel", "kernel_tables", "kernel_scratch", "PathKernelTables"]
