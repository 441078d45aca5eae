"""model.body.Body through pybullet's C API: the same engine commands, without the Python layer,
so that a rollout's whole step loop can run as ONE compiled call (model.stepper.run_steps).

Why: the pybullet module is a thin layer over the C API of its own shared library
(PhysicsClientC_API.h, exported from the same .so): getJointStates is b3RequestActualStateCommandInit
+ submit + one b3GetJointState per joint, setJointMotorControlArray(TORQUE_CONTROL) is
b3JointControlCommandInit2 + one b3JointControlSetDesiredForceTorque per joint + submit,
stepSimulation is b3InitStepSimulationCommand + submit. What the Python layer adds per step is
building and parsing tuples (getJointStates returns 23 x (q, qd, 6 reaction forces, motor torque)
as Python objects): ~12 us of a ~70 us step on the 2-core machine (prototype measured there: read
+ torques + step 37.1 us/step through the module, 25.3 us through the C API, same bits after 300
steps). The C API is reached with ctypes; the hot loop calls the ctypes functions from numba
(passed in as arguments, so the loop is cached like the other kernels).

``DirectBody`` is a Body whose engine methods (model.body: ``_build``, ``_dynamics_info``,
``_reset_joints``, ``_read_state``, ``read_state_into``, ``step_generalized``, ``_link_states``,
``save``/``restore``/``remove``, ``close``, ``bare_steps``) make the SAME commands with the same
arguments as the pybullet functions Body calls (checked against pybullet.c of Bullet 3.2x), so a
DirectBody is bitwise the same body: tests/sim/test_body_direct.py holds states, link states and
whole rollouts of the two to equality. Everything else (kinematics, J^T F, com, momentum) is
Body's own code. Only the "joint_torques" contact path exists here (the "external_forces"
reference stays with Body), and inverse_dynamics goes to a companion Body of the same model.

Handles (b3PhysicsClientHandle, command and status handles) and pointers travel as size_t
integers: ctypes and numba then pass them without conversion (same width as a pointer on every
platform pybullet wheels exist for).
"""
from __future__ import annotations

import ctypes
from functools import lru_cache
from types import SimpleNamespace

import numpy as np

from .body import (
    _GRAVITY_WORLD,
    _JOINT_TYPE,
    _MAX_JOINT_VELOCITY,
    ENGINE_LIBRARY,
    LINKS,
    PB_JOINT_ARR,
    TORQUE_CONTROL,
    VELOCITY_CONTROL,
    Body,
)
from .gait2354 import N_DOF

# EnumSharedMemoryServerStatus (SharedMemoryPublic.h, Bullet 3.2x; pyproject pins pybullet < 3.3):
# the status each command answers with when it worked
CLIENT_COMMAND_COMPLETED = 2
DESIRED_STATE_RECEIVED_COMPLETED = 25
ACTUAL_STATE_UPDATE_COMPLETED = 21
STEP_FORWARD_SIMULATION_COMPLETED = 26
GET_DYNAMICS_INFO_COMPLETED = 77
CREATE_MULTI_BODY_COMPLETED = 84
SAVE_STATE_COMPLETED = 93
RESTORE_STATE_COMPLETED = 95
REMOVE_STATE_COMPLETED = 108
# struct sizes in doubles: b3JointSensorState (q, qd, 6 reaction, motor torque), b3LinkState
# (10 vectors: 3+4+3+4+3+4+3+3+3+3), b3DynamicsInfo (read: mass, inertia diagonal; buffer larger
# than the struct); b3JointInfo: two char[1024] names, then int jointType, qIndex, uIndex
JOINT_SENSOR_DOUBLES, LINK_STATE_DOUBLES, DYNAMICS_INFO_DOUBLES = 9, 33, 64
_JOINT_INFO_BYTES, _JOINT_INFO_INTS_AT = 4096, 2048
# b3LinkState fields as pybullet.getLinkStates returns them (items 0-7; AABB not returned)
_LINK_STATE_FIELDS = ((0, 3), (3, 7), (7, 10), (10, 14), (14, 17), (17, 21), (21, 24), (24, 27))

_H, _I, _D = ctypes.c_size_t, ctypes.c_int, ctypes.c_double
#: name: (restype, argtypes) of the C functions used (PhysicsClientC_API.h)
_SIGNATURES = {
    "b3ConnectPhysicsDirect": (_H, ()),
    "b3CanSubmitCommand": (_I, (_H,)),
    "b3DisconnectSharedMemory": (None, (_H,)),
    "b3SubmitClientCommandAndWaitStatus": (_H, (_H, _H)),
    "b3GetStatusType": (_I, (_H,)),
    "b3InitPhysicsParamCommand": (_H, (_H,)),
    "b3PhysicsParamSetTimeStep": (_I, (_H, _D)),
    "b3PhysicsParamSetNumSubSteps": (_I, (_H, _I)),
    "b3PhysicsParameterSetDeterministicOverlappingPairs": (_I, (_H, _I)),
    "b3PhysicsParamSetGravity": (_I, (_H, _D, _D, _D)),
    "b3CreateMultiBodyCommandInit": (_H, (_H,)),
    "b3CreateMultiBodyBase": (_I, (_H, _D, _I, _I, _H, _H, _H, _H)),
    "b3CreateMultiBodyLink": (_I, (_H, _D, _D, _D, _H, _H, _H, _H, _I, _I, _H)),
    "b3GetStatusBodyIndex": (_I, (_H,)),
    "b3InitChangeDynamicsInfo": (_H, (_H,)),
    "b3ChangeDynamicsInfoSetMass": (_I, (_H, _I, _I, _D)),
    "b3ChangeDynamicsInfoSetLocalInertiaDiagonal": (_I, (_H, _I, _I, _H)),
    "b3ChangeDynamicsInfoSetLinearDamping": (_I, (_H, _I, _D)),
    "b3ChangeDynamicsInfoSetAngularDamping": (_I, (_H, _I, _D)),
    "b3ChangeDynamicsInfoSetJointDamping": (_I, (_H, _I, _I, _D)),
    "b3ChangeDynamicsInfoSetMaxJointVelocity": (_I, (_H, _I, _D)),
    "b3GetDynamicsInfoCommandInit": (_H, (_H, _I, _I)),
    "b3GetDynamicsInfo": (_I, (_H, _H)),
    "b3GetJointInfo": (_I, (_H, _I, _I, _H)),
    "b3JointControlCommandInit2": (_H, (_H, _I, _I)),
    "b3JointControlSetDesiredVelocity": (_I, (_H, _I, _D)),
    "b3JointControlSetKd": (_I, (_H, _I, _D)),
    "b3JointControlSetMaximumForce": (_I, (_H, _I, _D)),
    "b3JointControlSetDesiredForceTorque": (_I, (_H, _I, _D)),
    "b3InitStepSimulationCommand": (_H, (_H,)),
    "b3RequestActualStateCommandInit": (_H, (_H, _I)),
    "b3RequestActualStateCommandComputeLinkVelocity": (_I, (_H, _I)),
    "b3RequestActualStateCommandComputeForwardKinematics": (_I, (_H, _I)),
    "b3GetJointState": (_I, (_H, _H, _I, _H)),
    "b3GetLinkState": (_I, (_H, _H, _I, _H)),
    "b3CreatePoseCommandInit": (_H, (_H, _I)),
    "b3CreatePoseCommandSetJointPosition": (_I, (_H, _H, _I, _D)),
    "b3CreatePoseCommandSetJointVelocity": (_I, (_H, _H, _I, _D)),
    "b3SaveStateCommandInit": (_H, (_H,)),
    "b3GetStatusGetStateId": (_I, (_H,)),
    "b3LoadStateCommandInit": (_H, (_H,)),
    "b3LoadStateSetStateId": (_I, (_H, _I)),
    "b3InitRemoveStateCommand": (_H, (_H, _I)),
}


@lru_cache(maxsize=None)
def capi(path: str = ENGINE_LIBRARY) -> SimpleNamespace:
    """The C functions of ``_SIGNATURES`` from the shared library at ``path`` (default: the
    pybullet module's own), typed, as attributes named without the b3 prefix. Raises
    RuntimeError naming the first function the library lacks."""
    lib = ctypes.CDLL(path)
    out = {}
    for name, (res, args) in _SIGNATURES.items():
        try:
            f = getattr(lib, name)
        except AttributeError:
            raise RuntimeError(f"model.body_direct: {path} has no C function {name} (pybullet build without its C API?)") from None
        f.restype, f.argtypes = res, list(args)
        out[name[2:]] = f
    return SimpleNamespace(**out)


def _addr(a: np.ndarray) -> int:
    return a.ctypes.data


class DirectBody(Body):
    """A model.body.Body on its own DIRECT client made through the C API (see the module text).
    Same constructor (contact_path must be "joint_torques") and methods; ``engine()`` gives what
    model.stepper.run_steps needs to step it from compiled code."""

    def __init__(self, dt: float = 0.001, contact_path: str = "joint_torques", library: str = ENGINE_LIBRARY):
        if contact_path != "joint_torques":
            raise ValueError(f"DirectBody: only contact_path='joint_torques' (use model.body.Body for {contact_path!r})")
        self._api = capi(library)
        self._js = np.zeros(JOINT_SENSOR_DOUBLES)
        self._ls = np.zeros(LINK_STATE_DOUBLES)
        self._reference = None  # a model.body.Body for inverse_dynamics, made on first use
        super().__init__(dt=dt, contact_path=contact_path)

    # ---- helpers ------------------------------------------------------------------------------
    def _open(self) -> int:
        """The client handle; RuntimeError once the body is closed (a null handle would crash)."""
        if self._cid is None:
            raise RuntimeError("DirectBody: the body is closed")
        return self._cid

    def _submit(self, command: int, expect: int, what: str) -> int:
        """Submit ``command``, return its status handle; RuntimeError naming ``what`` unless the
        status type is ``expect``."""
        status = self._api.SubmitClientCommandAndWaitStatus(self._open(), command)
        kind = self._api.GetStatusType(status)
        if kind != expect:
            raise RuntimeError(f"DirectBody.{what}: the engine answered status {kind}, expected {expect}")
        return status

    def _vec(self, x) -> np.ndarray:
        a = np.ascontiguousarray(x, dtype=np.float64)
        self._keep.append(a)  # alive until the command that points at it is submitted
        return a

    # ---- the engine (Body's engine methods, same commands through the C API) -----------------
    def _build(self) -> None:
        api = self._api
        sm = api.ConnectPhysicsDirect()
        if not sm or not api.CanSubmitCommand(sm):
            raise RuntimeError("DirectBody: b3ConnectPhysicsDirect failed")
        self._cid = sm
        self._keep: list = []
        c = api.InitPhysicsParamCommand(sm)  # setPhysicsEngineParameter(fixedTimeStep, numSubSteps, deterministicOverlappingPairs)
        api.PhysicsParamSetTimeStep(c, self.dt)
        api.PhysicsParamSetNumSubSteps(c, 0)
        api.PhysicsParameterSetDeterministicOverlappingPairs(c, 1)
        self._submit(c, CLIENT_COMMAND_COMPLETED, "setPhysicsEngineParameter")
        c = api.InitPhysicsParamCommand(sm)  # setGravity
        api.PhysicsParamSetGravity(c, *_GRAVITY_WORLD)
        self._submit(c, CLIENT_COMMAND_COMPLETED, "setGravity")
        # createMultiBody: the base at the origin (mass 0: fixed), then LINKS, as Body passes them
        v, zero3, unit_q = self._vec, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]
        c = api.CreateMultiBodyCommandInit(sm)
        api.CreateMultiBodyBase(c, 0.0, -1, -1, _addr(v(zero3)), _addr(v(unit_q)), _addr(v(zero3)), _addr(v(unit_q)))
        for lk in LINKS:
            api.CreateMultiBodyLink(c, float(lk["mass"]), -1.0, -1.0, _addr(v(lk["pos"])), _addr(v(unit_q)),
                                    _addr(v(lk["com"])), _addr(v(unit_q)), lk["parent"] + 1,
                                    _JOINT_TYPE[lk["type"]], _addr(v(lk["axis"])))
        self._bid = bid = api.GetStatusBodyIndex(self._submit(c, CREATE_MULTI_BODY_COMPLETED, "createMultiBody"))
        # changeDynamics: damping through the base (see Body._build), then mass + inertia, then
        # joint damping + velocity clamp, one command per pybullet call of Body
        c = api.InitChangeDynamicsInfo(sm)
        api.ChangeDynamicsInfoSetLinearDamping(c, bid, 0.0)
        api.ChangeDynamicsInfoSetAngularDamping(c, bid, 0.0)
        self._submit(c, CLIENT_COMMAND_COMPLETED, "changeDynamics(damping)")
        for i, lk in enumerate(LINKS):
            c = api.InitChangeDynamicsInfo(sm)
            api.ChangeDynamicsInfoSetMass(c, bid, i, float(lk["mass"]))
            api.ChangeDynamicsInfoSetLocalInertiaDiagonal(c, bid, i, _addr(v(lk["inertia"])))
            self._submit(c, CLIENT_COMMAND_COMPLETED, f"changeDynamics(link {i} mass)")
            c = api.InitChangeDynamicsInfo(sm)
            api.ChangeDynamicsInfoSetJointDamping(c, bid, i, 0.0)
            api.ChangeDynamicsInfoSetMaxJointVelocity(c, bid, _MAX_JOINT_VELOCITY)
            self._submit(c, CLIENT_COMMAND_COMPLETED, f"changeDynamics(link {i} joint)")
        self._keep.clear()
        # joint u / q indices as the engine numbers them (pybullet passes info.m_uIndex)
        info = np.zeros(_JOINT_INFO_BYTES // 8)
        u_of_joint = np.zeros(len(LINKS), dtype=np.intp)
        for j in range(len(LINKS)):
            if not api.GetJointInfo(sm, bid, j, _addr(info)):
                raise RuntimeError(f"DirectBody: b3GetJointInfo failed for joint {j}")
            u_of_joint[j] = info.view(np.int32)[_JOINT_INFO_INTS_AT // 4 + 2]
        # setJointMotorControlArray(VELOCITY_CONTROL, forces=0): target 0, kd 1 (pybullet's default), force 0
        c = api.JointControlCommandInit2(sm, bid, VELOCITY_CONTROL)
        for j in range(len(LINKS)):
            api.JointControlSetDesiredVelocity(c, int(u_of_joint[j]), 0.0)
            api.JointControlSetKd(c, int(u_of_joint[j]), 1.0)
            api.JointControlSetMaximumForce(c, int(u_of_joint[j]), 0.0)
        self._submit(c, DESIRED_STATE_RECEIVED_COMPLETED, "setJointMotorControlArray(VELOCITY_CONTROL)")
        #: (23,) engine u index of each gait2354 coordinate (where its torque goes)
        self.u_index = np.ascontiguousarray(u_of_joint[PB_JOINT_ARR])

    def _dynamics_info(self, link: int) -> tuple[float, np.ndarray]:
        c = self._api.GetDynamicsInfoCommandInit(self._open(), self._bid, link)
        st = self._submit(c, GET_DYNAMICS_INFO_COMPLETED, f"getDynamicsInfo({link})")
        buf = np.zeros(DYNAMICS_INFO_DOUBLES)
        if not self._api.GetDynamicsInfo(st, _addr(buf)):
            raise RuntimeError(f"DirectBody: b3GetDynamicsInfo failed for link {link}")
        return float(buf[0]), buf[1:4].copy()

    def _reset_joints(self, q: np.ndarray, qd: np.ndarray) -> None:
        api, sm = self._api, self._open()
        for i, j in enumerate(PB_JOINT_ARR.tolist()):  # resetJointState: one pose command per joint
            c = api.CreatePoseCommandInit(sm, self._bid)
            api.CreatePoseCommandSetJointPosition(sm, c, j, float(q[i]))
            api.CreatePoseCommandSetJointVelocity(sm, c, j, float(qd[i]))
            self._submit(c, CLIENT_COMMAND_COMPLETED, "resetJointState")

    def _actual_state(self, link_kinematics: bool = False) -> int:
        c = self._api.RequestActualStateCommandInit(self._open(), self._bid)
        if link_kinematics:
            self._api.RequestActualStateCommandComputeLinkVelocity(c, 1)
            self._api.RequestActualStateCommandComputeForwardKinematics(c, 1)
        return self._submit(c, ACTUAL_STATE_UPDATE_COMPLETED, "getJointStates")

    def read_state_into(self, q: np.ndarray, qd: np.ndarray) -> None:
        api, sm, js = self._api, self._open(), self._js
        st = self._actual_state()
        for i, j in enumerate(PB_JOINT_ARR.tolist()):
            api.GetJointState(sm, st, j, _addr(js))
            q[i], qd[i] = js[0], js[1]

    def _read_state(self) -> None:
        self._q, self._qd = np.zeros(N_DOF), np.zeros(N_DOF)
        self.read_state_into(self._q, self._qd)

    def step_generalized(self, tau_total: np.ndarray) -> None:
        api, sm = self._api, self._open()
        c = api.JointControlCommandInit2(sm, self._bid, TORQUE_CONTROL)
        for u, t in zip(self.u_index.tolist(), np.asarray(tau_total, dtype=np.float64).tolist()):
            api.JointControlSetDesiredForceTorque(c, u, t)
        self._submit(c, DESIRED_STATE_RECEIVED_COMPLETED, "setJointMotorControlArray(TORQUE_CONTROL)")
        self._submit(api.InitStepSimulationCommand(sm), STEP_FORWARD_SIMULATION_COMPLETED, "stepSimulation")
        self._invalidate()

    def _link_states(self, links):
        """pybullet.getLinkStates(links, computeLinkVelocity=1, computeForwardKinematics=1):
        per link the tuple of its 8 items (tuples of floats)."""
        api, sm, buf = self._api, self._open(), self._ls
        st = self._actual_state(link_kinematics=True)
        out = []
        for k in links:
            if not api.GetLinkState(sm, st, int(k), _addr(buf)):
                raise RuntimeError(f"DirectBody: b3GetLinkState failed for link {k}")
            vals = buf.tolist()
            out.append(tuple(tuple(vals[a:b]) for a, b in _LINK_STATE_FIELDS))
        return out

    def inverse_dynamics(self, q, qd, qdd) -> np.ndarray:
        """Body.inverse_dynamics on a companion Body of the same model (the engine's recursive
        Newton-Euler does not depend on the body's state, which stays as it is)."""
        if self._reference is None:
            self._reference = Body(dt=self.dt)
        return self._reference.inverse_dynamics(q, qd, qdd)

    def save(self) -> int:
        return self._api.GetStatusGetStateId(self._submit(self._api.SaveStateCommandInit(self._open()),
                                                          SAVE_STATE_COMPLETED, "saveState"))

    def restore(self, state_id: int) -> None:
        c = self._api.LoadStateCommandInit(self._open())
        self._api.LoadStateSetStateId(c, int(state_id))
        self._submit(c, RESTORE_STATE_COMPLETED, f"restoreState({state_id})")
        self._invalidate()

    def remove(self, state_id: int) -> None:
        self._submit(self._api.InitRemoveStateCommand(self._open(), int(state_id)), REMOVE_STATE_COMPLETED,
                     f"removeState({state_id})")

    def close(self) -> None:
        if self._reference is not None:
            self._reference.close()
            self._reference = None
        if self._cid is not None:
            self._api.DisconnectSharedMemory(self._cid)
            self._cid = None

    def bare_steps(self, steps: int, io: bool = False) -> None:
        """``steps`` engine steps with the torques last set; io=True: each also with the state
        read and torque command of a compiled rollout step (model.stepper.bare_steps)."""
        from .stepper import bare_steps
        q, qd = np.zeros(N_DOF), np.zeros(N_DOF)  # io: read into scratch; the torques of the last step
        bare_steps(self.engine(), self._open(), self._bid, self.u_index, self._js, self._tau_total, q, qd, PB_JOINT_ARR,
                   int(steps), bool(io))

    def engine(self) -> tuple:
        """The C functions model.stepper.run_steps calls, in its order: (submit, actual-state
        request, joint state, joint-control init, set torque, step init, status type)."""
        a = self._api
        return (a.SubmitClientCommandAndWaitStatus, a.RequestActualStateCommandInit, a.GetJointState,
                a.JointControlCommandInit2, a.JointControlSetDesiredForceTorque, a.InitStepSimulationCommand,
                a.GetStatusType)


__all__ = ["DirectBody", "capi"]
