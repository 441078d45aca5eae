"""model/io/report: figures exist, Table 1 numbers, heel-strike alignment, reference mirroring."""
from __future__ import annotations

import csv
from dataclasses import replace

import numpy as np
import pytest

from deploy.cli import main as gaitopt_main
from model import gait2354
from model.gait2354 import GRAVITY as G
from model.io.record import synthetic_half_cycle, write_trajectory_mcap
from model.io.report import (
    FALLBACK_OTO_PERCENT,
    HS_THRESHOLD_BW,
    PAPER_TABLE1,
    TERMS,
    cycle_of,
    energy_table,
    reference_cycle,
)

FIGS = ("fig4_pelvis.png", "fig5_back.png", "fig6_hip.png", "fig7_knee_ankle.png",
        "fig8_grf.png", "fig9_excitations.png")
RATES = np.array([107.0, 70.0, 109.0, 38.0, 148.0])  # W, constant (paper Table 1, J/s row)


@pytest.fixture(scope="module")
def half():
    h = synthetic_half_cycle(n=41)
    return replace(h, metabolic_rate=np.tile(RATES, (len(h), 1)),
                   metadata={**h.metadata, "body_mass_kg": "71.005"})


def _cli(argv):
    return gaitopt_main(argv)  # the real `gaitopt` front, with its exit-code mapping


def test_report_command_writes_every_figure_and_table1(half, tmp_path, capsys):
    mcap = tmp_path / "best.mcap"
    write_trajectory_mcap(str(mcap), half, {})
    comp = tmp_path / "cmp.csv"
    comp.write_text("percent,hip_flexion_r,hip_flexion_r_sd,ground_force_vy\n"
                    "0,20,5,700\n50,-10,5,800\n100,20,5,700\n")
    out = tmp_path / "rep"
    assert _cli(["report", str(mcap), "--out", str(out), "--compare", str(comp)]) == 0
    printed = capsys.readouterr().out
    assert "| total |" in printed and "J/(kg s)" in printed
    for f in FIGS:
        data = (out / f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, f
    rows = list(csv.DictReader(open(out / "table1.csv")))
    assert [r["term"] for r in rows] == list(TERMS)
    dur, mass = 1.12, 71.005  # 2 x 0.56 s; mass from the metadata
    com = half.com[:, 0]
    dist = 2 * (com[-1] - com[0])
    for r, rate in zip(rows, [*RATES, RATES.sum()]):
        J = float(r["J"])
        assert J == pytest.approx(rate * dur, rel=1e-12)  # constant rate: any rule is exact
        assert float(r["J_per_s"]) == pytest.approx(J / dur, rel=1e-12)
        assert float(r["J_per_m"]) == pytest.approx(J / dist, rel=1e-12)
        assert float(r["J_per_kg_m"]) == pytest.approx(J / (mass * dist), rel=1e-12)
        assert float(r["J_per_kg_s"]) == pytest.approx(J / (mass * dur), rel=1e-12)
        assert [float(r[f"paper_{k}"]) for k in ("J", "J_per_s", "J_per_m", "J_per_kg_m",
                                                 "J_per_kg_s")] == list(PAPER_TABLE1[r["term"]])
    assert float(rows[-1]["J"]) == pytest.approx(sum(float(r["J"]) for r in rows[:-1]))
    md = (out / "table1.md").read_text()
    assert "| work |" in md and "(166)" in md and "71.005 kg" in md
    assert _cli(["report", str(tmp_path / "missing.mcap")]) == 2


def test_paper_table_is_self_consistent():
    """Our transcription of the paper's Table 1 against its own caption (1.52 m, 1.12 s,
    71.005 kg). The paper's columns agree only to ~2 % (e.g. total 527 J / 1.52 m = 346.7 vs
    the printed 345 J/m; 4.88 vs 4.8 J/(kg m)), so a typo would show but its rounding not."""
    for term, (J, Js, Jm, Jkgm, Jkgs) in PAPER_TABLE1.items():
        assert Js == pytest.approx(J / 1.12, rel=0.025, abs=0.6), term
        assert Jm == pytest.approx(J / 1.52, rel=0.025, abs=0.6), term
        assert Jkgm == pytest.approx(J / 1.52 / 71.005, rel=0.025, abs=0.06), term
        assert Jkgs == pytest.approx(J / 1.12 / 71.005, rel=0.025, abs=0.06), term
    parts = [PAPER_TABLE1[t][0] for t in TERMS[:-1]]
    assert sum(parts) == PAPER_TABLE1["total"][0]


def test_heel_strike_alignment(half):
    cyc = cycle_of(half)
    # synthetic left vertical force: 0.9 BW sin(pi/2 (s - 0.76)/0.24) after s = 0.76, so the
    # mirrored (right) heel strike crosses 5 % BW at s*; left toe-off is (1 - s*)/2 later
    s_star = 0.76 + 0.24 * (2 / np.pi) * np.arcsin(HS_THRESHOLD_BW / 0.9)
    assert cyc.events["OTO"] == pytest.approx((1 - s_star) / 2 * 100, abs=0.3)
    assert cyc.events["TO"] == pytest.approx(cyc.events["OTO"] + 50)
    assert cyc.events["OHS"] == pytest.approx(50.0, abs=0.3)
    assert np.all(np.diff(cyc.percent) >= 0) and 0 <= cyc.percent[0] < 2.6
    assert cyc.percent[-1] < 100
    # at 0 % the right foot has just loaded past the threshold
    bw = 71.005 * G
    fy = cyc.full.grf[cyc.order, 0, 1] / bw
    assert fy[0] >= HS_THRESHOLD_BW and fy[-1] < HS_THRESHOLD_BW
    no_grf = cycle_of(replace(half, grf=np.zeros_like(half.grf)))
    assert no_grf.events["OTO"] == pytest.approx(FALLBACK_OTO_PERCENT)
    assert "no heel strike" in no_grf.method


def test_energy_table_integrates(half):
    s = np.linspace(0, 1, len(half))
    rate = np.column_stack([np.sin(np.pi * s)] * 5) * 100.0  # integral 2/pi * 100 * 0.56 s
    e = energy_table(replace(half, metabolic_rate=rate))
    assert e.joules[0] == pytest.approx(2 * 100 * 0.56 * 2 / np.pi, rel=2e-3)
    assert e.mass_kg == 71.005 and e.duration_s == pytest.approx(1.12)


def test_reference_cycle_is_mirrored():
    ref = gait2354.reference_half_cycle_json()
    pc, vals = reference_cycle()
    phase = np.asarray(ref["phase"])
    k = 10
    first = FALLBACK_OTO_PERCENT + 50 * phase[k]
    second = FALLBACK_OTO_PERCENT + 50 + 50 * phase[k]
    i = np.flatnonzero(np.isclose(pc, first))[0]
    j = np.flatnonzero(np.isclose(pc, second))[0]
    assert vals["hip_flexion_r"][i] == ref["coordinates"]["hip_flexion_r"][k]
    assert vals["hip_flexion_r"][j] == ref["coordinates"]["hip_flexion_l"][k]
    assert vals["pelvis_list"][j] == -ref["coordinates"]["pelvis_list"][k]
    assert pc.min() < 0 and pc.max() > 100  # padded cyclically so bands span 0..100 %


def test_energy_of_start_of_step_samples(half):
    """Recorder-style half cycle (no end sample): energy = sum(rate * dt) over [0, T), exactly
    the rollout's own accounting, and the end COM is extrapolated."""
    n = len(half) - 1
    md = {k: v for k, v in half.metadata.items() if k != "half_cycle_s"}
    rec = replace(half, t=half.t[:n], metabolic_rate=half.metabolic_rate[:n], com=half.com[:n],
                  com_velocity=half.com_velocity[:n], metadata=md)
    e = energy_table(rec)
    assert e.duration_s == pytest.approx(1.12, rel=1e-12)
    assert e.joules[:5] == pytest.approx(RATES * 1.12, rel=1e-12)
    dt = half.t[1] - half.t[0]
    want = 2 * (rec.com[-1, 0] + rec.com_velocity[-1, 0] * dt - rec.com[0, 0])
    assert e.distance_m == pytest.approx(want, rel=1e-12)


def test_table1_reports_positive_and_negative_work(half, tmp_path):
    """The work split comes from the recording's metadata (J per half cycle, written by
    GaitProblem.simulate) and is doubled like every row; it adds up to the work row when the
    metadata are consistent with the rates (148 W x 0.56 s = 82.88 J per half cycle)."""
    from model.io.report import SPLIT_TERMS, write_table1
    md = {**half.metadata, "metabolic_work_positive_J": repr(100.0), "metabolic_work_negative_J": repr(-17.12)}
    e = energy_table(replace(half, metadata=md))
    assert e.work_split == pytest.approx([200.0, -34.24], rel=1e-15)
    assert e.work_split.sum() == pytest.approx(e.joules[4], rel=1e-12)  # = 148 W x 1.12 s
    _, _, text = write_table1(e, str(tmp_path))
    rows = list(csv.DictReader(open(tmp_path / "table1.csv")))
    assert [r["term"] for r in rows] == [*TERMS, *SPLIT_TERMS]
    assert float(rows[-2]["J"]) == 200.0 and float(rows[-1]["J"]) == pytest.approx(-34.24)
    assert float(rows[-1]["J_per_s"]) == pytest.approx(-34.24 / 1.12) and rows[-1]["paper_J"] == ""
    assert "| work_positive |" in text and "uses the net work" in text
    # an older recording without the split: the paper's rows only, and the table says so
    _, _, text = write_table1(energy_table(half), str(tmp_path))
    assert [r["term"] for r in csv.DictReader(open(tmp_path / "table1.csv"))] == list(TERMS)
    assert "not in this recording" in text
