"""The "It walks" criteria (model.io.walkcheck): the hump finder on hand-made force curves,
and the whole check on real rollouts: the default controls (the body sinks: a fall) and the
committed feasible point results/walking-progress/01p_feasible (periodic, but its left knee
is 31.6 deg RMS off the measured half cycle)."""
from pathlib import Path

import numpy as np
import pytest

from model.io.walkcheck import stance_humps, walk_check
from model.problem import GaitConfig, GaitProblem

REPO = Path(__file__).resolve().parents[2]


def _bump(t, c, w, h):
    return h * np.exp(-0.5 * ((t - c) / w) ** 2)


def test_humps_of_hand_made_stance_curves():
    dt, bw = 0.001, 700.0
    t = np.arange(0, 1.12, dt)
    stance = (t > 0.1) & (t < 0.75)
    two = np.where(stance, _bump(t, 0.25, 0.06, 1.2) + _bump(t, 0.6, 0.06, 1.1) + 0.5, 0.0) * bw
    p1, tr, p2 = stance_humps(two, dt, bw)
    assert p1 == pytest.approx(1.7, abs=0.02) and p2 == pytest.approx(1.6, abs=0.02)
    assert tr == pytest.approx(0.5 + _bump(0.425, 0.25, 0.06, 1.2) + _bump(0.425, 0.6, 0.06, 1.1), abs=0.02)
    # a periodic cycle whose stance wraps around the end of the array gives the same humps
    assert stance_humps(np.roll(two, 500), dt, bw) == pytest.approx((p1, tr, p2), abs=1e-9)
    one = np.where(stance, _bump(t, 0.42, 0.15, 1.3), 0.0) * bw
    q1, qt, q2 = stance_humps(one, dt, bw)
    assert qt >= min(q1, q2) - 0.05  # no trough below the lower peak: not walking's shape
    assert np.isnan(stance_humps(np.zeros_like(t), dt, bw)[0])


@pytest.fixture(scope="module")
def problem():
    p = GaitProblem(GaitConfig())
    yield p
    p.close()


def _by_name(wc):
    return {c.name: c for c in wc.criteria}


def test_default_controls_fall(problem):
    ev, traj = problem.simulate(problem.spec.x0)
    wc = walk_check(traj)
    c = _by_name(wc)
    assert not wc.ok and not c["pelvis_height_min_m"].ok
    assert c["pelvis_height_min_m"].value == pytest.approx(ev.info["min_pelvis_height_m"], abs=1e-9)
    # the speed is the centre of mass's, over the recorded 559 steps: the problem's own distance
    # / T within the last step's share (a sinking body's speed changes by ~0.2 % in 1 ms)
    assert c["speed_m_s"].value == pytest.approx(ev.info["distance_m"] / 0.56, rel=3e-3)


def test_committed_feasible_point(problem):
    x = np.load(REPO / "results" / "walking-progress" / "01p_feasible" / "x.npy")
    ev, traj = problem.simulate(x)
    c = _by_name(walk_check(traj))
    assert c["pelvis_height_min_m"].ok and c["flight_min_load_bw"].ok and c["speed_m_s"].ok
    assert c["grf_humps_min_bw"].ok  # two humps near 1.9 BW, trough ~0.37 BW
    assert not c["sagittal_rms_deg_max"].ok and "knee_angle_l" in c["sagittal_rms_deg_max"].detail
    # and it still meets all 90 terminal constraints with the current model (max 0.48 tol when
    # it was found): a model change that breaks the first feasible gait shows up here
    from model.symmetry import constraint_names
    from model.terminal import check
    chk = check(constraint_names(), problem.terminal_eq(ev.eq))
    assert chk.met, chk.summary()
    assert max(r.ratio for r in chk.rows) < 0.6
