"""Trajectory <-> MCAP: a recording Foxglove can show (3D scene + plots) that also reads back
bit-exactly into a ``Trajectory``.

Topics (JSON messages, jsonschema schemas; one message per sample, log time = simulation time
t * 1e9 ns, ``sequence`` = sample index):

- ``/tf`` ``foxglove.FrameTransform``: per sample, ``map -> world`` (fixed) and, per body,
  ``world -> <body>`` (translation = body_position, rotation = body_orientation).
  Frame choice: our model is Y-up (X forward, Z right) but Foxglove's 3D panel is Z-up, so the
  root frame ``map`` holds ``world`` rotated +90 deg about X (world +Y -> map +Z, world +Z ->
  map -Y). Pick ``map`` as the display frame.
- ``/scene`` ``foxglove.SceneUpdate``: in frame ``world``: "skeleton" (LINE_LIST between joint
  centres, plus the trunk), "contacts" (a sphere per foot contact point; red when loaded) and
  "grf" (an arrow per foot at the centre of pressure, 1 m per body weight).
- ``/coordinates`` ``gaitopt.Coordinates``: ``t`` (s); the 23 coordinate names at top level in
  DEGREES for angles and m for translations (for plotting); ``q`` and ``qd``: the same names in
  SI (rad, m; rad/s, m/s), exactly as simulated (these are what is read back).
- ``/grf`` ``gaitopt.GroundReaction``: ``right``/``left`` {x, y, z} N, world frame.
- ``/contacts`` ``gaitopt.Contacts``: ``points``: 10 x {position {x,y,z} m, force {x,y,z} N}.
- ``/muscles/excitation``, ``/muscles/activation`` (0..1), ``/muscles/force`` (N),
  ``/muscles/fiber_length`` (m), ``/muscles/fiber_velocity`` (m/s): 54 named fields each.
- ``/metabolics`` ``gaitopt.Metabolics``: basal, activation, maintenance, shortening, work,
  total (W, whole body).
- ``/com`` ``gaitopt.CenterOfMass``: x, y, z (m), vx, vy, vz (m/s).
- ``/ligaments`` ``gaitopt.LigamentTorques``: 17 named joint coordinates (N m).

Metadata records: ``gaitopt`` (all strings: model_version, samples, t range, plus whatever the
caller passes: config, git commit, cost, constraint violation...) and ``gaitopt.layout`` (name
lists as JSON, format version), written first so they survive a truncated file.
"""
from __future__ import annotations

import json
from typing import Mapping

import numpy as np

from model import gait2354
from model.gait2354 import GRAVITY
from model.trajectory import METABOLIC_TERMS, Trajectory
from protocol import mcap as mio

from . import foxglove as fox

FORMAT = "gaitopt-trajectory/1"
_SQ = float(np.sqrt(0.5))
MAP_FROM_WORLD = (_SQ, 0.0, 0.0, _SQ)  # quaternion (x,y,z,w): +90 deg about X
CONTACT_NAMES = tuple(f"{s}{i}" for s in ("r", "l") for i in range(5))
MUSCLE_TOPICS = {"excitation": "/muscles/excitation", "activation": "/muscles/activation",
                 "muscle_force": "/muscles/force", "fiber_length": "/muscles/fiber_length",
                 "fiber_velocity": "/muscles/fiber_velocity"}
#: Topics read_trajectory_mcap needs (every sample must have one message on each).
REQUIRED_TOPICS = ("/coordinates", "/grf", "/contacts", "/metabolics", "/com", "/ligaments",
                   "/tf", *MUSCLE_TOPICS.values())


# ----------------------------------------------------------------------------- helpers
def center_of_pressure(position: np.ndarray, force: np.ndarray) -> np.ndarray:
    """Vertical-force-weighted mean of contact points, per foot.

    position, force: (..., K, 3) m and N for the K contact points of one foot.
    Returns (..., 3) m. Weights are max(F_y, 0) (pulling springs carry no pressure); where the
    foot carries less than 1 N the plain centroid is used, so the point stays under the foot.
    """
    w = np.maximum(force[..., 1], 0.0)
    tot = w.sum(axis=-1)
    safe = np.where(tot > 1.0, tot, 1.0)
    cop = (w[..., None] * position).sum(axis=-2) / safe[..., None]
    centroid = position.mean(axis=-2)
    return np.where((tot > 1.0)[..., None], cop, centroid)


def _arrow_orientation(v: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (x,y,z,w) turning +X onto the direction of v (Foxglove arrows point +X)."""
    n = float(np.linalg.norm(v))
    if n == 0.0:
        return (0.0, 0.0, 0.0, 1.0)
    d = v / n
    q = np.array([0.0, -d[2], d[1], 1.0 + d[0]])  # half-way quaternion from +X to d
    if q[3] < 1e-12:  # d = -X: turn half a revolution about Y
        return (0.0, 1.0, 0.0, 0.0)
    q /= np.linalg.norm(q)
    return tuple(float(c) for c in q)  # type: ignore[return-value]


def _rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    x, y, z, w = quat
    u = np.array([x, y, z])
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def _named(names, row) -> dict:
    return {n: float(v) for n, v in zip(names, row)}


def _check(traj: Trajectory) -> None:
    """Shape checks with messages naming the field (misuse -> ValueError)."""
    T = len(traj)
    nq, nm, nb = len(traj.coordinate_names), len(traj.muscle_names), len(traj.body_names)
    want = {"q": (T, nq), "qd": (T, nq), "excitation": (T, nm), "activation": (T, nm),
            "fiber_length": (T, nm), "fiber_velocity": (T, nm), "muscle_force": (T, nm),
            "contact_position": (T, 10, 3), "contact_force": (T, 10, 3), "grf": (T, 2, 3),
            "metabolic_rate": (T, len(METABOLIC_TERMS)), "com": (T, 3), "com_velocity": (T, 3),
            "body_position": (T, nb, 3), "body_orientation": (T, nb, 4),
            "ligament_torque": (T, nq - 6)}
    for name, shape in want.items():
        got = np.shape(getattr(traj, name))
        if got != shape:
            raise ValueError(f"Trajectory.{name} has shape {got}, expected {shape}")
    if T == 0:
        raise ValueError("Trajectory has no samples")
    if np.any(np.diff(traj.t) < 0):
        raise ValueError("Trajectory.t must be non-decreasing")


def _strings(md: Mapping[str, object], where: str) -> dict[str, str]:
    out = {}
    for k, v in md.items():
        if not isinstance(k, str):
            raise TypeError(f"{where}: metadata key {k!r} is not a str")
        if isinstance(v, str):
            out[k] = v
        elif isinstance(v, (bool, int, float, np.floating, np.integer)):
            out[k] = repr(v.item() if hasattr(v, "item") else v)
        else:
            raise TypeError(f"{where}: metadata {k!r} must be a str or a number, "
                            f"got {type(v).__name__}")
    return out


# ----------------------------------------------------------------------------- writing
def _schemas(traj: Trajectory) -> dict[str, tuple[str, dict]]:
    cn, mn = traj.coordinate_names, traj.muscle_names
    v3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"},
          "required": list("xyz")}
    named = lambda names: {"type": "object", "properties": {n: {"type": "number"} for n in names},
                           "required": list(names)}
    s = {
        "/coordinates": ("gaitopt.Coordinates", fox.numbers_schema(
            "gaitopt.Coordinates", cn,
            "angles in deg, pelvis translations in m; q/qd: SI (rad, m; rad/s, m/s)",
            extra={"t": {"type": "number"}, "q": named(cn), "qd": named(cn)})),
        "/grf": ("gaitopt.GroundReaction", {
            "title": "gaitopt.GroundReaction", "description": "summed ground force per foot, N",
            "type": "object", "properties": {"right": v3, "left": v3},
            "required": ["right", "left"]}),
        "/contacts": ("gaitopt.Contacts", {
            "title": "gaitopt.Contacts", "type": "object",
            "description": "10 foot contact points (5 right, 5 left): position m, force N",
            "properties": {"points": {"type": "array", "items": {
                "type": "object", "properties": {"name": {"type": "string"},
                                                 "position": v3, "force": v3},
                "required": ["name", "position", "force"]}}},
            "required": ["points"]}),
        "/metabolics": ("gaitopt.Metabolics", fox.numbers_schema(
            "gaitopt.Metabolics", (*METABOLIC_TERMS, "total"), "whole-body rates, W")),
        "/com": ("gaitopt.CenterOfMass", fox.numbers_schema(
            "gaitopt.CenterOfMass", ("x", "y", "z", "vx", "vy", "vz"), "m and m/s, world")),
        "/ligaments": ("gaitopt.LigamentTorques", fox.numbers_schema(
            "gaitopt.LigamentTorques", cn[6:], "N m at the joint coordinates")),
        "/tf": ("foxglove.FrameTransform", fox.FRAME_TRANSFORM_SCHEMA),
        "/scene": ("foxglove.SceneUpdate", fox.SCENE_UPDATE_SCHEMA),
    }
    for field, topic in MUSCLE_TOPICS.items():
        s[topic] = ("gaitopt.MuscleValues", fox.numbers_schema(
            "gaitopt.MuscleValues", mn, "one value per muscle"))
    return s


def _segments(body_names) -> list[tuple[int, int]]:
    """(parent index, child index) for every body whose gait2354 parent is also recorded."""
    idx = {n: i for i, n in enumerate(body_names)}
    out = []
    for n in body_names:
        try:
            parent = gait2354.body(n)["parent_body"]
        except KeyError:
            continue
        if parent in idx:
            out.append((idx[parent], idx[n]))
    return out


def _scene(traj: Trajectory, i: int, ns: int, segs, weight_n: float) -> dict:
    bp, bo = traj.body_position[i], traj.body_orientation[i]
    pts = []
    for a, b in segs:
        pts += [fox.vec3(bp[a]), fox.vec3(bp[b])]
    if "torso" in traj.body_names:  # the HAT: a 0.6 m line up its own Y axis
        k = traj.body_names.index("torso")
        pts += [fox.vec3(bp[k]), fox.vec3(bp[k] + _rotate(bo[k], np.array([0.0, 0.6, 0.0])))]
    line = {"type": 2, "pose": fox.pose((0, 0, 0)), "thickness": 0.02, "scale_invariant": False,
            "points": pts, "color": fox.color(0.1, 0.1, 0.1), "colors": [], "indices": []}
    spheres = []
    for j in range(10):
        loaded = traj.contact_force[i, j, 1] > 1.0
        spheres.append({"pose": fox.pose(traj.contact_position[i, j]),
                        "size": {"x": 0.02, "y": 0.02, "z": 0.02},
                        "color": fox.color(0.9, 0.1, 0.1) if loaded else fox.color(0.3, 0.3, 0.9)})
    arrows = []
    for f in range(2):
        force = traj.grf[i, f]
        length = float(np.linalg.norm(force)) / weight_n  # 1 m per body weight
        if not np.isfinite(length) or length < 1e-4:
            continue
        cop = center_of_pressure(traj.contact_position[i, 5 * f:5 * f + 5],
                                 traj.contact_force[i, 5 * f:5 * f + 5])
        arrows.append({"pose": fox.pose(cop, _arrow_orientation(force)),
                       "shaft_length": 0.8 * length, "shaft_diameter": 0.015,
                       "head_length": 0.2 * length, "head_diameter": 0.04,
                       "color": fox.color(0.1, 0.7, 0.1)})
    return {"deletions": [], "entities": [
        fox.entity(ns, "world", "skeleton", lines=[line]),
        fox.entity(ns, "world", "contacts", spheres=spheres),
        fox.entity(ns, "world", "grf", arrows=arrows)]}


def write_trajectory_mcap(path: str, traj: Trajectory, metadata: Mapping[str, object],
                          *, chunk_size: int = mio.DEFAULT_CHUNK_SIZE) -> None:
    """Record ``traj`` into a new MCAP file at ``path`` (see the module doc for the topics).

    metadata: str -> str (numbers are accepted and written with repr), stored with
    ``traj.metadata`` in the "gaitopt" record; caller keys win over the trajectory's.
    """
    _check(traj)
    meta = _strings(traj.metadata, "Trajectory.metadata")
    meta.update(_strings(metadata, "write_trajectory_mcap"))
    meta.setdefault("model_version", gait2354.MODEL_VERSION)
    meta.update({"samples": str(len(traj)), "t_start_s": repr(float(traj.t[0])),
                 "t_end_s": repr(float(traj.t[-1]))})
    layout = {"format": FORMAT, "coordinate_names": json.dumps(list(traj.coordinate_names)),
              "muscle_names": json.dumps(list(traj.muscle_names)),
              "body_names": json.dumps(list(traj.body_names)),
              "contact_names": json.dumps(list(CONTACT_NAMES)),
              "coordinates_units": "top level: deg (angles), m (translations); q, qd: SI"}
    mass = float(meta.get("body_mass_kg", gait2354.TOTAL_MASS))
    segs = _segments(traj.body_names)
    cn, mn = traj.coordinate_names, traj.muscle_names
    deg = np.where(gait2354.ROTATIONAL, 180.0 / np.pi, 1.0) if len(cn) == gait2354.N_DOF \
        else np.ones(len(cn))
    with mio.JsonMcapWriter(path, chunk_size=chunk_size) as w:
        w.metadata("gaitopt", meta)
        w.metadata("gaitopt.layout", layout)
        ch = {topic: w.channel(topic, name, schema)
              for topic, (name, schema) in _schemas(traj).items()}
        for i in range(len(traj)):
            t = float(traj.t[i])
            ns = mio.ns_from_seconds(t)
            put = lambda topic, obj: w.write(ch[topic], ns, obj, sequence=i)
            put("/tf", {"timestamp": mio.stamp(ns), "parent_frame_id": "map",
                        "child_frame_id": "world", "translation": fox.vec3((0, 0, 0)),
                        "rotation": fox.quat(MAP_FROM_WORLD)})
            for b, name in enumerate(traj.body_names):
                put("/tf", {"timestamp": mio.stamp(ns), "parent_frame_id": "world",
                            "child_frame_id": name,
                            "translation": fox.vec3(traj.body_position[i, b]),
                            "rotation": fox.quat(traj.body_orientation[i, b])})
            put("/scene", _scene(traj, i, ns, segs, mass * GRAVITY))
            coords = {"t": t, **_named(cn, traj.q[i] * deg), "q": _named(cn, traj.q[i]),
                      "qd": _named(cn, traj.qd[i])}
            put("/coordinates", coords)
            put("/grf", {"right": fox.vec3(traj.grf[i, 0]), "left": fox.vec3(traj.grf[i, 1])})
            put("/contacts", {"points": [
                {"name": CONTACT_NAMES[j], "position": fox.vec3(traj.contact_position[i, j]),
                 "force": fox.vec3(traj.contact_force[i, j])} for j in range(10)]})
            for field, topic in MUSCLE_TOPICS.items():
                put(topic, _named(mn, getattr(traj, field)[i]))
            rates = traj.metabolic_rate[i]
            put("/metabolics", {**_named(METABOLIC_TERMS, rates), "total": float(rates.sum())})
            c, v = traj.com[i], traj.com_velocity[i]
            put("/com", {"x": float(c[0]), "y": float(c[1]), "z": float(c[2]),
                         "vx": float(v[0]), "vy": float(v[1]), "vz": float(v[2])})
            put("/ligaments", _named(cn[6:], traj.ligament_torque[i]))


# ----------------------------------------------------------------------------- reading
def _f(v) -> float:
    return np.nan if v is None else float(v)


def _xyz(d) -> list[float]:
    return [_f(d["x"]), _f(d["y"]), _f(d["z"])]


def trajectory_from_scan(scan: mio.Scan, allow_partial: bool = False) -> Trajectory:
    """Rebuild the Trajectory from a scanned recording.

    A truncated recording raises ValueError unless ``allow_partial``; then the samples that
    have a message on every required topic (a prefix) are returned.
    """
    if not scan.complete and not allow_partial:
        raise ValueError(f"recording is truncated ({scan.error}); recover it first or pass "
                         "allow_partial=True")
    layout = scan.metadata_dict("gaitopt.layout")
    if layout.get("format") != FORMAT:
        raise ValueError(f"not a gaitopt trajectory recording (layout format "
                         f"{layout.get('format')!r}, expected {FORMAT!r})")
    cn = tuple(json.loads(layout["coordinate_names"]))
    mn = tuple(json.loads(layout["muscle_names"]))
    bn = tuple(json.loads(layout["body_names"]))
    by_topic: dict[str, dict[int, list]] = {t: {} for t in REQUIRED_TOPICS}
    for m in scan.messages:
        topic = scan.topic_of(m)
        if topic in by_topic:
            by_topic[topic].setdefault(m.sequence, []).append(json.loads(m.data))
    n = len(by_topic["/coordinates"])
    for topic, d in by_topic.items():  # keep the prefix of samples complete on every topic
        k = 0
        need = len(bn) + 1 if topic == "/tf" else 1
        while k < n and len(d.get(k, ())) >= need:
            k += 1
        n = k
    if n == 0:
        raise ValueError("recording holds no complete sample")
    one = lambda topic: [by_topic[topic][i][0] for i in range(n)]
    co = one("/coordinates")
    arr = lambda rows: np.array(rows, dtype=np.float64)
    muscles = {f: arr([[_f(r[name]) for name in mn] for r in one(topic)])
               for f, topic in MUSCLE_TOPICS.items()}
    contacts = one("/contacts")
    body_pos = np.zeros((n, len(bn), 3))
    body_ori = np.zeros((n, len(bn), 4))
    bidx = {name: b for b, name in enumerate(bn)}
    for i in range(n):
        for tf in by_topic["/tf"][i]:
            b = bidx.get(tf["child_frame_id"])
            if b is not None and tf["parent_frame_id"] == "world":
                body_pos[i, b] = _xyz(tf["translation"])
                r = tf["rotation"]
                body_ori[i, b] = [_f(r["x"]), _f(r["y"]), _f(r["z"]), _f(r["w"])]
    com = one("/com")
    return Trajectory(
        t=arr([_f(r["t"]) for r in co]),
        q=arr([[_f(r["q"][c]) for c in cn] for r in co]),
        qd=arr([[_f(r["qd"][c]) for c in cn] for r in co]),
        excitation=muscles["excitation"], activation=muscles["activation"],
        fiber_length=muscles["fiber_length"], fiber_velocity=muscles["fiber_velocity"],
        muscle_force=muscles["muscle_force"],
        contact_position=arr([[_xyz(p["position"]) for p in r["points"]] for r in contacts]),
        contact_force=arr([[_xyz(p["force"]) for p in r["points"]] for r in contacts]),
        grf=arr([[_xyz(r["right"]), _xyz(r["left"])] for r in one("/grf")]),
        metabolic_rate=arr([[_f(r[k]) for k in METABOLIC_TERMS] for r in one("/metabolics")]),
        com=arr([[_f(r["x"]), _f(r["y"]), _f(r["z"])] for r in com]),
        com_velocity=arr([[_f(r["vx"]), _f(r["vy"]), _f(r["vz"])] for r in com]),
        body_position=body_pos, body_orientation=body_ori,
        ligament_torque=arr([[_f(r[c]) for c in cn[6:]] for r in one("/ligaments")]),
        coordinate_names=cn, muscle_names=mn, body_names=bn,
        metadata=scan.metadata_dict("gaitopt"))


def read_trajectory_mcap(path: str, allow_partial: bool = False) -> Trajectory:
    """The Trajectory recorded in ``path`` by write_trajectory_mcap (bit-exact)."""
    return trajectory_from_scan(mio.scan_mcap(path), allow_partial=allow_partial)


# ----------------------------------------------------------------------------- synthetic
def synthetic_half_cycle(n: int = 57, duration: float = 0.56) -> Trajectory:
    """A smooth, deterministic stand-in half cycle for tests and demos (not a simulation).
    Unlike the rollout recorder it includes the end sample (metadata half_cycle_s says T).

    q: the measured reference half cycle (data/reference_half_cycle.json) resampled to n
    samples over [0, duration] (both ends included); pelvis_tx advances at 1.36 m/s (paper
    Table 1: 1.52 m per 1.12 s). GRF: right foot in stance throughout with a double hump of
    about 1 body weight; left foot in swing until 76 % of the half (left heel strike, i.e. 50 %
    of the cycle when left toe-off is at 12 %), then loading. Muscles and metabolic rates are
    sinusoids; bodies sit at fixed offsets from the pelvis with identity orientation.
    """
    ref = gait2354.reference_half_cycle_json()
    phase = np.asarray(ref["phase"], dtype=float)
    s = np.linspace(0.0, 1.0, n)
    t = s * duration
    names = gait2354.COORDINATES
    q = np.empty((n, len(names)))
    for j, name in enumerate(names):
        v = np.interp(s, phase, np.asarray(ref["coordinates"][name], dtype=float))
        q[:, j] = np.deg2rad(v) if gait2354.ROTATIONAL[j] else v
    tx = gait2354.COORD_INDEX["pelvis_tx"]
    q[:, tx] = q[0, tx] + 1.36 * t
    qd = np.gradient(q, t, axis=0)
    nm = gait2354.N_MUSCLES
    ph = np.arange(nm)[None, :] * 0.37
    exc = 0.5 + 0.4 * np.sin(2 * np.pi * s[:, None] + ph)
    act = 0.5 + 0.4 * np.sin(2 * np.pi * s[:, None] + ph - 0.3)
    weight = gait2354.TOTAL_MASS * GRAVITY
    right_fy = weight * (0.9 + 0.25 * np.sin(2 * np.pi * s) ** 2) * (1.0 - s ** 8)
    left_on = np.clip((s - 0.76) / 0.24, 0.0, 1.0)
    left_fy = weight * 0.9 * np.sin(0.5 * np.pi * left_on)
    grf = np.zeros((n, 2, 3))
    grf[:, 0, 1], grf[:, 1, 1] = right_fy, left_fy
    grf[:, 0, 0] = 0.15 * weight * np.sin(2 * np.pi * s)
    grf[:, 1, 0] = -0.1 * left_fy
    grf[:, 0, 2], grf[:, 1, 2] = 0.05 * right_fy, -0.05 * left_fy
    share = np.array([0.3, 0.25, 0.2, 0.15, 0.1])
    cforce = np.concatenate([grf[:, 0:1, :] * share[None, :, None],
                             grf[:, 1:2, :] * share[None, :, None]], axis=1)
    foot = np.array([[-0.05, 0.0, 0.0], [0.0, 0.0, 0.03], [0.05, 0.0, -0.03],
                     [0.12, 0.0, 0.03], [0.17, 0.0, -0.02]])
    cpos = np.zeros((n, 10, 3))
    cpos[:, :5] = foot + np.array([0.3, 0.0, 0.09])
    cpos[:, 5:] = foot * np.array([1, 1, -1]) + (q[:, tx, None, None] * np.array([1, 0, 0])
                                                  + np.array([-0.2, 0.0, -0.09]))
    cpos[:, 5:, 1] = 0.05 * (1 - left_on[:, None])
    met = np.stack([107.0 + 0 * s, 70 + 30 * np.sin(2 * np.pi * s),
                    109 + 20 * np.cos(2 * np.pi * s), 38 + 10 * np.sin(4 * np.pi * s),
                    148 + 50 * np.sin(2 * np.pi * s)], axis=1)
    pel = q[:, [tx, tx + 1, tx + 2]]
    com = pel + np.array([0.0, 0.1, 0.0])
    bodies = tuple(b["name"] for b in gait2354.bodies_json()["bodies"])
    offs = np.array([[0.0, -0.4 * k, 0.08 * (1 if "_r" in b else -1 if "_l" in b else 0)]
                     for k, b in enumerate(bodies)])
    bpos = pel[:, None, :] + offs[None]
    bori = np.zeros((n, len(bodies), 4))
    bori[..., 3] = 1.0
    return Trajectory(
        t=t, q=q, qd=qd, excitation=exc, activation=act, fiber_length=0.1 + 0.01 * exc,
        fiber_velocity=0.05 * np.cos(2 * np.pi * s[:, None] + ph), muscle_force=1000.0 * act,
        contact_position=cpos, contact_force=cforce, grf=grf, metabolic_rate=met, com=com,
        com_velocity=np.gradient(com, t, axis=0), body_position=bpos, body_orientation=bori,
        ligament_torque=0.1 * np.sin(q[:, 6:]), coordinate_names=names,
        muscle_names=gait2354.MUSCLES, body_names=bodies,
        metadata={"source": "synthetic", "half_cycle_s": repr(float(duration))})
