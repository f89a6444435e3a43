"""Bullet's C API on a pybullet client, called from compiled (numba) code: the calls a control
loop makes, without pybullet's Python wrapper around each.

pybullet's extension module exports the C API it is built on (``b3InitStepSimulationCommand``,
``b3SubmitClientCommandAndWaitStatus``, ...), so ``ctypes`` can bind it and numba can call it
from a jitted loop. What it does not export is the handle of a client that ``pybullet.connect``
made: the module keeps its clients' handles in a static table, slot ``k`` for client ``k``.
:func:`client_handle` finds that table once per process: a client of its own through the C
API gives the client class's virtual-table address; the module's writable data is searched
for words that point to objects with that first word, before and after ``pybullet.connect``
makes a probe client ``k``; the one slot that changed is slot ``k`` of the table. The handle is
then checked against pybullet itself (a body's pose read both ways must be the same floats) and
refused with a clear error where it is not.

It reads a private table of one pybullet build (3.2.7, the one pyproject.toml pins) and needs
numba (a wheel; no system compiler), so it is imported only where both are there: without
them the compiled control loop (:mod:`amarl_sim.sim.compiled`) is not used, and the plain one
makes the same records. ``benchmarks/compiled_floor.py`` measures
what the calls cost this way (issue 30).
"""

from __future__ import annotations

import ctypes
from importlib import metadata

import llvmlite.binding as llvm
import numpy as np
from numba import carray, njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from amarl_sim.sim.physics import p  # pybullet, imported once, its banner silenced

#: The pybullet build whose client table :func:`client_handle` knows how to find.
PYBULLET_VERSION = "3.2.7"

# The C API is bound twice: by ctypes for the few calls made from Python (the table search),
# and by name for numba (``ExternalFunction``: resolved when the jitted code is loaded, so that
# numba can cache it, which it cannot do for a function that holds a ctypes pointer).
_LIB = ctypes.CDLL(p.__file__)
llvm.load_library_permanently(p.__file__)
_LIB.b3ConnectPhysicsDirect.restype = ctypes.c_uint64
_LIB.b3DisconnectSharedMemory.argtypes = [ctypes.c_uint64]
_LIB.b3DisconnectSharedMemory.restype = None


def _extern(name: str, restype, *argtypes):
    return types.ExternalFunction(name, restype(*argtypes))


# Handles (client, command, status) and out-pointers are passed as 64-bit integers: on x86-64
# and aarch64 an integer and a pointer argument travel in the same register.
_H, _I, _D = types.uint64, types.int32, types.float64
step_command = _extern("b3InitStepSimulationCommand", _H, _H)
submit = _extern("b3SubmitClientCommandAndWaitStatus", _H, _H, _H)
status_type = _extern("b3GetStatusType", _I, _H)
joint_control = _extern("b3JointControlCommandInit2", _H, _H, _I, _I)
set_velocity = _extern("b3JointControlSetDesiredVelocity", _I, _H, _I, _D)
set_kd = _extern("b3JointControlSetKd", _I, _H, _I, _D)
set_max_force = _extern("b3JointControlSetMaximumForce", _I, _H, _I, _D)
set_torque = _extern("b3JointControlSetDesiredForceTorque", _I, _H, _I, _D)
state_request = _extern("b3RequestActualStateCommandInit", _H, _H, _I)
# (status, bodyUniqueId*, numQ*, numU*, rootLocalInertialFrame**, actualStateQ**,
#  actualStateQdot**, jointReactionForces**): the base pose is actualStateQ[0:7].
actual_state = _extern("b3GetStatusActualState", _I, _H, _H, _H, _H, _H, _H, _H, _H)
# (client, status, jointIndex, b3JointSensorState*): position, velocity, 6 reaction terms and
# the motor torque, 9 doubles.
joint_state = _extern("b3GetJointState", _I, _H, _H, _I, _H)

# A brake's calls (PlantSim.hold): a position motor, the base's speed and the wheels' angles
# reset, the sleep threshold and activation states; a release's (set_wheels): the states.
set_position = _extern("b3JointControlSetDesiredPosition", _I, _H, _I, _D)
set_kp = _extern("b3JointControlSetKp", _I, _H, _I, _D)
pose_command = _extern("b3CreatePoseCommandInit", _H, _H, _I)
pose_linear_velocity = _extern("b3CreatePoseCommandSetBaseLinearVelocity", _I, _H, _H)
pose_angular_velocity = _extern("b3CreatePoseCommandSetBaseAngularVelocity", _I, _H, _H)
pose_joint_position = _extern("b3CreatePoseCommandSetJointPosition", _I, _H, _H, _I, _D)
pose_joint_velocity = _extern("b3CreatePoseCommandSetJointVelocity", _I, _H, _H, _I, _D)
dynamics_command = _extern("b3InitChangeDynamicsInfo", _H, _H)
set_sleep_threshold = _extern("b3ChangeDynamicsInfoSetSleepThreshold", _I, _H, _I, _D)
set_activation = _extern("b3ChangeDynamicsInfoSetActivationState", _I, _H, _I, _I)

# (clock id, timespec*): libc's clock, for a benchmark that times the steps a compiled loop
# makes (CLOCK_THREAD_CPUTIME_ID: this thread's CPU time, which other jobs move least).
clock_gettime = _extern("clock_gettime", _I, _I, _H)
THREAD_CPU_CLOCK = 3

VELOCITY, TORQUE, POSITION = p.VELOCITY_CONTROL, p.TORQUE_CONTROL, p.POSITION_CONTROL
#: The velocity gain pybullet's setJointMotorControlArray passes by default, and its position
#: gain.
KD, KP = 1.0, 0.1
WAKE_UP, DISABLE_SLEEPING = p.ACTIVATION_STATE_WAKE_UP, p.ACTIVATION_STATE_DISABLE_SLEEPING
ENABLE_SLEEPING, SLEEP = p.ACTIVATION_STATE_ENABLE_SLEEPING, p.ACTIVATION_STATE_SLEEP
#: Doubles in a b3JointSensorState.
JOINT_STATE_DOUBLES = 9

_table: int | None = None


def _maps() -> list[tuple[int, int, str, str]]:
    out = []
    with open("/proc/self/maps") as f:
        for line in f:
            fields = line.split()
            lo, hi = (int(x, 16) for x in fields[0].split("-"))
            out.append((lo, hi, fields[1], fields[5] if len(fields) > 5 else ""))
    return out


def _client_slots(vtable: int) -> dict[int, int]:
    """Address -> value of every word in pybullet's writable data that points to an object
    whose first word is ``vtable`` (a client of the C API's direct kind)."""
    maps = _maps()
    writable = [(lo, hi) for lo, hi, perm, _ in maps if perm.startswith("rw")]
    segments = []
    for i, (lo, hi, perm, path) in enumerate(maps):
        if path == p.__file__ and "w" in perm:
            segments.append((lo, hi))
            nxt = maps[i + 1] if i + 1 < len(maps) else None
            if nxt and nxt[3] == "" and nxt[0] == hi and nxt[2].startswith("rw"):
                segments.append((nxt[0], nxt[1]))  # the module's .bss
    # The writable ranges sorted, to test every word at once (a word is a candidate where it
    # points at least 8 bytes inside one of them).
    writable.sort()
    los = np.array([lo for lo, _ in writable], dtype=np.uint64)
    his = np.array([hi for _, hi in writable], dtype=np.uint64)
    found = {}
    for lo, hi in segments:
        words = np.frombuffer((ctypes.c_uint64 * ((hi - lo) // 8)).from_address(lo),
                              dtype=np.uint64)
        k = np.searchsorted(los, words, side="right").astype(np.int64) - 1
        inside = (k >= 0) & (words % 8 == 0)
        inside[inside] &= words[inside] + np.uint64(8) < his[k[inside]]
        for i in np.nonzero(inside)[0]:
            w = int(words[i])
            if ctypes.c_uint64.from_address(w).value == vtable:
                found[lo + 8 * int(i)] = w
    return found


def _find_table() -> int:
    """The address of pybullet's table of client handles: the slot that a client connected
    here (pybullet gives it id ``k``) fills, less ``8 k``. Other clients of the process may be
    connected, and their slots are there before and after; only the new one's is new."""
    own = _LIB.b3ConnectPhysicsDirect()
    try:
        vtable = ctypes.c_uint64.from_address(own).value
    finally:
        _LIB.b3DisconnectSharedMemory(own)
    before = _client_slots(vtable)
    probe = p.connect(p.DIRECT)
    try:
        new = [a for a, w in _client_slots(vtable).items() if before.get(a) != w]
    finally:
        p.disconnect(probe)
    if len(new) != 1:
        raise RuntimeError(
            f"amarl_sim.sim.bullet: pybullet's client table not found ({len(new)} candidate slots; "
            f"pybullet {metadata.version('pybullet')}, this probe knows {PYBULLET_VERSION})"
        )
    return new[0] - 8 * probe


def client_table() -> int:
    """The address of pybullet's table of client handles, found once per process (about 50
    ms); a RuntimeError where this pybullet is not the build it is known for."""
    global _table
    if _table is None:  # the version read is slow too (about a millisecond)
        if metadata.version("pybullet") != PYBULLET_VERSION:
            raise RuntimeError(
                f"amarl_sim.sim.bullet: pybullet {metadata.version('pybullet')} installed; its "
                f"client table is known for {PYBULLET_VERSION} only (pyproject.toml pins it)"
            )
        _table = _find_table()
    return _table


def client_handle(client: int, body: int) -> int:
    """The C API handle of pybullet client ``client``, checked on ``body``: its pose read
    through the handle must be the floats pybullet reads."""
    handle = ctypes.c_uint64.from_address(client_table() + 8 * client).value
    pose = np.zeros(7)
    read_pose(handle, body, pose)
    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=client)
    if tuple(pose) != tuple(pos) + tuple(orn):
        raise RuntimeError(
            f"amarl_sim.sim.bullet: the handle found for client {client} reads body {body} at "
            f"{tuple(pose)}, pybullet at {pos + orn}: not the same client"
        )
    return handle


@intrinsic
def _as_pointer(typingctx, address):
    """An integer address as a ``void*`` (for :func:`numba.carray`)."""
    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)
    return types.voidptr(address), codegen


@njit(cache=True)
def _request_pose(handle, body, slot, out):
    """One state request of ``body``: ``out[0:7]`` = its base position and orientation (x, y,
    z, qx, qy, qz, qw); ``slot`` (one uint64) receives the state's address. Returns the
    status, from which the body's joint states can be read too."""
    status = submit(handle, state_request(handle, body))
    actual_state(status, 0, 0, 0, 0, slot.ctypes.data, 0, 0)
    q = carray(_as_pointer(slot[0]), (7,), np.float64)
    for i in range(7):
        out[i] = q[i]
    return status


@njit(cache=True)
def read_pose(handle, body, out):
    """``out[0:7]`` = the base position and orientation (x, y, z, qx, qy, qz, qw)."""
    _request_pose(handle, body, np.zeros(1, np.uint64), out)


@njit(cache=True)
def _torque_command(handle, body, dofs, torques):
    """The rolling-resistance torques ``torques`` on a robot's wheels (velocity indices
    ``dofs``), as one torque-control command."""
    command = joint_control(handle, body, TORQUE)
    set_torque(command, dofs[0], torques[0])
    set_torque(command, dofs[1], torques[1])
    submit(handle, command)


@njit(cache=True)
def velocity_command(handle, body, dof_left, dof_right, left, right, force):
    """A robot's wheels' velocity motors at ``left`` and ``right`` (rad/s), each at ``force``
    (N m), as pybullet's ``setJointMotorControlArray`` sets them in velocity control (its
    default velocity gain :data:`KD`)."""
    command = joint_control(handle, body, VELOCITY)
    set_velocity(command, dof_left, left)
    set_kd(command, dof_left, KD)
    set_max_force(command, dof_left, force)
    set_velocity(command, dof_right, right)
    set_kd(command, dof_right, KD)
    set_max_force(command, dof_right, force)
    submit(handle, command)


@njit(cache=True)
def torque_command(handle, body, dof_left, dof_right, left, right):
    """Torques ``left`` and ``right`` (N m) on a robot's wheels, as pybullet's
    ``setJointMotorControlArray`` sets them in torque control."""
    command = joint_control(handle, body, TORQUE)
    set_torque(command, dof_left, left)
    set_torque(command, dof_right, right)
    submit(handle, command)


@njit(cache=True)
def step(handle):
    """One physics step; returns its status type."""
    return status_type(submit(handle, step_command(handle)))


@njit(cache=True)
def thread_cpu_s(timespec):
    """This thread's CPU time (s); ``timespec``: two int64 of scratch."""
    clock_gettime(THREAD_CPU_CLOCK, timespec.ctypes.data)
    return timespec[0] + 1e-9 * timespec[1]


@njit(cache=True)
def read_state(handle, body, joint_left, joint_right, slot, out):
    """A robot's base pose and its wheels' joint states from one state request, into ``out``
    (:data:`STATE_DOUBLES`): x, y, z, qx, qy, qz, qw, then each wheel's position, velocity,
    six reaction terms and motor torque. ``slot``: one uint64 of scratch."""
    status = _request_pose(handle, body, slot, out)
    joint_state(handle, status, joint_left, out[7:].ctypes.data)
    joint_state(handle, status, joint_right, out[7 + JOINT_STATE_DOUBLES:].ctypes.data)


@njit(cache=True)
def raw_steps(handle, steps):
    """``steps`` bare physics steps; returns the sum of their status types (a check)."""
    total = 0
    for _ in range(steps):
        total += status_type(submit(handle, step_command(handle)))
    return total


@njit(cache=True)
def control_loop(handle, bodies, joints, dofs, speeds, forces, resist, steps, every,
                 one_read, torques, poses, wheels):
    """The calls a control loop makes, as ``speed.time_bindings`` makes them through pybullet:
    every ``every`` steps, per robot, its pose, its wheels' joint states (into ``poses`` and
    ``wheels``) and a velocity command (``speeds``, ``forces``: one row a robot); at every step,
    per robot, the rolling-resistance torques ``resist``, then the step.

    ``bodies``: body ids; ``joints``: the wheels' joint indices; ``dofs``: their velocity
    (``u``) indices, as pybullet's setJointMotorControlArray looks them up. ``one_read``: the
    pose and the joint states from one state request per robot (pybullet makes two);
    ``torques``: whether to apply the per-step torques."""
    n = bodies.shape[0]
    slot = np.zeros(1, np.uint64)
    total = 0
    for k in range(steps):
        if k % every == 0:
            for r in range(n):
                status = _request_pose(handle, bodies[r], slot, poses[r])
                if not one_read:
                    status = submit(handle, state_request(handle, bodies[r]))
                joint_state(handle, status, joints[r, 0], wheels[r, 0].ctypes.data)
                joint_state(handle, status, joints[r, 1], wheels[r, 1].ctypes.data)
                command = joint_control(handle, bodies[r], VELOCITY)
                for w in range(2):
                    set_velocity(command, dofs[r, w], speeds[r, w])
                    set_kd(command, dofs[r, w], KD)
                    set_max_force(command, dofs[r, w], forces[r, w])
                submit(handle, command)
        if torques:
            for r in range(n):
                _torque_command(handle, bodies[r], dofs[r], resist[r])
        total += status_type(submit(handle, step_command(handle)))
    return total


@njit(cache=True)
def torque_steps(handle, bodies, dofs, torques, active, steps):
    """``steps`` physics steps, each after the rolling-resistance torques of every robot ``r``
    with ``active[r]`` (``torques[r]`` on its wheels' velocity indices ``dofs[r]``), as
    ``PlantSim.step`` makes them through pybullet; returns the sum of the steps' status types."""
    total = 0
    for _ in range(steps):
        for r in range(bodies.shape[0]):
            if active[r]:
                _torque_command(handle, bodies[r], dofs[r], torques[r])
        total += status_type(submit(handle, step_command(handle)))
    return total


#: Doubles per robot that :func:`read_states` writes: the base pose (7), then each wheel's
#: joint state (9 each), as pybullet's getBasePositionAndOrientation and getJointStates give
#: them.
STATE_DOUBLES = 7 + 2 * JOINT_STATE_DOUBLES


@njit(cache=True)
def read_states(handle, bodies, joints, out):
    """Every robot's base pose and its wheels' joint states from one state request each, into
    ``out[r]`` (:data:`STATE_DOUBLES` a row)."""
    slot = np.zeros(1, np.uint64)
    for r in range(bodies.shape[0]):
        status = _request_pose(handle, bodies[r], slot, out[r])
        joint_state(handle, status, joints[r, 0], out[r, 7:].ctypes.data)
        joint_state(handle, status, joints[r, 1], out[r, 7 + JOINT_STATE_DOUBLES:].ctypes.data)


@njit(cache=True)
def _activation(handle, body, state):
    """``changeDynamics(body, -1, activationState=state)`` as pybullet makes it."""
    command = dynamics_command(handle)
    set_activation(command, body, state)
    submit(handle, command)


@njit(cache=True)
def brake(handle, body, joint_left, joint_right, q_left, q_right, dof_left, dof_right, left,
          right, force, sleep_threshold, zeros):
    """:meth:`PlantSim.hold`'s brake of a robot, call for call as pybullet makes them: the
    wheels' position motors at the angles ``left`` and ``right`` (targets at the joints'
    position indices ``q_*``, the rest at their velocity indices ``dof_*``; pybullet's default
    gains, speed 0, ``force``), the base's speeds zeroed, each wheel (joint ``joint_*``) reset
    to its angle at rest, the body's sleep threshold, then sleeping allowed and the body
    asleep. ``zeros``: three zeros (a speed)."""
    command = joint_control(handle, body, POSITION)
    set_position(command, q_left, left)
    set_kp(command, dof_left, KP)
    set_velocity(command, dof_left, 0.0)
    set_kd(command, dof_left, KD)
    set_max_force(command, dof_left, force)
    set_position(command, q_right, right)
    set_kp(command, dof_right, KP)
    set_velocity(command, dof_right, 0.0)
    set_kd(command, dof_right, KD)
    set_max_force(command, dof_right, force)
    submit(handle, command)
    command = pose_command(handle, body)
    pose_linear_velocity(command, zeros.ctypes.data)
    pose_angular_velocity(command, zeros.ctypes.data)
    submit(handle, command)
    command = pose_command(handle, body)
    pose_joint_position(handle, command, joint_left, left)
    pose_joint_velocity(handle, command, joint_left, 0.0)
    submit(handle, command)
    command = pose_command(handle, body)
    pose_joint_position(handle, command, joint_right, right)
    pose_joint_velocity(handle, command, joint_right, 0.0)
    submit(handle, command)
    command = dynamics_command(handle)
    set_sleep_threshold(command, body, sleep_threshold)
    submit(handle, command)
    _activation(handle, body, ENABLE_SLEEPING)
    _activation(handle, body, SLEEP)


@njit(cache=True)
def release(handle, body):
    """:meth:`PlantSim.set_wheels`' release of a braked robot before its motors: the body
    woken, and kept awake."""
    _activation(handle, body, WAKE_UP)
    _activation(handle, body, DISABLE_SLEEPING)
