"""The paper's 54 musculotendon actuators, built from OpenSim gait2392's 92 muscles.

Anderson & Pandy (2001), Fig. 2 caption: 24 actuators per leg (ILPSO ... EDH) and 6 for the
trunk (ERCSPN, EXTOBL, INTOBL per side), each naming the muscles it lumps. Which gait2392
muscle goes into which actuator, and the judgment calls where the caption does not settle it,
follow data/PAPER_MUSCLES.md (J1-J5 there); the decisions made HERE, on how several muscles
become one actuator, are in data/ACTUATORS.md and summarised:

- Members. An actuator is a set of gait2392 paths ("members"); a member is a whole muscle or,
  for the four long toe muscles (PAPER_MUSCLES.md J3, reading A), its "hindfoot" part (path
  points up to and including the last calcn point: crosses ankle + subtalar) or its "toes" part
  (from that point on: crosses mtp only).
- Path (lumping rule). The actuator's musculotendon length is the Fmax-weighted mean of its
  members' lengths, L(q) = sum_i w_i L_i(q), w_i = Fmax_i / sum Fmax. So its moment arm about
  every coordinate is the Fmax-weighted mean of the members' (r = -dL/dq), and its isometric
  torque capacity sum(Fmax) r equals sum_i Fmax_i r_i, the members' summed capacity when they
  work at the same normalised fibre length.
- Parameters. Fmax = sum Fmax_i; lopt, tendon slack and pennation are the same weighted means
  (L, lopt cos(alpha) + lts and the slack state are then consistent to first order, since the
  means are linear); vmax = 10 lopt/s (paper). Muscle mass for the metabolics (Fmax lopt rho /
  sigma) is then exactly the members' summed mass.
- Part members keep the whole muscle's Fmax and pennation; the hindfoot part keeps lopt and
  its tendon loses the toes part's length, the toes part is the whole muscle scaled to its
  share of the path (``member_fibre_tendon``), both at the default posture (all coordinates 0).
- quad_fem and gem are left out (J5); the four long toe muscles appear in two actuators each,
  through disjoint parts, so no joint moment is counted twice (J3).

Names: the paper's abbreviation plus the side, e.g. ``PFEV_r``, ``ERCSPN_l``. Order: the 24 leg
actuators of the right side in the caption's order, the same for the left, then the trunk.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

#: Muscle set name reported by ``gaitopt model info``.
MUSCLE_SET = "anderson-pandy-2001 from gait2392"
SOURCE_FILE = "gait2392_muscles.json"

#: Per-leg actuators in the Fig. 2 caption order; members are gait2392 names without the side
#: suffix, ``:hindfoot`` / ``:toes`` marking a part (PAPER_MUSCLES.md, groups table).
LEG_GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("ILPSO", ("iliacus", "psoas")),
    ("ADLB", ("add_long", "add_brev")),
    ("ADM", ("add_mag1", "add_mag2", "add_mag3")),
    ("GMEDA", ("glut_med1", "glut_min1", "glut_min2")),  # J1
    ("GMEDP", ("glut_med2", "glut_med3", "glut_min3")),  # J1
    ("GMAXM", ("glut_max3",)),  # J2
    ("GMAXL", ("glut_max1", "glut_max2")),  # J2
    ("TFL", ("tfl",)),
    ("SAR", ("sar",)),
    ("GRA", ("grac",)),
    ("HAMS", ("semimem", "semiten", "bifemlh")),
    ("RF", ("rect_fem",)),
    ("VAS", ("vas_med", "vas_int", "vas_lat")),
    ("BFSH", ("bifemsh",)),
    ("GAS", ("med_gas", "lat_gas")),
    ("SOL", ("soleus",)),
    ("PFEV", ("per_brev", "per_long")),
    ("DFEV", ("per_tert", "ext_dig:hindfoot")),  # J3
    ("DFIN", ("tib_ant", "ext_hal:hindfoot")),  # J3
    ("PFIN", ("tib_post", "flex_dig:hindfoot", "flex_hal:hindfoot")),  # J3
    ("PIRI", ("peri",)),
    ("PECT", ("pect",)),
    ("FDH", ("flex_dig:toes", "flex_hal:toes")),  # J3
    ("EDH", ("ext_dig:toes", "ext_hal:toes")),  # J3
)
#: Trunk actuators: one gait2392 muscle per side each.
TRUNK_GROUPS: tuple[tuple[str, str], ...] = (("ERCSPN", "ercspn"), ("EXTOBL", "extobl"), ("INTOBL", "intobl"))
#: Groups whose membership is a judgment of PAPER_MUSCLES.md, not the caption's wording.
JUDGMENT = frozenset({"GMEDA", "GMEDP", "GMAXM", "GMAXL", "DFEV", "DFIN", "PFIN", "FDH", "EDH"})
#: gait2392 muscles in no actuator (PAPER_MUSCLES.md J5).
LEFT_OUT = ("quad_fem", "gem")


@lru_cache(maxsize=None)
def gait2392_json() -> dict:
    """The converted gait2392 muscle file (CC BY 3.0, see data/LICENSE-NOTES.md)."""
    return json.loads(resources.files("model.data").joinpath(SOURCE_FILE).read_text())


@dataclass(frozen=True)
class Member:
    """One gait2392 path inside an actuator.

    actuator: index into ACTUATORS; muscle: gait2392 name with side; part: "whole" |
    "hindfoot" | "toes"; path_points: the JSON records of the points used (in path order);
    joints_crossed: joint names; fmax [N], lopt [m], lts [m] (the WHOLE muscle's; see
    ``member_fibre_tendon`` for parts), alpha0 [rad]; weight: Fmax share in its actuator.
    """

    actuator: int
    muscle: str
    part: str
    path_points: tuple
    joints_crossed: tuple[str, ...]
    fmax: float
    lopt: float
    lts: float
    alpha0: float
    weight: float


def _names() -> tuple[str, ...]:
    legs = [f"{g}_{s}" for s in ("r", "l") for g, _ in LEG_GROUPS]
    return tuple(legs + [f"{g}_{s}" for g, _ in TRUNK_GROUPS for s in ("r", "l")])


#: The 54 actuator names in control order.
ACTUATORS: tuple[str, ...] = _names()


def _split(muscle: dict, part: str) -> tuple[tuple, tuple[str, ...]]:
    """Points and joints of a member: the whole path, or one side of its last calcn point."""
    pts = tuple(muscle["path_points"])
    joints = tuple(muscle["joints_crossed"])
    if part == "whole":
        return pts, joints
    calcn = [i for i, p in enumerate(pts) if p["body"].startswith("calcn")]
    if not calcn or not any(p["body"].startswith("toes") for p in pts):
        raise ValueError(f"{muscle['name']}: a '{part}' part needs points on calcn and toes")
    k = calcn[-1]
    if part == "hindfoot":
        return pts[: k + 1], tuple(j for j in joints if not j.startswith("mtp"))
    if part == "toes":
        return pts[k:], tuple(j for j in joints if j.startswith("mtp"))
    raise ValueError(f"unknown member part {part!r}")


@lru_cache(maxsize=None)
def members() -> tuple[Member, ...]:
    """Every member of every actuator, grouped by actuator in ACTUATORS order."""
    by_name = {m["name"]: m for m in gait2392_json()["muscles"]}
    out: list[Member] = []
    for ai, name in enumerate(ACTUATORS):
        group, side = name.rsplit("_", 1)
        spec = dict(LEG_GROUPS).get(group)
        specs = spec if spec is not None else (dict(TRUNK_GROUPS)[group],)
        recs = []
        for s in specs:
            base, _, part = s.partition(":")
            m = by_name[f"{base}_{side}"]
            pts, joints = _split(m, part or "whole")
            recs.append((m, part or "whole", pts, joints))
        total = sum(m["max_isometric_force"] for m, *_ in recs)
        for m, part, pts, joints in recs:
            out.append(Member(actuator=ai, muscle=m["name"], part=part, path_points=pts, joints_crossed=joints,
                              fmax=float(m["max_isometric_force"]), lopt=float(m["optimal_fiber_length"]),
                              lts=float(m["tendon_slack_length"]),
                              alpha0=float(m["pennation_angle_at_optimal"]),
                              weight=float(m["max_isometric_force"]) / total))
    return tuple(out)


def member_fibre_tendon(default_lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lopt, lts), each (n_members,) m, per member at the default posture q = 0.

    Whole members keep the muscle's own values. The long toe muscles' fibres lie in the shank,
    so the HINDFOOT part keeps lopt and loses the toes part's length from its tendon:
    lts_h = lts - L_toes(0). The TOES part (standing in for the brevis muscles, whose fibres
    lie in the foot) is too short to hold that fibre (ext_dig: 6.3 cm of path for a 10.2 cm
    fibre), so it is the whole muscle scaled to its share s = L_toes(0) / L_whole(0) of the
    path: lopt_t = s lopt, lts_t = s lts. Both parts then sit at the whole muscle's normalised
    fibre length at q = 0, and the two parts' masses sum to (1 + s) x the muscle's.

    default_lengths: (n_members,) m, each member's path length at q = 0 (model.geometry).
    """
    ms = members()
    own = {(m.muscle, m.part): float(default_lengths[i]) for i, m in enumerate(ms)}
    lopt = np.array([m.lopt for m in ms])
    lts = np.array([m.lts for m in ms])
    for i, m in enumerate(ms):
        if m.part == "hindfoot":
            lts[i] = m.lts - own[(m.muscle, "toes")]
        elif m.part == "toes":
            share = own[(m.muscle, "toes")] / (own[(m.muscle, "toes")] + own[(m.muscle, "hindfoot")])
            lopt[i], lts[i] = share * m.lopt, share * m.lts
    if not np.all(lts > 0.0):
        bad = [ms[i].muscle for i in np.flatnonzero(lts <= 0.0)]
        raise ValueError(f"tendon slack <= 0 after the part rule for {bad}")
    return lopt, lts


def lumped(values: np.ndarray) -> np.ndarray:
    """(54,) Fmax-weighted means over each actuator's members of per-member ``values``."""
    ms = members()
    a = np.array([m.actuator for m in ms])
    w = np.array([m.weight for m in ms])
    return np.bincount(a, weights=w * np.asarray(values, dtype=float), minlength=len(ACTUATORS))


__all__ = ["ACTUATORS", "MUSCLE_SET", "Member", "members", "member_fibre_tendon", "lumped", "JUDGMENT",
           "LEG_GROUPS", "TRUNK_GROUPS", "LEFT_OUT", "gait2392_json"]
