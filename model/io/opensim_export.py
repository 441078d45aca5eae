"""Bilateral symmetry (half cycle -> full cycle) and OpenSim interchange files.

Symmetry (paper, "Constraints"): the left-side stance and swing are the mirror of the right
side's. Mirroring is the reflection of the world about its sagittal X-Y plane (z -> -z) plus
the right <-> left swap of coordinates, muscles, bodies, feet and contact points:
- leg coordinates swap names with the SAME sign: gait2354 negates the left hip adduction and
  rotation axes and mirrors the left ankle/subtalar/mtp axes (data/GAIT2354_SUMMARY.md), so
  reflecting R(a, th) gives R(-S a, th) = the left joint at the same angle (S = diag(1,1,-1));
- pelvis and back (no left/right joint): angles about X and Y change sign (pelvis_list,
  pelvis_rotation, lumbar_bending, lumbar_rotation), about Z keep it (pelvis_tilt,
  lumbar_extension), as the paper's terminal constraints state; pelvis_tz changes sign;
- vectors: z components change sign; quaternions (x, y, z, w) -> (-x, -y, z, w).
``mirror_trajectory`` is exactly its own inverse (only sign flips and permutations).

The full cycle (``full_cycle``) is the half cycle [t0, t0+T] followed by its mirror at t + T,
translated forward by the half-cycle progression D = pelvis_tx(end) - pelvis_tx(start) and
laterally so that the mirror plane is the walking line z_c = (tz(start) + tz(end)) / 2 (for a
symmetric gait tz(t + T) = 2 z_c - tz(t), so this choice makes tz continuous at the junction).
The half-cycle duration T comes from the metadata (``half_cycle_s``, ``duration_s``, or
``duration_s`` inside the JSON ``config``); without it the samples are taken to be the
rollout recorder's start-of-step samples t0, t0+dt, ..., t0+T-dt (T = span + dt). Values at
t0 + T that were not recorded (tx, tz for D and z_c) are extrapolated from the last sample with
its rate. When the half cycle does include its end (span = T), that last sample is dropped,
because the mirror's first sample stands at the same time.

Files (OpenSim Storage text format: name line, version=1, nRows, nColumns, inDegrees,
endheader, then a tab-separated column-label line and rows):
coordinates.mot (time + 23 gait2354 coordinates; deg, m), grf.mot (the ground_force_v*/p* and
ground_torque_* columns of OpenSim's example grf files; first set = right foot, "1_" = left;
N, m, N m; point = centre of pressure, torque = moment of the contact forces about it),
excitations.sto and activations.sto (one column per muscle).
"""
from __future__ import annotations

import json
import os
from dataclasses import replace

import numpy as np

from model import gait2354
from model.symmetry import coordinate_mirror, mirror_permutation
from model.trajectory import Trajectory

from .record import center_of_pressure, read_trajectory_mcap


def _flip_z(v: np.ndarray) -> np.ndarray:
    out = np.array(v, dtype=np.float64, copy=True)
    out[..., 2] = -out[..., 2]
    return out


def mirror_trajectory(traj: Trajectory) -> Trajectory:
    """The mirror image of ``traj`` (same times); mirror_trajectory(mirror_trajectory(x)) == x."""
    cp, cs = coordinate_mirror(traj.coordinate_names)
    mp = mirror_permutation(traj.muscle_names)
    bp = mirror_permutation(traj.body_names)
    lig_names = traj.coordinate_names[6:]
    lp, ls = coordinate_mirror(lig_names)
    feet = np.array([1, 0])
    points = np.r_[5:10, 0:5]
    ori = np.array(traj.body_orientation[:, bp], dtype=np.float64, copy=True)
    ori[..., :2] = -ori[..., :2]
    return replace(
        traj,
        q=traj.q[:, cp] * cs, qd=traj.qd[:, cp] * cs,
        excitation=traj.excitation[:, mp], activation=traj.activation[:, mp],
        fiber_length=traj.fiber_length[:, mp], fiber_velocity=traj.fiber_velocity[:, mp],
        muscle_force=traj.muscle_force[:, mp],
        contact_position=_flip_z(traj.contact_position[:, points]),
        contact_force=_flip_z(traj.contact_force[:, points]),
        grf=_flip_z(traj.grf[:, feet]), com=_flip_z(traj.com),
        com_velocity=_flip_z(traj.com_velocity),
        body_position=_flip_z(traj.body_position[:, bp]), body_orientation=ori,
        ligament_torque=traj.ligament_torque[:, lp] * ls)


def _concat(a: Trajectory, b: Trajectory) -> Trajectory:
    arrays = {f: np.concatenate([getattr(a, f), getattr(b, f)]) for f in (
        "t", "q", "qd", "excitation", "activation", "fiber_length", "fiber_velocity",
        "muscle_force", "contact_position", "contact_force", "grf", "metabolic_rate", "com",
        "com_velocity", "body_position", "body_orientation", "ligament_torque")}
    return replace(a, **arrays)


def _find_key(obj, key: str):
    if isinstance(obj, dict):
        if key in obj and isinstance(obj[key], (int, float)):
            return float(obj[key])
        for v in obj.values():
            found = _find_key(v, key)
            if found is not None:
                return found
    return None


def half_cycle_duration(traj: Trajectory) -> tuple[float, bool]:
    """(T in s, whether the last sample stands at t0 + T); see the module doc."""
    if len(traj) < 2:
        raise ValueError("a half cycle needs at least 2 samples")
    span = float(traj.t[-1] - traj.t[0])
    dt = float(np.median(np.diff(traj.t)))
    md = traj.metadata
    T = None
    for k in ("half_cycle_s", "duration_s"):
        if k in md:
            T = float(md[k])
            break
    if T is None and "config" in md:
        try:
            T = _find_key(json.loads(md["config"]), "duration_s")
        except ValueError:
            T = None
    if T is None:
        T = span + dt  # the rollout Recorder samples the start of every step
    if T < span - 0.5 * dt:
        raise ValueError(f"half-cycle duration {T} s is shorter than the recorded span {span} s")
    return T, abs(span - T) <= 0.5 * dt


def end_gap(traj: Trajectory) -> tuple[float, float, bool]:
    """(T, gap, includes_end): gap = t0 + T - t[-1], the unrecorded stretch at the end."""
    T, inc = half_cycle_duration(traj)
    return T, 0.0 if inc else float(traj.t[0] + T - traj.t[-1]), inc


def coverage_warning(traj: Trajectory) -> str:
    """"" if the samples cover the half cycle, else a sentence saying how much is missing
    (e.g. a recovered, truncated recording: its mirror and Table 1 are then extrapolations)."""
    T, gap, _ = end_gap(traj)
    dt = float(np.median(np.diff(traj.t)))
    if gap > 1.5 * dt:
        return (f"warning: the recording covers {traj.t[-1] - traj.t[0]:.4f} s of a "
                f"{T:.4f} s half cycle; the full cycle and energies extrapolate the rest")
    return ""


def full_cycle(half: Trajectory) -> Trajectory:
    """Half cycle + its mirror at t + T (see module doc): 2N - 1 samples over [t0, t0 + 2T]
    when the half cycle includes its end, else 2N samples over [t0, t0 + 2T)."""
    names = half.coordinate_names
    tx, tz = names.index("pelvis_tx"), names.index("pelvis_tz")
    T, gap, inc = end_gap(half)
    end = lambda j: float(half.q[-1, j] + half.qd[-1, j] * gap)
    D = end(tx) - float(half.q[0, tx])
    zc = 0.5 * (float(half.q[0, tz]) + end(tz))
    m = mirror_trajectory(half)
    shift = np.array([D, 0.0, 2.0 * zc])
    q = m.q.copy()
    q[:, tx] += D
    q[:, tz] += 2.0 * zc
    second = replace(m, t=m.t + T, q=q, com=m.com + shift,
                     contact_position=m.contact_position + shift,
                     body_position=m.body_position + shift)
    if not inc:
        return _concat(half, second)
    first = replace(half, **{f: getattr(half, f)[:-1] for f in (
        "t", "q", "qd", "excitation", "activation", "fiber_length", "fiber_velocity",
        "muscle_force", "contact_position", "contact_force", "grf", "metabolic_rate", "com",
        "com_velocity", "body_position", "body_orientation", "ligament_torque")})
    return _concat(first, second)


# ----------------------------------------------------------------------------- files
def _fmt(x: float) -> str:
    return f"{x:.12g}"


def write_storage(path: str, name: str, labels, data: np.ndarray, in_degrees: bool) -> None:
    """One OpenSim Storage file (.mot/.sto). data: (rows, len(labels)), first column time."""
    data = np.asarray(data, dtype=np.float64)
    if data.ndim != 2 or data.shape[1] != len(labels):
        raise ValueError(f"{path}: data shape {data.shape} does not match {len(labels)} labels")
    lines = [name, "version=1", f"nRows={data.shape[0]}", f"nColumns={data.shape[1]}",
             f"inDegrees={'yes' if in_degrees else 'no'}", "endheader", "\t".join(labels)]
    lines += ["\t".join(_fmt(v) for v in row) for row in data]
    with open(path, "w", encoding="ascii", newline="\n") as f:
        f.write("\n".join(lines) + "\n")


def read_storage(path: str) -> tuple[dict[str, str], list[str], np.ndarray]:
    """(header key=values incl. 'name', column labels, data) of an OpenSim Storage file."""
    with open(path, encoding="ascii") as f:
        lines = f.read().splitlines()
    header: dict[str, str] = {"name": lines[0]}
    try:
        end = lines.index("endheader")
    except ValueError:
        raise ValueError(f"{path}: no 'endheader' line") from None
    for line in lines[1:end]:
        k, _, v = line.partition("=")
        header[k.strip()] = v.strip()
    labels = lines[end + 1].split("\t")
    rows = [[float(x) for x in line.split("\t")] for line in lines[end + 2:] if line.strip()]
    data = np.array(rows, dtype=np.float64).reshape(len(rows), len(labels))
    return header, labels, data


GRF_LABELS = ("time",
              "ground_force_vx", "ground_force_vy", "ground_force_vz",
              "ground_force_px", "ground_force_py", "ground_force_pz",
              "1_ground_force_vx", "1_ground_force_vy", "1_ground_force_vz",
              "1_ground_force_px", "1_ground_force_py", "1_ground_force_pz",
              "ground_torque_x", "ground_torque_y", "ground_torque_z",
              "1_ground_torque_x", "1_ground_torque_y", "1_ground_torque_z")


def grf_table(traj: Trajectory) -> np.ndarray:
    """(T, 19) rows for grf.mot: per foot force (N), centre of pressure (m), and the moment
    (N m) of that foot's contact forces about the centre of pressure, world frame."""
    cols = [traj.t[:, None]]
    torques = []
    for f in range(2):
        p = traj.contact_position[:, 5 * f:5 * f + 5]
        F = traj.contact_force[:, 5 * f:5 * f + 5]
        cop = center_of_pressure(p, F)
        torques.append(np.cross(p - cop[:, None, :], F).sum(axis=1))
        cols += [traj.grf[:, f], cop]
    return np.concatenate(cols + torques, axis=1)


def export_opensim(traj: Trajectory, outdir: str, mirror_to_full_cycle: bool = True) -> list[str]:
    """Write coordinates.mot, grf.mot, excitations.sto, activations.sto into outdir.

    traj: a half cycle (mirrored into a full cycle unless mirror_to_full_cycle is False).
    Returns the written paths.
    """
    cyc = full_cycle(traj) if mirror_to_full_cycle else traj
    os.makedirs(outdir, exist_ok=True)
    names = cyc.coordinate_names
    rot = np.array([gait2354.ROTATIONAL[gait2354.COORD_INDEX[n]] for n in names])
    q = np.where(rot, np.rad2deg(cyc.q), cyc.q)
    out = []
    jobs = [("coordinates.mot", "coordinates", ("time", *names),
             np.column_stack([cyc.t, q]), True),
            ("grf.mot", "grf", GRF_LABELS, grf_table(cyc), False),
            ("excitations.sto", "excitations", ("time", *cyc.muscle_names),
             np.column_stack([cyc.t, cyc.excitation]), False),
            ("activations.sto", "activations", ("time", *cyc.muscle_names),
             np.column_stack([cyc.t, cyc.activation]), False)]
    for fname, title, labels, data, deg in jobs:
        path = os.path.join(outdir, fname)
        write_storage(path, title, labels, data, deg)
        out.append(path)
    return out


def load_trajectory(path: str) -> Trajectory:
    """A Trajectory from an MCAP file, or from RUN_DIR/best.mcap when path is a directory."""
    mcap = os.path.join(path, "best.mcap") if os.path.isdir(path) else path
    if not os.path.isfile(mcap):
        raise FileNotFoundError(f"no recording at {mcap}"
                                + (" (a run directory must hold best.mcap)"
                                   if os.path.isdir(path) else ""))
    return read_trajectory_mcap(mcap)
