"""The PyBullet plant: one explicit DIRECT client per object, walls as one static body.

The simulator's adapter to the engine: the only module of :mod:`amarl_sim.sim` that imports
pybullet; the mission reaches the physics through :class:`PlantSim` alone.

Robots are URDF multibodies driven by wheel velocity motors: real dynamics, never teleported.
Every pybullet call passes ``physicsClientId``; nothing here is module-global, so simulators can
live side by side in one process and one per process in a pool.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from amarl_sim.fleet import GRAVITY, RobotType
from amarl_sim.util.quiet import quiet_c_output
from amarl_sim.world import World

# The one import of pybullet in the simulator. Its module init prints a build-time banner
# straight to the C-level output, which would land in ``amarl ... --json`` output and in every
# user's terminal.
with quiet_c_output(1, 2):
    import pybullet as p

#: Bump when the plant's physics model changes (bodies, shapes, contacts, solver), so that
#: results derived from rollouts of the old model (cached calibrations) are not reused.
MODEL_VERSION = 7

#: Bullet's contact breaking threshold (m): contact points are made, kept and solved while the
#: shapes are at most this far apart. Bullet's default, 0.02 m, keeps up to four stale points
#: under a rolling wheel (the sphere curves away from where it touched a step before) and solves
#: them all; at 0.002 m a wheel has one or two, and a rollout steps 1.5 times faster with energy
#: and risk within 0.5 % and 1 % (docs/physics.md). pybullet keeps this value in one variable for
#: the whole process, not per client: every :class:`PlantSim` sets the same constant, so
#: simulators side by side in one process agree on it.
CONTACT_BREAKING_M = 0.002

#: Bullet's constraint solvers by the names :class:`PhysicsSettings` takes.
SOLVERS = {"dantzig": p.CONSTRAINT_SOLVER_LCP_DANTZIG, "si": p.CONSTRAINT_SOLVER_LCP_SI}


@dataclass(frozen=True)
class PhysicsSettings:
    """Physics rate and solver. The default is the cheapest setting within 2 % of a 960 Hz
    reference in energy and risk (``benchmarks/fidelity.py``; the figures are in
    docs/physics.md).

    Args:
        physics_hz: physics steps per simulated second.
        solver_iterations: constraint-solver iterations per step (the sequential-impulse
            solver's; Bullet's MLCP solver also runs them, to warm-start and where the direct
            solve fails).
        control_hz: control steps per simulated second; must divide ``physics_hz``.
        solver: ``"dantzig"``, Bullet's MLCP solver with a direct (Dantzig) LCP solve of each
            step's contacts and motors, or ``"si"``, Bullet's default sequential-impulse
            (projected Gauss-Seidel) solver, which needs a finer step to converge the motors.
    """

    physics_hz: int = 30
    solver_iterations: int = 12
    control_hz: int = 10
    solver: str = "dantzig"

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {sorted(SOLVERS)}, got {self.solver!r}")
        if self.control_hz < 1 or self.physics_hz % self.control_hz:
            raise ValueError(
                f"control_hz must divide physics_hz ({self.physics_hz}), got {self.control_hz}"
            )
        # 10 Hz (one step per control tick) is the least that runs; below 30 Hz the fidelity
        # tolerances fail (benchmarks/results/fidelity_low_rates.md).
        if self.physics_hz < 10 or self.physics_hz > 2000:
            raise ValueError(f"physics_hz must be in [10, 2000], got {self.physics_hz}")
        if self.solver_iterations < 1:
            raise ValueError(f"solver_iterations must be >= 1, got {self.solver_iterations}")

    @property
    def control_every(self) -> int:
        """Physics steps per control step."""
        return self.physics_hz // self.control_hz

    @property
    def dt_s(self) -> float:
        return 1.0 / self.physics_hz


_WALLS_URDF = """<?xml version="1.0"?>
<robot name="walls"><material name="wall"><color rgba="0.55 0.55 0.6 1"/></material>
<link name="walls"><inertial><mass value="0"/><inertia ixx="0" iyy="0" izz="0" ixy="0" ixz="0" iyz="0"/></inertial>
{shapes}
</link></robot>
"""
_BOX = (
    '<{kind}><origin xyz="{x:.4f} {y:.4f} {z:.4f}" rpy="0 0 {yaw:.6f}"/>'
    '<geometry><box size="{lx:.4f} {ly:.4f} {lz:.4f}"/></geometry>{mat}</{kind}>'
)


#: Wheel speed (rad/s) up to which rolling resistance grows linearly to its full value: Coulomb
#: friction without the chatter of a sign function at rest (0.1 rad/s is 1 cm/s on the floor).
_ROLLING_SMOOTH_RADPS = 0.1

#: The gains pybullet's ``setJointMotorControlArray`` takes by default (0.1 and 1.0), passed
#: positionally by :meth:`PlantSim._velocity_motors`: keyword arguments cost pybullet about
#: 0.4 us a call to parse, and the wheel commands (and, in :meth:`PlantSim.step`, the
#: rolling-resistance torques) run for every robot at every control tick or physics step.
#: Velocity control reads the velocity gain (its default, 1.0, as before); torque control
#: reads the forces alone (the other sequences are checked for their length only).
_DEFAULT_GAINS = ((0.1, 0.1), (1.0, 1.0))

#: Physics steps a newly placed robot gets to settle on the floor before it may brake and sleep.
_SETTLE_STEPS = 30

#: Bullet's sleep threshold of a braked body (the sum of the squares of its base and joint
#: speeds, in SI units; Bullet's default for a multibody is 0.05). At the default, a braked robot
#: that had pitched onto a caster comes out of the step after the brake moving above it and is
#: woken: 12 of Map C's 33 brakes, 7 of Map B's 83 (benchmarks/results/brake_sleep.md). At 1 none
#: is (0 of 33 and 0 of 81: brake_sleep_threshold_1.md). A driving robot never sleeps
#: (:meth:`PlantSim.set_wheels` disables sleeping), so the threshold acts only while braked.
BRAKED_SLEEP_THRESHOLD = 1.0

#: Bullet's sleep threshold of a newly loaded multibody (``INITIAL_SLEEP_EPSILON`` of
#: btMultiBody.cpp): what a kept body gets back when it is placed for a new episode.
_INITIAL_SLEEP_THRESHOLD = 0.05

#: What ``getJointStates`` reports for a wheel of a newly loaded body before its first step:
#: angle, speed, reaction forces and motor torque all zero.
_FRESH_WHEEL_STATE = (0.0, 0.0, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 0.0)


def _through_matrix(q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """The quaternion ``q`` (x, y, z, w) as Bullet keeps a base orientation it was loaded with:
    made into a rotation matrix and back (btMatrix3x3's setRotation and getRotation, their
    double-precision arithmetic in their order). ``loadURDF`` passes the base orientation
    through a transform; ``resetBasePositionAndOrientation`` stores it as given, so a kept body
    is placed at this quaternion to stand exactly where a newly loaded one would (the last bit
    of the yaw differs otherwise)."""
    x, y, z, w = q
    s = 2.0 / (x * x + y * y + z * z + w * w)
    xs, ys, zs = x * s, y * s, z * s
    wx, wy, wz = w * xs, w * ys, w * zs
    xx, xy, xz = x * xs, x * ys, x * zs
    yy, yz, zz = y * ys, y * zs, z * zs
    m = ((1.0 - (yy + zz), xy - wz, xz + wy),
         (xy + wz, 1.0 - (xx + zz), yz - wx),
         (xz - wy, yz + wx, 1.0 - (xx + yy)))
    trace = m[0][0] + m[1][1] + m[2][2]
    out = [0.0, 0.0, 0.0, 0.0]
    if trace > 0.0:
        r = math.sqrt(trace + 1.0)
        out[3] = r * 0.5
        r = 0.5 / r
        out[0] = (m[2][1] - m[1][2]) * r
        out[1] = (m[0][2] - m[2][0]) * r
        out[2] = (m[1][0] - m[0][1]) * r
    else:
        i = (2 if m[1][1] < m[2][2] else 1) if m[0][0] < m[1][1] else (
            2 if m[0][0] < m[2][2] else 0)
        j, k = (i + 1) % 3, (i + 2) % 3
        r = math.sqrt(m[i][i] - m[j][j] - m[k][k] + 1.0)
        out[i] = r * 0.5
        r = 0.5 / r
        out[3] = (m[k][j] - m[j][k]) * r
        out[j] = (m[j][i] + m[i][j]) * r
        out[k] = (m[k][i] + m[i][k]) * r
    return out[0], out[1], out[2], out[3]


@dataclass(frozen=True)
class _KeptBodies:
    """The robots' bodies of a plant's last full build, kept for the next episodes: the
    client's state saved before their first step (``saveState``), their types in the order
    they were added, their handles and how far each one's centre of mass sits above its base
    link frame (m)."""

    state: int
    types: tuple[RobotType, ...]
    bodies: tuple[tuple[int, tuple[int, int]], ...]
    lift_m: tuple[float, ...]


@dataclass
class RobotBody:
    """Handles of one robot in the client."""

    body: int
    wheels: tuple[int, int]
    rtype: RobotType
    rolling_nm: float  # rolling-resistance torque of each wheel while it turns
    brake: tuple[float, float] | None = None  # wheel angles held while braked
    placed_step: int = 0  # the step count when it was put on the floor
    wheel_states: tuple = ()  # the wheels' getJointStates at step ``read_step``
    read_step: int = -1


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence what Bullet prints to the C stdout (it announces every solver change).

    File descriptor 1 is the whole process's: for the few microseconds of the call, output of
    other threads is dropped too. Where there is no descriptor 1 to save, nothing is silenced.
    """
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class PlantSim:
    """A plant (world) in its own PyBullet client.

    Args:
        world: the validated world.
        settings: physics rate and solver settings.
        visual_shapes: load the walls' and robots' visual shapes (what a video renders).
            ``False`` for a plant nobody renders: a robot's URDF then loads in about half
            the time (1.0 against 2.3 ms here), and the physics is the same (visual shapes
            take no part in it).
    """

    def __init__(
        self, world: World, settings: PhysicsSettings | None = None, visual_shapes: bool = True
    ) -> None:
        self.world = world
        self.settings = settings or PhysicsSettings()
        self.visual_shapes = visual_shapes
        self._urdf_flags = 0 if visual_shapes else p.URDF_IGNORE_VISUAL_SHAPES
        self.client = p.connect(p.DIRECT)
        self._kept: _KeptBodies | None = None
        self._build()

    def reset(self, types: Sequence[RobotType] | None = None) -> None:
        """Empty the client and build the plant again, as a new :class:`PlantSim` would.

        A new DIRECT client costs about 10 ms; emptying this one (``resetSimulation``) 1 ms. The
        rebuilt plant steps exactly as a new one does (``tests/test_rollout.py``).

        Args:
            types: the types of the robots about to be added, in order. Where they are those
                of the last full build, whose robots have stepped since, the robots' bodies
                are kept instead of loaded again (a robot's URDF takes about 1 ms to load):
                the client goes back to its state before their first step, and
                :meth:`add_robot` must then add robots of these types in this order; it puts
                each kept body where a newly loaded one would stand. The plant then steps as a
                rebuilt one over ``tests/test_fast_path.py``'s four episodes, but not over a
                training run's (:class:`~amarl_sim.sim.mission.MissionSim`'s ``keep_bodies``):
                missions do not keep bodies. Given, a rebuild also saves the state before the
                robots' first step for the next reset to restore.
        """
        kept = self._kept
        if kept is not None and types is not None and tuple(types) == kept.types:
            self._restore(kept)
            return
        if kept is not None:
            p.removeState(kept.state, physicsClientId=self.client)
            self._kept = None
        p.resetSimulation(physicsClientId=self.client)
        self._build()
        self._keep_due = types is not None

    def _keep_bodies(self) -> None:
        """Save the client's state before the robots' first step, to keep their bodies for
        the next episodes (:meth:`reset`): only where every robot was newly loaded and its
        centre of mass lies straight above its base link frame (what :meth:`add_robot` uses to
        place a kept body exactly)."""
        self._keep_due = False
        c = self.client
        lifts = []
        for rb in self.robots.values():
            info = p.getDynamicsInfo(rb.body, -1, physicsClientId=c)
            (ox, oy, oz), orn = info[3], info[4]
            if ox != 0.0 or oy != 0.0 or tuple(orn) != (0.0, 0.0, 0.0, 1.0):
                return
            lifts.append(oz)
        self._kept = _KeptBodies(
            p.saveState(physicsClientId=c),
            tuple(rb.rtype for rb in self.robots.values()),
            tuple((rb.body, rb.wheels) for rb in self.robots.values()),
            tuple(lifts),
        )

    def _restore(self, kept: _KeptBodies) -> None:
        """The client as it was before the kept robots' first step, for :meth:`add_robot` to
        place them again.

        ``restoreState`` brings back poses and speeds, not a body's sleep: a robot braked and
        asleep at the end of the last episode would sit out the first step of the next one (a
        body woken with ``changeDynamics`` rejoins the solver only at the end of a step). So
        the kept bodies are woken, with sleeping off, for one step before the state is
        restored, which also zeroes their sleep timers, and sleeping is on again, as on a
        newly loaded body."""
        c = self.client
        change = p.changeDynamics
        for body, _ in kept.bodies:
            change(body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=c)
            change(body, -1, activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
                   physicsClientId=c)
        p.stepSimulation(c)
        for body, _ in kept.bodies:
            change(body, -1, activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING,
                   physicsClientId=c)
        p.restoreState(kept.state, physicsClientId=c)
        # Collisions between every pair of robots on again (the dock switches them off).
        handles = [body for body, _ in kept.bodies]
        for i, a in enumerate(handles):
            for b in handles[i + 1:]:
                for la in range(-1, p.getNumJoints(a, physicsClientId=c)):
                    for lb in range(-1, p.getNumJoints(b, physicsClientId=c)):
                        p.setCollisionFilterPair(a, b, la, lb, 1, physicsClientId=c)
        self.robots = {}
        self.steps = 0
        self._resist = []
        self._to_place = list(range(len(kept.bodies)))
        self._reused = True

    def _build(self) -> None:
        c = self.client
        p.setGravity(0, 0, -GRAVITY, physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.settings.dt_s,
            numSolverIterations=self.settings.solver_iterations,
            deterministicOverlappingPairs=1,
            # Bullet's friction cone, its default, stays: the cheaper two-direction pyramid
            # (enableConeFriction=0, 10 % faster) makes a Runner driving straight on sphere
            # wheels veer off by 110 degrees in 8 s.
            enableConeFriction=1,
            contactBreakingThreshold=CONTACT_BREAKING_M,
            physicsClientId=c,
        )
        with _quiet_stdout():
            p.setPhysicsEngineParameter(
                constraintSolverType=SOLVERS[self.settings.solver], physicsClientId=c
            )
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        self.floor = p.createMultiBody(0, plane, physicsClientId=c)
        p.changeDynamics(self.floor, -1, lateralFriction=1.0, physicsClientId=c)
        self.walls = self._load_walls()
        self.robots: dict[str, RobotBody] = {}
        self.steps = 0
        self._resist: list = []  # this control period's rolling-resistance torques
        self._to_place: list[int] = []  # kept bodies (their index in _kept) still to place
        # Save the state at the first step, for the next reset to keep the bodies: only where a
        # reset asked for it (reset(types)); a saved state costs about a millisecond a build.
        self._keep_due = False
        self._reused = False  # the robots are kept bodies (reset() with their types)

    def _load_walls(self) -> int:
        h = self.world.wall_height_m
        shapes = []
        for b in self.world.wall_boxes():
            for kind, mat in (("collision", ""), ("visual", '<material name="wall"/>')):
                shapes.append(_BOX.format(
                    kind=kind, x=b.cx, y=b.cy, z=h / 2, yaw=b.yaw_rad, lx=b.length_m,
                    ly=b.thickness_m, lz=h, mat=mat,
                ))
        fd, path = tempfile.mkstemp(suffix=".urdf", prefix="amarl_walls_")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(_WALLS_URDF.format(shapes="\n".join(shapes)))
            return p.loadURDF(
                path, useFixedBase=True, flags=self._urdf_flags, physicsClientId=self.client
            )
        finally:
            os.unlink(path)

    def add_robot(self, robot_id: str, rtype: RobotType, x: float, y: float, yaw: float) -> None:
        """Load a robot on the floor at (x, y) facing ``yaw`` (rad), or after a
        :meth:`reset` that kept the bodies, put the next kept one there."""
        c = self.client
        orn = p.getQuaternionFromEuler((0, 0, yaw))
        if self._to_place:
            self._place_kept(self._to_place.pop(0), robot_id, rtype, x, y, orn)
            return
        if self._reused:
            raise RuntimeError("add_robot: the plant kept its robots' bodies at reset() and "
                               "all are placed; add only the robots of the types given to it")
        body = p.loadURDF(
            rtype.urdf, (x, y, rtype.wheel_radius_m + 0.002), orn,
            flags=p.URDF_USE_INERTIA_FROM_FILE | self._urdf_flags, physicsClientId=c,
        )
        names = {
            p.getJointInfo(body, j, physicsClientId=c)[1].decode(): j
            for j in range(p.getNumJoints(body, physicsClientId=c))
        }
        wheels = (names["left_wheel_joint"], names["right_wheel_joint"])
        for link in range(-1, p.getNumJoints(body, physicsClientId=c)):
            p.changeDynamics(
                body, link, lateralFriction=1.0, rollingFriction=0.0, spinningFriction=0.0,
                linearDamping=0.0, angularDamping=0.0, physicsClientId=c,
            )
        for j in wheels:
            p.changeDynamics(body, j, jointDamping=rtype.wheel_joint_damping_nms, physicsClientId=c)
        # Ball casters roll freely in every direction: model them frictionless. They are
        # shapes of the chassis link (a rigid base with the wheels as its only links steps
        # 35 % faster than casters on fixed joints), so the chassis is frictionless too: it
        # touches nothing but walls and other robots, and slides along them.
        p.changeDynamics(body, -1, lateralFriction=0.0, physicsClientId=c)
        # Rolling resistance is a torque on the wheel joints (see :meth:`step`), not Bullet's
        # rolling friction: that adds two constraint rows per wheel contact which the solver
        # converges slowly, and which Bullet's direct (MLCP) solver does not solve at all.
        self.robots[robot_id] = RobotBody(
            body, wheels, rtype, rtype.wheel_rolling_torque_nm, placed_step=self.steps
        )
        self.set_wheels(robot_id, 0.0, 0.0)

    def _place_kept(
        self, index: int, robot_id: str, rtype: RobotType, x: float, y: float,
        orn: tuple[float, float, float, float],
    ) -> None:
        """Put kept body ``index`` at (x, y) facing ``orn``, at rest, as :meth:`add_robot`
        loads a new one: its centre of mass where ``loadURDF`` puts it, the orientation as
        Bullet keeps a loaded one (:func:`_through_matrix`), wheels at angle 0, Bullet's
        initial sleep threshold, and the wheels' states a new body reports before its first
        step (a kept body's motors still report the torque of its last step)."""
        kept = self._kept
        if kept is None or kept.types[index] != rtype:
            raise RuntimeError(f"add_robot: {robot_id} is not of the type reset() was given "
                               "at its place; add the robots of those types, in order")
        c = self.client
        body, wheels = kept.bodies[index]
        z = rtype.wheel_radius_m + 0.002 + kept.lift_m[index]
        p.resetBasePositionAndOrientation(body, (x, y, z), _through_matrix(orn), c)
        p.resetBaseVelocity(body, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=c)
        for joint in wheels:
            p.resetJointState(body, joint, 0.0, 0.0, physicsClientId=c)
        p.changeDynamics(body, -1, sleepThreshold=_INITIAL_SLEEP_THRESHOLD, physicsClientId=c)
        rb = RobotBody(body, wheels, rtype, rtype.wheel_rolling_torque_nm, placed_step=self.steps)
        self.robots[robot_id] = rb
        self.set_wheels(robot_id, 0.0, 0.0)
        rb.wheel_states, rb.read_step = (_FRESH_WHEEL_STATE, _FRESH_WHEEL_STATE), self.steps

    def set_wheels(self, robot_id: str, left_radps: float, right_radps: float) -> None:
        """Drive the wheels at these speeds (velocity motors, torque-limited); releases the
        brake."""
        rb = self.robots[robot_id]
        if rb.brake is not None:
            rb.brake = None
            p.changeDynamics(
                rb.body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=self.client
            )
            p.changeDynamics(
                rb.body, -1, activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
                physicsClientId=self.client,
            )
        self._velocity_motors(rb, (left_radps, right_radps))

    def _velocity_motors(self, rb: RobotBody, speeds: tuple[float, float]) -> None:
        """The wheels' velocity motors at ``speeds`` (rad/s), at the type's torque limit."""
        f = rb.rtype.max_wheel_torque_nm
        # Positional: targetPositions (unread by velocity control), targetVelocities, forces,
        # positionGains (unread), velocityGains (pybullet's default) and the client.
        kp, kd = _DEFAULT_GAINS
        p.setJointMotorControlArray(
            rb.body, rb.wheels, p.VELOCITY_CONTROL, speeds, speeds, (f, f), kp, kd, self.client
        )

    def hold(self, robot_id: str, stopped_radps: float = 0.3) -> None:
        """Stand still: wheel speed 0 until the wheels have (nearly) stopped, then brake them
        at their angles (position motors) and let the body sleep.

        A velocity motor at 0 lets a standing robot creep by about a centimetre a second: it
        rests on its wheels and leans on one caster, and the motor holds the lean's torque
        only as a soft constraint. The brake also sets the robot's remaining speed to zero
        (its wheels turn slower than ``stopped_radps`` by then: 3 cm/s on a Runner's wheels at
        most), so that it sleeps at once: Bullet wakes a body that sleeps with velocities
        above its threshold. A sleeping body is left out of the solver until something touches
        it (a robot driving into it wakes it) or :meth:`set_wheels` drives it again: on Map B a
        step with one robot driving and two asleep costs 48 us, against 79 us with all three
        driving (brake_sleep.md).

        Bullet still solves the body in the step after the brake, and a robot that had pitched
        onto a caster comes out of it still moving: at Bullet's default sleep threshold it was
        woken (until plant model 6: 12 of Map C's 33 brakes on the patrols of
        ``benchmarks/brake_sleep.py``, 7 of Map B's 83), slid on its locked wheels by up to
        3 cm and cost a step nearly what a driving robot does. So the brake also raises the
        body's sleep threshold to :data:`BRAKED_SLEEP_THRESHOLD` (model 7; docs/physics.md,
        "Standing robots brake and sleep").
        """
        rb = self.robots[robot_id]
        if rb.brake is not None:
            return
        left, right = self._wheel_states(rb)
        settling = self.steps - rb.placed_step < _SETTLE_STEPS  # just dropped onto the floor
        if settling or max(abs(left[1]), abs(right[1])) > stopped_radps:
            self._velocity_motors(rb, (0.0, 0.0))
            return
        f = rb.rtype.max_wheel_torque_nm
        rb.brake = (left[0], right[0])
        c = self.client
        p.setJointMotorControlArray(
            rb.body, rb.wheels, p.POSITION_CONTROL, targetPositions=rb.brake,
            targetVelocities=(0.0, 0.0), forces=(f, f), physicsClientId=c,
        )
        # The brake stops the robot. Left with its last cm/s, Bullet would wake the body at
        # the next step and keep it in the solver until it had been still for 2 s.
        p.resetBaseVelocity(rb.body, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=c)
        for joint, angle in zip(rb.wheels, rb.brake, strict=True):
            p.resetJointState(rb.body, joint, angle, 0.0, physicsClientId=c)
        rb.read_step = -1  # the states read above are gone
        p.changeDynamics(rb.body, -1, sleepThreshold=BRAKED_SLEEP_THRESHOLD, physicsClientId=c)
        for state in (p.ACTIVATION_STATE_ENABLE_SLEEPING, p.ACTIVATION_STATE_SLEEP):
            p.changeDynamics(rb.body, -1, activationState=state, physicsClientId=c)

    def set_robot_collisions(self, a: str, b: str, collide: bool) -> None:
        """Switch collisions between robots ``a`` and ``b`` (every pair of their links) on or
        off; the robots' contacts with the walls and the floor stay as they are."""
        ba, bb, c = self.robots[a].body, self.robots[b].body, self.client
        for la in range(-1, p.getNumJoints(ba, physicsClientId=c)):
            for lb in range(-1, p.getNumJoints(bb, physicsClientId=c)):
                p.setCollisionFilterPair(ba, bb, la, lb, int(collide), physicsClientId=c)

    def braked(self, robot_id: str) -> bool:
        """Whether the robot stands braked (see :meth:`hold`)."""
        return self.robots[robot_id].brake is not None

    def pose(self, robot_id: str) -> tuple[float, float, float]:
        """(x, y, yaw) of the robot's base."""
        pos, orn = p.getBasePositionAndOrientation(
            self.robots[robot_id].body, physicsClientId=self.client
        )
        x, y, z, w = orn
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return pos[0], pos[1], yaw

    def poses(self) -> dict[str, tuple[float, float, float]]:
        """(x, y, yaw) of every robot's base, by robot id in the order they were added: one
        read per robot, as :meth:`pose` makes, for the whole control tick."""
        read, client, atan2 = p.getBasePositionAndOrientation, self.client, math.atan2
        out = {}
        for rid, rb in self.robots.items():
            pos, (x, y, z, w) = read(rb.body, client)  # positional: cheaper for pybullet
            out[rid] = (pos[0], pos[1], atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
        return out

    def drive_terms(self, robot_id: str) -> tuple[float, float, float, float] | None:
        """:meth:`wheel_power_terms`, or ``None`` while the robot stands braked (its wheels
        held still: no mechanical work)."""
        rb = self.robots[robot_id]
        if rb.brake is not None:
            return None
        if rb.read_step != self.steps:
            rb.wheel_states = p.getJointStates(rb.body, rb.wheels, self.client)
            rb.read_step = self.steps
        left, right = rb.wheel_states
        return left[1], right[1], left[3], right[3]

    def wheel_power_terms(self, robot_id: str) -> tuple[float, float, float, float]:
        """(left speed, right speed, left torque, right torque) in rad/s and N m."""
        left, right = self._wheel_states(self.robots[robot_id])
        return left[1], right[1], left[3], right[3]

    def _wheel_states(self, rb: RobotBody) -> tuple:
        """The wheels' joint states now, read from Bullet once per step."""
        if rb.read_step != self.steps:
            rb.wheel_states = p.getJointStates(rb.body, rb.wheels, self.client)
            rb.read_step = self.steps
        return rb.wheel_states

    def tilt_rad(self, robot_id: str) -> float:
        """Angle between the robot's up axis and the vertical (a tipped robot is stuck)."""
        _, orn = p.getBasePositionAndOrientation(
            self.robots[robot_id].body, physicsClientId=self.client
        )
        x, y, _, _ = orn
        return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))

    def min_wall_distance(self, robot_id: str, max_distance_m: float = 0.05) -> float:
        """Closest distance between the robot and the walls (negative = penetration)."""
        pts = p.getClosestPoints(
            self.robots[robot_id].body, self.walls, max_distance_m, physicsClientId=self.client
        )
        return min((pt[8] for pt in pts), default=max_distance_m)

    def scale_rolling_resistance(self, robot_id: str, k: float) -> None:
        """Scale the robot's rolling resistance by ``k`` for this mission (floor dust, tyre
        wear and pressure: :mod:`amarl_sim.models.noise`)."""
        rb = self.robots[robot_id]
        rb.rolling_nm = rb.rtype.wheel_rolling_torque_nm * k

    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` steps.

        Every wheel that is not braked gets its rolling resistance: a torque of arm x load
        against its turning (Coulomb friction, smoothed over the first
        ``_ROLLING_SMOOTH_RADPS`` so that a wheel at rest feels none). It is set from the wheel
        speeds at the start of each control period (every ``control_every`` steps) and held
        for the period, as the wheel command is, so the physics is the same however the
        period's steps are split into calls. The wheel motors work against it, so it is in
        their torque and the drive energy.
        """
        client, setjm, torque = self.client, p.setJointMotorControlArray, p.TORQUE_CONTROL
        step = p.stepSimulation
        every = self.settings.control_every
        for _ in range(n):
            if self.steps % every == 0:
                if self.steps == 0:
                    self._first_step()
                self._resist = self._rolling_torques()
            # Positional (see _DEFAULT_GAINS): torque control reads the forces alone, and the
            # four sequences around them are checked for their length only.
            for body, wheels, forces in self._resist:
                setjm(body, wheels, torque, forces, forces, forces, forces, forces, client)
            step(client)
            self.steps += 1

    def _first_step(self) -> None:
        """Before a build's first step: every kept body placed, and the state saved for the
        next episodes where the robots were newly loaded."""
        if self._to_place:
            raise RuntimeError(f"step: {len(self._to_place)} kept robot bodies were not placed "
                               "(add_robot) after reset()")
        if self._keep_due and self.robots:
            self._keep_bodies()

    def _rolling_torques(self) -> list[tuple[int, tuple[int, int], tuple[float, float]]]:
        """(body, wheels, torques) of every robot that is not braked, from its wheel speeds."""
        out = []
        for rb in self.robots.values():
            if rb.brake is None:
                left, right = self._wheel_states(rb)
                cap, k = rb.rolling_nm, rb.rolling_nm / _ROLLING_SMOOTH_RADPS
                # -max(-cap, min(cap, k * speed)) as conditionals (the same floats, signed
                # zeros and NaN too), without four builtin calls per robot and tick.
                tl, tr = k * left[1], k * right[1]
                tl = tl if tl < cap else cap
                tr = tr if tr < cap else cap
                tl = -(tl if tl > -cap else -cap)
                tr = -(tr if tr > -cap else -cap)
                out.append((rb.body, rb.wheels, (tl, tr)))
        return out

    def close(self) -> None:
        if self.client is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None

    def __reduce__(self):
        # A PyBullet client lives in one process: a copy would share (and could disconnect) it,
        # and in another process its id means nothing.
        raise TypeError(
            "a PlantSim holds a PyBullet client, which cannot be pickled, copied or sent to "
            "another process: build the simulator where it runs, from the picklable Plant "
            "(amarl_sim.plant.load_plant) or its world and fleet"
        )

    def __enter__(self) -> PlantSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: pybullet may already be gone
            pass
