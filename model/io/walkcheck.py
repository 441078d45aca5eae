"""Does a simulated half cycle walk? Issue 8's "It walks" criteria, from a recorded Trajectory.

* no fall: pelvis height (pelvis_ty) above FALL_M = 0.80 m throughout;
* no flight phase: at every sample at least one foot carries more than FLIGHT_BW = 0.02 body
  weights (20 N loads a contact spring to ~1 mm, model.contact: "touching", not "standing");
* walking's two humps: over the stance of the right foot in the full cycle (the half cycle and
  its mirror, model.io.opensim_export.full_cycle) the vertical force, smoothed over 10 ms, has
  a peak in each half of stance of at least HUMP_BW = 1.0 body weight and a trough between them
  at least TROUGH_DIP_BW = 0.05 body weights below the lower peak;
* speed: forward displacement of the centre of mass / duration in SPEED_M_S = [1.1, 1.6] m/s
  (the paper's 1.36 inside);
* sagittal kinematics: hip flexion, knee and ankle angles of both legs within RMS_DEG = 10 deg
  RMS of the measured half cycle (model/data/reference_half_cycle.json), time-normalised
  (phase t / T against the file's phase).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..gait2354 import GRAVITY, reference_half_cycle_json
from ..trajectory import Trajectory
from .opensim_export import full_cycle, half_cycle_duration
from .report import body_mass

FALL_M = 0.80
FLIGHT_BW = 0.02
HUMP_BW = 1.0
TROUGH_DIP_BW = 0.05
SPEED_M_S = (1.1, 1.6)
RMS_DEG = 10.0
SMOOTH_S = 0.010
SAGITTAL = ("hip_flexion_r", "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l", "ankle_angle_l")


@dataclass(frozen=True)
class Criterion:
    name: str
    ok: bool
    value: float
    limit: str
    detail: str = ""


@dataclass(frozen=True)
class WalkCheck:
    criteria: tuple[Criterion, ...]

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.criteria)

    def to_json(self) -> dict:
        return {"walks": self.ok, "criteria": [{"name": c.name, "ok": c.ok, "value": c.value, "limit": c.limit,
                                                 "detail": c.detail} for c in self.criteria]}

    def summary(self) -> str:
        head = "walks: every criterion met" if self.ok else "DOES NOT WALK by: " + ", ".join(
            c.name for c in self.criteria if not c.ok)
        return head + "; " + "; ".join(f"{c.name} {c.value:.3g} ({c.limit}){' ' + c.detail if c.detail else ''}"
                                      for c in self.criteria)


def _smooth(f: np.ndarray, dt: float) -> np.ndarray:
    k = max(1, int(round(SMOOTH_S / dt)))
    return np.convolve(np.concatenate([f[-k:], f, f[:k]]), np.ones(k) / k, mode="same")[k:-k]


def stance_humps(fy: np.ndarray, dt: float, bw: float) -> tuple[float, float, float]:
    """(first peak, trough, second peak) in body weights of one foot's vertical force fy (N)
    over a whole, periodic cycle: its longest stretch above FLIGHT_BW is the stance, halved in
    time; the trough is the lowest point between the two peaks. NaNs without a stance."""
    f = _smooth(np.asarray(fy, dtype=np.float64), dt) / bw
    start = int(np.argmin(f))  # in swing: roll the periodic cycle so that stance is contiguous
    f = np.roll(f, -start)
    on = f > FLIGHT_BW
    best, run, best_end = 0, 0, 0
    for i, v in enumerate(on):
        run = run + 1 if v else 0
        if run > best:
            best, best_end = run, i
    if best < 4:
        return float("nan"), float("nan"), float("nan")
    s = f[best_end - best + 1:best_end + 1]
    h = len(s) // 2
    i1, i2 = int(np.argmax(s[:h])), h + int(np.argmax(s[h:]))
    return float(s[i1]), float(np.min(s[i1:i2 + 1])), float(s[i2])


def walk_check(half: Trajectory) -> WalkCheck:
    """The criteria above for a half cycle from left toe-off (recorded, e.g. GaitProblem.simulate)."""
    names = half.coordinate_names
    T, _ = half_cycle_duration(half)
    mass = body_mass(half)
    bw = mass * GRAVITY
    out = []
    low = float(np.min(half.q[:, names.index("pelvis_ty")]))
    out.append(Criterion("pelvis_height_min_m", low > FALL_M, low, f"> {FALL_M:g} m"))
    feet = half.grf[:, :, 1] / bw
    carried = float(np.min(np.max(feet, axis=1)))
    out.append(Criterion("flight_min_load_bw", carried > FLIGHT_BW, carried, f"> {FLIGHT_BW:g} BW on some foot at every sample"))
    full = full_cycle(half)
    dt = float(np.median(np.diff(full.t)))
    p1, tr, p2 = stance_humps(full.grf[:, 0, 1], dt, bw)
    humps = bool(np.isfinite(p1) and min(p1, p2) >= HUMP_BW and tr <= min(p1, p2) - TROUGH_DIP_BW)
    out.append(Criterion("grf_humps_min_bw", humps, float(min(p1, p2)), f">= {HUMP_BW:g} BW each, trough {TROUGH_DIP_BW:g} BW below",
                         f"peaks {p1:.3f} / {p2:.3f} BW, trough {tr:.3f} BW"))
    # over the recorded span: a recording's last sample may stand one step before t0 + T
    speed = float(half.com[-1, 0] - half.com[0, 0]) / float(half.t[-1] - half.t[0])
    out.append(Criterion("speed_m_s", SPEED_M_S[0] <= speed <= SPEED_M_S[1], speed, f"in [{SPEED_M_S[0]:g}, {SPEED_M_S[1]:g}] m/s"))
    ref = reference_half_cycle_json()
    phase = (half.t - half.t[0]) / T
    rms = {}
    for c in SAGITTAL:
        r = np.interp(phase, np.asarray(ref["phase"], float), np.asarray(ref["coordinates"][c], float))
        rms[c] = float(np.sqrt(np.mean((np.degrees(half.q[:, names.index(c)]) - r) ** 2)))
    worst = max(rms, key=rms.get)
    out.append(Criterion("sagittal_rms_deg_max", rms[worst] <= RMS_DEG, rms[worst], f"<= {RMS_DEG:g} deg RMS each",
                         ", ".join(f"{k} {v:.1f}" for k, v in rms.items())))
    return WalkCheck(tuple(out))


__all__ = ["WalkCheck", "Criterion", "walk_check", "stance_humps"]
