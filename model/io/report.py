"""The paper-style report: Figs. 4-9 (joint angles, ground reaction forces, excitations over a
full gait cycle) and Table 1 (metabolic energy by term), from a simulated half cycle.

Full cycle: the half cycle (left toe-off -> right toe-off) plus its mirror (see
model/io/opensim_export.py). Percent of cycle has 0 % at RIGHT heel strike, found as the rising
crossing of the right vertical ground force through 5 % of body weight that follows the
longest unloaded stretch (the swing), interpolated between samples. If no crossing exists the
fallback shift puts left toe-off (the start of the simulation) at 12 % of the cycle, the usual
normative opposite toe-off (Perry, Gait Analysis, 1992: double support 0-12 %, toe-off ~62 %);
the measured reference half cycle, which has no forces, is always placed that way.
Model curves are black; comparison data are grey (band = mean +/- SD). The default comparison
for joint angles is data/reference_half_cycle.json (mirrored into a full cycle) with a NOMINAL
SD of 5 deg, since the file has none.
"""
from __future__ import annotations

import csv
import os
from dataclasses import dataclass

import numpy as np

from model import gait2354
from model.gait2354 import GRAVITY
from model.symmetry import coordinate_mirror
from model.trajectory import METABOLIC_TERMS, Trajectory

from .opensim_export import end_gap, full_cycle, half_cycle_duration

HS_THRESHOLD_BW = 0.05  # fraction of body weight for heel strike detection
FALLBACK_OTO_PERCENT = 12.0  # left toe-off in % of cycle when no heel strike is found
REFERENCE_SD_DEG = 5.0  # nominal band half-width for the reference angles

#: Paper Table 1 (full cycle; 1.52 m in 1.12 s, 71.005 kg), keyed by term then unit.
PAPER_TABLE1 = {
    "basal": (120, 107, 79, 1.1, 1.5), "activation": (77, 70, 50, 0.7, 1.0),
    "maintenance": (122, 109, 80, 1.1, 1.5), "shortening": (42, 38, 27, 0.4, 0.5),
    "work": (166, 148, 109, 1.5, 2.1), "total": (527, 472, 345, 4.8, 6.6)}
UNITS = ("J", "J/s", "J/m", "J/(kg m)", "J/(kg s)")
TERMS = (*METABOLIC_TERMS, "total")
#: extra Table 1 rows below the paper's (which reports only the net work)
SPLIT_TERMS = ("work_positive", "work_negative")

#: Fig. 9 panels: the paper's actuators (Fig. 2 abbreviations), right side; trunk first, then
#: the 24 leg actuators in the caption's order (model.actuators). The 27 panels are the model's
#: own actuators, so each can be put beside the paper's panel of the same name.
def _fig9_groups() -> tuple[tuple[str, tuple[str, ...]], ...]:
    from model.actuators import LEG_GROUPS, TRUNK_GROUPS
    return tuple((g, (f"{g}_r",)) for g, _ in TRUNK_GROUPS) + tuple((g, (f"{g}_r",)) for g, _ in LEG_GROUPS)


FIG9_GROUPS = _fig9_groups()

ANGLE_FIGS = (
    ("fig4_pelvis.png", "Fig. 4 Pelvis", (("pelvis_list", "List (right +)"),
                                         ("pelvis_rotation", "Transverse rotation (left +)"),
                                         ("pelvis_tilt", "Tilt (posterior +)"))),
    ("fig5_back.png", "Fig. 5 Back", (("lumbar_extension", "Flexion-Extension (extension +)"),
                                     ("lumbar_bending", "Lateral bending (right +)"),
                                     ("lumbar_rotation", "Axial rotation (left +)"))),
    ("fig6_hip.png", "Fig. 6 Right hip", (("hip_flexion_r", "Flexion (+)"),
                                         ("hip_adduction_r", "Adduction (+)"),
                                         ("hip_rotation_r", "Internal rotation (+)"))),
    ("fig7_knee_ankle.png", "Fig. 7 Right knee, ankle, subtalar",
     (("knee_angle_r", "Knee extension (+)"), ("ankle_angle_r", "Ankle dorsiflexion (+)"),
      ("subtalar_angle_r", "Subtalar inversion (+)"))))
GRF_PANELS = (("ground_force_vy", 1, "Vertical"), ("ground_force_vx", 0, "Fore-aft (anterior +)"),
              ("ground_force_vz", 2, "Medio-lateral (lateral +)"))


# ----------------------------------------------------------------------------- cycle phase
def _crossing_time(t: np.ndarray, f: np.ndarray, thr: float) -> float | None:
    """Time of the rising crossing of f through thr after the longest stretch below thr
    (cyclic); None if f never rises through thr."""
    n = len(f)
    below = f < thr
    best, best_run = None, -1
    for i in range(n):
        j = (i - 1) % n
        if below[j] and not below[i]:
            run, k = 0, j
            while below[k] and run < n:
                run, k = run + 1, (k - 1) % n
            if run > best_run:
                best, best_run = i, run
    if best is None or best == 0:
        return None if best is None else float(t[0])
    a, b = f[best - 1], f[best]
    return float(t[best - 1] + (thr - a) / (b - a) * (t[best] - t[best - 1]))


@dataclass(frozen=True)
class Cycle:
    """A full cycle reordered to start at right heel strike.

    percent: (M,) non-decreasing, 0..100; order: (M,) indices into the full-cycle arrays;
    events: percent of OTO (left toe-off), OHS (left heel strike), TO (right toe-off);
    method: how heel strike was found.
    """

    full: Trajectory
    percent: np.ndarray
    order: np.ndarray
    events: dict
    method: str
    mass_kg: float


def body_mass(traj: Trajectory) -> float:
    """kg: metadata body_mass_kg (or mass_kg) if present, else gait2354.TOTAL_MASS."""
    for k in ("body_mass_kg", "mass_kg", "total_mass_kg"):
        if k in traj.metadata:
            return float(traj.metadata[k])
    return gait2354.TOTAL_MASS


def cycle_of(half: Trajectory) -> Cycle:
    """Mirror into a full cycle and express it in percent from right heel strike."""
    mass = body_mass(half)
    full = full_cycle(half)
    t = full.t
    t0 = float(half.t[0])
    period = 2.0 * half_cycle_duration(half)[0]
    thr = HS_THRESHOLD_BW * mass * GRAVITY
    ths = _crossing_time(t, full.grf[:, 0, 1], thr)
    if ths is None:
        ths = t0 - FALLBACK_OTO_PERCENT / 100.0 * period
        method = f"no heel strike found: left toe-off placed at {FALLBACK_OTO_PERCENT} %"
    else:
        method = f"right vertical GRF rising through {HS_THRESHOLD_BW:g} BW"
    after = np.nonzero(t >= ths)[0]
    before = np.nonzero(t < ths)[0]
    order = np.concatenate([after, before])
    tt = np.concatenate([t[after], t[before] + period])
    percent = (tt - ths) / period * 100.0
    pct = lambda te: float(((te - ths) % period) / period * 100.0)
    events = {"OTO": pct(t0), "TO": pct(t0 + period / 2)}
    ohs = _crossing_time(t, full.grf[:, 1, 1], thr)
    if ohs is not None:
        events["OHS"] = pct(ohs)
    return Cycle(full, percent, order, events, method, mass)


def reference_cycle() -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The measured reference half cycle mirrored into a full cycle, in percent (left toe-off at
    FALLBACK_OTO_PERCENT); values in deg/m as in the file. Returns (percent, name -> values)."""
    ref = gait2354.reference_half_cycle_json()
    names = gait2354.COORDINATES
    phase = np.asarray(ref["phase"], dtype=float)
    v = np.column_stack([np.asarray(ref["coordinates"][n], dtype=float) for n in names])
    perm, sign = coordinate_mirror(names)
    pc = np.concatenate([FALLBACK_OTO_PERCENT + 50.0 * phase,
                         FALLBACK_OTO_PERCENT + 50.0 + 50.0 * phase]) % 100.0
    vals = np.concatenate([v, v[:, perm] * sign])
    # cyclic padding so the band reaches both edges of the 0..100 % axis
    pc = np.concatenate([pc - 100.0, pc, pc + 100.0])
    vals = np.concatenate([vals, vals, vals])
    keep = (pc >= -10.0) & (pc <= 110.0)
    pc, vals = pc[keep], vals[keep]
    o = np.argsort(pc, kind="stable")
    return pc[o], {n: vals[o, j] for j, n in enumerate(names)}


def load_compare_csv(path: str) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """name -> (percent, mean, sd or None) from a CSV with a 'percent' column; a column
    '<name>_sd' gives that column's SD. Angles in deg, forces in N, excitations 0..1."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "percent" not in rows[0]:
        raise ValueError(f"{path}: comparison CSV needs a header with a 'percent' column")
    pc = np.array([float(r["percent"]) for r in rows])
    out = {}
    for name in rows[0]:
        if name == "percent" or name.endswith("_sd"):
            continue
        mean = np.array([float(r[name]) for r in rows])
        sd = (np.array([float(r[name + "_sd"]) for r in rows])
              if name + "_sd" in rows[0] else None)
        out[name] = (pc, mean, sd)
    return out


# ----------------------------------------------------------------------------- Table 1
@dataclass(frozen=True)
class EnergyTable:
    """Metabolic energy over a full cycle (2 x the half cycle, as the paper's Table 1).

    joules: (6,) J in TERMS order; values: (6, 5) in UNITS order. work_split: (2,) J, positive
    and negative muscle work (their sum is the work row, which is what the cost uses), from
    the recording's metadata (the recorded rates hold only the net work); None if not recorded.
    """

    joules: np.ndarray
    duration_s: float
    distance_m: float
    mass_kg: float
    work_split: np.ndarray | None = None

    @property
    def split_values(self) -> np.ndarray | None:
        """(2, 5) work_positive, work_negative in UNITS order, or None."""
        if self.work_split is None:
            return None
        j = np.asarray(self.work_split, float)
        d, x, m = self.duration_s, self.distance_m, self.mass_kg
        return np.column_stack([j, j / d, j / x, j / (m * x), j / (m * d)])

    @property
    def values(self) -> np.ndarray:
        j = self.joules
        d, x, m = self.duration_s, self.distance_m, self.mass_kg
        return np.column_stack([j, j / d, j / x, j / (m * x), j / (m * d)])


def energy_table(half: Trajectory, mass_kg: float | None = None) -> EnergyTable:
    """Integrate each metabolic rate over the half cycle and double it; duration and COM
    forward distance doubled likewise.

    Integration: each sample's rate holds until the next sample and the last one until
    t0 + T (left rectangles), which is exactly how the rollout accumulates energy from its
    start-of-step samples; a sample recorded at t0 + T itself gets no weight. The COM at
    t0 + T, if not recorded, is the last sample extrapolated with its velocity.
    """
    T, gap, _ = end_gap(half)
    widths = np.diff(np.append(half.t, half.t[0] + T))
    e = 2.0 * (half.metabolic_rate * widths[:, None]).sum(axis=0)
    joules = np.append(e, e.sum())
    duration = 2.0 * T
    distance = 2.0 * float(half.com[-1, 0] + half.com_velocity[-1, 0] * gap - half.com[0, 0])
    split = None
    keys = ("metabolic_work_positive_J", "metabolic_work_negative_J")
    if all(k in half.metadata for k in keys):  # J per half cycle (model.problem.simulate)
        split = 2.0 * np.array([float(half.metadata[k]) for k in keys])
    return EnergyTable(joules, duration, distance,
                       body_mass(half) if mass_kg is None else float(mass_kg), split)


def write_table1(table: EnergyTable, outdir: str) -> tuple[str, str, str]:
    """table1.csv and table1.md (model beside the paper); returns (csv, md, printable text)."""
    keys = ("J", "J_per_s", "J_per_m", "J_per_kg_m", "J_per_kg_s")
    csv_path, md_path = os.path.join(outdir, "table1.csv"), os.path.join(outdir, "table1.md")
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["term", *keys, *("paper_" + k for k in keys)])
        for i, term in enumerate(TERMS):
            w.writerow([term, *(repr(float(v)) for v in table.values[i]),
                        *(repr(float(v)) for v in PAPER_TABLE1[term])])
        if table.split_values is not None:  # the paper reports only the net work
            for term, row in zip(SPLIT_TERMS, table.split_values):
                w.writerow([term, *(repr(float(v)) for v in row), *("",) * len(keys)])
    speed = table.distance_m / table.duration_s
    head = (f"Table 1: metabolic energy over one full cycle (2 x the simulated half cycle). "
            f"Model: {table.distance_m:.3f} m in {table.duration_s:.3f} s "
            f"({speed:.2f} m/s), {table.mass_kg:.3f} kg. Paper: 1.52 m in 1.12 s (1.36 m/s), "
            f"71.005 kg. Cells: model (paper).")
    lines = [head, "", "| term | " + " | ".join(UNITS) + " |",
             "|---|" + "---|" * len(UNITS)]
    for i, term in enumerate(TERMS):
        cells = [f"{table.values[i, k]:.4g} ({PAPER_TABLE1[term][k]:g})" for k in range(5)]
        lines.append(f"| {term} | " + " | ".join(cells) + " |")
    if table.split_values is not None:
        for term, row in zip(SPLIT_TERMS, table.split_values):
            lines.append(f"| {term} | " + " | ".join(f"{v:.4g} (-)" for v in row) + " |")
        lines += ["", "work = work_positive + work_negative (muscle fibres, net); the cost uses the "
                  "net work, and each muscle's total rate is kept >= 0 (model.metabolics)."]
    else:
        lines += ["", "work_positive / work_negative: not in this recording's metadata."]
    text = "\n".join(lines) + "\n"
    with open(md_path, "w") as f:
        f.write(text)
    return csv_path, md_path, text


# ----------------------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _events(ax, events: dict, top: bool = True) -> None:
    """Dotted lines at the gait events, labelled above the axes (or inside, at the bottom)."""
    for name, p in events.items():
        ax.axvline(p, color="0.6", lw=0.6, ls=":")
        ax.text(p, 1.0 if top else 0.02, name, transform=ax.get_xaxis_transform(), fontsize=6,
                ha="center", va="bottom", color="0.4")


def _band(ax, comp, label: str) -> None:
    pc, mean, sd = comp
    o = np.argsort(pc, kind="stable")
    if sd is None:
        ax.plot(pc[o], mean[o], color="0.65", lw=3, label=label, zorder=1)
    else:
        ax.fill_between(pc[o], (mean - sd)[o], (mean + sd)[o], color="0.8", lw=0, label=label,
                        zorder=1)


def _line(ax, pc: np.ndarray, y: np.ndarray, **kw) -> None:
    """Plot y(pc), broken where samples are missing (a gap > 3 median spacings), so a partial
    recording is not drawn as straight lines across what was never simulated."""
    d = np.diff(pc)
    if len(d):
        gaps = np.flatnonzero(d > 3.0 * np.median(d)) + 1
        pc = np.insert(pc, gaps, np.nan)
        y = np.insert(np.asarray(y, dtype=float), gaps, np.nan)
    ax.plot(pc, y, **kw)


def _finish(fig, ax_last, path: str) -> None:
    ax_last.set_xlabel("% of gait cycle (0 = right heel strike)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)


def make_report(half: Trajectory, outdir: str, compare_csv: str | None = None) -> dict:
    """Write fig4..fig9 PNGs, table1.csv/md and terminal_constraints.json into outdir. Returns
    {"files", "table", "table_text", "cycle", "terminal"}. When the terminal constraints are
    not met, every figure title and table1.md say so (the full cycle is then not a gait cycle)."""
    from .terminal_check import from_trajectory, write_check

    plt = _plt()
    os.makedirs(outdir, exist_ok=True)
    chk = from_trajectory(half)
    # A figure of a non-periodic half cycle looks like a gait cycle; its title must not let it.
    warn = "" if chk.met else (f"\nNOT PERIODIC: {len(chk.violated())}/{len(chk.rows)} terminal "
                               f"constraints unmet\nworst {chk.rows[0].name} "
                               f"{chk.rows[0].value:+.3g} {chk.rows[0].unit}")
    cyc = cycle_of(half)
    full, o, pc = cyc.full, cyc.order, cyc.percent
    comp = load_compare_csv(compare_csv) if compare_csv else {}
    ref_pc, ref = reference_cycle()
    files = []
    cidx = {n: i for i, n in enumerate(full.coordinate_names)}
    for fname, title, panels in ANGLE_FIGS:
        fig, axes = plt.subplots(3, 1, figsize=(5.5, 7.5), sharex=True)
        for ax, (name, label) in zip(axes, panels):
            if name in comp:
                _band(ax, comp[name], f"comparison ({os.path.basename(compare_csv)})")
            else:
                _band(ax, (ref_pc, ref[name], np.full_like(ref[name], REFERENCE_SD_DEG)),
                      f"reference half cycle, mirrored (nominal SD {REFERENCE_SD_DEG:g} deg)")
            _line(ax, pc, np.rad2deg(full.q[o, cidx[name]]), color="k", lw=1.2, label="model",
                  zorder=2)
            ax.set_ylabel(f"{label}\n{name} [deg]", fontsize=8)
            ax.set_xlim(0, 100)
            _events(ax, cyc.events)
            ax.legend(fontsize=6, loc="best")
        fig.suptitle(title + warn, fontsize=10)
        _finish(fig, axes[-1], os.path.join(outdir, fname))
        files.append(os.path.join(outdir, fname))
    bw = cyc.mass_kg * GRAVITY
    fig, axes = plt.subplots(3, 1, figsize=(5.5, 7.5), sharex=True)
    for ax, (name, k, label) in zip(axes, GRF_PANELS):
        if name in comp:
            p, m, sd = comp[name]
            _band(ax, (p, m / bw, None if sd is None else sd / bw), "comparison")
        _line(ax, pc, full.grf[o, 0, k] / bw, color="k", lw=1.2, label="model (right foot)")
        ax.set_ylabel(f"{label}\n[body weights]", fontsize=8)
        ax.set_xlim(0, 100)
        _events(ax, cyc.events)
    axes[0].legend(fontsize=6)
    fig.suptitle(f"Fig. 8 Ground reaction force, right foot (1 BW = {bw:.0f} N)" + warn, fontsize=10)
    _finish(fig, axes[-1], os.path.join(outdir, "fig8_grf.png"))
    files.append(os.path.join(outdir, "fig8_grf.png"))
    midx = {n: i for i, n in enumerate(full.muscle_names)}
    fig, axes = plt.subplots(6, 5, figsize=(11, 10.5), sharex=True, sharey=True)
    for ax in axes.flat[len(FIG9_GROUPS):]:
        ax.axis("off")
    for ax, (group, muscles) in zip(axes.flat, FIG9_GROUPS):
        for k, mname in enumerate(muscles):
            if mname in comp:
                _band(ax, comp[mname], "comparison")
            if mname in midx:
                _line(ax, pc, full.excitation[o, midx[mname]], color="k",
                      ls=("-", "--")[k % 2], lw=1.0, label=mname)
        ax.set_title(group, fontsize=7)
        ax.set_ylim(0, 1)
        ax.set_xlim(0, 100)
        ax.tick_params(labelsize=6)
        _events(ax, cyc.events, top=False)
    fig.suptitle("Fig. 9 Muscle excitations, right side (0..1), the paper's 54 actuators" + warn,
                 fontsize=9)
    fig.supxlabel("% of gait cycle (0 = right heel strike)", fontsize=8)
    fig.tight_layout()
    path = os.path.join(outdir, "fig9_excitations.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    files.append(path)
    table = energy_table(half, cyc.mass_kg)
    csv_path, md_path, text = write_table1(table, outdir)
    if not chk.met:
        text += "\n" + chk.summary() + "\n"
        with open(md_path, "a") as f:
            f.write("\n" + chk.summary() + "\n")
    files += [csv_path, md_path, write_check(chk, outdir)]
    return {"files": files, "table": table, "table_text": text, "cycle": cyc, "terminal": chk}
