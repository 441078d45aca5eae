"""Honest outputs of unfinished runs: export and report say when the terminal constraints are
not met (in deg, rad/s and 1), and `export --half-cycle` writes the half cycle alone."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from deploy.cli import main as gaitopt_main
from model.io.opensim_export import read_storage
from model.io.record import synthetic_half_cycle, write_trajectory_mcap
from model.io.terminal_check import from_trajectory
from model.symmetry import constraint_names
from model.terminal import check


@pytest.fixture(scope="module")
def half():
    return synthetic_half_cycle(n=25)


def test_units_and_tolerances():
    names = constraint_names()
    eq = np.zeros(len(names))
    eq[0] = math.radians(0.4)  # within 0.5 deg
    eq[18] = 0.049  # a rate, within 0.05 rad/s
    eq[36] = 0.0099  # an activation, within 0.01
    assert check(names, eq).met
    eq[0] = math.radians(0.6)
    chk = check(names, eq)
    assert not chk.met and len(chk.violated()) == 1
    r = chk.rows[0]
    assert r.name == names[0] and r.unit == "deg" and r.value == pytest.approx(0.6)
    assert r.ratio == pytest.approx(1.2)
    eq[0], eq[18] = 0.0, -0.2
    r = check(names, eq).rows[0]
    assert (r.unit, r.value, r.ratio) == ("rad/s", -0.2, pytest.approx(4.0))
    with pytest.raises(ValueError):
        check(names[:3], eq)


def test_recorded_residuals_win_over_the_estimate(half):
    names = constraint_names()
    exact = half.__class__(**{**half.__dict__, "metadata": {
        **half.metadata, "terminal_eq": json.dumps([0.0] * len(names)),
        "terminal_names": json.dumps(names)}})
    assert from_trajectory(exact).met
    est = from_trajectory(half)  # the synthetic half cycle is not periodic
    assert not est.met and "recording" in est.source


def test_export_and_report_say_so(half, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    write_trajectory_mcap(str(run / "best.mcap"), half, {"git_commit": "x"})
    assert gaitopt_main(["export", str(run), str(tmp_path / "full")]) == 0
    err = capsys.readouterr().err
    assert "NOT PERIODIC" in err and "--half-cycle" in err and " deg" in err and "rad/s" in err
    rep = json.loads((tmp_path / "full" / "terminal_constraints.json").read_text())
    assert rep["met"] is False and rep["violated"] > 0 and len(rep["rows"]) == 90
    _, _, data = read_storage(str(tmp_path / "full" / "coordinates.mot"))
    assert data.shape[0] == 2 * len(half) - 1
    assert gaitopt_main(["export", "--half-cycle", str(run), str(tmp_path / "half")]) == 0
    capsys.readouterr()
    _, labels, data = read_storage(str(tmp_path / "half" / "coordinates.mot"))
    assert data.shape == (len(half), 24)
    assert np.allclose(data[:, 0], half.t)
    assert gaitopt_main(["report", str(run), "--out", str(tmp_path / "rep")]) == 0
    out, err = capsys.readouterr()
    assert "NOT PERIODIC" in out and "NOT PERIODIC" in err
    assert "NOT PERIODIC" in (tmp_path / "rep" / "table1.md").read_text()
    assert (tmp_path / "rep" / "terminal_constraints.json").is_file()


def test_met_run_is_quiet(half, tmp_path, capsys):
    names = constraint_names()
    md = {"terminal_eq": json.dumps([1e-4] * len(names)), "terminal_names": json.dumps(names)}
    write_trajectory_mcap(str(tmp_path / "ok.mcap"), half, md)
    assert gaitopt_main(["export", str(tmp_path / "ok.mcap"), str(tmp_path / "o")]) == 0
    assert "NOT PERIODIC" not in capsys.readouterr().err
    assert json.loads((tmp_path / "o" / "terminal_constraints.json").read_text())["met"] is True


def test_simulate_out_records_the_exact_residuals(tmp_path, capsys):
    """`gaitopt simulate --out` stores the terminal residuals in the paper's units (undoing a
    config's velocity_constraint_scale), and prints the tracking figures of a tracking config."""
    from model.io.record import read_trajectory_mcap
    from model.problem import GaitConfig, GaitProblem
    cfg = tmp_path / "c.toml"
    cfg.write_text('problem = "gait"\n[gait]\nduration_s = 0.12\nnodes = 4\ntracking_weight = 1.0\n'
                   'tracking_samples = 3\nvelocity_constraint_scale = 3.0\n')
    assert gaitopt_main(["simulate", "--config", str(cfg), "--out", str(tmp_path / "s.mcap")]) == 0
    assert "deg RMS" in capsys.readouterr().out
    traj = read_trajectory_mcap(str(tmp_path / "s.mcap"))
    prob = GaitProblem(GaitConfig(duration_s=0.12, nodes=4))  # same simulation, paper's units
    try:
        want = prob.evaluate(prob.spec.x0).eq
    finally:
        prob.close()
    got = np.array(json.loads(traj.metadata["terminal_eq"]))
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)
    assert from_trajectory(traj).source == "residuals recorded with the trajectory"


@pytest.mark.parametrize("scale", [1.0, 3.0])
def test_gait_problem_eq_tol_is_issue_8_in_the_problem_units(scale):
    """ProblemSpec.eq_tol of the gait problem: 0.5 deg in rad on the 18 angles, 0.05 rad/s
    divided by velocity_constraint_scale on the 18 rates, 0.01 on the 54 activations; and it is
    the same rule as the export/report check: residuals just inside eq_tol are met there, just
    outside are not, row by row."""
    from model.problem import GaitConfig, GaitProblem

    prob = GaitProblem(GaitConfig(velocity_constraint_scale=scale))
    tol = prob.spec.eq_tol
    names = prob.spec.eq_names
    assert tol.shape == (prob.spec.n_eq,) == (90,)
    kinds = [n.split("[", 1)[0] for n in names]
    assert kinds == ["q"] * 18 + ["qd"] * 18 + ["a"] * 54
    np.testing.assert_allclose(tol[:18], 0.5 * math.pi / 180.0, rtol=1e-15)
    np.testing.assert_allclose(tol[18:36], 0.05 / scale, rtol=1e-15)
    np.testing.assert_allclose(tol[36:], 0.01, rtol=1e-15)
    signs = np.where(np.arange(90) % 2 == 0, 1.0, -1.0)
    inside = check(names, prob.terminal_eq(0.999 * signs * tol))
    assert inside.met
    outside = check(names, prob.terminal_eq(1.001 * signs * tol))
    assert len(outside.violated()) == 90
    assert all(1.0 < r.ratio < 1.0011 for r in outside.rows)


def test_deadzone_shape_and_inverse():
    """s(u) = u - d tanh(u / d): odd, increasing, ~u^3 / (3 d^2) near 0 and u - d sign(u) far
    out (Taylor / limits by hand); the bisection inverse gives u back to float64 spacing."""
    import numpy as np

    from model.terminal import deadzone, deadzone_inverse
    d = 0.6
    u = np.concatenate([-np.logspace(-6, 2, 200)[::-1], [0.0], np.logspace(-6, 2, 200)])
    s = deadzone(u, d)
    assert np.all(np.diff(s) >= 0) and np.all(np.diff(s[np.abs(u) > 1e-4]) > 0)
    np.testing.assert_array_equal(s, -deadzone(-u, d))
    small = np.abs(u) < 1e-2
    np.testing.assert_allclose(s[small], u[small] ** 3 / (3 * d * d), rtol=1e-3)
    big = np.abs(u) > 20
    np.testing.assert_allclose(s[big], u[big] - d * np.sign(u[big]), rtol=1e-12)
    back = deadzone_inverse(s, d)
    sel = np.abs(u) > 1e-3  # below that s ~ 1e-9 and its cancellation error decides u
    np.testing.assert_allclose(back[sel], u[sel], rtol=1e-12, atol=1e-12)  # tolerance units: 1e-12 of one
