"""Generator of data/muscle_geometry.json: polynomial fits of the 54 musculotendon lengths.

    python -m model.geometry_fit            # writes model/data/muscle_geometry.json, prints report

For each muscle, L(q) ~ sum_k w_k prod_v u_v^e_kv over the coordinates it crosses
(``geometry.muscle_coordinates``), u = normalised coordinate (|u| <= 1 over FIT_RANGE_DEG),
total degree <= d. w comes from linear least squares on exact lengths (``geometry.path_length``,
hinge knee) at N_FIT random postures (fixed seed). d is chosen per muscle pair on a holdout part
of the fitting sample; the validation report uses a third, independent sample (N_VAL postures,
its own seed) and the central-difference moment arms of the exact paths.

Deterministic: fixed seeds, fixed sample order, fixed monomial order; same machine, same bits.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import sys
from pathlib import Path

import numpy as np

from model import geometry, kinematics
from model.gait2354 import (COORD_INDEX, MUSCLE_MIRROR, MUSCLES, N_DOF, N_MUSCLES, bodies_json,
                            muscles_json, reference_half_cycle_json)

FORMAT = "gaitopt-muscle-geometry-1"
#: Fitted range of motion [deg] per coordinate (both sides). In the paper's walking solution
#: the knee flexes to 70 deg, hip ad/abduction and back angles stay within ~5 deg, subtalar
#: -7..+15 deg (Anderson & Pandy 2001, Figs. 5-7); the measured half cycle shipped with gaitopt
#: (data/reference_half_cycle.json) has hip flexion -22..+20, hip rotation -18..+1, knee
#: -69..-1, ankle -6..+15, subtalar 5..15, lumbar extension -20..-18 deg. The box adds margin
#: for the optimizer's excursions; knee +5 stays inside gait2354's range (max +10).
FIT_RANGE_DEG = {
    "hip_flexion": (-30.0, 60.0),
    "hip_adduction": (-20.0, 20.0),
    "hip_rotation": (-25.0, 20.0),
    "knee_angle": (-100.0, 5.0),
    "ankle_angle": (-40.0, 30.0),
    "subtalar_angle": (-20.0, 20.0),
    "lumbar_extension": (-35.0, 25.0),
    "lumbar_bending": (-25.0, 25.0),
    "lumbar_rotation": (-25.0, 25.0),
}
#: Walking validation box: per coordinate the measured half cycle's range (both sides pooled)
#: widened by WALK_MARGIN_DEG, clipped to the fitted box (``walking_box``).
WALK_MARGIN_DEG = 5.0
WALK_SEED, N_WALK = 1999, 200
FIT_SEED, N_FIT = 2354, 3000  # fitting sample (last HOLDOUT_FRACTION used to choose the degree)
VAL_SEED, N_VAL = 2001, 600  # independent validation sample
HOLDOUT_FRACTION = 0.2
#: Degree candidates and the length accuracy [m] at which the smallest sufficient one is taken.
MIN_DEGREE = 3
MAX_DEGREE = {1: 7, 2: 6, 3: 6, 4: 5}
DEGREE_TARGET = 0.1e-3
#: Half-width [rad] of the zone around a conditional-point switch that the "smooth" validation
#: numbers exclude (5 deg).
SWITCH_ZONE = np.deg2rad(5.0)
OUTPUT = Path(__file__).resolve().parent / "data" / geometry.GEOMETRY_FILE
#: Knee of the exact reference paths: "hinge" = the simulated body (model/kinematics.py). The
#: sliding gait2354 knee gives up to ~40% larger quadriceps moment arms in flexion
#: (``knee_model_comparison``); set "sliding" to fit OpenSim's muscle geometry instead.
KNEE = geometry.MUSCLE_KNEE


def fit_box() -> tuple[np.ndarray, np.ndarray]:
    """lower, upper (23,) rad of the fitted range; nan for coordinates no muscle crosses."""
    lo, hi = np.full(N_DOF, np.nan), np.full(N_DOF, np.nan)
    for name, i in COORD_INDEX.items():
        base = name[:-2] if name.endswith(("_r", "_l")) else name
        if base in FIT_RANGE_DEG:
            lo[i], hi[i] = np.deg2rad(FIT_RANGE_DEG[base])
    used = sorted({c for cs in geometry.muscle_coordinates() for c in cs})
    if np.isnan(lo[used]).any():
        raise ValueError("a coordinate crossed by a muscle has no FIT_RANGE_DEG entry")
    return lo, hi


def walking_box() -> tuple[np.ndarray, np.ndarray]:
    """lower, upper (23,) rad: range of data/reference_half_cycle.json (left and right pooled)
    widened by WALK_MARGIN_DEG and clipped to ``fit_box``; nan where the fit box is nan."""
    ref = reference_half_cycle_json()["coordinates"]  # degrees
    flo, fhi = fit_box()
    lo, hi = flo.copy(), fhi.copy()
    for name, i in COORD_INDEX.items():
        if np.isnan(flo[i]):
            continue
        base = name[:-2] if name.endswith(("_r", "_l")) else name
        vals = np.concatenate([ref[n] for n in (base + "_r", base + "_l", base) if n in ref])
        lo[i] = max(flo[i], np.deg2rad(vals.min() - WALK_MARGIN_DEG))
        hi[i] = min(fhi[i], np.deg2rad(vals.max() + WALK_MARGIN_DEG))
    return lo, hi


def sample_postures(n: int, seed: int, box=None, arcsine: bool = True) -> np.ndarray:
    """(n, 23) postures in the fitted box (or ``box`` = (lower, upper) (23,) rad): first half
    uniform, second half arcsine-distributed (denser near the box edges, where least-squares
    polynomial errors peak; ``arcsine=False``: all uniform). Other coordinates 0, pelvis_ty at
    its default 0.95 m (lengths do not depend on them)."""
    lo, hi = fit_box() if box is None else box
    m = np.isfinite(lo)
    v = np.random.default_rng(seed).random((n, int(m.sum())))
    u = 2.0 * v - 1.0
    if arcsine:
        u[n // 2:] = np.sin(np.pi * (v[n // 2:] - 0.5))
    Q = np.zeros((n, N_DOF))
    Q[:, COORD_INDEX["pelvis_ty"]] = 0.95
    Q[:, m] = 0.5 * (lo[m] + hi[m]) + 0.5 * (hi[m] - lo[m]) * u
    return Q


def exact_lengths(Q: np.ndarray) -> np.ndarray:
    """(n, 54) m: exact lengths at each posture row of Q (n, 23)."""
    return np.array([geometry.path_length(q, KNEE) for q in Q])


def exponents(nv: int, degree: int) -> list[tuple[int, ...]]:
    """All exponent tuples of nv variables with total degree <= degree, in a fixed order."""
    out = []
    for d in range(degree + 1):
        out += [e for e in sorted(itertools.product(range(d + 1), repeat=nv), reverse=True) if sum(e) == d]
    return out


def _normalised(Q: np.ndarray, coords) -> np.ndarray:
    lo, hi = fit_box()
    c = list(coords)
    return (Q[:, c] - 0.5 * (lo[c] + hi[c])) * (2.0 / (hi[c] - lo[c]))


def _design(U: np.ndarray, E) -> np.ndarray:
    return np.prod(U[:, None, :] ** np.array(E, dtype=np.float64)[None], axis=2)


def fit_muscle(mi: int, Q: np.ndarray, L: np.ndarray, degree: int) -> list[float]:
    """Least-squares coefficients of muscle mi (order of ``exponents``) on samples Q, L[:, mi]."""
    coords = geometry.muscle_coordinates()[mi]
    A = _design(_normalised(Q, coords), exponents(len(coords), degree))
    w, *_ = np.linalg.lstsq(A, L[:, mi], rcond=None)
    return [float(x) for x in w]


def choose_degree(mi: int, Q: np.ndarray, L: np.ndarray) -> int:
    """Smallest degree whose holdout max length error is <= DEGREE_TARGET, else the best one."""
    coords = geometry.muscle_coordinates()[mi]
    n_fit = int(round(len(Q) * (1.0 - HOLDOUT_FRACTION)))
    U = _normalised(Q, coords)
    best = (np.inf, MIN_DEGREE)
    for d in range(MIN_DEGREE, MAX_DEGREE[len(coords)] + 1):
        E = exponents(len(coords), d)
        w, *_ = np.linalg.lstsq(_design(U[:n_fit], E), L[:n_fit, mi], rcond=None)
        err = float(np.abs(_design(U[n_fit:], E) @ w - L[n_fit:, mi]).max())
        if err <= DEGREE_TARGET:
            return d
        best = min(best, (err, d))
    return best[1]


def settings() -> dict:
    return {"fit_range_deg": FIT_RANGE_DEG, "fit_seed": FIT_SEED, "n_fit": N_FIT,
            "val_seed": VAL_SEED, "n_val": N_VAL, "walk_margin_deg": WALK_MARGIN_DEG,
            "walk_seed": WALK_SEED, "n_walk": N_WALK, "holdout_fraction": HOLDOUT_FRACTION,
            "min_degree": MIN_DEGREE, "max_degree": {str(k): v for k, v in MAX_DEGREE.items()},
            "degree_target_m": DEGREE_TARGET, "switch_zone_rad": float(SWITCH_ZONE),
            "knee": KNEE, "knee_ref_angle": kinematics.KNEE_REF_ANGLE,
            "knee_offset": [float(x) for x in kinematics.knee_offset()]}


def inputs_sha256() -> str:
    """Hash of everything the fit and its report depend on: model JSONs, settings, reference."""
    blob = json.dumps([muscles_json(), bodies_json(), settings(), reference_half_cycle_json()], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def fit_all(muscles=None) -> list[dict]:
    """Fit records for muscle indices ``muscles`` (default all 54), in that order."""
    Q = sample_postures(N_FIT, FIT_SEED)
    L = exact_lengths(Q)
    idx = range(N_MUSCLES) if muscles is None else muscles
    # one degree per left/right pair (chosen on the right/first member) keeps blocks alike
    degree = {}
    for mi in idx:
        key = min(mi, int(MUSCLE_MIRROR[mi]))
        if key not in degree:
            degree[key] = choose_degree(key, Q, L)
    fits = []
    for mi in idx:
        coords = geometry.muscle_coordinates()[mi]
        key = min(mi, int(MUSCLE_MIRROR[mi]))
        d = degree[key]
        E = exponents(len(coords), d)
        w = fit_muscle(key, Q, L, d)
        if key != mi:
            w = mirrored_coefficients(key, mi, E, w)
        fits.append({"name": MUSCLES[mi], "coords": list(coords), "degree": d,
                     "exponents": [list(e) for e in E], "coefficients": w})
    return fits


def mirrored_coefficients(key: int, mi: int, E, w) -> list[float]:
    """Coefficients of muscle mi as the exact mirror image of muscle ``key``'s fit.

    By the model's bilateral symmetry L_mi(q) = L_key(M q) (M: model.symmetry mirror). The fit
    box is symmetric about 0 in every coordinate whose mirror sign is -1 (lumbar bending and
    rotation), so in normalised coordinates a sign flip of q flips u, and a monomial's
    coefficient picks up prod(sign_k ** e_k). The left and right muscles are then mirror images
    bit for bit (fitting them separately left asymmetries of ~0.1 mm that a mirrored-controls
    rollout amplified to 1e-3 rad in 0.15 s)."""
    from .symmetry import COORD_MIRROR_INDEX, COORD_MIRROR_SIGN
    ck, cm = geometry.muscle_coordinates()[key], geometry.muscle_coordinates()[mi]
    if [int(COORD_MIRROR_INDEX[c]) for c in cm] != list(ck):
        raise ValueError(f"{MUSCLES[mi]} does not cross the mirror coordinates of {MUSCLES[key]}")
    lo, hi = fit_box()
    sign = COORD_MIRROR_SIGN[list(cm)]
    for c, sg in zip(cm, sign):
        if sg < 0 and abs(lo[c] + hi[c]) > 1e-15:
            raise ValueError(f"fit box of {c} must be symmetric about 0 to mirror {MUSCLES[key]}")
    return [float(wi * np.prod(sign ** np.array(e))) for wi, e in zip(w, E)]


def validate(model: geometry.MuscleGeometry) -> dict:
    """Per-muscle worst errors [mm] of fitted vs exact: over N_VAL fresh postures in the fitted
    box, all and excluding the switching zones, and over N_WALK postures in ``walking_box``;
    also the largest exact length jump at each switch [mm]."""
    dl, dr, zone = _errors(model, sample_postures(N_VAL, VAL_SEED))
    wl, wr, _ = _errors(model, sample_postures(N_WALK, WALK_SEED, walking_box(), arcsine=False))
    smooth = np.where(zone, 0.0, 1.0)
    out = {}
    for mi, name in enumerate(MUSCLES):
        out[name] = {"length_mm": 1e3 * dl[:, mi].max(), "moment_arm_mm": 1e3 * dr[:, mi].max(),
                     "length_mm_smooth": 1e3 * (dl[:, mi] * smooth[:, mi]).max(),
                     "moment_arm_mm_smooth": 1e3 * (dr[:, mi] * smooth[:, mi]).max(),
                     "length_rms_mm": 1e3 * float(np.sqrt(np.mean(dl[:, mi] ** 2))),
                     "length_mm_walking": 1e3 * wl[:, mi].max(),
                     "moment_arm_mm_walking": 1e3 * wr[:, mi].max()}
    for name, jump in switch_jumps().items():
        out[name]["switch_jump_mm"] = jump
    return {k: {kk: round(float(vv), 4) for kk, vv in v.items()} for k, v in out.items()}


def _errors(model: geometry.MuscleGeometry, Q: np.ndarray):
    """|fitted - exact| lengths (n, 54) m, worst moment arm per muscle (n, 54) m, and whether
    each posture is within SWITCH_ZONE of a switch of that muscle (n, 54)."""
    used = sorted({c for cs in geometry.muscle_coordinates() for c in cs})
    dl, dr = np.zeros((len(Q), N_MUSCLES)), np.zeros((len(Q), N_MUSCLES))
    zone = np.zeros((len(Q), N_MUSCLES), dtype=bool)
    for n, q in enumerate(Q):
        lf, rf = model.evaluate(q)
        dl[n] = np.abs(lf - geometry.path_length(q, KNEE))
        dr[n] = np.abs(rf - geometry.moment_arms_numeric(q, coords=used, knee=KNEE)).max(axis=1)
        zone[n] = geometry.switching_distance(q) < SWITCH_ZONE
    return dl, dr, zone


def switch_jumps(n: int = 40) -> dict[str, float]:
    """Largest |L(switch + 2e-5) - L(switch - 2e-5)| [mm] over n postures, per muscle with a
    conditional point whose switch lies inside the fitted box (the exact length is discontinuous
    there: the conditional point is not on the line of its neighbours at the switch)."""
    t = geometry.path_tables()
    lo, hi = fit_box()
    Q = sample_postures(n, VAL_SEED + 1)
    out: dict[str, float] = {}
    for k in np.flatnonzero(t.cond >= 0):
        c, mi = int(t.cond[k]), int(t.point_muscle[k])
        for edge in (t.lo[k], t.hi[k]):
            s = float(edge)  # the switch (range end widened by CONDITIONAL_TOLERANCE)
            if not lo[c] < s < hi[c]:
                continue
            jumps = []
            for q in Q:
                a, b = q.copy(), q.copy()
                a[c], b[c] = s - 2e-5, s + 2e-5
                jumps.append(abs(geometry.path_length(a, KNEE)[mi] - geometry.path_length(b, KNEE)[mi]))
            out[MUSCLES[mi]] = max(out.get(MUSCLES[mi], 0.0), 1e3 * max(jumps))
    return out


def knee_model_comparison(angles=(0.0, -0.35, -1.05)) -> dict[str, list]:
    """Knee moment arms [mm] of the right knee muscles, hinge vs sliding (OpenSim) knee, at the
    given knee angles [rad], other coordinates 0: {muscle: [[angle, hinge, sliding], ...]}."""
    k = COORD_INDEX["knee_angle_r"]
    out: dict[str, list] = {}
    for a in angles:
        q = np.zeros(N_DOF)
        q[k] = a
        rh = geometry.moment_arms_numeric(q, coords=[k], knee="hinge")[:, k]
        rs = geometry.moment_arms_numeric(q, coords=[k], knee="sliding")[:, k]
        for mi in range(N_MUSCLES):
            if MUSCLES[mi].endswith("_r") and k in geometry.muscle_coordinates()[mi]:
                out.setdefault(MUSCLES[mi], []).append([a, round(1e3 * rh[mi], 2), round(1e3 * rs[mi], 2)])
    return out


def build() -> dict:
    lo, hi = fit_box()
    d = {"format": FORMAT, "inputs_sha256": inputs_sha256(), "settings": settings(),
         "convention": "L [m] = sum_k coefficients[k] * prod_v u_v**exponents[k][v], "
                       "u_v = (q[coords[v]] - (lower+upper)/2) * 2/(upper-lower); "
                       "moment arm = -dL/dq [m/rad]",
         "muscles": list(MUSCLES),
         "lower": [None if np.isnan(x) else float(x) for x in lo],
         "upper": [None if np.isnan(x) else float(x) for x in hi],
         "fits": fit_all()}
    val = validate(geometry.MuscleGeometry.from_dict(d))
    worst = lambda key, names=MUSCLES: max(val[n][key] for n in names)  # noqa: E731
    d["summary"] = {
        "worst_length_mm": worst("length_mm"), "worst_moment_arm_mm": worst("moment_arm_mm"),
        "worst_length_mm_smooth": worst("length_mm_smooth"),
        "worst_moment_arm_mm_smooth": worst("moment_arm_mm_smooth"),
        "worst_length_mm_walking": worst("length_mm_walking"),
        "worst_moment_arm_mm_walking": worst("moment_arm_mm_walking"),
        "n_monomials": sum(len(f["exponents"]) for f in d["fits"])}
    d["validation"] = val
    d["knee_moment_arms_hinge_vs_sliding_mm"] = knee_model_comparison()
    return d


def report(d: dict) -> str:
    lines = [f"{'muscle':13s} deg  L_max  L_rms  r_max | smooth: L_max r_max | walking: L_max r_max | jump [mm]"]
    for f in d["fits"]:
        v = d["validation"][f["name"]]
        lines.append(f"{f['name']:13s} {f['degree']:3d} {v['length_mm']:6.2f} {v['length_rms_mm']:6.3f} "
                     f"{v['moment_arm_mm']:6.2f} |        {v['length_mm_smooth']:6.2f} "
                     f"{v['moment_arm_mm_smooth']:5.2f} |          {v['length_mm_walking']:5.2f} "
                     f"{v['moment_arm_mm_walking']:5.2f} | {v.get('switch_jump_mm', 0.0):5.2f}")
    lines.append(json.dumps(d["summary"]))
    return "\n".join(lines)


def main(argv=None) -> int:
    d = build()
    OUTPUT.write_text(json.dumps(d, indent=1) + "\n")
    print(report(d))
    print(f"wrote {OUTPUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
