"""Foot-ground contact (model/contact.py): hand values, static load, friction, stability, smoothness."""
import numpy as np
import pytest

from model.contact import ContactParams, bristle_step, contact_forces, elastic_normal_force, initial_bristles

P = ContactParams()
G = 9.80665
FACTOR0 = 0.1 * np.log1p(np.exp(10.0))  # softplus factor of (C3) at zero velocity: 1.0000045


def _one_point(h, x=0.0, v=(0.0, 0.0, 0.0)):
    pos = np.zeros((10, 3))
    pos[:, 1] = 1.0  # the other nine points well above ground
    pos[0] = (x, h, 0.0)
    vel = np.zeros((10, 3))
    vel[0] = v
    return pos, vel


def test_vertical_force_vs_height_hand_values():
    for h in (-0.012, -0.005, 0.003):
        pos, vel = _one_point(h)
        f = contact_forces(P, pos, vel, initial_bristles(pos))
        hand = 75.1646 * G / 5 * np.exp(-(h + 0.010) / 0.004) * FACTOR0
        assert abs(f[0, 1] - hand) < 1e-9 * hand
        assert f[0, 0] == 0.0 and f[0, 2] == 0.0
    assert abs(elastic_normal_force(P, np.array(-0.010)) - 147.42) < 0.01


def test_force_negligible_well_above_ground():
    pos, vel = _one_point(0.05, v=(1.0, -1.0, 0.5))
    f = contact_forces(P, pos, vel, initial_bristles(pos) + 0.01)
    assert np.max(np.abs(f)) < 1e-3


def test_static_height_for_body_weight_on_five_points():
    # 5 points share 75.1646 kg: Fe(h) FACTOR0 = m g / 5 -> h = h_ref + lam ln(F_ref FACTOR0 5 / (m g))
    w = 75.1646 * G
    h = -0.010 + 0.004 * np.log(P.f_ref * FACTOR0 * 5 / w)
    assert -0.02 <= h <= -0.003
    pos = np.zeros((10, 3))
    pos[:, 1] = 1.0
    pos[:5, 1] = h
    f = contact_forces(P, pos, np.zeros((10, 3)), initial_bristles(pos))
    assert abs(f[:, 1].sum() - w) < 1e-6 * w


def test_horizontal_force_linear_in_displacement_for_loaded_point():
    pos, vel = _one_point(-0.010)
    fe = elastic_normal_force(P, np.array(-0.010))
    fx = []
    for d in (0.001, 0.002, 0.003):
        z = initial_bristles(pos)
        z[0, 0] = d
        fx.append(contact_forces(P, pos, vel, z)[0, 0])
    # the bristle's load-scaled relaxation (~0.002 1/s at this load) adds a damping force
    # 1e-7 relative: hence rtol 1e-6. Linear up to the saturation (C6) against mu Fy:
    # factor (1 + (|Fb| / (mu Fy))^4)^(-1/4) = 0.99994, 0.9990, 0.9951 at 1, 2, 3 mm
    fb = -fe * np.array([0.001, 0.002, 0.003]) / 0.010
    hand = fb / (1.0 + (fb / (0.8 * fe * FACTOR0)) ** 4) ** 0.25
    assert np.allclose(fx, hand, rtol=1e-6)
    assert np.allclose(fx, fb, rtol=5e-3)
    # at rest on an unstretched bristle, a velocity adds damping -beta (v - r z) = -beta v
    f = contact_forces(P, pos, _one_point(0, v=(0.1, 0, 0))[1], initial_bristles(pos))
    fb = -400.0 * fe / (fe + 50.0) * 0.1  # -29.87 N, then (C6): factor 0.99897
    assert abs(f[0, 0] - fb / (1.0 + (fb / (0.8 * fe * FACTOR0)) ** 4) ** 0.25) < 1e-9


def test_sliding_force_is_bounded_by_friction():
    # a loaded point sliding steadily at 0.5 m/s: the bristle saturates at mu l_h, so the
    # horizontal force tends to mu Fe (hand value), never above it
    pos, vel = _one_point(-0.010, v=(0.5, 0.0, 0.0))
    fe = elastic_normal_force(P, np.array(-0.010))
    z = initial_bristles(pos)
    peak = 0.0
    for _ in range(200):
        f = contact_forces(P, pos, vel, z)
        peak = max(peak, abs(f[0, 0]))
        z = bristle_step(P, pos, vel, z, 1e-3)
    # steady sliding: z = mu l_h v / s(v), s(v) = sqrt(v^2 + v_eps^2) - v_eps (Eq. C5), so the
    # bristle force is Fb = mu Fe v / s(v), then saturated by (C6) against mu Fy, Fy = Fe FACTOR0
    fb = 0.8 * fe * 0.5 / (np.sqrt(0.25 + 1e-6) - 1e-3)
    hand = fb / (1.0 + (fb / (0.8 * fe * FACTOR0)) ** 4) ** 0.25  # ~0.84 mu Fy (module doc)
    assert abs(f[0, 0]) == pytest.approx(hand, rel=5e-5)  # + the tiny air relaxation (2e-3 1/s)
    assert 0.83 * 0.8 * fe < abs(f[0, 0]) < 0.85 * 0.8 * fe
    # the onset transient (the bristle damper, up to beta v = 148 N) is held below mu Fy too
    assert peak < 0.8 * fe * FACTOR0


def test_tangential_force_vanishes_with_normal_force():
    # A loaded-posture point (Fe = F_ref at h_ref) lifting off at 0.5 m/s: the damping of (C3)
    # takes Fy to ~0 (c vy = 400/(147.4+50) * 0.5 = 1.01 > 1), while the bristle force of (C4)
    # scales with Fe. Without (C6) Fx = -beta v_x = -149 N * 0.3 = -45 N here.
    pos, vel = _one_point(-0.010, v=(0.3, 0.5, 0.0))
    z = initial_bristles(pos)
    z[0, 0] = 0.004
    f = contact_forces(P, pos, vel, z)
    fe = elastic_normal_force(P, np.array(-0.010))
    fy_hand = 0.1 * fe * np.log1p(np.exp((1.0 - 400.0 / (fe + 50.0) * 0.5) / 0.1))
    assert f[0, 1] == pytest.approx(fy_hand, rel=1e-12) and f[0, 1] < 0.1 * fe
    assert np.hypot(f[0, 0], f[0, 2]) < 0.8 * f[0, 1]
    # the factor of (C6): 1 at no load ratio, 2^(-1/4) at |Fb| = mu Fy, -> mu Fy / |Fb| beyond
    fy = np.array([10.0, 10.0, 10.0, 0.0])
    fb = np.array([0.0, 8.0, 800.0, 1.0])
    from model.contact import friction_saturation
    s = friction_saturation(P, fb, np.zeros(4), fy)
    assert s[0] == 1.0 and s[1] == pytest.approx(2 ** -0.25, rel=1e-14)
    assert s[2] * 800.0 == pytest.approx(8.0, rel=1e-6) and s[2] * 800.0 < 8.0
    assert s[3] * 1.0 < 1e-14  # no normal force: no tangential force (and no NaN)
    # smooth: converges to the hard Coulomb clip min(|Fb|, mu Fy) as p grows
    # (worst error at |Fb| = mu Fy: 1 - 2^(-1/p) = 0.043, 0.021, 0.0108)
    for p, tol in ((16.0, 0.044), (32.0, 0.022), (64.0, 0.011)):
        sp = friction_saturation(ContactParams(friction_sharpness=p), fb[:3], np.zeros(3), fy[:3])
        hard = np.minimum(fb[:3], 8.0)
        assert np.max(np.abs(sp * fb[:3] - hard)) <= tol * 8.0


def test_rollout_tangential_force_within_friction_cone_at_every_step():
    # The default controls' half cycle (the left foot is in the air at t = 0: before (C6) it
    # carried 21.7 N horizontally with Fy = 0): |F_xz| <= mu Fy at every point and step.
    from model.problem import GaitConfig, GaitProblem
    prob = GaitProblem(GaitConfig())
    try:
        _, traj = prob.simulate(prob.spec.x0)
    finally:
        prob.close()
    f = traj.contact_force  # (T, 10, 3) N
    assert traj.t[0] == 0.0 and f.shape[0] == 560
    ft = np.hypot(f[..., 0], f[..., 2])
    assert np.all(ft <= 0.8 * f[..., 1] + 1e-12)
    left = f[0, 5:]  # the left foot's five points at t = 0
    assert left[:, 1].sum() < 1.0 and np.hypot(left[:, 0], left[:, 2]).sum() < 0.8
    # and the count of the issue: samples with |Fy| < 1 N but tangential force > 1 N
    fy_foot = f[:, 5:, 1].sum(axis=1)
    ft_foot = np.hypot(f[:, 5:, 0].sum(axis=1), f[:, 5:, 2].sum(axis=1))
    assert int(np.sum((fy_foot < 1.0) & (ft_foot > 1.0))) == 0


def test_ground_never_pulls():
    rng = np.random.default_rng(0)
    pos = rng.uniform(-0.03, 0.05, (10, 3))
    vel = rng.uniform(-5, 5, (10, 3))
    f = contact_forces(P, pos, vel, initial_bristles(pos))
    assert np.all(f[:, 1] >= 0.0)


def test_bristle_relaxes_in_air_and_holds_when_loaded_and_still():
    pos, vel = _one_point(0.03)
    z = initial_bristles(pos) + np.array([0.01, 0.0])
    for _ in range(5):
        z = bristle_step(P, pos, vel, z, 1e-3)
    assert abs(z[0, 0]) < 1e-4  # relaxed within 5 ms off the ground
    pos, vel = _one_point(-0.010)
    stuck = initial_bristles(pos) + np.array([0.5 * 0.8 * 0.010, 0.0])  # half the friction limit
    z = stuck.copy()
    for _ in range(500):
        z = bristle_step(P, pos, vel, z, 1e-3)
    assert np.allclose(z[0], stuck[0], rtol=1e-2)  # a still, loaded point keeps its spring


def _drop(m, h0, v0, t_end, push=(0.0, 0.0), dt=1e-3):
    """Point mass on contact point 0, semi-implicit Euler (as PyBullet applies external forces)."""
    pos, vel = _one_point(h0, v=v0)
    z = initial_bristles(pos)
    hs = []
    for _ in range(int(round(t_end / dt))):
        f = contact_forces(P, pos, vel, z)
        z = bristle_step(P, pos, vel, z, dt)
        vel[0] += (f[0] + np.array([push[0], -m * G + push[1], 0.0])) / m * dt
        pos[0] += vel[0] * dt
        hs.append(pos[0, 1])
    return pos[0].copy(), vel[0].copy(), np.array(hs)


def test_touch_down_does_not_bounce_and_settles():
    # A fifth of the body (15 kg) landing at 0.5 m/s (heel strike is ~0.3-0.5 m/s vertically):
    # the point never leaves the ground again and settles at h_ref.
    p, _, hs = _drop(15.0, 0.0, (0.0, -0.5, 0.0), 0.56)
    assert np.max(hs[np.argmin(hs):]) < 0.0
    assert abs(p[1] + 0.010) < 1e-4


def test_light_toe_is_stable_at_1ms_under_push_off_load():
    # toes segment (0.22 kg, effective ~0.26 kg) pressed by 600 N: converges, no oscillation
    p, v, hs = _drop(0.26, 0.0, (0.0, 0.0, 0.0), 0.3, push=(0.0, -600.0 + 0.26 * G))
    expected = -0.010 + 0.004 * np.log(P.f_ref * FACTOR0 / 600.0)
    assert abs(p[1] - expected) < 1e-6 and np.std(hs[-100:]) < 1e-7


def test_rollout_is_smooth_for_finite_differences():
    # 15 kg point landing with forward speed (stick after slip), 0.56 s: d x_final / d v_x0.
    def final(vx):
        return _drop(15.0, 0.01, (vx, -0.3, 0.0), 0.56)[0][0]

    grads = [(final(0.4 + h) - final(0.4 - h)) / (2 * h) for h in (1e-3, 1e-4, 1e-5)]
    assert abs(grads[1]) > 1e-3
    assert np.ptp(grads) < 0.01 * abs(grads[1])


def test_shapes_and_params_are_checked():
    with pytest.raises(ValueError, match="pos"):
        initial_bristles(np.zeros((9, 3)))
    with pytest.raises(ValueError, match="decay"):
        ContactParams(decay=0.0)
    with pytest.raises(ValueError, match="friction_sharpness"):
        ContactParams(friction_sharpness=65.0)


def test_a_gait_contact_table_reaches_both_rollout_paths_and_the_problem_digest(tmp_path):
    """[gait.contact] in a run TOML: its constants reach the compiled kernel and the numpy
    reference step alike (the same cost to 1e-9), change the rollout, and change the problem's
    digest (so a checkpoint of the default model cannot be resumed under it); the default
    table leaves the digest the published runs have. A bad value names its place."""
    from coordinator.runconfig import load_run_config, problem_section
    from model.configtools import ConfigError
    from model.problem import GaitConfig, GaitProblem
    from model.registry import make_problem
    from model.rollout import Simulator

    short = "problem = \"gait\"\n[gait]\nduration_s = 0.2\nnodes = 5\n"
    (tmp_path / "soft.toml").write_text(short + "[gait.contact]\nb_max = 150.0\n")
    (tmp_path / "default.toml").write_text(short + "[gait.contact]\nb_max = 400.0\n")
    (tmp_path / "bad.toml").write_text(short + "[gait.contact]\nb_max = -1.0\n")
    probs = {n: make_problem("gait", problem_section(load_run_config(str(tmp_path / f"{n}.toml"))))
             for n in ("soft", "default")}
    plain = GaitProblem(GaitConfig(duration_s=0.2, nodes=5))
    try:
        soft = probs["soft"]
        assert soft.sim.contact_params.b_max == 150.0 and soft.config.contact == ContactParams(b_max=150.0)
        x = np.full(soft.spec.n, 0.1)
        cost = soft.evaluate(x).cost
        assert cost != plain.evaluate(x).cost
        # the numpy reference loop with the same constants
        ref = Simulator(soft.config.dt_s, fused=False, contact_params=ContactParams(b_max=150.0))
        try:
            u_hist, a0 = soft._excitations(x)
            end, _ = ref.run(ref.start(soft.initial.q, soft.initial.qd, a0), u_hist, soft.n_steps)
            assert soft._finish(end, a0).cost == pytest.approx(cost, rel=1e-9)
        finally:
            ref.close()
        assert soft.spec.digest != plain.spec.digest
        assert probs["default"].spec.digest == plain.spec.digest
    finally:
        for p in (*probs.values(), plain):
            p.close()
    with pytest.raises(ConfigError, match=r"contact.*b_max.*-1"):
        make_problem("gait", problem_section(load_run_config(str(tmp_path / "bad.toml"))))
