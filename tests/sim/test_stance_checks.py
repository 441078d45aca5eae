"""Checks of the gait problem where the solver goes: on a stance-phase control vector (one
that keeps the body up for the whole half cycle), not at the default x, where the body
collapses. Finite differences per entry at two steps, the 1 ms step against 0.5 ms, and the
left/right mirror over the whole half cycle.

Budget: ~20 s (about 100 restarted rollouts and three full ones).
"""
import numpy as np
import pytest

from model.gait2354 import MUSCLE_INDEX, MUSCLE_MIRROR
from model.problem import GaitConfig, GaitProblem
from model.symmetry import mirror_coordinates

#: Constant excitations (and initial activations) of the antigravity and stabilising muscles
#: that hold the body up through the half cycle (measured: lowest pelvis height 0.83 m, it
#: moves 0.62 m forward); 0.05 elsewhere, the default guess. A stand-in for a walking stance.
STANCE = {"VAS": 0.2, "SOL": 0.2, "GAS": 0.1, "GMAXL": 0.2, "GMAXM": 0.2, "HAMS": 0.1, "ERCSPN": 0.1,
          "GMEDA": 0.2, "GMEDP": 0.2, "RF": 0.1, "DFIN": 0.06, "PFEV": 0.1, "PFIN": 0.1, "ILPSO": 0.06,
          "ADM": 0.06}


def stance_controls(problem: GaitProblem) -> np.ndarray:
    lay = problem.layout
    nodes = np.full((lay.free_nodes, 54), 0.05)
    a0 = np.full(54, 0.05)
    for name, v in STANCE.items():
        for side in "rl":
            nodes[:, MUSCLE_INDEX[f"{name}_{side}"]] = v
            a0[MUSCLE_INDEX[f"{name}_{side}"]] = v
    return lay.join(nodes, a0)


@pytest.fixture(scope="module")
def problem():
    p = GaitProblem(GaitConfig())
    yield p
    p.close()


@pytest.fixture(scope="module")
def stance(problem):
    x = stance_controls(problem)
    ev = problem.evaluate(x)
    assert ev.ok and ev.info["fell"] == 0.0 and ev.info["min_pelvis_height_m"] > 0.8
    return x


def _columns(problem, n=40):
    """n columns spread over muscles, nodes and the initial activations (deterministic)."""
    lay = problem.layout
    cols = [lay.excitation_index((7 * k) % 54, k % lay.free_nodes) for k in range(n - 6)]
    cols += [lay.activation_index(m) for m in (0, 12, 14, 30, 48, 52)]
    return sorted(set(cols))


#: Agreement required of forward differences at h = 1e-5 and 1e-6, per entry of the cost and
#: of each of the 90 constraints: 5 % of the entry, or an absolute floor of 0.01 per unit
#: control. Why that floor: a Jacobian entry wrong by 0.01 predicts a constraint wrong by
#: 0.01 x |dx| <= 1e-3 (rad, rad/s or activation) for the steps of |dx| <= 0.1 the SQP takes,
#: under the 0.5 deg = 8.7e-3 rad tolerance the solve must meet; entries below it are noise
#: of the scale of the rollout's rounding (measured on 40 columns: 1e-5 vs 1e-6 within 5 % for
#: all but 0.03 % of the entries, those within 4e-5 absolute; 1e-4 vs 1e-5 put one entry in
#: 1,200 just past 5 %, the O(h) truncation of the larger step).
FD_REL, FD_FLOOR = 0.05, 0.01


def test_finite_differences_agree_per_entry_at_two_steps(problem, stance):
    nom = problem.nominal(stance)
    f0 = np.concatenate([[nom.evaluation.cost], nom.evaluation.eq])
    cols = _columns(problem)
    assert len(cols) >= 40
    worst = 0.0
    for i in cols:
        d = []
        for h in (1e-5, 1e-6):
            ev = problem.evaluate_perturbed(nom, i, h)
            assert ev.ok, (i, h, ev.reason)
            d.append((np.concatenate([[ev.cost], ev.eq]) - f0) / h)
        a, b = d
        bad = np.abs(a - b) > np.maximum(FD_REL * np.abs(b), FD_FLOOR)
        assert not bad.any(), (problem.spec.variable_names[i], np.flatnonzero(bad), a[bad], b[bad])
        worst = max(worst, float(np.max(np.abs(a - b) / np.maximum(np.abs(b), FD_FLOOR))))
    print(f"worst relative disagreement of 1e-5 vs 1e-6 forward differences: {worst:.4f}")


def test_half_millisecond_step_agrees_with_one_millisecond(stance):
    """The 1 ms step against 0.5 ms on the stance trajectory (measured: cost 0.59 %, angles
    6.0e-3 rad, velocities 0.12 rad/s apart; 0.5 vs 0.25 ms: 0.28 %, 4.4e-3 rad, 0.083 rad/s,
    i.e. first-order convergence). The bounds catch a step that stops converging."""
    res = {}
    for dt in (0.001, 0.0005):
        p = GaitProblem(GaitConfig(dt_s=dt))
        try:
            res[dt] = p.evaluate(stance)
        finally:
            p.close()
    a, b = res[0.001], res[0.0005]
    assert a.ok and b.ok
    d = np.abs(a.eq - b.eq)
    print(f"1 ms vs 0.5 ms: cost {a.cost:.3f} vs {b.cost:.3f} ({abs(a.cost - b.cost) / b.cost:.2%}), "
          f"angles {d[:18].max():.2e} rad, velocities {d[18:36].max():.3f} rad/s, activations {d[36:].max():.1e}")
    assert abs(a.cost - b.cost) < 0.015 * b.cost
    assert d[:18].max() < 0.015 and d[18:36].max() < 0.3 and d[36:].max() < 1e-9


def test_mirrored_controls_mirror_the_whole_half_cycle(problem, stance):
    sim, init = problem.sim, problem.initial
    x = np.clip(stance + np.random.default_rng(7).uniform(0, 0.05, stance.size), 0, 1)
    u, a0 = problem._excitations(x)
    end, _ = sim.run(sim.start(init.q, init.qd, a0), u, problem.n_steps)
    endm, _ = sim.run(sim.start(mirror_coordinates(init.q), mirror_coordinates(init.qd), a0[MUSCLE_MIRROR]),
                      u[:, MUSCLE_MIRROR], problem.n_steps)
    assert not end.diverged and end.state.min_pelvis_height > 0.8
    # measured 4e-12 rad and 2e-11 rad/s after 560 steps: left and right are exact mirror images
    np.testing.assert_allclose(endm.q, mirror_coordinates(end.q), atol=1e-9)
    np.testing.assert_allclose(endm.qd, mirror_coordinates(end.qd), atol=1e-8)
    np.testing.assert_allclose(endm.state.a, end.state.a[MUSCLE_MIRROR], atol=1e-12)
