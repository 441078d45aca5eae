"""Metabolic rates (model/metabolics.py): signs, monotonicity, hand values, magnitude."""
import numpy as np
import pytest

from model import muscle as M
from model.gait2354 import MUSCLE_INDEX, TOTAL_MASS, muscle_table
from model.metabolics import (BASAL_ANDERSON_PANDY_W_PER_KG, MetabolicParams, basal_rate,
                              maintenance_length_factor, metabolic_rates, muscle_masses,
                              muscle_total_rate)

T = muscle_table()
P = MetabolicParams()
MASS = muscle_masses(T)


def _random_state(n_rep, seed):
    rng = np.random.default_rng(seed)
    n = 54 * n_rep
    idx = np.tile(np.arange(54), n_rep)
    u, a = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    ln = rng.uniform(0.3, 2.0, n)
    vn = rng.uniform(-2.0, 2.0, n)
    fl = M.force_length_active(ln)
    fv = np.clip(M.force_velocity(vn), M.Y_LO, M.Y_HI)  # the range the muscle model produces
    f = a * fl * fv * T.fmax[idx]
    return idx, u, a, ln * T.lopt[idx], vn * T.vmax[idx], f, fl


class _Rep:
    def __init__(self, idx):
        self.fmax, self.lopt, self.vmax = T.fmax[idx], T.lopt[idx], T.vmax[idx]


def test_heat_terms_never_negative():
    idx, u, a, lm, vm, f, fl = _random_state(200, 0)
    act, maint, short, work = metabolic_rates(P, MASS[idx], _Rep(idx), u, a, lm, vm, f, fl)
    assert np.all(act >= 0) and np.all(maint >= 0) and np.all(short >= 0)
    assert np.any(work < 0) and np.any(work > 0)  # negative (eccentric) work is counted
    x = np.linspace(-2, 5, 100001)
    assert np.all(maintenance_length_factor(x) >= 0)


def test_activation_and_maintenance_increase_with_activation():
    levels = np.linspace(0, 1, 11)
    out = [metabolic_rates(P, MASS, T, np.full(54, s), np.full(54, s), T.lopt, np.zeros(54),
                           s * T.fmax, np.ones(54)) for s in levels]
    act = np.array([o[0] for o in out])
    maint = np.array([o[1] for o in out])
    assert np.all(np.diff(act, axis=0) > 0) and np.all(np.diff(maint, axis=0) > 0)
    assert np.all(act[0] == 0) and np.all(maint[0] == 0)


def test_isometric_does_no_work_and_no_shortening_heat():
    a = np.full(54, 0.5)
    _, _, short, work = metabolic_rates(P, MASS, T, a, a, T.lopt, np.zeros(54), 0.5 * T.fmax, np.ones(54))
    assert np.all(work == 0) and np.all(short == 0)


def test_hand_values_for_soleus():
    i = MUSCLE_INDEX["SOL_r"]
    m = 3549.0 / 0.25e6 * 1059.7 * 0.05  # 0.75218 kg (gait2392 soleus: Fmax 3549 N, lopt 5 cm)
    assert abs(MASS[i] - m) < 1e-12
    u, a, v, f, fl = 0.5, 0.4, -0.2, 1000.0, 0.9
    sel = np.array([i])
    act, maint, short, work = metabolic_rates(P, MASS[sel], _Rep(sel), np.array([u]), np.array([a]),
                                              np.array([0.05]), np.array([v]), np.array([f]), np.array([fl]))
    a_hand = m * (0.5 * 40 * np.sin(np.pi / 4) + 0.5 * 133 * (1 - np.cos(np.pi / 4)))
    # L(1) of the smoothed curve: S1 = 1 - S2 = 2 (r(0.5) - r(0)), r(x) = (x + sqrt(x^2 + 0.02^2))/2
    step = 2 * (0.5 * (0.5 + np.sqrt(0.25 + 0.0004)) - 0.01)  # 0.9804
    l1 = 0.5 * (1 + step) * step
    m_hand = m * l1 * (0.5 * 74 * np.sin(0.2 * np.pi) + 0.5 * 111 * (1 - np.cos(0.2 * np.pi)))
    vs = 0.01 * 0.5  # 0.01 vmax, vmax = 10 lopt/s = 0.5 m/s
    q = np.hypot(v, vs)
    s_hand = (0.16 * a * fl * 3549 + 0.18 * f) * 0.5 * (q - v) * (1 - vs / q)
    assert abs(act[0] - a_hand) < 1e-9 and abs(maint[0] - m_hand) < 1e-6 * m_hand
    assert abs(short[0] - s_hand) < 1e-9 and abs(work[0] - 200.0) < 1e-12
    # g ~ |v| - vs when shortening much faster than vs
    assert abs(s_hand - (0.16 * 0.4 * 0.9 * 3549 + 180) * (0.2 - vs)) < 1e-3 * s_hand


def test_shortening_heat_is_smooth_at_zero_velocity():
    vs = 0.01 * T.vmax[0]
    vm = np.array([-1e-4, 0.0, 1e-4]) * vs
    sel = np.zeros(3, int)
    s = metabolic_rates(P, MASS[sel], _Rep(sel), np.ones(3), np.ones(3), np.full(3, T.lopt[0]), vm,
                        np.full(3, T.fmax[0]), np.ones(3))[2]
    assert s[1] == 0.0 and abs(s[0] - s[2]) < 1e-3 * s[0]  # quadratic minimum, no kink


def test_one_leg_at_twenty_percent_activation_isometric():
    # Right leg (first 24 muscles), u = a = 0.2, isometric at lopt, F = 0.2 fl Fmax.
    # Per kg: A = 20 sin(0.1 pi) + 66.5 (1 - cos(0.1 pi)) = 9.43 W/kg,
    #         M = L(1) (37 sin(0.1 pi) + 55.5 (1 - cos(0.1 pi))) = 0.971 * 14.15 = 13.74 W/kg;
    # x 13.3 kg of gait2354 right-leg muscle (its lumped Fmax make the leg heavy) = ~308 W.
    a = np.full(54, 0.2)
    fl = M.force_length_active(np.ones(54))
    rates = metabolic_rates(P, MASS, T, a, a, T.lopt, np.zeros(54), a * fl * T.fmax, fl)
    leg = sum(r[:24].sum() for r in rates)
    hand = MASS[:24].sum() * (9.435 + 13.74)
    assert abs(leg - hand) < 0.01 * hand
    assert 200.0 < leg < 400.0


def test_basal_rate():
    assert abs(basal_rate(TOTAL_MASS) - 1.2 * 75.1646) < 1e-3
    assert abs(BASAL_ANDERSON_PANDY_W_PER_KG * 71.005 - 107.0) < 1e-9
    with pytest.raises(ValueError, match="body mass"):
        basal_rate(0.0)


def test_total_rate_floor():
    e = muscle_total_rate(np.array([1.0, 1.0]), np.array([1.0, 1.0]), np.array([0.0, 0.0]),
                          np.array([10.0, -50.0]))
    assert abs(e[0] - 12.0) < 1e-3 and 0.0 <= e[1] < 1e-3
