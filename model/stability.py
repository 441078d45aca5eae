"""Numerical stability of the explicit contact step, and the step-size check of a rollout.

Why (issue 8): the ground forces of model.contact are computed from the state at the start of
a step and applied over the whole step (explicit), and the body then advances by
semi-implicit Euler (PyBullet: v+ = v + dt M^-1 f, q+ = q + dt v+). For one contact point of
inverse effective mass w (1/kg) under a spring k (N/m) and a damper c (N s/m) that map has the
characteristic polynomial z^2 - (2 - c w dt - k w dt^2) z + (1 - c w dt), stable (|z| < 1)
iff (Jury's test)

    c w dt < 2   and   c w dt + k w dt^2 / 2 < 2.                                        (S1)

A loaded foot is not one point: its five points share the light hind foot and toes, so the
point-space inverse inertia W = J M^-1 J^T (15 x 15 per foot) has eigenvalues up to ~7 1/kg
(measured on gait2354's foot; a single point's own 1/m_eff is 0.2-2.5 1/kg). With
b_max = 400 N s/m on several points, c w dt reaches ~2.8 at dt = 1 ms: (S1) fails while the foot
is fully loaded, and a state perturbation grows by ~1e4 within ~20 ms of stance (measured on a
multiple-shooting segment of issue 8; gone at dt = 0.5 ms, or with b_max = 200).

This module measures that, per foot, from the linearised discrete map of the contact points
(positions (3), velocities (3) and bristles (2) per point): its spectral radius rho, > 1 where
the explicit step amplifies, and the growth rate log(rho) / dt (1/s). The gains are finite
differences of model.contact's own force and bristle functions (so every term of (C1)-(C6) is
in), W is probed on the body by unit forces through one real step.

Pure functions (numpy) here, the probe takes a model.body.Body (no pybullet import).
"""
from __future__ import annotations

import numpy as np

from . import contact

N_POINTS = contact.N_POINTS
FEET = (("right", slice(0, 5)), ("left", slice(5, 10)))
#: m and m/s: central-difference steps of the contact gains (the force is smooth on the scale
#: of the decay length 4 mm and of v_eps = 1 mm/s; 1e-7 of them keeps truncation ~1e-14).
_GAIN_STEP_POS = 1e-7
_GAIN_STEP_VEL = 1e-7
#: N: probe force of point_mobility. The step is linear in the force except through q+ (the
#: force moves q by dt^2 w F ~ 1e-8 m), so 1 N gives W to ~1e-6 relative.
PROBE_FORCE_N = 1.0
#: rho above 1 + UNSTABLE_MARGIN counts as unstable: the free tangential drift of a point is
#: an eigenvalue 1 with a Jordan block, which eigvals returns as 1 +- ~1e-5.
UNSTABLE_MARGIN = 1e-3
#: N: a point counts as loaded (its spring and damper enter the map) above this elastic force;
#: below it the gains are < 0.2 N/mm and cannot destabilise anything.
LOADED_N = 1.0


def one_point_criterion(w: float, k: float, c: float, dt: float) -> float:
    """c w dt + k w dt^2 / 2 of (S1) (dimensionless; with k >= 0 it bounds c w dt too): the
    explicit spring-damper step of one point is stable iff it is below 2.
    w 1/kg, k N/m >= 0, c N s/m, dt s."""
    return c * w * dt + 0.5 * k * w * dt * dt


def contact_gains(params: contact.ContactParams, pos: np.ndarray, vel: np.ndarray,
                  z: np.ndarray, dt: float) -> dict:
    """Linearisation of the contact force and bristle step at one state (central differences).

    Args: pos, vel (10, 3) m, m/s; z (10, 2) m; dt s.
    Returns dict of per-point blocks, each (10, a, b): ``dF_dpos`` (10, 3, 3) N/m, ``dF_dvel``
    (10, 3, 3) N s/m, ``dF_dz`` (10, 3, 2) N/m, and of the bristle step ``dz_dpos`` (10, 2, 3),
    ``dz_dvel`` (10, 2, 3) s, ``dz_dz`` (10, 2, 2). Each point's force depends on that point
    only, so the blocks are the whole Jacobian.
    """
    pos, vel, z = (np.asarray(v, dtype=np.float64) for v in (pos, vel, z))
    out = {k: np.zeros(s) for k, s in (("dF_dpos", (N_POINTS, 3, 3)), ("dF_dvel", (N_POINTS, 3, 3)),
                                       ("dF_dz", (N_POINTS, 3, 2)), ("dz_dpos", (N_POINTS, 2, 3)),
                                       ("dz_dvel", (N_POINTS, 2, 3)), ("dz_dz", (N_POINTS, 2, 2)))}

    state = {"pos": pos, "vel": vel, "z": z}
    for name, h in (("pos", _GAIN_STEP_POS), ("vel", _GAIN_STEP_VEL), ("z", _GAIN_STEP_POS)):
        for j in range(state[name].shape[1]):
            sides = []
            for sign in (1.0, -1.0):
                moved = dict(state)
                moved[name] = state[name].copy()
                moved[name][:, j] += sign * h
                sides.append((contact.contact_forces(params, moved["pos"], moved["vel"], moved["z"]),
                              contact.bristle_step(params, moved["pos"], moved["vel"], moved["z"], dt)))
            (fp, zp), (fm, zm) = sides
            out[f"dF_d{name}"][:, :, j] = (fp - fm) / (2 * h)
            out[f"dz_d{name}"][:, :, j] = (zp - zm) / (2 * h)
    return out


def step_matrix(W: np.ndarray, gains: dict, points: np.ndarray, dt: float) -> np.ndarray:
    """The linearised one-step map of the given contact points, (8m, 8m) for m points.

    State per point (x (3), v (3), z (2)), ordered [x of all, v of all, z of all]:
    v+ = v + dt W dF, x+ = x + dt v+ (semi-implicit Euler), z+ = the bristle step's
    linearisation; dF = dF_dpos x + dF_dvel v + dF_dz z. W: (3m, 3m) 1/kg, the point-space
    inverse inertia of those points (point_mobility). points: (m,) indices into the 10.
    """
    m = len(points)
    n3, n2 = 3 * m, 2 * m
    Kx = np.zeros((n3, n3))
    Cv = np.zeros((n3, n3))
    Kz = np.zeros((n3, n2))
    Zx = np.zeros((n2, n3))
    Zv = np.zeros((n2, n3))
    Zz = np.zeros((n2, n2))
    for a, i in enumerate(points):
        r3, r2 = slice(3 * a, 3 * a + 3), slice(2 * a, 2 * a + 2)
        Kx[r3, r3] = gains["dF_dpos"][i]
        Cv[r3, r3] = gains["dF_dvel"][i]
        Kz[r3, r2] = gains["dF_dz"][i]
        Zx[r2, r3] = gains["dz_dpos"][i]
        Zv[r2, r3] = gains["dz_dvel"][i]
        Zz[r2, r2] = gains["dz_dz"][i]
    I3 = np.eye(n3)
    dv = np.hstack([dt * W @ Kx, I3 + dt * W @ Cv, dt * W @ Kz])  # rows of v+
    dx = np.hstack([I3, np.zeros((n3, n3)), np.zeros((n3, n2))]) + dt * dv  # x+ = x + dt v+
    dz = np.hstack([Zx, Zv, Zz])
    return np.vstack([dx, dv, dz])


def spectral_radius(A: np.ndarray) -> float:
    """max |eigenvalue| of a square matrix (the step amplifies some perturbation iff > 1)."""
    return float(np.max(np.abs(np.linalg.eigvals(A)))) if A.size else 0.0


def point_mobility(body, q: np.ndarray, qd: np.ndarray, dt: float) -> np.ndarray:
    """W = J M^-1 J^T of the 10 contact points, (30, 30) 1/kg, [point, axis] order, measured on
    the body: the change of the points' velocities over one real step per unit force at one
    point, less the same step without it. The body's simulation state is restored after.

    body: model.body.Body. q, qd: (23,) the state. dt: the body's step, s.
    """
    saved = body.save()
    try:
        zero = np.zeros(len(q))

        def velocity_after(forces):
            body.set_state(q, qd)
            body.step(zero, forces)
            return body.contact_kinematics()[1].reshape(-1)

        base = velocity_after(np.zeros((N_POINTS, 3)))
        W = np.empty((3 * N_POINTS, 3 * N_POINTS))
        for j in range(3 * N_POINTS):
            f = np.zeros((N_POINTS, 3))
            f[j // 3, j % 3] = PROBE_FORCE_N
            W[:, j] = (velocity_after(f) - base) / (PROBE_FORCE_N * dt)
        return W
    finally:
        body.restore(saved)
        body.remove(saved)


def foot_stability(W: np.ndarray, params: contact.ContactParams, pos: np.ndarray, vel: np.ndarray,
                   z: np.ndarray, dt: float) -> dict:
    """Per foot: spectral radius of its loaded points' step map and its growth rate.

    W: (30, 30) from point_mobility; pos, vel (10, 3); z (10, 2). Returns {foot: {"rho",
    "growth_per_s", "loaded"}}: rho 1.0 and growth 0 for a foot without a loaded point.
    """
    gains = contact_gains(params, pos, vel, z, dt)
    fe = contact.elastic_normal_force(params, np.asarray(pos)[:, 1])
    out = {}
    for name, sl in FEET:
        pts = np.array([i for i in range(sl.start, sl.stop) if fe[i] > LOADED_N])
        if pts.size == 0:
            out[name] = {"rho": 1.0, "growth_per_s": 0.0, "loaded": 0}
            continue
        idx = np.concatenate([np.arange(3 * i, 3 * i + 3) for i in pts])
        rho = spectral_radius(step_matrix(W[np.ix_(idx, idx)], gains, pts, dt))
        out[name] = {"rho": rho, "growth_per_s": float(np.log(max(rho, 1e-300)) / dt), "loaded": int(pts.size)}
    return out


def rollout_stability(problem, x: np.ndarray, every: int = 5) -> dict:
    """Stability of the explicit contact step along the rollout of controls x (810,).

    problem: model.problem.GaitProblem (single shooting). every: steps between samples.
    The rollout runs in stretches of ``every`` steps (the same bits as one run: each stretch
    continues the state of the last, and the probe restores the body). Returns per foot the
    largest spectral radius rho of its step map, the time (s) where it occurs, its growth rate
    log(rho) / dt (1/s, 0 unless unstable), and the fraction of samples with rho > 1 +
    UNSTABLE_MARGIN; plus ``cost`` of the rollout (a diverged one: the failed evaluation's cost),
    ``samples`` and ``dt_s``.
    """
    sim, dt = problem.sim, problem.config.dt_s
    u_hist, a0 = problem._excitations(problem._check_x(x))
    init = problem.initial
    state = sim.start(init.q, init.qd, a0)
    worst = {name: {"rho": 1.0, "t_s": 0.0, "growth_per_s": 0.0, "unstable": 0} for name, _ in FEET}
    n, end = 0, None
    for k in range(0, problem.n_steps, every):
        if k > state.step:
            end, _ = sim.run(state, u_hist, k)
            if end.diverged:  # finish from where it stopped: nothing left to probe
                break
            state = end.state
        q, qd = sim.body.get_state()
        pos, vel = sim.body.contact_kinematics()
        W = point_mobility(sim.body, q, qd, dt)
        for name, r in foot_stability(W, sim.contact_params, pos, vel, state.bristle, dt).items():
            w = worst[name]
            w["unstable"] += int(r["rho"] > 1.0 + UNSTABLE_MARGIN)
            if r["rho"] > w["rho"]:
                w.update(rho=r["rho"], t_s=k * dt,
                         growth_per_s=r["growth_per_s"] if r["rho"] > 1.0 + UNSTABLE_MARGIN else 0.0)
        n += 1
    if end is None or not end.diverged:
        end, _ = sim.run(state, u_hist, problem.n_steps)
    ev = problem._finish(end, a0, None) if problem.tracking is None else problem.evaluate(x)
    feet = {name: {"max_rho": w["rho"], "at_s": w["t_s"], "max_growth_per_s": w["growth_per_s"],
                   "unstable_fraction": w["unstable"] / max(n, 1)} for name, w in worst.items()}
    return {"feet": feet, "samples": n, "dt_s": dt, "cost": ev.cost}


__all__ = ["rollout_stability", "one_point_criterion", "contact_gains", "step_matrix", "spectral_radius",
           "point_mobility", "foot_stability", "FEET"]
