"""One compiled call per simulation step: the body's forward kinematics, the fused step and the
generalized contact forces in ONE numba kernel, called through its compiled entry point.

Why: before this module a step made three compiled calls (chain_kinematics through
Body.contact_kinematics, FusedStep.__call__ -> step_kernel, joint_forces inside Body.step), each
typing and unboxing its arguments again (~90 ns per array; step_kernel alone takes ~55), plus
copies of q, qd, pos and vel, shape checks and a numpy divergence test every 10 steps. Here the
three kernels run as one (``step_all``, which calls the unchanged model.fused.step_kernel and
model.body_kernels functions, so the arithmetic and its order are the same: bitwise the same
trajectory, tests/sim/test_stepper.py), the divergence test is inside it, and ``Stepper`` calls the
compiled entry point for argument types fixed once (no per-call type dispatch). Measured on the
2-core machine (rollout at x0, CPU us per step, one run each, same load): before read +
kinematics ~19, kernel ~33, joint forces + motor + engine ~27 (total ~80); after (profile_steps)
state read ~13, kernel (all three) ~37, motor + engine ~26, glue < 1 (total ~77): about 8-12 %
off a rollout (rollout / engine floor 6.2 -> 5.4 in paired runs). What remains is the engine
(~19 us bare for this 23-link chain), PyBullet's Python API (getJointStates ~10 us,
setJointMotorControlArray ~3 us) and the kernel's arithmetic (the fitted geometry alone 9-25 us,
more outside the fitted box, where the falling x0 gait spends most of its time); the unboxing of
the ~60 argument arrays is still ~5 us of the kernel call.

run_steps (later): the state read, the torque command and the engine step are compiled as well,
through pybullet's C API (model/body_direct.py: the functions come in as ctypes arguments, so this
module still imports nothing of pybullet and stays cached), and a whole stretch of steps is ONE
call. Measured (gaitopt bench rollout, 2-core machine, one run, a CI run beside it): 55 us/step
-> kernel 19.8 + engine 17.8 + C API reads/commands 9.1 = 48.8 us; the same rollout through the
pybullet module 43.5 ms, through run_steps 29.7 ms (same bits: tests/sim/test_body_direct.py).

Nothing here imports pybullet: model/body.py / model/body_direct.py read the state and step the
engine (the per-step path), or hand their C functions to run_steps.
"""
from __future__ import annotations

import numba
import numpy as np

from .body_kernels import chain_kinematics, joint_forces
from .fused import step_kernel

_JIT = dict(cache=True, nogil=False, fastmath=False, error_model="numpy")

#: step_all return codes
OK, DIVERGED, PELVIS_TORQUE = 0, 1, 2


@numba.njit(**_JIT)
def step_all(n, check_every, max_rate, u_hist, q, qd,
             pb_joint, parent, prismatic, pivot, axis, cp_link, cp_local,
             origin, rot, axis_w, pos, vel, tau_total,
             dt, lm, a, z, lm_next, a_next, z_next, tau, forces, consts, outputs):
    """Step ``n`` of model.rollout's loop from the joint state q, qd (23,) [rad, m; rad/s, m/s]
    (gait2354 order) and excitations u_hist[n] (54,).

    1. If n % check_every == 0 and any |qd| is not < max_rate (also NaN): return DIVERGED,
       having changed nothing (the rollout's divergence guard).
    2. chain_kinematics: link frames (origin (23, 3) m, rot (23, 3, 3), axis_w (23, 3)) and the
       10 contact points' pos, vel (10, 3) [m, m/s] (model.body_kernels, link tables of Body).
    3. model.fused.step_kernel: muscles, ligaments, contact, metabolics, activation into the
       fused buffers (lm_next, a_next, z_next and FusedStep.outputs, among them tau (23,) and
       forces (10, 3), given here again by name; see there). consts / outputs: the tuples
       FusedStep.consts / FusedStep.outputs, passed on unchanged.
    4. joint_forces: tau_total (23,) [N m, N] = tau + J^T forces, for all 23 joints in gait2354
       order (what Body.step_generalized applies). Returns PELVIS_TORQUE if tau[0:6] != 0.
    5. lm, a, z (54,), (54,), (10, 2) := lm_next, a_next, z_next (the state after dt).
    Returns OK (0)."""
    if n % check_every == 0:
        for i in range(qd.shape[0]):
            if not (abs(qd[i]) < max_rate):
                return DIVERGED
    chain_kinematics(q, qd, pb_joint, parent, prismatic, pivot, axis, cp_link, cp_local,
                     origin, rot, axis_w, pos, vel)
    step_kernel(dt, q, qd, pos, vel, u_hist[n], lm, a, z, *consts, lm_next, a_next, z_next, *outputs)
    if joint_forces(tau, forces, pos, origin, axis_w, pb_joint, parent, prismatic, cp_link, tau_total):
        return PELVIS_TORQUE
    lm[:] = lm_next
    a[:] = a_next
    z[:] = z_next
    return OK


#: run_steps also returns ENGINE_FAILED: a C API command answered with an unexpected status
ENGINE_FAILED = 3
_ACTUAL_STATE_OK, _STEP_OK = 21, 26  # model.body_direct's ACTUAL_STATE_UPDATE_COMPLETED, STEP_FORWARD_...


@numba.njit(**_JIT)
def _read_state(engine, sm, bid, pb_joint, js, q, qd):
    """q, qd (23,) from the engine (what getJointStates does: b3RequestActualStateCommandInit +
    submit + b3GetJointState per joint into js (9,)); False if the engine refused."""
    submit, state_init, joint_state, status_type = engine[0], engine[1], engine[2], engine[6]
    st = submit(sm, state_init(sm, bid))
    if status_type(st) != _ACTUAL_STATE_OK:
        return False
    js_addr = js.ctypes.data
    for i in range(q.shape[0]):
        joint_state(sm, st, pb_joint[i], js_addr)
        q[i] = js[0]
        qd[i] = js[1]
    return True


@numba.njit(**_JIT)
def _command_torques(engine, sm, bid, u_index, tau_total):
    """tau_total (23,) as TORQUE_CONTROL targets at the engine's u indices (what
    setJointMotorControlArray does: b3JointControlCommandInit2, one
    b3JointControlSetDesiredForceTorque per joint, submit)."""
    submit, control_init, set_torque = engine[0], engine[3], engine[4]
    c = control_init(sm, bid, 1)  # CONTROL_MODE_TORQUE
    for i in range(tau_total.shape[0]):
        set_torque(c, u_index[i], tau_total[i])
    submit(sm, c)


@numba.njit(**_JIT)
def run_steps(engine, sm, bid, u_index, js, start, stop, check_every, max_rate, u_hist, q, qd,
              pb_joint, parent, prismatic, pivot, axis, cp_link, cp_local,
              origin, rot, axis_w, pos, vel, tau_total,
              dt, lm, a, z, lm_next, a_next, z_next, tau, forces, consts, outputs):
    """Steps start .. stop-1 of a rollout on a model.body_direct.DirectBody, each: read q, qd
    (``_read_state``), step_all (above), the 23 generalized forces tau_total as torque targets
    (``_command_torques``, u_index (23,): the engine's u index of each coordinate),
    b3InitStepSimulationCommand. engine: the C functions of DirectBody.engine(); sm, bid: its
    client handle and body id; js (9,): scratch for one b3JointSensorState. Returns (n, code):
    code OK with n = stop; step_all's code (DIVERGED, PELVIS_TORQUE) at step n, where q, qd
    hold step n's state and nothing of step n has been applied; or ENGINE_FAILED when the
    engine refused a command of step n (a state read or the step itself)."""
    submit, step_init, status_type = engine[0], engine[5], engine[6]
    for n in range(start, stop):
        if not _read_state(engine, sm, bid, pb_joint, js, q, qd):
            return n, ENGINE_FAILED
        code = step_all(n, check_every, max_rate, u_hist, q, qd, pb_joint, parent, prismatic, pivot, axis,
                        cp_link, cp_local, origin, rot, axis_w, pos, vel, tau_total,
                        dt, lm, a, z, lm_next, a_next, z_next, tau, forces, consts, outputs)
        if code != OK:
            return n, code
        _command_torques(engine, sm, bid, u_index, tau_total)
        if status_type(submit(sm, step_init(sm))) != _STEP_OK:
            return n, ENGINE_FAILED
    return stop, OK


@numba.njit(**_JIT)
def bare_steps(engine, sm, bid, u_index, js, tau_total, q, qd, pb_joint, steps, io):
    """``steps`` b3InitStepSimulationCommand submits (the engine alone, torques as last set);
    io=True: each with run_steps' state read into q, qd and torque command of tau_total (23,)
    (everything of a run_steps step except step_all), so profile_steps can tell the kernel's
    share of a compiled step from the engine's and the C API's."""
    submit, step_init = engine[0], engine[5]
    for _ in range(steps):
        if io:
            _read_state(engine, sm, bid, pb_joint, js, q, qd)
            _command_torques(engine, sm, bid, u_index, tau_total)
        submit(sm, step_init(sm))


def compiled_entry(dispatcher, args: tuple):
    """The machine-code entry point of ``dispatcher`` for exactly the types of ``args``
    (compiled, or loaded from numba's cache, once). Calling it skips numba's per-call type
    dispatch (typeof of every argument, ~40 % of the call overhead); the arguments must then
    keep these types, which holds because Stepper passes the same buffers every call."""
    sig = tuple(numba.typeof(x) for x in args)
    dispatcher.compile(sig)
    return dispatcher.overloads[sig].entry_point


class Stepper:
    """Binds step_all to one Simulator's buffers. ``q, qd`` (23,) are what the caller fills
    from the body before each call; after ``stepper(n)``: Body buffers (pos, vel, tau_total)
    and FusedStep buffers (mo, forces, rates, t_lig, acc) describe step n, and lm, a, z hold
    the state after it. ``bind(u_hist, lm, a, z)`` sets the run's excitations (n_steps, 54)
    and state arrays (updated in place) and returns the per-step callable ``f(n) -> code``."""

    def __init__(self, fused, kinematic_tables: tuple, kinematic_buffers: tuple, check_every: int,
                 max_rate: float):
        self.fs = fused
        self.q = np.zeros(kinematic_buffers[0].shape[0])
        self.qd = np.zeros_like(self.q)
        self.tables = kinematic_tables
        self.buffers = kinematic_buffers
        self.check_every, self.max_rate = int(check_every), float(max_rate)
        self._entry = self._run_entry = None

    def bind(self, u_hist: np.ndarray, lm: np.ndarray, a: np.ndarray, z: np.ndarray):
        fs = self.fs
        for name, x, shape in (("lm", lm, fs.lm_next.shape), ("a", a, fs.a_next.shape),
                               ("z", z, fs.z_next.shape)):
            if x.dtype != np.float64 or x.shape != shape or not x.flags.c_contiguous:
                raise ValueError(f"Stepper.bind: {name} must be float64 C-contiguous {shape}, got {x.dtype} {x.shape}")
        if u_hist.dtype != np.float64 or u_hist.ndim != 2 or not u_hist.flags.c_contiguous:
            raise ValueError("Stepper.bind: u_hist must be a float64 C-contiguous (n_steps, 54) array")
        tail = (self.q, self.qd) + self.tables + self.buffers + (
            fs.dt, lm, a, z, fs.lm_next, fs.a_next, fs.z_next, fs.tau, fs.forces, fs.consts, fs.outputs)
        head = (self.check_every, self.max_rate, u_hist)
        if self._entry is None:
            self._entry = compiled_entry(step_all, (0,) + head + tail)
        entry, args = self._entry, head + tail
        self._bound = (head, tail)
        return lambda n: entry(n, *args)

    def bind_run(self, body, u_hist: np.ndarray, lm: np.ndarray, a: np.ndarray, z: np.ndarray):
        """``bind`` for whole stretches on a model.body_direct.DirectBody: returns
        ``run(start, stop) -> (n, code)``, run_steps over the same buffers (the per-step callable
        of ``bind`` stays usable for steps that need Python in between, e.g. recording)."""
        step = self.bind(u_hist, lm, a, z)
        head, tail = self._bound
        lead = (body.engine(), body._cid, body._bid, body.u_index, body._js)
        if self._run_entry is None:
            self._run_entry = compiled_entry(run_steps, lead + (0, 0) + head + tail)
        entry = self._run_entry
        return step, lambda start, stop: entry(*lead, start, stop, *head, *tail)


__all__ = ["step_all", "run_steps", "bare_steps", "Stepper", "compiled_entry", "OK", "DIVERGED", "PELVIS_TORQUE",
           "ENGINE_FAILED"]
