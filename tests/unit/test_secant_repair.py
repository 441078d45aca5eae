"""Secant repair after a failed line-search round (line_search.secant_repair): the rank-one
update makes the derivatives reproduce the change measured along the trial step exactly,
leaves them unchanged orthogonal to it, and line_search_failed uses it only as often as
OptConfig.secant_repairs allows, each time with a new QP step from the same x."""
import dataclasses

import numpy as np
import pytest

from coordinator import sqp as opt
from coordinator.sqp.line_search import line_search_failed, secant_repair
from coordinator.sqp.types import EvalResult, Phase
from model.api import ProblemSpec


def _state(repairs_allowed):
    n, me = 6, 2
    spec = ProblemSpec(name="lin", n=n, n_eq=me, n_ineq=0, lower=np.full(n, -1.0),
                       upper=np.full(n, 1.0), x0=np.zeros(n), digest="lin")
    st = opt.init(spec, opt.OptConfig(secant_repairs=repairs_allowed, max_step=0.1))
    rng = np.random.default_rng(4)
    return dataclasses.replace(st, have_base=True, f=1.0, c=np.array([0.01, -0.02]),
                               grad=rng.normal(size=n), jac_eq=rng.normal(size=(me, n)),
                               phase=Phase.LINE_SEARCH, ls_round=1)


def test_the_update_matches_the_measured_change_and_nothing_else():
    st = _state(3)
    s = np.array([0.01, -0.02, 0.0, 0.005, 0.0, 0.0])
    trial = EvalResult(cost=0.97, eq=np.array([0.05, -0.01]), ineq=np.zeros(0))
    new = secant_repair(st, {}, (st.x + s, trial))
    np.testing.assert_allclose(new.jac_eq @ s, trial.eq - st.c, rtol=0, atol=1e-15)
    assert abs(float(new.grad @ s) - (trial.cost - st.f)) < 1e-15
    v = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # orthogonal to s
    np.testing.assert_array_equal(new.jac_eq @ v, st.jac_eq @ v)
    assert new.repairs == 1 and new.phase == Phase.LINE_SEARCH and new.ls_round == 0
    assert not np.array_equal(new.d, st.d)  # a new QP step from the same x
    np.testing.assert_array_equal(new.x, st.x)


def test_line_search_failed_repairs_only_as_often_as_allowed():
    trial = (np.full(6, 1e-3), EvalResult(cost=1.2, eq=np.array([0.3, 0.2]), ineq=np.zeros(0)))
    st = _state(2)
    a = line_search_failed(st, {}, trial)
    b = line_search_failed(a, {}, trial)
    c = line_search_failed(b, {}, trial)
    assert (a.repairs, b.repairs, c.repairs) == (1, 2, 2)
    assert c.ls_round == b.ls_round + 1 or c.b_reset  # the third failure takes the old path
    off = line_search_failed(_state(0), {}, trial)
    assert off.repairs == 0
    np.testing.assert_array_equal(off.jac_eq, _state(0).jac_eq)


def test_a_short_accepted_step_shrinks_the_trust_box_to_twice_it_when_asked():
    from coordinator.sqp.line_search import accept
    for on in (False, True):
        st = dataclasses.replace(_state(0), config=opt.OptConfig(max_step=0.1, radius_to_step=on),
                                 radius=0.1)
        xn = st.x + np.array([0.0, 3e-4, -1e-4, 0.0, 0.0, 0.0])
        new = accept(st, {}, 1 / 128, xn, 0.99, np.array([0.01, -0.02]), np.zeros(0), np.zeros(0))
        assert new.radius == (6e-4 if on else 0.1)
        full = accept(dataclasses.replace(st, radius=0.01), {}, 1.0, xn, 0.99,
                      np.array([0.01, -0.02]), np.zeros(0), np.zeros(0))
        assert full.radius == 0.02  # a full step widens it as before


def test_radius_keep_bounds_how_far_a_short_step_shrinks_the_box():
    """radius_keep = k: after a short accepted step the box is max(2 x the step, k x the box)
    (never wider than it was); k = 0 is the old rule; k outside [0, 1] is refused."""
    from coordinator.sqp.line_search import accept
    from model.configtools import ConfigError
    xn_step = np.array([0.0, 3e-4, -1e-4, 0.0, 0.0, 0.0])
    for keep, radius, want in ((0.0, 8e-3, 6e-4), (0.5, 8e-3, 4e-3), (0.5, 1e-3, 6e-4), (1.0, 8e-3, 8e-3)):
        cfg = opt.OptConfig(max_step=0.1, radius_to_step=True, radius_keep=keep)
        st = dataclasses.replace(_state(0), config=cfg, radius=radius)
        new = accept(st, {}, 1 / 32, st.x + xn_step, 0.99, np.array([0.01, -0.02]), np.zeros(0), np.zeros(0))
        assert new.radius == pytest.approx(want, rel=1e-12), (keep, radius)
    with pytest.raises(ConfigError, match="radius_keep"):
        opt.OptConfig(radius_keep=1.5).validate()
