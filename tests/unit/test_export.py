"""model/io/opensim_export: mirror rules (checked against joint geometry), full cycle, file formats."""
from __future__ import annotations

import shutil
from dataclasses import fields, replace

import numpy as np
import pytest

from deploy.cli import main as gaitopt_main
from model import gait2354
from model.io.opensim_export import (
    GRF_LABELS,
    export_opensim,
    full_cycle,
    grf_table,
    half_cycle_duration,
    mirror_trajectory,
    read_storage,
)
from model.io.record import synthetic_half_cycle, write_trajectory_mcap
from model.symmetry import coordinate_mirror

S = np.diag([1.0, 1.0, -1.0])  # reflection through the sagittal (X-Y) plane


@pytest.fixture(scope="module")
def half():
    return synthetic_half_cycle(n=25)


def _axis_rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _joint_rot(body, q):
    """Rotation of a gait2354 CustomJoint (rotation1..3, body-fixed) at coordinates q (dict)."""
    r = np.eye(3)
    for tr in gait2354.body(body)["joint"]["spatial_transform"]:
        if tr["kind"] != "rotation":
            continue
        fn = tr["function"]
        if tr["coordinates"]:
            c0, c1 = fn["coefficients"]
            ang = c0 * q[tr["coordinates"][0]] + c1
        else:
            ang = fn["value"] if fn["type"] == "Constant" else 0.0
        r = r @ _axis_rot(tr["axis"], ang)
    return r


def test_mirror_twice_is_identity(half):
    twice = mirror_trajectory(mirror_trajectory(half))
    for f in fields(half):
        a = getattr(half, f.name)
        if isinstance(a, np.ndarray):
            assert np.array_equal(a, getattr(twice, f.name)), f.name
    assert not np.array_equal(mirror_trajectory(half).q, half.q)


def test_mirror_signs_follow_joint_geometry(half):
    """Reflecting each joint's rotation (S R S) must equal the mirrored side's joint rotation at
    the mirrored coordinates: an independent check of the sign table."""
    names = gait2354.COORDINATES
    m = mirror_trajectory(half)
    for i in (0, 7, 19):
        q = dict(zip(names, half.q[i]))
        qm = dict(zip(names, m.q[i]))
        for body in ("pelvis", "torso", "femur_r", "tibia_r", "talus_r", "calcn_r", "toes_r",
                     "femur_l", "talus_l", "calcn_l", "toes_l"):
            partner = body[:-2] + {"_r": "_l", "_l": "_r"}[body[-2:]] if body[-2:] in (
                "_r", "_l") else body
            assert np.allclose(S @ _joint_rot(body, q) @ S, _joint_rot(partner, qm),
                               atol=1e-12), (body, i)
    perm, sign = coordinate_mirror(names)
    assert names[perm[names.index("hip_flexion_r")]] == "hip_flexion_l"
    assert {n for n, s in zip(names, sign) if s < 0} == {
        "pelvis_list", "pelvis_rotation", "pelvis_tz", "lumbar_bending", "lumbar_rotation"}


def test_mirror_swaps_sides(half):
    m = mirror_trajectory(half)
    mi = gait2354.MUSCLE_INDEX
    assert np.array_equal(m.excitation[:, mi["SOL_r"]], half.excitation[:, mi["SOL_l"]])
    assert np.array_equal(m.grf[:, 0, :2], half.grf[:, 1, :2])
    assert np.array_equal(m.grf[:, 0, 2], -half.grf[:, 1, 2])
    assert np.array_equal(m.contact_position[:, 0], half.contact_position[:, 5] * [1, 1, -1])
    assert np.array_equal(m.metabolic_rate, half.metabolic_rate)


def test_full_cycle_layout(half):
    full = full_cycle(half)
    n = len(half)
    T = half.t[-1] - half.t[0]
    assert len(full) == 2 * n - 1
    assert np.array_equal(full.t[:n - 1], half.t[:-1])
    assert np.allclose(full.t[n - 1:], half.t + T)
    ix = gait2354.COORD_INDEX
    # the mirror continues forward by the half-cycle distance, and lateral position is
    # mirrored about the walking line, so both are continuous at the junction
    D = half.q[-1, ix["pelvis_tx"]] - half.q[0, ix["pelvis_tx"]]
    assert full.q[n - 1, ix["pelvis_tx"]] == pytest.approx(half.q[-1, ix["pelvis_tx"]])
    assert full.q[-1, ix["pelvis_tx"]] == pytest.approx(half.q[0, ix["pelvis_tx"]] + 2 * D)
    assert full.q[n - 1, ix["pelvis_tz"]] == pytest.approx(half.q[-1, ix["pelvis_tz"]])
    assert np.array_equal(full.q[n - 1:, ix["hip_flexion_r"]], half.q[:, ix["hip_flexion_l"]])
    assert np.array_equal(full.q[n - 1:, ix["pelvis_list"]], -half.q[:, ix["pelvis_list"]])
    assert np.array_equal(full.q[n - 1:, ix["pelvis_tilt"]], half.q[:, ix["pelvis_tilt"]])


def test_grf_point_and_torque_are_equivalent_to_contact_forces(half):
    g = grf_table(half)
    i = 22  # both feet loaded (left heel strike is at 76 % of the synthetic half cycle)
    assert half.grf[i, 1, 1] > 100 and half.grf[10, 1, 1] == 0
    # an unloaded foot's point is the centroid of its contact points
    assert np.allclose(g[10, 10:13], half.contact_position[10, 5:].mean(0))
    for f, off in ((0, 1), (1, 7)):
        F = half.contact_force[i, 5 * f:5 * f + 5]
        p = half.contact_position[i, 5 * f:5 * f + 5]
        w = np.maximum(F[:, 1], 0)
        assert np.allclose(g[i, off:off + 3], half.grf[i, f])
        assert np.allclose(g[i, off + 3:off + 6], (w[:, None] * p).sum(0) / w.sum())
        torque = g[i, 13 + 3 * f:16 + 3 * f]
        # same moment about the origin: sum p x F == cop x F_total + torque
        assert np.allclose(np.cross(p, F).sum(0),
                           np.cross(g[i, off + 3:off + 6], F.sum(0)) + torque)


def test_files_headers_columns_values(half, tmp_path):
    paths = export_opensim(half, str(tmp_path / "os"))
    assert [p.rsplit("/", 1)[1] for p in paths] == [
        "coordinates.mot", "grf.mot", "excitations.sto", "activations.sto"]
    full = full_cycle(half)
    text = open(paths[0]).read().splitlines()
    assert text[:6] == ["coordinates", "version=1", f"nRows={len(full)}", "nColumns=24",
                        "inDegrees=yes", "endheader"]
    head, labels, data = read_storage(paths[0])
    assert labels == ["time", *gait2354.COORDINATES]
    deg = np.where(gait2354.ROTATIONAL, np.rad2deg(full.q), full.q)
    assert np.allclose(data[:, 1:], deg, rtol=1e-11, atol=1e-12)
    assert np.allclose(data[:, 0], full.t, rtol=0, atol=1e-11)  # 12 significant digits
    head, labels, data = read_storage(paths[1])
    assert tuple(labels) == GRF_LABELS and len(labels) == 19 and head["nColumns"] == "19"
    assert labels[1:4] == ["ground_force_vx", "ground_force_vy", "ground_force_vz"]
    assert labels[7] == "1_ground_force_vx" and labels[-1] == "1_ground_torque_z"
    assert np.allclose(data[:, 7:10], full.grf[:, 1], rtol=1e-11)
    for p, arr in ((paths[2], full.excitation), (paths[3], full.activation)):
        head, labels, data = read_storage(p)
        assert labels == ["time", *gait2354.MUSCLES] and head["nRows"] == str(len(full))
        assert head["inDegrees"] == "no" and np.allclose(data[:, 1:], arr, rtol=1e-11)


def _cli(argv):
    return gaitopt_main(argv)  # the real `gaitopt` front, with its exit-code mapping


def test_export_command_from_run_dir(half, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    assert _cli(["export", str(run), "--format", "opensim", str(tmp_path / "o")]) == 2
    assert "best.mcap" in capsys.readouterr().err
    write_trajectory_mcap(str(run / "best.mcap"), half, {"git_commit": "x"})
    assert _cli(["export", str(run), "--format", "opensim", str(tmp_path / "o")]) == 0
    _, labels, data = read_storage(str(tmp_path / "o" / "coordinates.mot"))
    assert data.shape == (2 * len(half) - 1, 24)
    shutil.rmtree(tmp_path / "o")
    with pytest.raises(ValueError, match="partner"):
        mirror_trajectory(replace(half, muscle_names=("a_r",) + half.muscle_names[1:]))


def _recorder_style(half):
    """What the rollout Recorder gives: start-of-step samples, no end sample, no T stated."""
    md = {k: v for k, v in half.metadata.items() if k != "half_cycle_s"}
    return replace(half, metadata=md, **{f.name: getattr(half, f.name)[:-1]
                                         for f in fields(half)
                                         if isinstance(getattr(half, f.name), np.ndarray)})


def test_start_of_step_samples_make_a_gapless_cycle(half):
    rec = _recorder_style(half)
    dt = half.t[1] - half.t[0]
    assert half_cycle_duration(rec) == (pytest.approx(0.56), False)
    full = full_cycle(rec)
    assert len(full) == 2 * len(rec)
    assert np.allclose(np.diff(full.t), dt)
    tx = gait2354.COORD_INDEX["pelvis_tx"]
    n = len(rec)
    assert full.q[n, tx] == pytest.approx(rec.q[-1, tx] + rec.qd[-1, tx] * dt)
    # T from the run config (what `gaitopt simulate --out` records), nested or not
    cfg = replace(rec, metadata={"config": '{"problem": {"duration_s": 0.6}}'})
    assert half_cycle_duration(cfg) == (pytest.approx(0.6), False)
    with pytest.raises(ValueError, match="shorter"):
        half_cycle_duration(replace(rec, metadata={"half_cycle_s": "0.3"}))


def test_coverage_warning(half):
    from model.io.opensim_export import coverage_warning

    assert coverage_warning(half) == ""
    assert coverage_warning(_recorder_style(half)) == ""
    short = replace(half, **{f.name: getattr(half, f.name)[:10] for f in fields(half)
                             if isinstance(getattr(half, f.name), np.ndarray)})
    assert "covers" in coverage_warning(short)
