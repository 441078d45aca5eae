"""The optional tracking term and constraint scaling of the gait problem: off by default (the
paper's problem, digest included, unchanged), residuals consistent with the cost, perturbed
evaluations from snapshots bitwise equal to full ones, and the reference time-normalised."""
from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np
import pytest

from model.configtools import ConfigError, from_mapping, to_mapping
from model.problem import STAGE_DEFAULTS, GaitConfig, GaitProblem, tracking_reference

SHORT = dict(duration_s=0.12, nodes=4)


@pytest.fixture(scope="module")
def probs():
    base = GaitProblem(GaitConfig(**SHORT))
    trk = GaitProblem(GaitConfig(**SHORT, tracking_weight=0.5, tracking_samples=6,
                                 velocity_constraint_scale=3.0))
    yield base, trk
    base.close()
    trk.close()


def test_default_is_the_papers_problem(probs):
    base, trk = probs
    cfg = GaitConfig(**SHORT)
    # the digest as it was computed before these fields existed
    old = {k: v for k, v in to_mapping(cfg).items() if k not in STAGE_DEFAULTS and k != "contact"}
    from importlib import resources

    from model.gait2354 import MODEL_VERSION
    data = b"".join(resources.files("model.data").joinpath(f).read_bytes()
                    for f in ("gait2354_bodies.json", "gait2392_muscles.json"))
    blob = json.dumps({"problem": "gait", "config": old, "model": MODEL_VERSION,
                       "data": hashlib.sha256(data).hexdigest()}, sort_keys=True)
    assert base.spec.digest == hashlib.sha256(blob.encode()).hexdigest()
    assert base.spec.n_res == 0 and base.spec.res_weight == 0.0
    assert trk.spec.digest != base.spec.digest
    x = base.spec.x0.copy()
    x[3] = 0.4
    eb, et = base.evaluate(x), trk.evaluate(x)
    assert eb.res.shape == (0,) and "tracking_cost" not in eb.info
    # same simulation: the paper's cost is the same bits, the rate constraints are scaled
    assert et.info["paper_cost"] == eb.cost
    k = 18
    np.testing.assert_array_equal(et.eq[:k], eb.eq[:k])
    np.testing.assert_array_equal(et.eq[2 * k:], eb.eq[2 * k:])
    np.testing.assert_allclose(et.eq[k:2 * k], eb.eq[k:2 * k] / 3.0, rtol=1e-15)
    np.testing.assert_allclose(trk.terminal_eq(et.eq), eb.eq, rtol=1e-15)


def test_residuals_make_the_cost(probs):
    _, trk = probs
    x = trk.spec.x0.copy()
    ev = trk.evaluate(x)
    assert ev.ok and ev.res.shape == (trk.spec.n_res,) == (6 * 13,)
    assert ev.cost == pytest.approx(ev.info["paper_cost"] + trk.spec.res_weight * float(ev.res @ ev.res),
                                    rel=1e-14)
    assert trk.spec.res_weight == pytest.approx(0.5 * 1e4 / 78)
    # the last sample is the end state: its residual is q(T) - q_ref(T) on the tracked coords
    steps, ref = trk.tracking
    assert steps[-1] == trk.n_steps and steps[0] == 20
    assert ev.info["tracking_rms_deg"] == pytest.approx(np.degrees(np.sqrt(np.mean(ev.res ** 2))))


def test_perturbed_equals_full_with_tracking(probs):
    _, trk = probs
    x = trk.spec.x0.copy()
    x[5] = 0.3
    nom = trk.nominal(x)
    for i in (0, 2, 5, 7, trk.spec.n - 1):  # first node, later nodes, an initial activation
        a = trk.evaluate_perturbed(nom, i, 1e-3)
        xp = x.copy()
        xp[i] += 1e-3
        b = trk.evaluate(xp)
        assert a.cost == b.cost, i
        np.testing.assert_array_equal(a.res, b.res)
        np.testing.assert_array_equal(a.eq, b.eq)
    # a later node does not move the earlier samples
    late = trk.evaluate_perturbed(nom, 2, 0.05)
    k0 = int(np.searchsorted(trk.tracking[0], trk.restart_step(2)))
    np.testing.assert_array_equal(late.res[:k0 * 13], nom.evaluation.res[:k0 * 13])
    assert not np.array_equal(late.res, nom.evaluation.res)


def test_reference_is_time_normalised():
    cfg = GaitConfig(tracking_weight=1.0, tracking_samples=4, tracking_coordinates=("knee_angle_r",))
    steps, ref = tracking_reference(cfg, 560)
    assert steps.tolist() == [140, 280, 420, 560]
    from model.gait2354 import reference_half_cycle_json
    r = reference_half_cycle_json()
    assert ref[-1, 0] == pytest.approx(np.deg2rad(r["coordinates"]["knee_angle_r"][-1]))
    assert ref[1, 0] == pytest.approx(np.deg2rad(np.interp(0.5, r["phase"], r["coordinates"]["knee_angle_r"])))


def test_config_checks():
    with pytest.raises(ConfigError, match="tracking_coordinates"):
        from_mapping(GaitConfig, {"tracking_weight": 1.0, "tracking_coordinates": ["nope"]})
    with pytest.raises(ConfigError, match="nothing to minimise"):
        from_mapping(GaitConfig, {"predictive_weight": 0.0})
    with pytest.raises(ConfigError, match="velocity_constraint_scale"):
        from_mapping(GaitConfig, {"velocity_constraint_scale": 0.0})
    cfg = from_mapping(GaitConfig, {"tracking_weight": 1.0, "tracking_coordinates": ["knee_angle_r"]})
    assert cfg.tracking_coordinates == ("knee_angle_r",)
    assert dataclasses.replace(cfg, tracking_weight=0.0).tracking_weight == 0.0


def test_feasibility_stage_turns_the_constraints_into_residuals():
    """[gait] feasibility_weight > 0: no equality constraints, the 90 terminal constraints
    divided by their tolerances (model.terminal: 0.5 deg, 0.05 rad/s, 0.01) are the
    least-squares residuals, cost = predictive * paper + w |c / tol|^2; constraints_of gives
    the constraints back in the problem's units."""
    import numpy as np

    from model.problem import GaitConfig, GaitProblem
    base = GaitProblem(GaitConfig(velocity_constraint_scale=3.0))
    feas = GaitProblem(GaitConfig(velocity_constraint_scale=3.0, feasibility_weight=2.0, predictive_weight=0.0))
    try:
        x = base.spec.x0
        a, b = base.evaluate(x), feas.evaluate(x)
        assert feas.spec.n_eq == 0 and feas.spec.n_res == 90 and feas.spec.res_weight == 2.0
        tol = base.spec.eq_tol
        # tolerances by hand: angles 0.5 deg in rad, rates 0.05 rad/s over the scale 3, activations 0.01
        np.testing.assert_allclose(tol[:18], np.radians(0.5), rtol=1e-15)
        np.testing.assert_allclose(tol[18:36], 0.05 / 3.0, rtol=1e-15)
        np.testing.assert_allclose(tol[36:], 0.01, rtol=1e-15)
        assert b.eq.size == 0 and np.array_equal(b.res, a.eq / tol)
        assert b.cost == 2.0 * float(b.res @ b.res)
        np.testing.assert_allclose(feas.constraints_of(b), a.eq, rtol=1e-15, atol=0)
        assert b.info["max_violation_ratio"] == float(np.max(np.abs(a.eq) / tol))
        assert base.spec.digest != feas.spec.digest
        assert GaitProblem(GaitConfig()).spec.digest == GaitProblem(GaitConfig(feasibility_weight=0.0)).spec.digest
    finally:
        base.close()
        feas.close()


def test_feasibility_stage_run_records_and_reports_its_constraints(tmp_path):
    """A finished feasibility-stage run (no equality constraints) is recorded with its 90
    terminal constraints (they were an empty max before: the solve crashed after its result)."""
    import json

    import numpy as np

    from model.io.record_run import record_run
    from model.problem import GaitConfig, GaitProblem
    cfg = tmp_path / "config.toml"
    cfg.write_text('problem = "gait"\n[gait]\nfeasibility_weight = 100.0\npredictive_weight = 0.0\n'
                   'velocity_constraint_scale = 3.0\n')
    p = GaitProblem(GaitConfig(feasibility_weight=100.0, predictive_weight=0.0, velocity_constraint_scale=3.0))
    try:
        x = p.spec.x0
        c = p.constraints_of(p.evaluate(x))
    finally:
        p.close()
    (tmp_path / "result.json").write_text(json.dumps({"problem": "gait", "x": x.tolist(), "iterations": 0}))
    out = record_run(str(tmp_path), "test")
    assert out is not None and c.size == 90
    from model.io.record import read_trajectory_mcap
    meta = read_trajectory_mcap(out).metadata
    assert len(json.loads(meta["terminal_eq"])) == 90
    assert float(meta["constraint_violation"]) == float(np.max(np.abs(c)))


def test_feasibility_deadzone_shapes_the_residuals_and_constraints_of_undoes_it():
    """[gait] feasibility_deadzone d: residuals deadzone(c / tol, d); constraints_of gives c
    back; the digest differs from the plain feasibility stage; without a feasibility weight it
    is a config error."""
    import numpy as np
    import pytest

    from model.configtools import ConfigError
    from model.problem import GaitConfig, GaitProblem
    from model.terminal import deadzone
    plain = GaitProblem(GaitConfig(feasibility_weight=0.01, predictive_weight=0.0))
    dz = GaitProblem(GaitConfig(feasibility_weight=0.01, predictive_weight=0.0, feasibility_deadzone=0.6))
    try:
        x = plain.spec.x0
        a, b = plain.evaluate(x), dz.evaluate(x)
        np.testing.assert_array_equal(b.res, deadzone(a.res, 0.6))
        ca, cb = plain.constraints_of(a), dz.constraints_of(b)
        big = np.abs(a.res) > 1e-3
        np.testing.assert_allclose(cb[big], ca[big], rtol=1e-12)
        assert b.cost == 0.01 * float(b.res @ b.res) and b.cost < a.cost
        assert b.info["max_violation_ratio"] == a.info["max_violation_ratio"]
        assert plain.spec.digest != dz.spec.digest
    finally:
        plain.close()
        dz.close()
    with pytest.raises(ConfigError, match="feasibility_deadzone"):
        GaitConfig(feasibility_deadzone=0.5).validate()


def test_a_feasibility_stage_that_tracks_sums_the_two_terms():
    """feasibility_weight and tracking_weight together (single shooting): the residuals are
    the 90 constraint ratios, then the tracking residuals scaled so that res_weight |r|^2 is
    the feasibility term plus the tracking term, each equal to what the stage with only that
    term computes for the same x; cost = predictive x paper + both."""
    kw = dict(velocity_constraint_scale=3.0, predictive_weight=0.01)
    trk_kw = dict(tracking_weight=0.3, tracking_coordinates=("ankle_angle_l", "ankle_angle_r"))
    feas, trk, both = (GaitProblem(GaitConfig(**kw, **extra)) for extra in (
        dict(feasibility_weight=100.0), trk_kw, dict(feasibility_weight=100.0, **trk_kw)))
    try:
        x = np.clip(feas.spec.x0 + 0.02 * np.sin(np.arange(feas.spec.n)), 0.0, 1.0)
        a, b, c = feas.evaluate(x), trk.evaluate(x), both.evaluate(x)
        n_track = 14 * 2
        assert both.spec.n_res == 90 + n_track and both.spec.res_weight == 100.0
        assert both.spec.res_names[:90] == feas.spec.res_names and both.spec.res_names[90:] == trk.spec.res_names
        assert np.array_equal(c.res[:90], a.res)
        # tracking block: sqrt(w_track / w_feas) x (q - q_ref), w_track = 0.3 x 1e4 / 28
        np.testing.assert_allclose(c.res[90:] * np.sqrt(100.0 / (0.3 * 1.0e4 / n_track)), b.res, rtol=1e-14)
        np.testing.assert_allclose(c.info["feasibility_cost"], a.info["feasibility_cost"], rtol=1e-15)
        np.testing.assert_allclose(c.info["tracking_cost"], b.info["tracking_cost"], rtol=1e-13)
        np.testing.assert_allclose(both.spec.res_weight * float(c.res @ c.res),
                                   c.info["feasibility_cost"] + c.info["tracking_cost"], rtol=1e-13)
        assert c.info["paper_cost"] == a.info["paper_cost"]
        np.testing.assert_allclose(c.cost, 0.01 * a.info["paper_cost"] + a.info["feasibility_cost"]
                                   + b.info["tracking_cost"], rtol=1e-13)
        np.testing.assert_allclose(both.constraints_of(c), feas.constraints_of(a), rtol=0, atol=0)
        assert len({feas.spec.digest, trk.spec.digest, both.spec.digest}) == 3
        with pytest.raises(ConfigError, match="deadzone"):
            from_mapping(GaitConfig, {"feasibility_weight": 1.0, "feasibility_deadzone": 0.5, "tracking_weight": 1.0})
    finally:
        for p in (feas, trk, both):
            p.close()


def test_capped_initial_activations_are_bounds_of_a0_only():
    """capped_activations / activation_cap: the upper bound of exactly those muscles' a(0)
    variables (and x0 under it), nothing else; the paper's problem keeps its digest; bad names
    and caps are refused naming the field."""
    from model.gait2354 import MUSCLES
    cfg = GaitConfig(**SHORT, capped_activations=("SOL_l", "GAS_l"), activation_cap=0.1)
    p = GaitProblem(cfg)
    try:
        lay, up = p.layout, p.spec.upper
        capped = [lay.activation_index(MUSCLES.index(m)) for m in ("SOL_l", "GAS_l")]
        assert np.flatnonzero(up < 1.0).tolist() == sorted(capped) and np.all(up[capped] == 0.1)
        assert np.all(p.spec.x0 <= up) and np.all(p.spec.lower == 0.0)
        assert p.spec.digest != GaitProblem(GaitConfig(**SHORT)).spec.digest
        assert GaitProblem(GaitConfig(**SHORT, activation_cap=1.0)).spec.digest == GaitProblem(GaitConfig(**SHORT)).spec.digest
    finally:
        p.close()
    with pytest.raises(ConfigError, match="capped_activations"):
        from_mapping(GaitConfig, {"capped_activations": ["SOL"]})
    with pytest.raises(ConfigError, match="activation_cap"):
        from_mapping(GaitConfig, {"capped_activations": ["SOL_l"], "activation_cap": 0.0})
