"""Multiple shooting (model.multishoot) on real PyBullet rollouts. Compared against: the
single-shooting rollout of the same controls (a lifted start has zero continuity defects and
its terminal residuals; the ground is flat, so only pelvis_tx differs, by rounding), the full
re-simulation (every perturbed evaluation bit for bit), and the defect's own definition (a
state variable's step moves its defect by -step / tolerance)."""
import dataclasses

import numpy as np
import pytest

from model.api import perturb
from model.configtools import ConfigError, from_mapping
from model.multishoot import CONTINUITY_TOL, STATE_NAMES, STATE_SIZE, MultipleShootingProblem
from model.problem import GaitConfig, GaitProblem
from model.registry import make_problem

FEAS = dict(feasibility_weight=0.01, predictive_weight=0.0, velocity_constraint_scale=3.0)


@pytest.fixture(scope="module")
def pair():
    """(multiple-shooting problem split at node 7 of 15, the single-shooting one, start controls)."""
    ms = MultipleShootingProblem(GaitConfig(shooting_nodes=(7,), **FEAS))
    single = GaitProblem(GaitConfig(**FEAS))
    rng = np.random.default_rng(3)
    x = np.clip(single.spec.x0 + rng.uniform(0.0, 0.2, single.spec.n), 0.0, 1.0)
    yield ms, single, x
    ms.close()
    single.close()


def test_lifted_start_is_the_single_shooting_rollout(pair):
    ms, single, x = pair
    X = ms.lift(x)
    assert X.shape == (810 + STATE_SIZE,) == (ms.spec.n,) and ms.spec.n_res == STATE_SIZE + 90
    assert np.all(X >= ms.spec.lower) and np.all(X <= ms.spec.upper)
    e_ms, e_ss = ms.evaluate(X), single.evaluate(x)
    assert e_ms.ok and e_ss.ok
    assert np.array_equal(e_ms.res[:STATE_SIZE], np.zeros(STATE_SIZE))  # the same computation: exact
    np.testing.assert_allclose(e_ms.res[STATE_SIZE:], e_ss.res, rtol=0, atol=1e-8)
    np.testing.assert_allclose(ms.constraints_of(e_ms), single.constraints_of(e_ss), rtol=0, atol=1e-10)
    assert e_ms.info["distance_m"] == pytest.approx(e_ss.info["distance_m"], abs=1e-9)
    assert e_ms.info["metabolic_total_J"] == pytest.approx(e_ss.info["metabolic_total_J"], rel=1e-9)
    # back: the single-shooting stage takes the controls at the head of the variables
    assert np.array_equal(single.lift(X), x)


def test_perturbed_evaluations_are_bitwise_full_ones(pair):
    ms, _, x = pair
    X = ms.lift(x)
    nom = ms.nominal(X)
    F = ms.layout.free_nodes
    # a node of segment 0 only, one across the boundary, one of segment 1, node 0 (tied to the
    # mirror muscle's last node: both segments), an initial activation, three state variables
    idx = [2, 3 * F + 6, 5 * F + 7, 9 * F + 12, 11 * F, ms.layout.n_excitation + 4, 810, 810 + 100, 810 + 172]
    for i in idx:
        a = ms.evaluate_perturbed(nom, i, 1e-5)
        b = ms.evaluate(perturb(X, i, 1e-5))
        assert a.ok and b.ok
        assert np.float64(a.cost).tobytes() == np.float64(b.cost).tobytes(), ms.spec.variable_names[i]
        assert a.res.tobytes() == b.res.tobytes(), ms.spec.variable_names[i]
    # node 2's hat starts at t_1 = node_steps[1] (weight 0 there): the first changed step is the next
    assert ms._first_changed(nom, perturb(X, 2, 1e-5), 2) == {0: ms.node_steps[1] + 1}
    assert set(ms._first_changed(nom, perturb(X, 11 * F, 1e-5), 11 * F)) == {0, 1}


def test_state_variable_moves_its_own_defect(pair):
    ms, _, x = pair
    X = ms.lift(x)
    j = STATE_NAMES.index("q[knee_angle_r]")
    h = 1e-4
    ev = ms.evaluate(perturb(X, 810 + j, h))
    assert ev.res[j] == pytest.approx(-h / CONTINUITY_TOL[j], rel=1e-9)
    others = np.delete(ev.res[:STATE_SIZE], j)
    assert np.all(others == 0.0)  # segment 0 is untouched by a segment-1 start state
    assert np.max(np.abs(ev.res[STATE_SIZE:] - ms.evaluate(X).res[STATE_SIZE:])) > 0  # it does move the end


def test_config_checks():
    with pytest.raises(ConfigError, match="tracking_weight"):
        from_mapping(GaitConfig, {"shooting_nodes": [7], "tracking_weight": 1.0, "predictive_weight": 0.0})
    with pytest.raises(ConfigError, match="shooting_nodes"):
        from_mapping(GaitConfig, {"shooting_nodes": [0], **FEAS})
    with pytest.raises(ConfigError, match="shooting_nodes"):
        from_mapping(GaitConfig, {"shooting_nodes": [9, 4], **FEAS})
    p = make_problem("gait", {"shooting_nodes": [4, 9], **FEAS})
    assert isinstance(p, MultipleShootingProblem) and p.spec.n == 810 + 2 * STATE_SIZE
    assert p.segments == ((0, 160), (160, 360), (360, 560))
    # the paper's problem keeps its digest; a multiple-shooting stage has its own
    assert make_problem("gait", {}).spec.digest == GaitProblem(GaitConfig()).spec.digest
    assert p.spec.digest != make_problem("gait", FEAS).spec.digest
    with pytest.raises(ConfigError, match="810 controls"):
        p.lift(np.zeros(5))
    with pytest.raises(ConfigError, match="MultipleShootingProblem"):
        MultipleShootingProblem(dataclasses.replace(GaitConfig(**FEAS)))


def test_predictive_stage_has_defects_as_equalities():
    """feasibility_weight = 0: the paper's cost over the segments and the defects as equality
    constraints (tolerance EQ_TOL_FRACTION of the defects'); at a lifted start the cost and
    terminal constraints are the single-shooting ones, the defects exactly 0."""
    from model.multishoot import EQ_TOL_FRACTION
    ms = make_problem("gait", {"shooting_nodes": [5, 10]})
    single = GaitProblem(GaitConfig())
    try:
        x = np.clip(single.spec.x0 + np.random.default_rng(4).uniform(0.0, 0.1, 810), 0.0, 1.0)
        X = ms.lift(x)
        assert ms.spec.n_eq == 2 * STATE_SIZE + 90 and ms.spec.n_res == 0
        np.testing.assert_array_equal(ms.spec.eq_tol[:STATE_SIZE], EQ_TOL_FRACTION * CONTINUITY_TOL)
        np.testing.assert_array_equal(ms.spec.eq_tol[2 * STATE_SIZE:], single.spec.eq_tol)
        e_ms, e_ss = ms.evaluate(X), single.evaluate(x)
        assert e_ms.ok and e_ss.ok
        assert np.array_equal(e_ms.eq[:STATE_SIZE], np.zeros(STATE_SIZE))  # the same computation
        # the second segment starts at pelvis_tx = 0, the rollout at ~0.2 m: rounding only
        np.testing.assert_allclose(e_ms.eq[STATE_SIZE:2 * STATE_SIZE], 0.0, rtol=0, atol=1e-12)
        np.testing.assert_allclose(e_ms.eq[2 * STATE_SIZE:], e_ss.eq, rtol=0, atol=1e-9)
        assert e_ms.cost == pytest.approx(e_ss.cost, rel=1e-9)
        np.testing.assert_allclose(ms.constraints_of(e_ms), e_ss.eq, rtol=0, atol=1e-9)
        nom = ms.nominal(X)
        for i in (7, 13 * 14 + 6, 810 + 5, 810 + STATE_SIZE + 40):
            a, b = ms.evaluate_perturbed(nom, i, 1e-5), ms.evaluate(perturb(X, i, 1e-5))
            assert np.float64(a.cost).tobytes() == np.float64(b.cost).tobytes() and a.eq.tobytes() == b.eq.tobytes()
    finally:
        ms.close()
        single.close()


def test_lift_between_segmentations_keeps_the_trajectory(pair):
    """From a stage split at node 7 to one split at 4, 7, 10: node 7's state is kept, the new
    boundaries are simulated from the latest known state (defects exactly 0), and the
    terminal residuals are the two-segment stage's (rounding: segments start at pelvis_tx 0)."""
    ms, _, x = pair
    X = ms.lift(x)
    X = perturb(X, 810 + STATE_NAMES.index("qd[pelvis_tz]"), 0.01)  # a point off single shooting
    e2 = ms.evaluate(X)
    ms3 = MultipleShootingProblem(GaitConfig(shooting_nodes=(4, 7, 10), **FEAS))
    try:
        Y = ms3.lift(X, (7,))
        assert Y.shape == (810 + 3 * STATE_SIZE,)
        assert np.array_equal(Y[810 + STATE_SIZE:810 + 2 * STATE_SIZE], X[810:])
        e3 = ms3.evaluate(Y)
        assert e3.ok
        d = e3.res[:3 * STATE_SIZE].reshape(3, STATE_SIZE)
        assert np.all(d[0] == 0.0) and np.all(d[2] == 0.0)
        np.testing.assert_allclose(d[1], e2.res[:STATE_SIZE], rtol=0, atol=1e-9)  # the old defect
        np.testing.assert_allclose(e3.res[3 * STATE_SIZE:], e2.res[STATE_SIZE:], rtol=0, atol=1e-8)
        with pytest.raises(ConfigError, match="boundary"):
            ms3.lift(X, (4, 7))
    finally:
        ms3.close()
