"""The compiled step (model.fused) against the numpy modules it mirrors (the reference).

Every comparison is with the numpy function of the same equations on the same random,
realistic state: joint angles inside (and, for the geometry, also beyond) the full range, fibre
lengths near static balance, activations in [0, 1], contact points from 3 cm above to 1.2 cm
into the ground. Agreement is required to 1e-12 of each quantity's scale (the two differ only
by libm vs numpy rounding and summation order), and to 1e-8 for a whole 0.56 s rollout's cost
and constraints. Budget: < 60 s including numba's first compile (cached afterwards).
"""
import numpy as np
import pytest

from model import activation, contact, fused, geometry, ligaments, metabolics, muscle, paths
from model.gait2354 import N_DOF, N_MUSCLES
from model.problem import GaitConfig, GaitProblem
from model.rollout import Simulator

DT = 0.001
RTOL = 1e-12


def close(x, ref, rtol=RTOL):
    """|x - ref| <= rtol * max|ref| elementwise (entries near zero are compared at the scale
    of the array: cancellation there is no disagreement of the equations)."""
    x, ref = np.asarray(x, float), np.asarray(ref, float)
    assert x.shape == ref.shape
    scale = max(float(np.max(np.abs(ref))), 1e-300)
    err = float(np.max(np.abs(x - ref))) / scale
    assert err <= rtol, f"relative disagreement {err:.3g} > {rtol:g}"


@pytest.fixture(scope="module")
def sim():
    s = Simulator(DT, fused=True)
    yield s
    s.close()


def random_state(sim, rng, outside=False):
    g = sim.geometry
    lower, upper = geometry.full_range()
    q = np.zeros(N_DOF)
    m = np.isfinite(lower)
    q[m] = rng.uniform(lower[m], upper[m]) * 0.9 + 0.05 * (lower[m] + upper[m])
    q[3], q[4], q[5] = rng.normal(0, 0.5), 0.95 + rng.normal(0, 0.02), rng.normal(0, 0.1)
    q[0:3] = rng.normal(0, 0.1, 3)
    if outside:  # knee past full extension, hip past its adduction range
        q[9] = upper[9] + 0.15
        q[7] = lower[7] - 0.1
    qd = rng.normal(0, 2.0, N_DOF)
    a = rng.uniform(0, 1, N_MUSCLES)
    u = rng.uniform(0, 1, N_MUSCLES)
    lmt, _ = g.evaluate(q)
    lm = muscle.equilibrium_fiber_length(sim.table, a, lmt) * (1 + rng.normal(0, 0.03, N_MUSCLES))
    # extreme postures leave some fibres at the short end of the balance search: keep the noisy
    # lengths above the pennation height h = lopt sin(alpha0), where cos(alpha) is defined
    lm = np.maximum(lm, 1.1 * sim.table.lopt * np.sin(sim.table.alpha0) + 1e-4)
    pos = rng.normal(0, 0.3, (10, 3))
    pos[:, 1] = rng.uniform(-0.012, 0.03, 10)
    pos[0, 1] = 0.5  # far in the air: exercises the yield-rate floor
    vel = rng.normal(0, 0.5, (10, 3))
    vel[0] = 0.0
    z = rng.uniform(-1, 1, (10, 2)) * sim.contact_params.mu * sim.contact_params.slip_length
    return q, qd, pos, vel, u, lm, a, z


@pytest.mark.parametrize("outside", [False, True])
def test_geometry_lengths_and_moment_arms(sim, outside):
    fs = sim.fused
    rng = np.random.default_rng(1 + outside)
    for _ in range(5):
        q = random_state(sim, rng, outside)[0]
        # the reference: the numpy exact paths (lengths) and their central differences
        lmt_ref = geometry.path_length(q)
        r_ref = geometry.moment_arms_numeric(q, coords=range(6, N_DOF))
        paths.path_kernel(q, fs.geo, fs.gscratch, fs.lmt, fs.arm)
        close(fs.lmt, lmt_ref)
        close(fs.moment_arm_matrix(), r_ref, rtol=1e-8)  # the central differences' own error


def test_muscle_step_and_outputs(sim):
    fs = sim.fused
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, qd, _, _, _, lm, a, _ = random_state(sim, rng)
        lmt, r = sim.geometry.evaluate(q)
        vmt = -(r @ qd)
        lm_ref, mo_ref = muscle.muscle_step(sim.table, lm, a, lmt, vmt, DT)
        lm_next = np.zeros(N_MUSCLES)
        fs.mo[fused.MO_PENN] = np.nan  # the kernel leaves pennation to fill_pennation
        fused.muscle_kernel(DT, lm, a, lmt, vmt, fs.mc, fs.mr, lm_next, fs.mo)
        close(lm_next, lm_ref)
        assert np.max(np.abs(lm_next - lm)) > 1e-6  # the states are off balance: a real step
        assert np.isnan(fs.mo[fused.MO_PENN]).all()
        out = fs.muscle_output  # fills it
        for name, row in zip(fused.MO_FIELDS, fs.mo):
            close(row, getattr(mo_ref, name))
            assert getattr(out, name) is not None and np.shares_memory(getattr(out, name), fs.mo)


def test_contact_forces_and_bristle_step(sim):
    cp = sim.contact_params
    rng = np.random.default_rng(4)
    for _ in range(5):
        _, _, pos, vel, _, _, _, z = random_state(sim, rng)
        forces, z_next = np.zeros((10, 3)), np.zeros((10, 2))
        fused.contact_kernel(DT, pos, vel, z, sim.fused.cc, forces, z_next)
        close(forces, contact.contact_forces(cp, pos, vel, z))
        close(z_next, contact.bristle_step(cp, pos, vel, z, DT))
        # the point in the air at rest keeps a (tiny) exact-step decay: same as the reference
        assert z_next[0] == pytest.approx(contact.bristle_step(cp, pos, vel, z, DT)[0], rel=1e-13)


def test_ligament_torques_and_penalty(sim):
    rng = np.random.default_rng(5)
    for _ in range(5):
        q, qd = random_state(sim, rng)[:2]
        q17, qd17 = q[6:23], qd[6:23]
        out = np.zeros(17)
        ss = fused.ligament_kernel(q17, qd17, sim.fused.lg, sim.fused.lig_damping, out)
        ref = ligaments.ligament_torques(q17, qd17)
        close(out, ref)
        assert ss == pytest.approx(float(ref @ ref), rel=RTOL)


# the probe's default switches, and every switch flipped (the kernel must follow each one)
METABOLIC_VARIANTS = [
    metabolics.MetabolicParams(),
    metabolics.MetabolicParams(use_force_dependent_shortening_prop_constant=True, include_negative_mechanical_work=False,
                               forbid_negative_total_power=False, muscle_effort_scaling_factor=0.8),
    metabolics.MetabolicParams(enforce_minimum_heat_rate_per_muscle=False, activation_rate_on=False,
                               mechanical_work_rate_on=False, decay_function_value=0.7),
    metabolics.MetabolicParams(maintenance_rate_on=False, shortening_rate_on=False, minimum_heat_rate_w_per_kg=5.0),
]


@pytest.mark.parametrize("variant", range(len(METABOLIC_VARIANTS)))
def test_metabolic_rates(sim, variant):
    mp = METABOLIC_VARIANTS[variant]
    me = fused._metabolic_constants(mp, 1.0)
    rng = np.random.default_rng(6)
    for _ in range(5):
        q, qd, _, _, u, lm, a, _ = random_state(sim, rng)
        lmt, r = sim.geometry.evaluate(q)
        _, mo = muscle.muscle_step(sim.table, lm, a, lmt, -(r @ qd), DT)
        per = np.zeros((fused.N_PER_MUSCLE, N_MUSCLES))
        fused.metabolic_kernel(u, a, mo.fiber_length, mo.fiber_velocity, mo.active_fiber_force,
                               mo.passive_fiber_force, mo.fl, me, sim.fused.mr, per)
        ref = metabolics.metabolic_rates(mp, sim.masses, sim.table, u, a, mo.fiber_length, mo.fiber_velocity,
                                         mo.active_fiber_force, mo.passive_fiber_force, mo.fl)
        for got, want in zip(per, ref):
            close(got, want)


def test_activation_step(sim):
    rng = np.random.default_rng(7)
    u, a = rng.uniform(0, 1, N_MUSCLES), rng.uniform(0, 1, N_MUSCLES)
    u[:2], a[:2] = (0.0, 1.0), (1.0, 0.0)
    out = np.zeros(N_MUSCLES)
    fused.activation_kernel(DT, u, a, sim.fused.mc, out)
    close(out, activation.activation_step(u, a, DT))


def reference_step(sim, q, qd, pos, vel, u, lm, a, z):
    """Steps 2-6 of the numpy loop (model.rollout.Simulator.run with fused=False)."""
    lmt, arms = sim.geometry.evaluate(q)
    lm_next, mo = muscle.muscle_step(sim.table, lm, a, lmt, -(arms @ qd), DT)
    tau = arms.T @ mo.tendon_force
    t_lig = ligaments.ligament_torques(q[6:23], qd[6:23])
    tau[6:23] += t_lig
    forces = contact.contact_forces(sim.contact_params, pos, vel, z)
    rates = metabolics.metabolic_rates(sim.metabolic_params, sim.masses, sim.table, u, a, mo.fiber_length,
                                       mo.fiber_velocity, mo.active_fiber_force, mo.passive_fiber_force, mo.fl)
    return dict(lm_next=lm_next, mo=mo, tau=tau, t_lig=t_lig, forces=forces,
                rates=np.array([sim.basal_w] + [x.sum() for x in rates[:4]]),
                work_split=np.array([rates[4].sum(), rates[3].sum() - rates[4].sum()]),
                z_next=contact.bristle_step(sim.contact_params, pos, vel, z, DT),
                a_next=activation.activation_step(u, a, DT), penalty=float(t_lig @ t_lig))


@pytest.mark.parametrize("outside", [False, True])
def test_full_step(sim, outside):
    fs = sim.fused
    rng = np.random.default_rng(8 + outside)
    for _ in range(4):
        state = random_state(sim, rng, outside)
        ref = reference_step(sim, *state)
        fs.acc[:] = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 2.0, 7.0, -8.0]
        fs(*state)
        for name in ("lm_next", "a_next", "z_next", "tau", "t_lig", "forces", "rates"):
            close(getattr(fs, name), ref[name])
        for name in fused.MO_FIELDS:
            close(getattr(fs.muscle_output, name), getattr(ref["mo"], name))
        assert np.all(fs.tau[0:6] == 0.0)  # the pelvis stays unactuated (Body.step insists)
        close(fs.acc[0:5] - [1.0, 2.0, 3.0, 4.0, 5.0], ref["rates"] * DT, rtol=1e-10)
        assert fs.acc[5] - 6.0 == pytest.approx(ref["penalty"] * DT, rel=1e-10)
        assert fs.acc[6] == min(2.0, state[0][4])
        close(fs.acc[7:9] - [7.0, -8.0], ref["work_split"] * DT, rtol=1e-10)
        assert ref["work_split"][0] >= 0.0 >= ref["work_split"][1]


def test_step_is_deterministic_and_leaves_inputs_alone(sim):
    fs = sim.fused
    state = random_state(sim, np.random.default_rng(10))
    before = [x.copy() for x in state]
    fs(*state)
    first = [x.copy() for x in (fs.lm_next, fs.a_next, fs.z_next, fs.tau, fs.forces, fs.mo, fs.rates)]
    fs(*state)
    again = (fs.lm_next, fs.a_next, fs.z_next, fs.tau, fs.forces, fs.mo, fs.rates)
    assert all(x.tobytes() == y.tobytes() for x, y in zip(first, again))
    assert all(x.tobytes() == y.tobytes() for x, y in zip(before, state))


def test_rollout_matches_numpy_path():
    fast = GaitProblem(GaitConfig())
    ref = GaitProblem(GaitConfig())
    try:
        ref.__dict__["sim"] = Simulator(ref.config.dt_s, fused=False,  # the reference path
                                        metabolic_params=ref.config.metabolics)
        assert fast.sim.fused is not None and ref.sim.fused is None
        x = np.clip(fast.spec.x0 + np.random.default_rng(11).normal(0, 0.02, fast.spec.n), 0, 1)
        a, b = fast.evaluate(x), ref.evaluate(x)
        assert a.ok and b.ok
        assert a.cost == pytest.approx(b.cost, rel=1e-8)
        close(a.eq, b.eq, rtol=1e-8)
        for k in b.info:
            assert a.info[k] == pytest.approx(b.info[k], rel=1e-8, abs=1e-12), k
        # the recorder sees the same trajectory (same fields, same values)
        _, ta = fast.simulate(x)
        _, tb = ref.simulate(x)
        for name in ("q", "activation", "fiber_length", "fiber_velocity", "muscle_force", "contact_force",
                     "metabolic_rate", "ligament_torque"):
            close(getattr(ta, name), getattr(tb, name), rtol=1e-8)
    finally:
        fast.close()
        ref.close()
