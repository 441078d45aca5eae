"""model.stability on the real body: the probed point-space inverse inertia W against an
independent J M^-1 J^T (M from PyBullet's inverse dynamics, J^T from our kinematics kernel);
the predicted per-step growth against perturbations simulated through the real nonlinear step;
the stability report along the published gait (which must not change the rollout's bits)."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from model.gaitconfig import GaitConfig
from model.problem import GaitProblem
from model.rollout import Simulator
from model.stability import UNSTABLE_MARGIN, foot_stability, point_mobility, rollout_stability

RESULTS = Path(__file__).resolve().parents[2] / "results"
N = 23


@pytest.fixture(scope="module")
def walking():
    p = GaitProblem(GaitConfig(), engine="python")
    yield p, np.load(RESULTS / "walking" / "controls.npy")
    p.close()


def test_probed_mobility_is_j_minv_jt(walking):
    p, _ = walking
    body = p.sim.body
    q, qd = p.initial.q, p.initial.qd
    W = point_mobility(body, q, qd, p.config.dt_s)
    h0 = body.inverse_dynamics(q, np.zeros(N), np.zeros(N))
    M = np.column_stack([body.inverse_dynamics(q, np.zeros(N), np.eye(N)[j]) - h0 for j in range(N)])
    body.set_state(q, qd)
    JT = np.column_stack([body.contact_generalized_forces(np.eye(30)[j].reshape(10, 3)) for j in range(30)])
    W2 = JT.T @ np.linalg.solve(M, JT)
    # the probe sees one real step, whose end velocity is read at q + dt qd (so ~1 % apart)
    assert np.abs(W - W2).max() <= 0.03 * np.abs(W2).max()
    right = np.linalg.eigvalsh(W2[:15, :15])
    assert np.linalg.eigvalsh(0.5 * (W[:15, :15] + W[:15, :15].T)).max() == pytest.approx(right.max(), rel=0.01)
    # an inverse inertia seen through 15 point coordinates of a foot with fewer degrees of
    # freedom: positive semidefinite
    assert right.min() > -1e-9 * right.max()


def test_predicted_growth_is_what_the_real_step_does(walking):
    # t = 50 ms of the published gait: the right foot in stance. At b_max 400 (the model's)
    # the step is stable there; at 530 N s/m the analysis says it amplifies by rho ~1.3 per
    # step, and two rollouts 1e-10 apart must separate at that rate while still linear.
    p, x = walking
    u_hist, a0 = p._excitations(x)
    sim = Simulator(p.config.dt_s, fused=False)
    try:
        state = sim.run(sim.start(p.initial.q, p.initial.qd, a0), u_hist, 50)[0].state
        q, qd = sim.body.get_state()
        pos, vel = sim.body.contact_kinematics()
        W = point_mobility(sim.body, q, qd, p.config.dt_s)
        d = np.random.default_rng(0).standard_normal(N) * 1e-10
        seen = {}
        for b_max in (400.0, 530.0):
            sim.contact_params = dataclasses.replace(sim.contact_params, b_max=b_max)
            rho = foot_stability(W, sim.contact_params, pos, vel, state.bristle, p.config.dt_s)["right"]["rho"]
            paths = []
            for dq in (np.zeros(N), d):
                sim.body.set_state(q, qd + dq)
                s, v = state, []
                for k in range(50, 58):
                    s = sim.run(s, u_hist, k + 1)[0].state
                    v.append(sim.body.contact_kinematics()[1][:5].ravel())
                paths.append(np.array(v))
            sep = np.linalg.norm(paths[1] - paths[0], axis=1)
            seen[b_max] = (rho, (sep[6] / sep[2]) ** 0.25)  # per step, steps 3-7
        rho, grew = seen[530.0]
        assert rho > 1.2 and grew == pytest.approx(rho, rel=0.1), seen
        rho, grew = seen[400.0]
        assert rho < 1 + UNSTABLE_MARGIN and grew < 1.02, seen
    finally:
        sim.close()


def test_the_published_gait_stays_in_the_stable_region_and_keeps_its_bits(walking):
    p, x = walking
    out = rollout_stability(p, x, every=5)
    assert out["cost"] == p.evaluate(x).cost  # the probes between stretches change nothing
    assert out["samples"] == 112
    for foot, r in out["feet"].items():
        assert r["max_rho"] < 1 + UNSTABLE_MARGIN and r["unstable_fraction"] == 0.0, (foot, r)
