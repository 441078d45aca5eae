"""A starting point for the walking solve: static optimisation along the measured half cycle.

The paper's problem is predictive and how its starting point is made is free. Anderson & Pandy
(2001b, J Biomech 34:153) found static and dynamic optimisation of gait "practically
equivalent", and Computed Muscle Control (Thelen, Anderson & Delp 2003) starts dynamic
simulations this way, two orders of magnitude cheaper. Steps, at n_samples times over the
half cycle:
 1. kinematics: the measured half cycle (data/reference_half_cycle.json, time-normalised from
    its 0.62 s to the problem's duration; cubic splines for q, qd, qdd) shifted so that
    q(0) is the problem's initial state; pelvis_tx advances at the initial forward speed;
 2. inverse dynamics of the skeleton with no ground (PyBullet, model.body): the six pelvis
    generalized forces it needs are what the ground must supply;
 3. ground forces: the contact points lower than ``contact_height_m`` share that wrench,
    bounded least squares with normal forces >= 0 and tangential |F| <= mu F_y (boxed);
 4. joint torques left for the muscles: tau = ID - J^T F_ground - ligament torques;
 5. static optimisation per sample: activations a in [a_min, 1] minimising
    sum a^2 + sum ((R F(a) - tau) / tau_scale)^2 (the second term a reserve actuator per joint),
    with rigid-tendon fibre lengths and velocities (F = (a fl fv + fp) Fmax cos(alpha));
 6. excitations from activations by inverting the activation dynamics (model.activation,
    Eq. A1, solved for u), clipped to [0, 1], read at the control nodes.
The result does not walk by itself when replayed open loop (CMC relies on feedback): it is a
starting point for a tracking stage, not a solution.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import lsq_linear

from . import activation, ligaments, muscle
from .gait2354 import COORD_INDEX, COORDINATES, N_DOF, N_MUSCLES, reference_half_cycle_json

#: Reserve-torque scale, N m: a joint torque the muscles leave unmatched by 10 N m costs as
#: much as one fully active muscle (so the muscles carry the torque wherever they can).
TAU_SCALE_NM = 10.0
#: Activation floor of the static optimisation (OpenSim's minimum activation, 0.01).
A_MIN = 0.01
#: Weights of the ground forces' size in the wrench fit, per N^2 of normal / tangential force
#: (relative to 1 per N^2 or (N m)^2 of unmatched pelvis wrench): without them the fit uses
#: opposing forces under the two feet, which cancel in the pelvis wrench but load the hips
#: with thousands of N m.
GROUND_REG_NORMAL, GROUND_REG_TANGENTIAL = 1e-3, 1e-2


@dataclass(frozen=True)
class StaticGuess:
    """t (n,) s; q, qd, qdd (n, 23) reference kinematics; tau (n, 23) joint torques for the
    muscles; grf (n, 10, 3) N ground forces; a (n, 54) activations; u (n, 54) excitations;
    residual (n, 23) N m reserve torques left; x (810,) the controls."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray
    grf: np.ndarray
    a: np.ndarray
    u: np.ndarray
    residual: np.ndarray
    x: np.ndarray


def reference_motion(problem, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q, qd, qdd (len(t), 23) of the measured half cycle on the problem's time axis, with
    q(0) = the initial state and pelvis_tx moving at the initial speed."""
    ref = reference_half_cycle_json()
    T = problem.config.duration_s
    coords = ref["coordinates"]
    n_ph = len(next(iter(coords.values())))
    phase = np.linspace(0.0, 1.0, n_ph)
    init = problem.initial
    q, qd, qdd = np.zeros((3, len(t), N_DOF))
    for name, i in COORD_INDEX.items():
        vals = np.asarray(coords[name], dtype=np.float64)
        if name not in ("pelvis_tx", "pelvis_ty", "pelvis_tz"):
            vals = np.deg2rad(vals)
        sp = CubicSpline(phase * T, vals)
        q[:, i] = sp(t) - sp(0.0) + init.q[i]
        qd[:, i] = sp(t, 1)
        qdd[:, i] = sp(t, 2)
    tx = COORD_INDEX["pelvis_tx"]
    q[:, tx] = init.q[tx] + init.qd[tx] * t
    qd[:, tx] = init.qd[tx]
    qdd[:, tx] = 0.0
    return q, qd, qdd


def ground_forces(body, params, wrench: np.ndarray, height_m: float) -> np.ndarray:
    """(10, 3) N: forces at the contact points below ``height_m`` whose generalized forces on
    the six pelvis coordinates best equal ``wrench`` (6,), F_y >= 0, |F_x|, |F_z| <= mu F_y
    (a box per point, linearised: F_x = mu F_y s_x with |s_x| <= 1 is not linear, so the box
    |F_x|, |F_z| <= mu F_y_max is used with F_y_max from the vertical load share)."""
    pos, _ = body.contact_kinematics()
    active = np.flatnonzero(pos[:, 1] < height_m)
    out = np.zeros((10, 3))
    if active.size == 0:
        return out
    cols, lo, hi = [], [], []
    total = max(float(wrench[COORD_INDEX["pelvis_ty"]]), 1.0)  # N, >0 keeps the box non-empty
    for k in active:
        for ax in range(3):
            f = np.zeros((10, 3))
            f[k, ax] = 1.0
            cols.append(body.contact_generalized_forces(f)[:6])
            lo.append(0.0 if ax == 1 else -params.mu * total)
            hi.append(np.inf if ax == 1 else params.mu * total)
    A = np.array(cols).T  # (6, 3 n_active)
    reg = np.tile([GROUND_REG_TANGENTIAL, GROUND_REG_NORMAL, GROUND_REG_TANGENTIAL], active.size)
    A = np.vstack([A, np.diag(np.sqrt(reg))])
    b = np.concatenate([wrench, np.zeros(A.shape[1])])
    sol = lsq_linear(A, b, bounds=(np.array(lo), np.array(hi)), method="bvls")
    out[active] = sol.x.reshape(-1, 3)
    return out


def static_guess(problem, n_samples: int = 57, contact_height_m: float = 0.02) -> StaticGuess:
    """Static optimisation along the measured half cycle (module docstring) -> StaticGuess."""
    sim = problem.sim
    body, table, geom = sim.body, sim.table, sim.geometry
    T = problem.config.duration_s
    t = np.linspace(0.0, T, n_samples)
    q, qd, qdd = reference_motion(problem, t)
    lig = np.asarray(ligaments.LIGAMENT_COORDS)
    h = table.lopt * np.sin(table.alpha0)
    tau_all, grf_all, a_all, res_all = [], [], [], []
    joint = np.arange(6, N_DOF)
    for k in range(n_samples):
        body.set_state(q[k], qd[k])
        id_tau = body.inverse_dynamics(q[k], qd[k], qdd[k])
        f = ground_forces(body, sim.contact_params, id_tau[:6], contact_height_m)
        tau = id_tau - body.contact_generalized_forces(f)
        tau[lig] -= ligaments.ligament_torques(q[k][lig], qd[k][lig])
        lmt, arms = geom.evaluate(q[k])
        vmt = -(arms @ qd[k])
        x_proj = np.maximum(lmt - table.lts, 0.2 * table.lopt)  # rigid tendon: fibre projection
        lm = np.sqrt(x_proj ** 2 + h ** 2)
        ca = x_proj / lm
        ln = lm / table.lopt
        vn = np.clip(vmt * ca / table.vmax, -0.95, 0.95)
        active = muscle.force_length_active(ln) * muscle.force_velocity(vn) * table.fmax * ca
        passive = muscle.force_length_passive(ln) * table.fmax * ca
        A = arms[:, joint].T * active[None, :]  # (17, 54): torque per unit activation
        b = tau[joint] - arms[:, joint].T @ passive
        M = np.vstack([A / TAU_SCALE_NM, np.eye(N_MUSCLES)])
        rhs = np.concatenate([b / TAU_SCALE_NM, np.zeros(N_MUSCLES)])
        sol = lsq_linear(M, rhs, bounds=(A_MIN, 1.0), method="bvls")
        a = sol.x
        res = np.zeros(N_DOF)
        res[joint] = b - A @ a
        tau_all.append(tau)
        grf_all.append(f)
        a_all.append(a)
        res_all.append(res)
    a = np.array(a_all)
    u = excitation_from_activation(a, t)
    x = controls_from_excitation(problem, u, t, a[0])
    return StaticGuess(t=t, q=q, qd=qd, qdd=qdd, tau=np.array(tau_all), grf=np.array(grf_all), a=a, u=u,
                       residual=np.array(res_all), x=x)


def excitation_from_activation(a: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(n, 54) excitations whose activation dynamics (model.activation Eq. A1) give da/dt of
    the samples a (n, 54) at times t (n,): A1 is linear in u, so
    u = (da/dt + a / tau_fall) / ((1 - a) / tau_rise + a / tau_fall), clipped to [0, 1]."""
    dadt = np.gradient(a, t, axis=0)
    num = dadt + (a - activation.A_MIN) / activation.TAU_FALL
    den = (1.0 - a) / activation.TAU_RISE + (a - activation.A_MIN) / activation.TAU_FALL
    return np.clip(num / den, 0.0, 1.0)


def controls_from_excitation(problem, u: np.ndarray, t: np.ndarray, a0: np.ndarray) -> np.ndarray:
    """The 810 controls: excitations u (n, 54) at times t (n,) read at the free control nodes
    (linear interpolation), initial activations a0 (54,); all clipped to [0, 1]."""
    lay = problem.layout
    tn = lay.node_times()[: lay.free_nodes]
    nodes = np.stack([np.interp(tn, t, u[:, m]) for m in range(N_MUSCLES)], axis=1)
    return np.clip(lay.join(nodes, a0), 0.0, 1.0)


__all__ = ["StaticGuess", "static_guess", "reference_motion", "excitation_from_activation",
           "controls_from_excitation", "COORDINATES"]
