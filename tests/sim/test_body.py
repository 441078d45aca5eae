"""model.body (PyBullet) against model.kinematics (numpy, from the JSON) and basic mechanics."""
import numpy as np
import pytest

from model import body as B
from model import body_kernels as BK
from model import body_links as L
from model import kinematics as K
from model.gait2354 import COORD_INDEX, TOTAL_MASS, bodies_json
from model.rollout import benchmark_step

G = np.array([0.0, -9.80665, 0.0])
RANGES = np.array([c["range"] for b in bodies_json()["bodies"] for c in b["joint"]["coordinates"]])
ORDER = [c["name"] for b in bodies_json()["bodies"] for c in b["joint"]["coordinates"]]


def random_posture(rng) -> np.ndarray:
    """q (23,) uniform within every coordinate's JSON range (pelvis translations within 1 m)."""
    q = np.zeros(23)
    for (lo, hi), name in zip(RANGES, ORDER):
        if name in ("pelvis_tx", "pelvis_ty", "pelvis_tz"):
            lo, hi = -1.0, 1.0
        q[COORD_INDEX[name]] = rng.uniform(lo, hi)
    return q


def standing() -> np.ndarray:
    q = np.zeros(23)
    q[COORD_INDEX["pelvis_ty"]] = L.STANDING_PELVIS_TY
    return q


PATHS = ("joint_torques", "external_forces")


@pytest.fixture(scope="module")
def body():
    with B.Body() as b:
        yield b


def test_joint_angles_read_back(body):
    rng = np.random.default_rng(0)
    q, qd = random_posture(rng), rng.normal(0.0, 2.0, 23)
    body.set_state(q, qd)
    q1, qd1 = body.get_state()
    assert np.array_equal(q1, q) and np.array_equal(qd1, qd)


def test_forward_kinematics_matches_numpy(body):
    rng = np.random.default_rng(1)
    for _ in range(6):
        q, qd = random_posture(rng), rng.normal(0.0, 1.0, 23)
        body.set_state(q, qd)
        fk = K.forward_kinematics(q)
        pos, quat = body.body_poses()
        for i, name in enumerate(body.body_names):
            R, p = fk[name]
            assert np.abs(pos[i] - p).max() < 1e-9, name
            assert np.abs(BK.quat_to_matrix(quat[i:i + 1])[0] - R).max() < 1e-9, name
        cp, cv = body.contact_kinematics()
        ref = np.array([K.point_in_world(fk, n, pt) for n, pt in L.CONTACT_POINTS])
        assert np.abs(cp - ref).max() < 1e-9
        # velocities: central differences of the numpy kinematics along qd
        h = 1e-6

        def pts(qq):
            f = K.forward_kinematics(qq)
            return np.array([K.point_in_world(f, n, pt) for n, pt in L.CONTACT_POINTS])

        fd = (pts(q + h * qd) - pts(q - h * qd)) / (2 * h)
        assert np.abs(cv - fd).max() < 1e-6
        c, v = body.com()
        assert np.abs(c - K.center_of_mass(q)).max() < 1e-9
        fdc = (K.center_of_mass(q + h * qd) - K.center_of_mass(q - h * qd)) / (2 * h)
        assert np.abs(v - fdc).max() < 1e-6


def test_kinematics_current_after_step(body):
    """After stepSimulation Bullet's cached link frames lag one step behind; the reads must not."""
    rng = np.random.default_rng(5)
    body.set_state(random_posture(rng) * 0.5, rng.normal(0.0, 3.0, 23))
    body.step(np.zeros(23), np.zeros((10, 3)))
    q, _ = body.get_state()
    fk = K.forward_kinematics(q)
    cp, _ = body.contact_kinematics()
    ref = np.array([K.point_in_world(fk, n, pt) for n, pt in L.CONTACT_POINTS])
    assert np.abs(cp - ref).max() < 1e-9
    body.step(np.zeros(23), np.zeros((10, 3)))
    q, _ = body.get_state()
    pos, _ = body.body_poses()
    fk = K.forward_kinematics(q)
    assert np.abs(pos - np.array([fk[n][1] for n in body.body_names])).max() < 1e-9


@pytest.mark.parametrize("path", PATHS)
def test_forces_use_current_frames_after_a_step(path):
    """Forces applied right after a step (moving body) act where a fresh body in the same state
    would apply them."""
    rng = np.random.default_rng(6)
    q0, qd0 = random_posture(rng) * 0.5, rng.normal(0.0, 3.0, 23)
    F = rng.normal(0.0, 300.0, (10, 3))
    tau = np.zeros(23)
    with B.Body(contact_path=path) as a, B.Body(contact_path=path) as c:
        a.set_state(q0, qd0)
        a.step(tau, np.zeros((10, 3)))
        q1, qd1 = a.get_state()
        a.step(tau, F)  # no contact_kinematics() call in between: step must refresh the frames
        c.set_state(q1, qd1)
        c.step(tau, F)
        sa, sc = np.concatenate(a.get_state()), np.concatenate(c.get_state())
    assert np.abs(sa - sc).max() < 1e-10


def test_contact_points_layout():
    assert len(L.CONTACT_POINTS) == 10
    assert [b for b, _ in L.CONTACT_POINTS] == ["calcn_r"] * 4 + ["toes_r"] + ["calcn_l"] * 4 + ["toes_l"]
    for (br, pr), (bl, pl) in zip(L.CONTACT_POINTS[:5], L.CONTACT_POINTS[5:]):
        assert bl == br[:-2] + "_l" and pl == (pr[0], pr[1], -pr[2])
    q = standing()
    fk = K.forward_kinematics(q)
    pts = np.array([K.point_in_world(fk, n, pt) for n, pt in L.CONTACT_POINTS])
    assert np.abs(pts[:, 1]).max() < 1e-12  # flat foot on y = 0 in the neutral posture
    assert 0.95 < L.STANDING_PELVIS_TY < 0.97
    ankle = fk["talus_r"][1][1]
    assert 0.065 <= ankle <= 0.08  # sole below the ankle centre
    heel_to_toe = pts[4, 0] - pts[0, 0]
    assert 0.2 < heel_to_toe < 0.26


def test_total_mass(body):
    assert body.mass == pytest.approx(75.1646, abs=1e-9)
    assert TOTAL_MASS == pytest.approx(75.1646, abs=1e-9)


def test_free_drop_falls_at_g():
    rng = np.random.default_rng(2)
    q0 = random_posture(rng) * 0.3
    q0[COORD_INDEX["pelvis_ty"]] = 1.0
    with B.Body() as b:
        b.set_state(q0, np.zeros(23))
        c0, _ = b.com()
        n = 300
        for _ in range(n):  # PD hold of the joints (their torques stay ~0 in free fall); gains
            q, qd = b.get_state()  # low enough for the 1e-4 kg m^2 toes at dt = 1 ms
            tau = np.zeros(23)
            tau[6:] = -2.0 * (q[6:] - q0[6:]) - 0.01 * qd[6:]
            b.step(tau, np.zeros((10, 3)))
        c1, v1 = b.com()
        q1, _ = b.get_state()
    t = n * b.dt
    drop = c1 - c0
    # continuous 0.5 g t^2; the semi-implicit Euler of Bullet gives 0.5 g dt^2 n (n + 1)
    assert drop[1] == pytest.approx(-0.5 * 9.80665 * t * t, abs=0.5 * 9.80665 * t * b.dt + 1e-9)
    assert drop[1] == pytest.approx(-0.5 * 9.80665 * b.dt ** 2 * n * (n + 1), abs=1e-9)
    assert v1[1] == pytest.approx(-9.80665 * t, abs=1e-9)  # no linear damping
    assert np.abs(drop[[0, 2]]).max() < 1e-9 and np.abs(v1[[0, 2]]).max() < 1e-9
    assert np.abs(q1[6:] - q0[6:]).max() < 1e-9


@pytest.mark.parametrize("path", PATHS)
def test_contact_forces_act_at_the_points(path):
    """After one step from rest, momentum = dt (sum F + M g) and angular momentum about the
    origin = dt (sum p_i x F_i + c x M g): the lever arms are the contact points (far from the
    origin here, so stale link frames or a wrong point would show). For the joint_torques path
    this is the physical check that J^T F in the joint torques IS the force at the point."""
    rng = np.random.default_rng(3)
    q = random_posture(rng) * 0.4
    q[[COORD_INDEX["pelvis_tx"], COORD_INDEX["pelvis_ty"], COORD_INDEX["pelvis_tz"]]] = (1.5, 1.0, -0.7)
    F = rng.normal(0.0, 300.0, (10, 3))
    with B.Body(contact_path=path) as b:
        b.set_state(random_posture(rng), np.zeros(23))
        sid = b.save()
        b.set_state(q, np.zeros(23))
        pos, _ = b.contact_kinematics()
        c, _ = b.com()
        b.restore(sid)  # make the cached link frames stale on purpose
        b.set_state(q, np.zeros(23))
        b.step(np.zeros(23), F)
        _, qd1 = b.get_state()
        # momentum of the new velocities in the start configuration: exactly dt x accelerations
        b.set_state(q, qd1)
        P, H = b.momentum()
    # 1e-4 kg of the tx link is held by the fixed base in y: m g dt = 1e-6 kg m/s
    assert np.abs(P - b.dt * (F.sum(axis=0) + b.mass * G)).max() < 2e-6
    Hexp = b.dt * (np.cross(pos, F).sum(axis=0) + np.cross(c, b.mass * G))
    assert np.abs(H - Hexp).max() < 1e-5  # |H| ~ 4 kg m^2/s; wrong lever arms give ~1
    assert np.abs(H).max() > 1.0


def test_no_angular_damping():
    """A spinning, flexing body in free fall keeps its angular momentum about its COM over 0.2 s
    (Bullet's default damping of 0.04/s would lose ~1-2 %; the first-order integrator error is
    ~2.5e-3 at dt = 1 ms and ~2.5e-4 at the dt = 0.1 ms used here)."""
    rng = np.random.default_rng(4)
    q = standing()
    q[[6, 9]] = (0.3, -0.5)
    qd = rng.uniform(-1.0, 1.0, 23)
    qd[0:6] = 0.0
    qd[COORD_INDEX["pelvis_rotation"]] = 2.0
    qd[COORD_INDEX["mtp_angle_r"]] = 150.0  # above Bullet's default 100 rad/s joint clamp
    with B.Body(dt=1e-4) as b:
        b.set_state(q, qd)
        b.step(np.zeros(23), np.zeros((10, 3)))
        assert b.get_state()[1][COORD_INDEX["mtp_angle_r"]] > 100.0
        qd[COORD_INDEX["mtp_angle_r"]] = 1.0
        b.set_state(q, qd)
        c0, _ = b.com()
        _, H0 = b.momentum(about=c0)
        for _ in range(2000):
            b.step(np.zeros(23), np.zeros((10, 3)))
        c1, _ = b.com()
        _, H1 = b.momentum(about=c1)
    assert np.linalg.norm(H1 - H0) / np.linalg.norm(H0) < 1e-3


def _run(b: B.Body, n: int, rng_seed: int, record: list | None = None):
    """n steps with state-dependent contact springs and PD torques plus seeded noise."""
    rng = np.random.default_rng(rng_seed)
    for _ in range(n):
        q, qd = b.get_state()
        pos, vel = b.contact_kinematics()
        f = np.zeros((10, 3))
        pen = np.maximum(0.0, 0.01 - pos[:, 1])
        f[:, 1] = 2.0e5 * pen - 300.0 * vel[:, 1] * (pen > 0)
        f[:, 0] = -200.0 * vel[:, 0] * (pen > 0)
        tau = np.zeros(23)
        tau[6:] = -300.0 * q[6:] - 10.0 * qd[6:] + rng.normal(0.0, 5.0, 17)
        b.step(tau, f)
        if record is not None:
            record.append(np.concatenate(b.get_state()))
    return np.concatenate(b.get_state())


def test_save_restore_continuation_is_bitwise_identical():
    with B.Body() as b:
        b.set_state(standing(), np.zeros(23))
        _run(b, 40, 10)
        sid = b.save()
        full = _run(b, 60, 11)
        b.restore(sid)  # link frames are now stale (60 steps later) unless recomputed
        again = _run(b, 60, 11)
        b.remove(sid)
    assert np.array_equal(full, again)
    assert not np.allclose(full[:23], standing())  # it did move


def test_two_bodies_are_bitwise_identical():
    with B.Body() as a, B.Body() as b:
        ra, rb = [], []
        for body, rec in ((a, ra), (b, rb)):
            body.set_state(standing(), np.zeros(23))
            _run(body, 80, 12, rec)
    assert np.array_equal(np.array(ra), np.array(rb))


def test_bad_input_is_named(body):
    with pytest.raises(ValueError, match="pelvis"):
        tau = np.zeros(23)
        tau[4] = 1.0
        body.step(tau, np.zeros((10, 3)))
    with pytest.raises(ValueError, match="contact_forces"):
        body.step(np.zeros(23), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="set_state"):
        body.set_state(np.zeros(22), np.zeros(23))
    with pytest.raises(ValueError, match="dt"):
        B.Body(dt=0.0)


def test_benchmark_runs():
    r = benchmark_step(50)
    assert r["n"] == 50 and r["us_per_step"] > 0.0


# ---- the joint_torques path (own chain kinematics, contact forces as J^T F) against the
# ---- reference external_forces path (PyBullet link states, applyExternalForce per point)

def test_chain_kinematics_matches_pybullet_link_states():
    """Contact points and velocities from the compiled FK of the joint state equal PyBullet's
    link-state path to rounding (positions ~1 m, velocities ~10 m/s here)."""
    rng = np.random.default_rng(20)
    with B.Body() as a, B.Body(contact_path="external_forces") as r:
        for _ in range(8):
            q, qd = random_posture(rng), rng.normal(0.0, 3.0, 23)
            a.set_state(q, qd)
            r.set_state(q, qd)
            pa, va = a.contact_kinematics()
            pr, vr = r.contact_kinematics()
            assert np.abs(pa - pr).max() < 1e-14 * max(1.0, np.abs(pr).max()) * 10
            assert np.abs(va - vr).max() < 1e-13 * max(1.0, np.abs(vr).max())
            assert np.abs(vr).max() > 1.0  # the velocities are not trivially zero


def _point_jacobians(q: np.ndarray) -> np.ndarray:
    """(10, 3, 23) d p_k / d q by central differences of model.kinematics (independent FK)."""
    h = 1e-6
    J = np.zeros((10, 3, 23))
    for i in range(23):
        dq = np.zeros(23)
        dq[i] = h
        fp, fm = K.forward_kinematics(q + dq), K.forward_kinematics(q - dq)
        J[:, :, i] = [(K.point_in_world(fp, n, pt) - K.point_in_world(fm, n, pt)) / (2 * h)
                      for n, pt in L.CONTACT_POINTS]
    return J


def test_joint_forces_are_virtual_work_of_the_contact_forces():
    """tau + J^T F from the kernel equals tau + sum_k (dp_k/dq)^T F_k with the Jacobian from
    finite differences of the numpy kinematics (virtual work; F ~ 300 N, lever arms ~1 m)."""
    rng = np.random.default_rng(21)
    with B.Body() as b:
        for _ in range(3):
            q = random_posture(rng)
            b.set_state(q, np.zeros(23))
            pos, _ = b.contact_kinematics()
            F = rng.normal(0.0, 300.0, (10, 3))
            tau = np.zeros(23)
            tau[6:] = rng.normal(0.0, 50.0, 17)
            out = np.zeros(23)
            BK.joint_forces(tau, F, b._pos, b._origin, b._axis_w, L.PB_JOINT_ARR, L.PARENT, L.PRISMATIC,
                           L.CP_LINK_ARR, out)
            ref = tau + np.einsum("kci,kc->i", _point_jacobians(q), F)
            assert np.abs(out - ref).max() < 1e-5 * np.abs(ref).max()
            # exact parts: the pelvis translations get the summed force, the torso nothing
            assert np.allclose(out[3:6], F.sum(axis=0), rtol=0, atol=1e-12)
            assert np.array_equal(out[20:23], tau[20:23])


def test_one_step_matches_external_forces_path():
    """Same state, torques and contact forces: the state after one step agrees with the
    applyExternalForce path to rounding (Featherstone's spatial-force propagation vs J^T F)."""
    rng = np.random.default_rng(22)
    with B.Body() as a, B.Body(contact_path="external_forces") as r:
        for _ in range(6):
            q, qd = random_posture(rng), rng.normal(0.0, 2.0, 23)
            F = rng.normal(0.0, 300.0, (10, 3))
            tau = np.zeros(23)
            tau[6:] = rng.normal(0.0, 20.0, 17)
            a.set_state(q, qd)
            r.set_state(q, qd)
            a.step(tau, F)
            r.step(tau, F)
            sa, sr = np.concatenate(a.get_state()), np.concatenate(r.get_state())
            # ~1e-13 typically; up to ~2e-12 of the largest rate where 300 N acts on the light
            # toes (1e-3 kg m^2: the mass matrix is ill-conditioned, ~1e4 rad/s^2 there)
            assert np.abs(sa - sr).max() < 1e-11 * max(1.0, np.abs(sr).max())
            assert np.abs(sr[23:] - qd).max() > 1e-3  # the forces did change the motion


def test_rollout_cost_matches_external_forces_path():
    """A whole 0.56 s rollout (initial state solve + walking half cycle) with the reference
    body gives the same cost and constraints to 1e-9 relative."""
    from model.problem import GaitConfig, GaitProblem
    from model.rollout import Simulator

    fast, ref = GaitProblem(GaitConfig()), GaitProblem(GaitConfig())
    try:
        sim = Simulator(ref.config.dt_s, engine="python")  # the per-step loop through the pybullet module
        sim.body.close()
        sim.body = B.Body(ref.config.dt_s, contact_path="external_forces")
        ref.__dict__["sim"] = sim
        x = np.clip(fast.spec.x0 + np.random.default_rng(23).normal(0, 0.02, fast.spec.n), 0, 1)
        e, f = fast.evaluate(x), ref.evaluate(x)
        assert e.ok and f.ok
        assert e.cost == pytest.approx(f.cost, rel=1e-9)
        assert np.abs(e.eq - f.eq).max() <= 1e-9 * max(1.0, np.abs(f.eq).max())
        assert fast.sim.body.contact_path == "joint_torques"
    finally:
        fast.close()
        ref.close()


def test_state_reads_are_fresh_and_follow_the_state(body):
    """get_state/contact_kinematics return copies (editing them changes nothing) and every
    state change (set_state, step, restore) is seen by the next read."""
    rng = np.random.default_rng(24)
    q, qd = random_posture(rng) * 0.5, rng.normal(0.0, 1.0, 23)
    body.set_state(q, qd)
    sid = body.save()
    q1, qd1 = body.get_state()
    p1, v1 = body.contact_kinematics()
    q1[:] = 0.0
    p1[:] = 0.0
    assert np.array_equal(body.get_state()[0], q)
    fk = K.forward_kinematics(q)
    ref = np.array([K.point_in_world(fk, n, pt) for n, pt in L.CONTACT_POINTS])
    assert np.abs(body.contact_kinematics()[0] - ref).max() < 1e-9
    body.step(np.zeros(23), np.zeros((10, 3)))
    q2, _ = body.get_state()
    assert not np.array_equal(q2, q)
    fk = K.forward_kinematics(q2)
    ref2 = np.array([K.point_in_world(fk, n, pt) for n, pt in L.CONTACT_POINTS])
    assert np.abs(body.contact_kinematics()[0] - ref2).max() < 1e-9
    body.restore(sid)
    body.remove(sid)
    assert np.array_equal(body.get_state()[0], q)
    assert np.abs(body.contact_kinematics()[0] - ref).max() < 1e-9


def test_bad_contact_path_is_named():
    with pytest.raises(ValueError, match="contact_path"):
        B.Body(contact_path="springs")


# ---- constants and the equilibrium solver this task touched in model.muscle / model.contact

def test_yield_rate_floor_is_the_named_constant():
    from model import contact, fused

    cp = contact.ContactParams()
    # infinite load, no slip: r is the floor alone, in the reference and the compiled constants
    assert contact._yield_rate(cp, np.array([np.inf]), np.zeros((1, 2)))[0] == contact.YIELD_RATE_FLOOR
    assert fused._contact_constants(cp)[fused.CC_R_FLOOR] == contact.YIELD_RATE_FLOOR


def test_equilibrium_fiber_length_equals_full_bisection():
    """The early stop at the bisection's fixed point and the memo give bitwise the result of all
    EQ_ITERATIONS halvings (reference bisection written out here), and the muscles balance."""
    from model import muscle as M
    from model.gait2354 import muscle_table

    T = muscle_table()
    d = M._derived(T)
    rng = np.random.default_rng(25)
    for k in range(3):
        a = rng.uniform(0.0, 1.0, 54) if k else np.zeros(54)
        lmt = (T.lopt + T.lts) * rng.uniform(0.85, 1.1, 54)
        lopt = 1.0 / d.inv_lopt  # as the function computes it (lumped lopt: 1/(1/x) != x)
        x_lo = np.sqrt(np.maximum((M.EQ_SHORT_FRACTION * lopt) ** 2 - d.h ** 2, (M.EQ_MIN_PROJECTION * lopt) ** 2))
        x_hi = np.maximum(lmt - M.EQ_SLACK_TENDON / d.inv_lts, x_lo * M.EQ_MIN_WIDTH)
        r_lo = M._balance(d, x_lo, a, lmt)
        lo, hi = x_lo.copy(), x_hi.copy()
        for _ in range(M.EQ_ITERATIONS):
            mid = 0.5 * (lo + hi)
            same = np.sign(M._balance(d, mid, a, lmt)) == np.sign(r_lo)
            lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
        x = np.where(r_lo > 0, 0.5 * (lo + hi), x_lo)
        ref = np.sqrt(x * x + d.h ** 2)
        M._EQ_MEMO.clear()
        got = M.equilibrium_fiber_length(T, a, lmt)
        assert got.tobytes() == ref.tobytes()
        got[:] = 0.0  # the memo hands out copies
        again = M.equilibrium_fiber_length(T, a, lmt)
        assert again.tobytes() == ref.tobytes()
        taut = (r_lo > 0) & (M._balance(d, x_hi, a, lmt) < 0)  # a root inside the bracket
        assert taut.sum() > 40  # most muscles are taut in these lengths
        v = M.muscle_output(T, ref, a, lmt).fiber_velocity
        assert np.abs(v[taut]).max() < 1e-9  # static balance: zero fibre velocity


@pytest.mark.parametrize("path", PATHS)
def test_pelvis_torque_is_refused_before_anything_moves(path):
    with B.Body(contact_path=path) as b:
        q = standing()
        b.set_state(q, np.zeros(23))
        for bad in (1.0, np.nan):
            tau = np.zeros(23)
            tau[2] = bad
            with pytest.raises(ValueError, match="pelvis"):
                b.step(tau, np.ones((10, 3)))
        b.step(np.zeros(23), np.zeros((10, 3)))  # a plain free-fall step from rest
        q1, qd1 = b.get_state()
    # only gravity acted: pelvis_ty fell by g dt^2 (semi-implicit Euler), nothing else moved
    assert q1[COORD_INDEX["pelvis_ty"]] - q[COORD_INDEX["pelvis_ty"]] == pytest.approx(-9.80665e-6, rel=1e-9)
    assert qd1[COORD_INDEX["pelvis_ty"]] == pytest.approx(-9.80665e-3, rel=1e-9)
