"""The step loop of one half cycle: PyBullet skeleton + our muscles, contact and ligaments.

One step of length dt (explicit in the skeleton, each pure module's own stable update):
 1. read q, qd and the 10 foot points' positions/velocities from the body;
 2. musculotendon lengths and moment arms from the exact paths (model.paths), vmt = -R qd;
 3. muscle step (tendon force now, fibre length next), joint torques R^T F + ligaments;
 4. contact forces from foot springs, bristle update;
 5. metabolic rates and the ligament penalty integrand accumulated (rectangle rule);
 6. activation step, then the skeleton step with the torques and contact forces.
Everything the loop needs to resume lives in ``SimState`` plus a PyBullet saved state, so a
run restarted from a snapshot is bitwise identical to the uninterrupted one.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import activation, contact, ligaments, metabolics, muscle
from .body import Body
from .gait2354 import muscle_table
from .paths import ExactGeometry
from .trajectory import Trajectory

#: Numerical guard for a blown-up simulation: joint rates beyond this (rad/s or m/s) mean the
#: integration diverged (walking peaks are ~10-20 rad/s at the knee in swing).
DIVERGED_RATE = 1.0e3
CHECK_EVERY = 10  # steps between divergence checks (cheap, and a diverged run stops early)


@dataclass(frozen=True)
class SimState:
    """Python-side state of the rollout at the start of step ``step``.

    lm: (54,) m fibre lengths. a: (54,) activations. bristle: (10, 2) m contact bristle displacements (x, z), model.contact (C4-C5).
    energy: (5,) J accumulated basal, activation, maintenance, shortening, work.
    ligament_penalty: integral of summed squared ligament torques, N^2 m^2 s.
    min_pelvis_height: m, lowest pelvis_ty so far (fall detection).
    work_split: (2,) J accumulated positive and negative muscle work (their sum is energy[4]).
    """

    step: int
    lm: np.ndarray
    a: np.ndarray
    bristle: np.ndarray
    energy: np.ndarray
    ligament_penalty: float
    min_pelvis_height: float
    work_split: np.ndarray = field(default_factory=lambda: np.zeros(2))


@dataclass(frozen=True)
class RunEnd:
    """What the loop returns: the final state and how the run ended."""

    state: SimState
    q: np.ndarray  # (23,) final coordinates
    qd: np.ndarray  # (23,) final rates
    com: np.ndarray  # (3,) final centre of mass, m
    diverged: bool
    reason: str


class Simulator:
    """Owns one PyBullet body and the model's parameters; runs stretches of simulation."""

    def __init__(self, dt: float, fused: bool = True,
                 metabolic_params: metabolics.MetabolicParams = metabolics.MetabolicParams(),
                 engine: str | None = None, engine_library: str | None = None,
                 contact_params: contact.ContactParams | None = None):
        """contact_params: model.contact's constants (default ContactParams()). fused: run steps 2-6 through the compiled kernel model.fused.FusedStep (the same
        equations; a rollout's cost agrees with the numpy path to ~1e-14, not bitwise, and is
        itself bitwise deterministic); False runs the numpy modules (the reference).
        metabolic_params: the metabolic model's switches and constants (GaitConfig.metabolics).
        engine: how PyBullet is driven: "capi" (default when fused: model.body_direct.DirectBody,
        whole stretches of steps in one compiled call, model.stepper.run_steps) or "python"
        (model.body.Body through the pybullet module, one Python-level loop pass per step; the
        default of the numpy path). The two give bitwise the same rollouts
        (tests/sim/test_body_direct.py). With engine None and fused, a library without the C
        API the compiled loop needs (another pybullet build, say) falls back to "python" with
        a RuntimeWarning naming what was missing (``engine_note``): the same bits, slower; an
        explicit engine="capi" raises instead. engine_library: the shared library holding
        PyBullet's C API (default: the pybullet module's own, model.body_direct.ENGINE_LIBRARY)."""
        chosen = engine
        engine = engine or ("capi" if fused else "python")
        if engine not in ("capi", "python"):
            raise ValueError(f"Simulator: engine must be 'capi' or 'python', got {engine!r}")
        if engine == "capi" and not fused:
            raise ValueError("Simulator: engine='capi' needs fused=True (the numpy path steps from Python)")
        self.dt = dt
        self.engine = engine
        self.engine_note = ""
        self.body = None
        if engine == "capi":
            from .body_direct import ENGINE_LIBRARY, DirectBody
            try:
                self.body = DirectBody(dt=dt, library=engine_library or ENGINE_LIBRARY)
            except (RuntimeError, OSError) as exc:
                if chosen == "capi":
                    raise
                import warnings
                self.engine, self.engine_note = "python", f"C API engine unavailable ({exc}); using the pybullet module (same results, slower)"
                warnings.warn(f"model.rollout.Simulator: {self.engine_note}", RuntimeWarning, stacklevel=2)
        if self.body is None:
            self.body = Body(dt=dt)
        self.geometry = ExactGeometry()
        self.table = muscle_table()
        self.contact_params = contact_params if contact_params is not None else contact.ContactParams()
        self.metabolic_params = metabolic_params
        self.masses = metabolics.muscle_masses(self.table, metabolic_params)
        self.basal_w = float(metabolics.basal_rate(self.body.mass, metabolic_params))
        self.lig_index = np.asarray(ligaments.LIGAMENT_COORDS)
        self.fused = None
        self._stepper = None  # model.stepper.Stepper, built on the first fused run
        if fused:
            from .fused import FusedStep
            self.fused = FusedStep(dt, self.table, self.contact_params, self.metabolic_params, self.masses,
                                   self.basal_w, self.geometry)

    def close(self) -> None:
        self.body.close()

    # -- set-up ---------------------------------------------------------------------------
    def start(self, q0: np.ndarray, qd0: np.ndarray, a0: np.ndarray) -> SimState:
        """Put the body in (q0, qd0) and build the muscle/contact state for activations a0:
        fibre lengths in force-length-velocity equilibrium at the initial joint velocities
        (musculotendon rate vmt = -R qd0 taken up by the fibres, model.muscle (M4): the tendon
        force starts without a transient), unstretched friction bristles."""
        self.body.set_state(q0, qd0)
        lmt, arms = self.geometry.evaluate(q0)
        lm = muscle.equilibrium_fiber_length(self.table, a0, lmt, vmt=-(arms @ np.asarray(qd0, float)))
        pos, _ = self.body.contact_kinematics()
        return SimState(step=0, lm=lm, a=np.array(a0, dtype=np.float64), bristle=contact.initial_bristles(pos),
                        energy=np.zeros(5), ligament_penalty=0.0, min_pelvis_height=float(q0[4]))

    def start_at(self, step: int, q: np.ndarray, qd: np.ndarray, lm: np.ndarray, a: np.ndarray,
                 bristle: np.ndarray) -> SimState:
        """Put the body in (q (23,), qd (23,)) with fibre lengths lm (54,) m, activations a (54,)
        and bristles (10, 2) m, as the state at the start of step ``step``: the start of a
        multiple-shooting segment (model.multishoot). Accumulators (energy, ligament penalty)
        start from zero, the fall height from q's pelvis height."""
        self.body.set_state(q, qd)
        return SimState(step=int(step), lm=np.array(lm, dtype=np.float64), a=np.array(a, dtype=np.float64),
                        bristle=np.array(bristle, dtype=np.float64).reshape(-1, 2), energy=np.zeros(5),
                        ligament_penalty=0.0, min_pelvis_height=float(q[4]))

    def snapshot(self, state: SimState) -> tuple[int, SimState]:
        """Save the PyBullet state; SimState is immutable so it is kept as it is."""
        return self.body.save(), state

    def restore(self, snap: tuple[int, SimState]) -> SimState:
        self.body.restore(snap[0])
        return snap[1]

    def forget(self, snap: tuple[int, SimState]) -> None:
        self.body.remove(snap[0])

    # -- the loop -------------------------------------------------------------------------
    def run(self, state: SimState, u_hist: np.ndarray, stop: int, snapshot_at: frozenset = frozenset(),
            recorder: "Recorder | None" = None) -> tuple[RunEnd, dict]:
        """Simulate from ``state.step`` up to (not including) step ``stop``.

        u_hist: (n_steps, 54) excitations per step. snapshot_at: steps at whose start a
        snapshot is taken (returned as {step: snapshot}). recorder: optional, gets every step.
        """
        if self.fused is not None:
            return self._run_fused(state, u_hist, stop, snapshot_at, recorder)
        body, geom, table, dt = self.body, self.geometry, self.table, self.dt
        cp, mp, masses, lig = self.contact_params, self.metabolic_params, self.masses, self.lig_index
        lm, a, bristle = state.lm, state.a, state.bristle
        energy = state.energy.copy()
        work_split = np.array(state.work_split, dtype=np.float64)
        penalty = state.ligament_penalty
        min_h = state.min_pelvis_height
        basal_j = self.basal_w * dt
        snaps: dict = {}
        n = state.step
        while n < stop:
            if n in snapshot_at:
                snaps[n] = self.snapshot(SimState(n, lm, a, bristle, energy.copy(), penalty, min_h, work_split.copy()))
            q, qd = body.get_state()
            if n % CHECK_EVERY == 0 and not (np.all(np.isfinite(qd)) and np.max(np.abs(qd)) < DIVERGED_RATE):
                st = SimState(n, lm, a, bristle, energy, penalty, min_h, work_split)
                return RunEnd(st, q, qd, np.full(3, np.nan), True,
                              f"diverged: joint rates non-finite or above {DIVERGED_RATE:g} at t={n * dt:.3f} s"), snaps
            pos, vel = body.contact_kinematics()
            u = u_hist[n]
            lmt, arms = geom.evaluate(q)
            vmt = -(arms @ qd)
            lm_next, mo = muscle.muscle_step(table, lm, a, lmt, vmt, dt)
            tau = arms.T @ mo.tendon_force
            t_lig = ligaments.ligament_torques(q[lig], qd[lig])
            tau[lig] += t_lig
            forces = contact.contact_forces(cp, pos, vel, bristle)
            act, mnt, sht, wrk, wpos = metabolics.metabolic_rates(
                mp, masses, table, u, a, mo.fiber_length, mo.fiber_velocity, mo.active_fiber_force,
                mo.passive_fiber_force, mo.fl)
            if recorder is not None:
                recorder.add(n * dt, q, qd, u, a, mo, pos, forces,
                             (self.basal_w, act.sum(), mnt.sum(), sht.sum(), wrk.sum()), t_lig)
            energy[0] += basal_j
            energy[1] += act.sum() * dt
            energy[2] += mnt.sum() * dt
            energy[3] += sht.sum() * dt
            energy[4] += wrk.sum() * dt
            work_split[0] += wpos.sum() * dt
            work_split[1] += (wrk.sum() - wpos.sum()) * dt
            penalty += float(t_lig @ t_lig) * dt
            if q[4] < min_h:
                min_h = float(q[4])
            bristle = contact.bristle_step(cp, pos, vel, bristle, dt)
            a = activation.activation_step(u, a, dt)
            lm = lm_next
            body.step(tau, forces)
            n += 1
        q, qd = body.get_state()
        diverged = not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.max(np.abs(qd)) < DIVERGED_RATE)
        com, _ = body.com()
        st = SimState(n, lm, a, bristle, energy, penalty, min_h, work_split)
        return RunEnd(st, q, qd, com, diverged, "diverged: non-finite final state" if diverged else ""), snaps

    def _run_fused(self, state: SimState, u_hist: np.ndarray, stop: int, snapshot_at: frozenset,
                   recorder: "Recorder | None") -> tuple[RunEnd, dict]:
        """``run`` with steps 1-6 in ONE compiled call per step (model.stepper.step_all: the
        body's kinematics, model.fused's step and the generalized contact forces). engine="capi":
        the state read, the torque command and the engine step are compiled too, and a whole
        stretch up to the next snapshot runs as one call (model.stepper.run_steps); with a
        recorder, and for engine="python", each step is one pass of a Python loop between the
        body's read_state_into and step_generalized. The two are the same commands in the same
        order (bitwise the same run). The state arrays are updated in place by the kernel and
        copied into every SimState handed out, so snapshots never alias them."""
        from .stepper import DIVERGED, ENGINE_FAILED, PELVIS_TORQUE
        body, dt, fs = self.body, self.dt, self.fused
        if self._stepper is None:
            from .stepper import Stepper
            self._stepper = Stepper(fs, body.kernel_tables(), body.kernel_buffers(), CHECK_EVERY, DIVERGED_RATE)
        stepper = self._stepper
        u_hist = np.ascontiguousarray(u_hist, dtype=np.float64)
        lm, a, bristle = (np.array(x, dtype=np.float64) for x in (state.lm, state.a, state.bristle))
        acc = fs.acc  # energy (5), ligament penalty, min pelvis height: accumulated by the kernel
        acc[0:5] = state.energy
        acc[5], acc[6] = state.ligament_penalty, state.min_pelvis_height
        acc[7:9] = state.work_split

        def sim_state(k: int) -> SimState:
            return SimState(k, lm.copy(), a.copy(), bristle.copy(), acc[0:5].copy(), float(acc[5]), float(acc[6]),
                            acc[7:9].copy())

        if self.engine == "capi":
            step, run = stepper.bind_run(body, u_hist, lm, a, bristle)
        else:
            step, run = stepper.bind(u_hist, lm, a, bristle), None
        q, qd = stepper.q, stepper.qd
        _, _, _, pos, _, tau_total = body.kernel_buffers()
        read, advance = body.read_state_into, body.step_generalized
        snaps: dict = {}

        def stopped(code: int, n: int) -> tuple[RunEnd, dict]:
            """The run's end at step n for a step_all / run_steps code other than OK."""
            if code == DIVERGED:
                return RunEnd(sim_state(n), q.copy(), qd.copy(), np.full(3, np.nan), True,
                              f"diverged: joint rates non-finite or above {DIVERGED_RATE:g} at t={n * dt:.3f} s"), snaps
            if code == PELVIS_TORQUE:
                raise ValueError(f"Simulator: pelvis torques must be 0, got {fs.tau[0:6].tolist()}")
            if code == ENGINE_FAILED:
                raise RuntimeError(f"Simulator: the PyBullet C API refused a command at step {n}")
            raise AssertionError(f"step_all returned {code}")

        n = state.step
        # compiled stretches end where Python must act: at each snapshot (a recorder needs every step)
        compiled = run is not None and recorder is None
        ends = sorted(k for k in snapshot_at if n < k < stop) + [stop]
        while n < stop:
            if n in snapshot_at:
                snaps[n] = self.snapshot(sim_state(n))
            if compiled:
                while ends[0] <= n:
                    ends.pop(0)
                n, code = run(n, ends[0])
                body._invalidate()  # the engine moved underneath Body's caches
                if code:
                    return stopped(code, n)
                continue
            read(q, qd)
            a_rec = a.copy() if recorder is not None else None  # the kernel updates a in place
            code = step(n)
            if code:
                return stopped(code, n)
            if recorder is not None:
                recorder.add(n * dt, q, qd, u_hist[n], a_rec, fs.muscle_output, pos, fs.forces, fs.rates, fs.t_lig)
            advance(tau_total)
            n += 1
        q, qd = body.get_state()
        diverged = not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.max(np.abs(qd)) < DIVERGED_RATE)
        com, _ = body.com()
        return RunEnd(sim_state(n), q, qd, com, diverged, "diverged: non-finite final state" if diverged else ""), snaps


def profile_steps(sim: "Simulator", state: SimState, u_hist: np.ndarray, stop: int) -> dict:
    """Where a fused rollout's step goes, from ``state`` to ``stop``, CPU us per step
    (time.process_time: on a shared machine a wall clock also counts other processes' slices).

    Both engines: total_us (the loop a rollout runs), kernel_us (model.stepper.step_all:
    kinematics, muscles, contact, metabolics, J^T F), engine_bare_us (the body's bare engine
    step, model.body.engine_step_cpu_us), engine_io_us (state reads + torque commands + loop,
    beyond the bare engine), timer_us, steps.
    engine="python": one pass of the per-step loop with a timer around each part, also giving
    state_read_us (getJointStates), motor_and_engine_us (setJointMotorControlArray +
    stepSimulation) and python_glue_us (the rest, less the timer's own cost, measured here).
    engine="capi": one model.stepper.run_steps call (one compiled call cannot be timed part by
    part): kernel_us = total - (the same loop without step_all, DirectBody.bare_steps(io=True)).
    Leaves the body wherever the run ended."""
    import time as _t

    from .body import engine_step_cpu_us
    from .stepper import Stepper
    if sim.fused is None:
        raise ValueError("profile_steps: needs a fused Simulator")
    body = sim.body
    if sim._stepper is None:
        sim._stepper = Stepper(sim.fused, body.kernel_tables(), body.kernel_buffers(), CHECK_EVERY, DIVERGED_RATE)
    sp = sim._stepper
    u_hist = np.ascontiguousarray(u_hist, dtype=np.float64)
    lm, a, z = state.lm.copy(), state.a.copy(), state.bristle.copy()
    clock = _t.process_time
    t0 = clock()
    for _ in range(1000):
        clock()
    timer = (clock() - t0) / 1000  # s per clock() read
    if sim.engine == "capi":
        _, run = sp.bind_run(body, u_hist, lm, a, z)
        t0 = clock()
        n, _ = run(state.step, stop)
        total = clock() - t0
        body._invalidate()
        m = n - state.step
        k = 1e6 / max(m, 1)
        io = engine_step_cpu_us(body, 560, io=True)  # the same loop without step_all
        engine = engine_step_cpu_us(body, 560)
        return {"engine": "capi", "kernel_us": total * k - io, "engine_bare_us": engine, "engine_io_us": io - engine,
                "total_us": total * k, "timer_us": 1e6 * timer, "steps": m}
    step = sp.bind(u_hist, lm, a, z)
    q, qd = sp.q, sp.qd
    tau_total = body.kernel_buffers()[5]
    read, advance = body.read_state_into, body.step_generalized
    t_read = t_kernel = t_adv = 0.0
    n = state.step
    t_start = clock()
    while n < stop:
        t0 = clock()
        read(q, qd)
        t1 = clock()
        if step(n):
            break
        t2 = clock()
        advance(tau_total)
        t3 = clock()
        t_read += t1 - t0
        t_kernel += t2 - t1
        t_adv += t3 - t2
        n += 1
    total = clock() - t_start
    m = n - state.step
    k = 1e6 / max(m, 1)
    # each timed part holds ~1 timer read; 4 reads per step in all
    t_read, t_kernel, t_adv = (x - m * timer for x in (t_read, t_kernel, t_adv))
    total -= 4 * m * timer
    engine = engine_step_cpu_us(body, 560)
    return {"engine": "python", "state_read_us": t_read * k, "kernel_us": t_kernel * k,
            "motor_and_engine_us": t_adv * k, "python_glue_us": (total - t_read - t_kernel - t_adv) * k,
            "engine_bare_us": engine, "engine_io_us": (t_read + t_adv) * k - engine, "total_us": total * k,
            "timer_us": 1e6 * timer, "steps": m}


class Recorder:
    """Collects per-step samples into a Trajectory (only when recording is asked for)."""

    def __init__(self, sim: Simulator):
        self.sim = sim
        self.rows: list[tuple] = []

    def add(self, t, q, qd, u, a, mo, pos, forces, rates, t_lig) -> None:
        body = self.sim.body
        com, com_v = body.com()
        bpos, bquat = body.body_poses()
        self.rows.append((t, q.copy(), qd.copy(), np.array(u), np.array(a), mo.fiber_length.copy(),
                          mo.fiber_velocity.copy(), mo.tendon_force.copy(), pos.copy(), forces.copy(),
                          np.array(rates, dtype=np.float64), com, com_v, bpos, bquat, np.array(t_lig)))

    def trajectory(self, metadata: dict | None = None) -> Trajectory:
        from .gait2354 import COORDINATES, MUSCLES
        cols = list(zip(*self.rows))
        stack = [np.array(c) for c in cols]
        cf = stack[9]
        grf = np.stack([cf[:, :5].sum(axis=1), cf[:, 5:].sum(axis=1)], axis=1)
        return Trajectory(
            t=stack[0], q=stack[1], qd=stack[2], excitation=stack[3], activation=stack[4],
            fiber_length=stack[5], fiber_velocity=stack[6], muscle_force=stack[7],
            contact_position=stack[8], contact_force=cf, grf=grf, metabolic_rate=stack[10],
            com=stack[11], com_velocity=stack[12], body_position=stack[13], body_orientation=stack[14],
            ligament_torque=stack[15], coordinate_names=COORDINATES, muscle_names=MUSCLES,
            body_names=tuple(self.sim.body.body_names), metadata=dict(metadata or {}))


__all__ = ["Simulator", "SimState", "RunEnd", "Recorder", "profile_steps"]


def benchmark_step(n: int = 1000) -> dict:
    """Time the hot-path sequence get_state, contact_kinematics, step (zero torques, heel forces
    holding the body up) on a standing body; returns microseconds per step and parts."""
    import time

    from .body_links import STANDING_PELVIS_TY
    from .gait2354 import COORD_INDEX, GRAVITY, N_DOF
    with Body() as b:
        q = np.zeros(N_DOF)
        q[COORD_INDEX["pelvis_ty"]] = STANDING_PELVIS_TY
        b.set_state(q, np.zeros(N_DOF))
        tau = np.zeros(N_DOF)
        f = np.zeros((10, 3))
        f[[0, 1, 5, 6], 1] = b.mass * GRAVITY / 4
        b.get_state()  # warm-up, untimed: the first calls load the compiled kernels (numba cache)
        b.contact_kinematics()
        b.step(tau, f)
        t_get = t_ck = t_step = 0.0
        for _ in range(n):
            t0 = time.perf_counter()
            b.get_state()
            t1 = time.perf_counter()
            b.contact_kinematics()
            t2 = time.perf_counter()
            b.step(tau, f)
            t3 = time.perf_counter()
            t_get += t1 - t0
            t_ck += t2 - t1
            t_step += t3 - t2
        k = 1e6 / n
        return {"n": n, "us_per_step": (t_get + t_ck + t_step) * k, "get_state_us": t_get * k,
                "contact_kinematics_us": t_ck * k, "step_us": t_step * k}
