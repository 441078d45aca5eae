"""Metabolic rates (model/metabolics.py) against OpenSim's Bhargava2004MuscleMetabolicsProbe.

The reference ``_probe`` below is the probe's computeProbeInputs written out with its exact
switches (if/else on the sign of v and of the totals), per muscle; the smooth model must
converge to it as its smoothing scales go to 0, with the probe's defaults and with every
switch flipped. Hand values use the probe's constants (40/133, 74/111 W/kg, 0.25, 0.16/0.18/
0.157, 1.0 W/kg, 1.2 W/kg, sigma 0.25 MPa, rho 1059.7 kg/m^3).
"""
import dataclasses

import numpy as np
import pytest

from model import muscle as M
from model.configtools import from_mapping
from model.gait2354 import MUSCLE_INDEX, TOTAL_MASS, muscle_table
from model.metabolics import (
    BASAL_ANDERSON_PANDY_W_PER_KG,
    MetabolicParams,
    basal_rate,
    maintenance_length_factor,
    metabolic_rates,
    muscle_masses,
)

T = muscle_table()
P = MetabolicParams()
MASS = muscle_masses(T)

#: the probe's defaults as its source states them (constructProperties of the probe and of its
#: MetabolicMuscleParameter; constants of computeProbeInputs)
OPENSIM_DEFAULTS = dict(
    activation_rate_on=True, maintenance_rate_on=True, shortening_rate_on=True, basal_rate_on=True,
    mechanical_work_rate_on=True, enforce_minimum_heat_rate_per_muscle=True,
    use_force_dependent_shortening_prop_constant=False, basal_coefficient=1.2, basal_exponent=1.0,
    muscle_effort_scaling_factor=1.0, include_negative_mechanical_work=True, forbid_negative_total_power=True,
    minimum_heat_rate_w_per_kg=1.0, decay_function_value=1.0, shortening_constant=0.25, lengthening_constant=0.0,
    shortening_iso=0.16, shortening_ce=0.18, lengthening_ce=0.157, slow_twitch_fraction=0.5,
    activation_slow=40.0, activation_fast=133.0, maintenance_slow=74.0, maintenance_fast=111.0,
    specific_tension=0.25e6, density=1059.7)


class _Rep:
    def __init__(self, idx):
        self.fmax, self.lopt, self.vmax = T.fmax[idx], T.lopt[idx], T.vmax[idx]


def _random_state(n_rep, seed):
    rng = np.random.default_rng(seed)
    n = 54 * n_rep
    idx = np.tile(np.arange(54), n_rep)
    u, a = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    u[: n // 10] = a[: n // 10] = 0.0  # resting muscles: the minimum-heat floor acts
    ln = rng.uniform(0.3, 1.9, n)
    vn = rng.uniform(-1.5, 1.5, n)
    fl = M.force_length_active(ln)
    fv = np.clip(M.force_velocity(vn), M.Y_LO, M.Y_HI)  # the range the muscle model produces
    f = a * fl * fv * T.fmax[idx]
    fp = rng.uniform(0.0, 0.3, n) * T.fmax[idx]
    return idx, u, a, ln * T.lopt[idx], vn * T.vmax[idx], f, fp, fl


def _probe(p, m, fmax, u, a, ln, v, f_active, f_passive, fl):
    """Bhargava2004MuscleMetabolicsProbe::computeProbeInputs, one muscle (scalars): A, M, S, W
    as reported terms (S with the forbid and minimum-heat corrections, as in model.metabolics)."""
    e = p.muscle_effort_scaling_factor
    u, a, f_ce = e * u, e * a, e * f_active
    f_tot = f_ce + f_passive
    slow = p.slow_twitch_fraction * np.sin(np.pi / 2 * u)
    fast = (1 - p.slow_twitch_fraction) * (1 - np.cos(np.pi / 2 * u))
    f_iso = a * fl * fmax
    A = m * p.decay_function_value * (p.activation_slow * slow + p.activation_fast * fast)
    L = np.interp(ln, [0.0, 0.5, 1.0, 1.5, 2.0], [0.5, 0.5, 1.0, 0.0, 0.0])
    Mt = m * L * (p.maintenance_slow * slow + p.maintenance_fast * fast)
    if p.use_force_dependent_shortening_prop_constant:
        alpha = p.shortening_iso * f_iso + p.shortening_ce * f_tot if v <= 0 else p.lengthening_ce * f_tot
    else:
        alpha = p.shortening_constant * f_tot if v <= 0 else p.lengthening_constant * f_tot
    S = -alpha * v
    W = -f_ce * v if (p.include_negative_mechanical_work or v <= 0) else 0.0
    if p.forbid_negative_total_power and A + Mt + S + W < 0:
        S -= A + Mt + S + W
    if p.enforce_minimum_heat_rate_per_muscle and p.heat_all_on and A + Mt + S < p.minimum_heat_rate_w_per_kg * m:
        S += p.minimum_heat_rate_w_per_kg * m - (A + Mt + S)
    return (A * p.activation_rate_on, Mt * p.maintenance_rate_on, S * p.shortening_rate_on,
            W * p.mechanical_work_rate_on)


def test_defaults_are_the_probes():
    got = {k: getattr(P, k) for k in OPENSIM_DEFAULTS}
    assert got == OPENSIM_DEFAULTS
    assert BASAL_ANDERSON_PANDY_W_PER_KG * 71.005 == pytest.approx(107.0, rel=1e-12)
    for f in dataclasses.fields(MetabolicParams):  # every field documents unit and default
        assert "default" in f.metadata["doc"], f.name


VARIANTS = [
    {},
    dict(use_force_dependent_shortening_prop_constant=True),
    dict(include_negative_mechanical_work=False, forbid_negative_total_power=False),
    dict(forbid_negative_total_power=False, enforce_minimum_heat_rate_per_muscle=False),
    dict(activation_rate_on=False, muscle_effort_scaling_factor=0.7),
    dict(use_force_dependent_shortening_prop_constant=True, mechanical_work_rate_on=False, decay_function_value=0.5),
]


@pytest.mark.parametrize("variant", range(len(VARIANTS)))
def test_smooth_model_converges_to_the_probe(variant):
    idx, u, a, lm, vm, f, fp, fl = _random_state(20, variant)
    ref = np.array([_probe(MetabolicParams(**VARIANTS[variant]), MASS[i], T.fmax[i], u[k], a[k],
                           lm[k] / T.lopt[i], vm[k], f[k], fp[k], fl[k]) for k, i in enumerate(idx)]).T
    scale = np.abs(ref).max(axis=0) + MASS[idx]  # per muscle: W, at least 1 W/kg x m
    errs = []
    for s in (1e-2, 1e-4, 1e-6):
        p = MetabolicParams(**VARIANTS[variant], velocity_smoothing=s, length_smoothing=s,
                            power_smoothing_w_per_kg=s)
        got = np.array(metabolic_rates(p, MASS[idx], _Rep(idx), u, a, lm, vm, f, fp, fl)[:4])
        errs.append(np.max(np.abs(got - ref) / scale))
    # first order in the scales: |P - max(-v, 0)| <= vs, Q's bias <= ps / 2 (per muscle, the
    # worst of 1080 states; measured 0.18-0.62, 2e-3-1e-2, 2e-5-1e-4)
    assert errs[0] < 1.0 and errs[1] < 0.02 and errs[2] < 2e-4, errs
    assert errs[2] < 2e-3 * errs[0] and errs[1] < 0.1 * errs[0]  # first order would be 1e-4, 1e-2


def test_default_model_at_default_smoothing_is_close_to_the_probe():
    idx, u, a, lm, vm, f, fp, fl = _random_state(20, 11)
    ref = np.array([_probe(P, MASS[i], T.fmax[i], u[k], a[k], lm[k] / T.lopt[i], vm[k], f[k], fp[k], fl[k])
                    for k, i in enumerate(idx)]).T
    got = np.array(metabolic_rates(P, MASS[idx], _Rep(idx), u, a, lm, vm, f, fp, fl)[:4])
    # whole-body sums (what the cost integrates): within 1 % of the exact probe
    assert np.abs(got.sum(axis=0).sum() - ref.sum(axis=0).sum()) < 0.01 * np.abs(ref).sum()


def test_hand_values_for_soleus():
    i = MUSCLE_INDEX["SOL_r"]
    m = 3549.0 / 0.25e6 * 1059.7 * 0.05  # 0.75218 kg (gait2392 soleus: Fmax 3549 N, lopt 5 cm)
    assert abs(MASS[i] - m) < 1e-12
    u, a, v, f, fp, fl = 0.5, 0.4, -0.2, 1000.0, 100.0, 0.9
    sel = np.array([i])
    act, maint, short, work, wpos = metabolic_rates(P, MASS[sel], _Rep(sel), *(np.array([x]) for x in (
        u, a, 0.05, v, f, fp, fl)))
    exc = (0.5 * np.sin(np.pi / 4), 0.5 * (1 - np.cos(np.pi / 4)))  # both A and M use u (probe)
    a_hand = m * (40 * exc[0] + 133 * exc[1])
    # L(1) of the smoothed curve: S1 = 1 - S2 = 2 (r(0.5) - r(0)), r(x) = (x + sqrt(x^2 + 0.02^2))/2
    step = 2 * (0.5 * (0.5 + np.sqrt(0.25 + 0.0004)) - 0.01)  # 0.9804
    m_hand = m * 0.5 * (1 + step) * step * (74 * exc[0] + 111 * exc[1])
    vs = 0.01 * 0.5  # 0.01 vmax, vmax = 10 lopt/s = 0.5 m/s
    q = np.hypot(v, vs)
    s_hand = 0.25 * (f + fp) * 0.5 * (q - v) * (1 - vs / q)  # alpha = 0.25 F_tot, P(v) ~ |v| - vs
    # the two floors are far away (E ~ 300 W, H ~ 100 W): their corrections ps^2 / (4 |x|) add
    # 1.5e-4 + 4.5e-4 W (ps = 0.5 W/kg x 0.752 kg)
    assert act[0] == pytest.approx(a_hand, rel=1e-12) and maint[0] == pytest.approx(m_hand, rel=1e-12)
    assert short[0] == pytest.approx(s_hand, abs=1e-3) and abs(s_hand - 0.25 * 1100 * (0.2 - vs)) < 0.01
    assert work[0] == pytest.approx(200.0, rel=1e-15) and wpos[0] == work[0]


def test_negative_total_power_is_forbidden_by_raising_shortening_heat():
    # soleus lengthening at 0.25 m/s under 2000 N of active force, resting excitation u = 0.05:
    # W = -500 W dwarfs the heat, the probe raises S so the muscle's total is 0 (smoothed:
    # Q(0) = ps / 2 = 0.25 W/kg x m), and the minimum heat rate keeps A + M + S >= 1 W/kg x m.
    i = MUSCLE_INDEX["SOL_r"]
    sel = np.array([i])
    args = [np.array([x]) for x in (0.05, 0.05, 0.05, 0.25, 2000.0, 50.0, 1.0)]
    act, maint, short, work, wpos = metabolic_rates(P, MASS[sel], _Rep(sel), *args)
    total = act + maint + short + work
    assert work[0] == -500.0 and wpos[0] == 0.0
    assert 0.0 < total[0] <= 0.5 * 0.5 * MASS[i] + 1e-12
    assert act[0] + maint[0] + short[0] >= 1.0 * MASS[i]
    # switched off: negative work is a refund, the total goes negative (the old behaviour)
    off = MetabolicParams(forbid_negative_total_power=False)
    assert sum(r[0] for r in metabolic_rates(off, MASS[sel], _Rep(sel), *args)[:4]) < -400.0


def test_minimum_heat_rate_for_a_resting_muscle():
    zeros = np.zeros(54)
    act, maint, short, work, _ = metabolic_rates(P, MASS, T, zeros, zeros, T.lopt, zeros, zeros, zeros, zeros)
    heat = act + maint + short
    # A = M = 0 at u = 0; the forbid floor gives S = Q(0) = ps / 2 = 0.25 W/kg x m, then the
    # minimum-heat floor adds Q(0.75) = (0.75 + sqrt(0.75^2 + 0.5^2)) / 2 = 0.8257 W/kg x m
    assert np.all(act == 0) and np.all(maint == 0) and np.all(work == 0)
    hand = 0.25 + 0.5 * (0.75 + np.sqrt(0.75 ** 2 + 0.5 ** 2))  # 1.0757 W/kg
    assert np.all(heat >= MASS) and np.allclose(heat, MASS * hand, rtol=1e-12)
    off = MetabolicParams(enforce_minimum_heat_rate_per_muscle=False)
    # without it only the forbid floor's Q(0) = ps / 2 remains
    heat_off = sum(metabolic_rates(off, MASS, T, zeros, zeros, T.lopt, zeros, zeros, zeros, zeros)[:3])
    assert np.allclose(heat_off, 0.25 * MASS, rtol=1e-12)


def test_lengthening_heat_of_the_force_dependent_form():
    # Bhargava 2004: alpha = 0.157 F_tot when lengthening, S = -alpha v < 0 (a negative heat)
    i = MUSCLE_INDEX["SOL_r"]
    sel = np.array([i])
    p = MetabolicParams(use_force_dependent_shortening_prop_constant=True, forbid_negative_total_power=False,
                        enforce_minimum_heat_rate_per_muscle=False)
    short = metabolic_rates(p, MASS[sel], _Rep(sel), *(np.array([x]) for x in (1.0, 1.0, 0.05, 0.1, 1000.0,
                                                                               0.0, 1.0)))[2]
    vs, q = 0.005, np.hypot(0.1, 0.005)
    damp = 0.5 * (1 - vs / q)  # N(v) = (q + v) damp ~ v - vs, P(v) = (q - v) damp ~ 0
    # shortening side alpha = 0.16 F_iso + 0.18 F_tot = 0.16 x 3549 + 0.18 x 1000 = 747.84 N, x P ~ 0
    assert short[0] == pytest.approx(-0.157 * 1000 * (q + 0.1) * damp + 747.84 * (q - 0.1) * damp, rel=1e-12)
    assert short[0] == pytest.approx(-0.157 * 1000 * (0.1 - 0.005), rel=5e-3)  # N(v) ~ v - vs


def test_work_split_is_exact_and_signed():
    idx, u, a, lm, vm, f, fp, fl = _random_state(20, 3)
    *_, work, wpos = metabolic_rates(P, MASS[idx], _Rep(idx), u, a, lm, vm, f, fp, fl)
    wneg = work - wpos
    assert np.all(wpos >= 0) and np.all(wneg <= 0) and np.any(wneg < 0) and np.any(wpos > 0)
    assert np.array_equal(wpos + wneg, work)


def test_shortening_heat_is_smooth_at_zero_velocity():
    vs = 0.01 * T.vmax[0]
    vm = np.array([-1e-4, 0.0, 1e-4]) * vs
    sel = np.zeros(3, int)
    p = MetabolicParams(forbid_negative_total_power=False, enforce_minimum_heat_rate_per_muscle=False)
    s = metabolic_rates(p, MASS[sel], _Rep(sel), np.ones(3), np.ones(3), np.full(3, T.lopt[0]), vm,
                        np.full(3, T.fmax[0]), np.zeros(3), np.ones(3))[2]
    # 0.25 F P(v): P(0) = 0 with zero slope, a quadratic minimum (isometric: no heat, as the probe)
    assert s[1] == 0.0 and abs(s[0] - s[2]) < 1e-3 * s[0]


def test_one_leg_at_twenty_percent_activation_isometric():
    # Right leg (first 24 muscles), u = a = 0.2, isometric at lopt, F = 0.2 fl Fmax.
    # Per kg: A = 20 sin(0.1 pi) + 66.5 (1 - cos(0.1 pi)) = 9.43 W/kg,
    #         M = L(1) (37 sin(0.1 pi) + 55.5 (1 - cos(0.1 pi))) = 0.971 * 14.15 = 13.74 W/kg;
    # x 13.3 kg of gait2354 right-leg muscle (its lumped Fmax make the leg heavy) = ~308 W;
    # S = 0.25 F P(0) = 0.25 F vs / 2 (the smoothing at v = 0) adds < 0.1 %.
    a = np.full(54, 0.2)
    fl = M.force_length_active(np.ones(54))
    rates = metabolic_rates(P, MASS, T, a, a, T.lopt, np.zeros(54), a * fl * T.fmax, np.zeros(54), fl)
    leg = sum(r[:24].sum() for r in rates[:4])
    hand = MASS[:24].sum() * (9.435 + 13.74)
    assert abs(leg - hand) < 0.01 * hand
    assert 200.0 < leg < 400.0


def test_basal_rate():
    assert basal_rate(TOTAL_MASS) == pytest.approx(1.2 * 75.1646, rel=1e-6)
    assert basal_rate(80.0, MetabolicParams(basal_coefficient=3.0, basal_exponent=0.75)) == pytest.approx(
        3.0 * 80.0 ** 0.75, rel=1e-14)
    assert basal_rate(80.0, MetabolicParams(basal_rate_on=False)) == 0.0
    with pytest.raises(ValueError, match="body mass"):
        basal_rate(0.0)


def test_switches_reach_the_simulator_from_the_toml_config():
    from model.problem import GaitConfig, GaitProblem
    cfg = from_mapping(GaitConfig, {"metabolics": {"basal_coefficient": BASAL_ANDERSON_PANDY_W_PER_KG,
                                                   "forbid_negative_total_power": False}}, "test [gait]")
    assert cfg.metabolics.forbid_negative_total_power is False
    prob = GaitProblem(cfg)
    try:
        assert prob.sim.metabolic_params is cfg.metabolics
        assert prob.sim.basal_w == pytest.approx(107.0 / 71.005 * prob.sim.body.mass, rel=1e-14)
        from model import fused
        assert prob.sim.fused.me[fused.ME_SW + 5] == 0.0  # the forbid switch, packed for the kernel
        assert prob.sim.fused.me[fused.ME_SW + 4] == 1.0  # minimum heat still on
    finally:
        prob.close()
    with pytest.raises(ValueError, match="unknown key"):
        from_mapping(GaitConfig, {"metabolics": {"no_such_switch": True}}, "test [gait]")
    x = np.linspace(-2, 5, 100001)
    assert np.all(maintenance_length_factor(x) >= 0)


def test_simulate_json_reports_work_split_and_the_config_switches_change_it(tmp_path):
    """`gaitopt simulate --json` (the installed command): metabolic.work_positive >= 0 >=
    metabolic.work_negative, adding up to metabolic.work (the net work the cost uses); a
    [gait.metabolics] table in the run TOML reaches the rollout (basal_coefficient 1.507 W/kg
    gives 1.507 x 75.1646 kg x 0.12 s of basal heat)."""
    import json
    import subprocess

    from helpers_proc import GAITOPT
    runs = {}
    for name, extra in (("default", ""), ("paper_basal", "[gait.metabolics]\nbasal_coefficient = 1.50694\n")):
        cfg = tmp_path / f"{name}.toml"
        cfg.write_text("[gait]\nduration_s = 0.12\nnodes = 4\n" + extra)
        out = subprocess.run([GAITOPT, "simulate", "--config", str(cfg), "--json"], capture_output=True,
                             text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        runs[name] = json.loads(out.stdout)["metabolic"]
    m = runs["default"]
    assert m["work_positive"] >= 0.0 >= m["work_negative"]
    assert m["work_positive"] + m["work_negative"] == pytest.approx(m["work"], rel=1e-9, abs=1e-9)
    assert m["basal"] == pytest.approx(1.2 * 75.1646 * 0.12, rel=1e-6)
    assert runs["paper_basal"]["basal"] == pytest.approx(1.50694 * 75.1646 * 0.12, rel=1e-6)
