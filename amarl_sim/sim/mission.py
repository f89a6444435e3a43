"""Multi-robot option execution: robots drive their planned paths at the same time.

``MissionSim`` owns a :class:`PlantSim` and advances it until some robot's option ends (the
decision points of the learners); ``run_routes`` drives fixed routes to the end (``amarl
rollout``). Battery and dose are integrated at the control rate from the physics state.

Dock: a robot waiting at the depot sits in the plant's shielded robot bay on the dock's power:
it takes no dose and its battery neither drains nor charges. Everywhere else (driving out of
or into the dock included) idle, drive and inspection draw come from its battery and the dose
rate of the sources applies.

Traffic (``TrafficSettings``; the geometry is in :mod:`amarl_sim.sim.traffic`):

- A travelling robot looks along its own path, ``horizon_m`` beyond its footprint, for robots
  whose footprints (plus ``gap_m``) overlap that stretch. None: it drives on.
- The robot in the way drives on and this robot is not in its way: follow it (wait). If it
  does not drive on either for ``deadlock_s`` (a waiting cycle), treat it as head-on.
- Both in each other's way (head-on, or crossing): one has right of way. Leaving a patrol
  point goes before arriving at it, else the lower index goes first; but if the robot that
  should step aside has nowhere to go and the other has, they swap. Right of way holds until
  the two part (or until the robot holding it has waited ``2 * deadlock_s`` in vain: then it
  steps aside itself). The other robot steps aside to a *refuge*: the nearest spot, in a straight
  wall-free line, off the next 6 m of the first robot's path and clear of every robot. It
  drives there (backwards if the spot is behind it), waits until the first robot has passed,
  then rejoins its own path in a straight, wall-free line. No refuge: it backs along its
  path. A refuge it cannot reach is swapped for another. A robot that has stepped aside for
  ``hold_max_s`` (refuges swapped or not) gives up and takes the right of way: the first
  robot did not come past in all that time (it may be waiting for it), so it steps aside.
- Three or more robots each waiting for the next (a junction reached from three sides), all
  for ``deadlock_s``: the lowest-index robot of the cycle holds the knot, and the robot in its
  way steps aside for it as above; pairwise rules alone let such a knot re-form.
- A robot standing in the way (inspecting, waiting at a refuge, failed) is passed by a detour:
  two waypoints beside it, on the side with room, then back onto the path. Where there is no
  room, wait; a waiting robot whose refuge turned out to be in the way looks for another.
- A robot standing at this robot's target is waited for.
- Stall: a robot that tries to drive but makes no progress for ``stall_s`` backs off for
  ``recover_s`` and then rejoins its path in a straight, wall-free line.
- Inside the depot's docking zone robot-robot collisions are off (the depot stands for
  parallel charging bays) and robots leave it one at a time, in index order.

Contacts (two footprints closer than 0.8 of their radii together) and stalls are counted;
an option that does not finish within the world's option time limit fails with its reason.
``benchmarks/traffic.py`` runs random free-roaming missions to measure all this.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from enum import StrEnum

import numpy as np
import pybullet as p

from amarl_sim.fleet import Fleet
from amarl_sim.geometry import Point
from amarl_sim.models.battery import Battery, drive_power_w, electrical_power_w
from amarl_sim.models.noise import (
    TRUNCATE_SIGMA,
    Localisation,
    NormalBuffer,
    RobotNoise,
    WorldNoise,
    draw_mission,
    factor,
    stream,
)
from amarl_sim.models.radiation import DoseMeter
from amarl_sim.planning.options import OptionPaths
from amarl_sim.sim.controller import (
    ControllerSettings,
    PurePursuit,
    goto_command,
    reverse_command,
    wheel_speeds,
)
from amarl_sim.sim.physics import PhysicsSettings, PlantSim
from amarl_sim.sim.traffic import (
    detour_path,
    dist_to_polyline,
    find_refuge,
    path_ahead,
    rejoin_path,
)
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import DEPOT, World


class Phase(StrEnum):
    IDLE = "idle"
    TRAVEL = "travel"
    INSPECT = "inspect"
    FAILED = "failed"


@dataclass(frozen=True)
class TrafficSettings:
    """Robot-robot coordination (the rules are in the module docstring).

    Args:
        horizon_m: how far beyond the two footprints a robot looks along its path for robots
            in its way.
        gap_m: the gap kept between two footprints when robots pass or wait.
        hold_max_s: a robot that stepped aside gives up waiting after this long.
        deadlock_s: a robot that has waited this long behind a robot that waits too treats
            the two as meeting head-on; a cycle of three or more robots that have all waited
            this long is untied by its lowest-index robot.
        dock_radius_m: robot-robot collisions are off within this distance of the depot.
        slot_spacing_m: spacing of the robots' start slots at the depot.
        stall_s: a robot that makes no progress for this long while driving is stalled.
        recover_s: a stalled robot backs off for this long, then drives back onto its path.
    """

    horizon_m: float = 1.0
    gap_m: float = 0.12
    hold_max_s: float = 30.0
    deadlock_s: float = 6.0
    dock_radius_m: float = 1.6
    slot_spacing_m: float = 0.9
    stall_s: float = 4.0
    recover_s: float = 1.5


@dataclass
class OptionRecord:
    """One executed option (a move to ``target`` and, at a patrol point, the inspection)."""

    robot: str
    origin: str
    target: str
    success: bool
    reason: str
    energy_pct: float
    risk: float
    duration_s: float
    distance_m: float
    start_time_s: float
    travel_energy_pct: float = 0.0
    travel_risk: float = 0.0
    travel_s: float = 0.0


@dataclass
class _Robot:
    rid: str
    index: int
    rtype_name: str
    battery: Battery
    dose: DoseMeter
    slot: Point
    location: str = DEPOT
    phase: Phase = Phase.IDLE
    target: str | None = None
    ctrl: PurePursuit | None = None
    inspect_left_s: float = 0.0
    opt_start_t: float = 0.0
    opt_start_j: float = 0.0
    opt_start_dose: float = 0.0
    opt_start_dist: float = 0.0
    arrive_t: float | None = None
    arrive_j: float = 0.0
    arrive_dose: float = 0.0
    distance_m: float = 0.0
    last_xy: Point = (0.0, 0.0)
    yaw: float = 0.0
    v_cmd: float = 0.0
    stall_ref: Point = (0.0, 0.0)
    stall_t: float = 0.0
    stalls: int = 0
    recover_until: float = -1.0
    rejoin: bool = False  # drive back onto the path once the stall recovery is over
    mode: str = "go"  # "go" (follow the path), "yield" (to the refuge), "hold" (wait there)
    yield_to: str | None = None
    refuge: Point | None = None
    hold_since: float = 0.0
    wait_since: float | None = None  # since when the robot has been waiting for another
    failure: str = ""
    options: list[OptionRecord] = field(default_factory=list)
    wheel_noise: float = 0.0  # relative spread of the wheel speeds about their command
    wheel_z: NormalBuffer | None = None
    localisation: Localisation | None = None  # the controller's pose error
    inspection_rng: np.random.Generator | None = None


#: Physics seeds are 32-bit: the noise streams (``models.noise.stream``) take the seed as one
#: 32-bit word, so a larger or negative one would wrap onto another seed's disturbances.
MAX_SEED = 2**32 - 1
#: Episode ``e`` of a training or play run with seed ``s`` has physics seed ``s x 100003 + e``.
RUN_SEED_STRIDE = 100_003


def check_seed(seed: object, what: str = "seed") -> int:
    """``seed`` as an int in [0, MAX_SEED]; a ValueError for anything else (a float, a string,
    a negative number, or one that would wrap onto another seed's streams)."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ValueError(f"{what} must be an int in [0, {MAX_SEED}], got {seed!r}")
    if not 0 <= int(seed) <= MAX_SEED:
        raise ValueError(f"{what} must be in [0, {MAX_SEED}], got {seed}")
    return int(seed)


def check_run_seed(seed: int, episodes: int, source: str, option: str) -> None:
    """A run's seed, whose episode ``e`` has physics seed ``seed x 100003 + e``: a ConfigError
    (naming ``source`` and ``option``) where the last episode's would pass :data:`MAX_SEED`."""
    if seed * RUN_SEED_STRIDE + episodes - 1 > MAX_SEED:
        raise ConfigError(source, option, f"{seed} is too large: its episodes' physics seeds "
                          f"(seed x {RUN_SEED_STRIDE} + episode) would pass {MAX_SEED}",
                          f"use a seed up to {(MAX_SEED - episodes + 1) // RUN_SEED_STRIDE}")


class MissionSim:
    """Executes options for a fleet in one world.

    Args:
        world: the validated world.
        fleet: the robots, in priority order.
        option_paths: planned paths per robot type name.
        seed: seeds the plant's disturbances (and nothing else is random).
        physics: physics settings.
        controller: pure-pursuit settings.
        traffic: coordination settings.
        noise: whether the plant is disturbed as the world and fleet files say
            (:mod:`amarl_sim.models.noise`); ``False``: the deterministic plant, the same
            whatever the seed.
        start_locations: where robots start (robot id -> location); the depot by default.
        sim: a plant of ``world`` with these physics settings to reuse instead of a new one:
            it is reset first, and stays open on :meth:`close` (its owner closes it).
        stop_at_limits: an empty battery or the damage dose ends a robot's mission (the plant
            as it is). ``False`` for calibration only: neither changes how a robot drives, so
            its options cost the same, and the calibration can drive a robot further.
    """

    def __init__(
        self,
        world: World,
        fleet: Fleet,
        option_paths: dict[str, OptionPaths],
        seed: int = 0,
        physics: PhysicsSettings | None = None,
        controller: ControllerSettings | None = None,
        traffic: TrafficSettings | None = None,
        noise: bool = True,
        start_locations: dict[str, str] | None = None,
        sim: PlantSim | None = None,
        stop_at_limits: bool = True,
    ) -> None:
        self.stop_at_limits = stop_at_limits
        self.world = world
        self._start_locations = start_locations or {}
        self.fleet = fleet
        self.option_paths = option_paths
        self.physics = physics or PhysicsSettings()
        self.ctrl_settings = controller or ControllerSettings()
        self.traffic = traffic or TrafficSettings()
        self.noise = bool(noise)
        self.seed = check_seed(seed)
        robot_noise = tuple(
            (rid, t.noise if self.noise else RobotNoise.none())
            for rid, t in zip(fleet.robot_ids, fleet.types, strict=True)
        )
        world_noise = world.noise if self.noise else WorldNoise.none()
        self._world_noise = world_noise
        self._robot_noise = dict(robot_noise)
        #: The per-mission factors this seed drew (all 1 without noise).
        self.draw = draw_mission(
            seed, world_noise, tuple(s.name for s in world.sources), robot_noise
        )
        self.sources = tuple(
            replace(
                s,
                strength_gy_per_h_at_1m=s.strength_gy_per_h_at_1m
                * self.draw.source_factors[s.name],
            )
            for s in world.sources
        )
        if sim is None:
            self.sim, self._owns_sim = PlantSim(world, self.physics), True
        elif sim.world is not world or sim.settings != self.physics:
            raise ValueError("sim: a plant of another world or with other physics settings")
        else:
            sim.reset()
            self.sim, self._owns_sim = sim, False
        self.time_s = 0.0
        self.contacts = 0
        self._in_contact: set[tuple[str, str]] = set()
        self._docked_pairs: set[tuple[str, str]] = set()
        self._right_of_way: dict[tuple[str, str], str] = {}
        self._blocked_by: dict[str, str] = {}  # robot -> the robot on its path it waits for
        self._docked_now: dict[str, bool] = {}  # whether each robot is in the dock, this tick
        self._pairs: list[tuple[str, str, float]] = []
        self.dt_ctrl = self.physics.dt_s * self.physics.control_every
        self.robots: dict[str, _Robot] = {}
        #: Robots whose drive has failed (a runtime scenario): their wheels stay held.
        self.broken: set[str] = set()
        self._place_fleet()

    # -- set-up -----------------------------------------------------------------------------

    def _depot_slots(self) -> list[Point]:
        n = len(self.fleet.types)
        cmap = self.world.clearance_map()
        dx, dy = self.world.depot.at
        need = max(t.footprint_radius_m for t in self.fleet.types)
        for ax, ay in ((1.0, 0.0), (0.0, 1.0)):
            slots = [
                (dx + ax * (i - (n - 1) / 2) * self.traffic.slot_spacing_m,
                 dy + ay * (i - (n - 1) / 2) * self.traffic.slot_spacing_m)
                for i in range(n)
            ]
            if all(cmap.clearance(*s) >= need for s in slots):
                return slots
        raise ConfigError(self.world.source_file, "depot.at", f"no room for {n} robots side by "
                          "side at the depot", "move the depot into open floor")

    def _place_fleet(self) -> None:
        slots = self._depot_slots()
        dt = self.dt_ctrl
        for i, (rid, rtype) in enumerate(zip(self.fleet.robot_ids, self.fleet.types, strict=True)):
            noise = self._robot_noise[rid]
            start = self._start_locations.get(rid, DEPOT)
            x0, y0 = slots[i] if start == DEPOT else self.world.locations[start].at
            rng = stream(self.seed, "start_pose", i)
            x = x0 + noise.start_pose_jitter_m * float(rng.standard_normal())
            y = y0 + noise.start_pose_jitter_m * float(rng.standard_normal())
            yaw = noise.start_yaw_jitter_rad * float(rng.standard_normal())
            if start != DEPOT and noise.start_yaw_jitter_rad > 0:
                yaw = float(rng.uniform(-math.pi, math.pi))  # arrived from an unknown direction
            self.sim.add_robot(rid, rtype, x, y, yaw)
            self.sim.scale_rolling_resistance(rid, self.draw.rolling_factors[rid])
            meter = DoseMeter(self.sources, rtype.shielding_factor, rtype.damage_dose_gy)
            meter.start(x, y)
            capacity = rtype.capacity_j * self.draw.capacity_factors[rid]
            self.robots[rid] = _Robot(
                rid, i, rtype.name, Battery(capacity), meter, slots[i], location=start,
                last_xy=(x, y), yaw=yaw, stall_ref=(x, y),
                wheel_noise=noise.wheel_speed_noise,
                wheel_z=NormalBuffer(stream(self.seed, "wheel_speed", i)),
                localisation=Localisation(noise, dt, stream(self.seed, "localisation", i)),
                inspection_rng=stream(self.seed, "inspection", i),
            )
        self._docked_now = {rid: self._in_dock(*r.last_xy) for rid, r in self.robots.items()}
        # Robot pairs, with the centre distance under which they count as touching.
        ids, types = list(self.robots), self.fleet.types
        self._pairs = [
            (ids[i], ids[j], 0.8 * (types[i].footprint_radius_m + types[j].footprint_radius_m))
            for i in range(len(ids))
            for j in range(i + 1, len(ids))
        ]
        self._update_docking()

    # -- options ------------------------------------------------------------------------------

    @property
    def targets(self) -> tuple[str, ...]:
        """Option targets in action order: the depot, then p1..pK."""
        return tuple(self.world.locations)

    def start_option(self, robot_id: str, target: str) -> None:
        """Send an idle robot to ``target`` (the depot or a patrol point)."""
        r = self.robots[robot_id]
        if r.phase != Phase.IDLE:
            raise RuntimeError(f"{robot_id} is {r.phase.value}, not idle")
        if target not in self.world.locations:
            raise ValueError(f"unknown target {target!r}; use one of {', '.join(self.targets)}")
        r.target = target
        r.opt_start_t = self.time_s
        r.opt_start_j = r.battery.drawn_j
        r.opt_start_dose = r.dose.dose_gy
        r.opt_start_dist = r.distance_m
        r.stall_ref, r.stall_t = r.last_xy, self.time_s
        r.mode, r.yield_to, r.refuge, r.rejoin = "go", None, None, False
        r.wait_since = None
        if target == r.location:
            # Staying put: an inspection at a patrol point, a short wait at the depot.
            self._arrive(r)
            r.phase = Phase.INSPECT
            r.inspect_left_s = self._dwell_s(r, target)
            r.ctrl = None
            return
        planned = self.option_paths[r.rtype_name].path(r.location, target)
        # The robot is near, not at, the path's start (a depot slot, where the last option
        # left it): join the path at its farthest point a straight, wall-free line reaches.
        path = rejoin_path(
            r.last_xy, planned, 0, self._radius(r), self.world.clearance_map(), search_m=2.0
        ) or [r.last_xy, *planned[1:]]
        if target == DEPOT:
            path.append(r.slot)
        r.ctrl = PurePursuit(path, self.ctrl_settings)
        r.phase = Phase.TRAVEL

    def _arrive(self, r: _Robot) -> None:
        r.arrive_t, r.arrive_j, r.arrive_dose = self.time_s, r.battery.drawn_j, r.dose.dose_gy

    def _dwell_s(self, r: _Robot, target: str) -> float:
        """An inspection's duration (its noise drawn), or a short wait at the depot."""
        if target == DEPOT:
            return 1.0
        spread = self._world_noise.inspection_time_spread
        return self.world.mission.inspection_s * factor(r.inspection_rng, spread)

    def _finish(self, r: _Robot, success: bool, reason: str) -> OptionRecord:
        if r.arrive_t is None:  # never arrived: the whole option was travel
            r.arrive_t, r.arrive_j, r.arrive_dose = self.time_s, r.battery.drawn_j, r.dose.dose_gy
        rec = OptionRecord(
            robot=r.rid, origin=r.location, target=r.target or r.location, success=success,
            reason=reason,
            energy_pct=100.0 * (r.battery.drawn_j - r.opt_start_j) / r.battery.capacity_j,
            risk=(r.dose.dose_gy - r.opt_start_dose) / r.dose.damage_dose_gy,
            duration_s=self.time_s - r.opt_start_t, distance_m=r.distance_m - r.opt_start_dist,
            start_time_s=r.opt_start_t,
            travel_energy_pct=100.0 * (r.arrive_j - r.opt_start_j) / r.battery.capacity_j,
            travel_risk=(r.arrive_dose - r.opt_start_dose) / r.dose.damage_dose_gy,
            travel_s=r.arrive_t - r.opt_start_t,
        )
        r.arrive_t = None
        for pair in [k for k in self._right_of_way if r.rid in k]:
            del self._right_of_way[pair]
        self._blocked_by.pop(r.rid, None)
        r.options.append(rec)
        r.ctrl = None
        r.mode, r.yield_to, r.refuge, r.rejoin = "go", None, None, False
        self.sim.set_wheels(r.rid, 0.0, 0.0)
        if success:
            r.location = r.target or r.location
            r.phase = Phase.IDLE
        else:
            r.phase = Phase.FAILED
            r.failure = reason
        r.target = None
        return rec

    # -- the loop -------------------------------------------------------------------------------

    def run_until_decision(self, max_time_s: float | None = None) -> list[OptionRecord]:
        """Step the physics until at least one option ends; returns the options that ended.

        Returns an empty list when no robot is busy or when ``max_time_s`` of simulated time
        (default: the mission time limit) is reached.
        """
        limit = self.world.mission.mission_time_limit_s if max_time_s is None else max_time_s
        ended: list[OptionRecord] = []
        every = self.physics.control_every
        while not ended:
            if not any(r.phase in (Phase.TRAVEL, Phase.INSPECT) for r in self.robots.values()):
                return ended
            if self.time_s >= limit:
                return ended
            ended = self._control_tick()
            self.sim.step(every)
            self.time_s += self.dt_ctrl
        return ended

    def idle_for(self, seconds: float) -> None:
        """Step the physics ``seconds`` of simulated time (at most to the mission time limit)
        while no option runs: the robots hold still where they are, and their batteries and
        dose meters go on counting (outside the dock)."""
        if any(r.phase in (Phase.TRAVEL, Phase.INSPECT) for r in self.robots.values()):
            raise RuntimeError("idle_for: an option is running (use run_until_decision)")
        end = min(self.time_s + seconds, self.world.mission.mission_time_limit_s)
        while self.time_s < end - 1e-9:
            self._control_tick()
            self.sim.step(self.physics.control_every)
            self.time_s += self.dt_ctrl

    def _control_tick(self) -> list[OptionRecord]:
        ended = []
        dt = self.dt_ctrl
        mission = self.world.mission
        poses = {rid: self.sim.pose(rid) for rid in self.robots}
        self._docked_now = {rid: self._in_dock(x, y) for rid, (x, y, _) in poses.items()}
        # What the controllers see: each robot's localised pose (dose and energy follow the
        # true motion).
        seen = {
            rid: (r.localisation.seen(*poses[rid]) if r.localisation.active else poses[rid])
            for rid, r in self.robots.items()
        }
        for rid, r in self.robots.items():
            if r.phase != Phase.TRAVEL:
                self.sim.hold(rid)  # idle, inspecting or failed: stand still
            if r.phase == Phase.FAILED:
                continue
            x, y, yaw = poses[rid]
            r.distance_m += math.hypot(x - r.last_xy[0], y - r.last_xy[1])
            r.last_xy, r.yaw = (x, y), yaw
            docked = r.location == DEPOT and (r.phase == Phase.IDLE or r.target == DEPOT)
            if docked and r.phase != Phase.TRAVEL:
                r.dose.start(x, y)  # the dock is the plant's shielded robot bay
            else:
                r.dose.advance(x, y, dt)
            rtype = self.fleet.types[r.index]
            if self.sim.braked(rid):
                drive = 0.0  # wheels held still: no mechanical work
            else:
                wl, wr, tl, tr = self.sim.wheel_power_terms(rid)
                drive = drive_power_w((tl, tr), (wl, wr), rtype.motor_efficiency)
            power = electrical_power_w(
                drive, rtype.idle_power_w, rtype.inspection_power_w,
                inspecting=r.phase == Phase.INSPECT and r.target != DEPOT,
            )
            if not docked or r.phase == Phase.TRAVEL:
                r.battery.draw(power, dt)  # a robot waiting in the dock runs on the dock's power
            if r.phase == Phase.IDLE:
                continue
            if r.battery.empty and self.stop_at_limits:
                ended.append(self._finish(r, False, "battery empty"))
            elif r.dose.damaged and self.stop_at_limits:
                ended.append(self._finish(r, False, "damaged by radiation"))
            elif self.time_s - r.opt_start_t > mission.option_time_limit_s:
                why = "stalled" if r.stalls else "option time limit"
                ended.append(self._finish(r, False, why))
            elif r.phase == Phase.INSPECT:
                r.inspect_left_s -= dt
                if r.inspect_left_s <= 1e-9:
                    ended.append(self._finish(r, True, "done"))
            else:
                self._drive(r, seen)
                if r.phase == Phase.INSPECT and r.inspect_left_s <= 0.0:
                    ended.append(self._finish(r, True, "done"))
        self._update_docking()
        self._count_contacts(poses)
        return ended

    def _drive(self, r: _Robot, poses: dict[str, tuple[float, float, float]]) -> None:
        rtype = self.fleet.types[r.index]
        x, y, yaw = poses[r.rid]
        if r.mode != "go" and not self._still_yielding(r, poses):
            if self.time_s - r.hold_since > self.traffic.hold_max_s:
                # Stepped aside in vain (a wedged robot can swap refuges for ever while the
                # other waits for it): the right of way is now this robot's.
                self._right_of_way[_pair(r.rid, r.yield_to)] = r.rid
            self._back_on_path(r, (x, y))
        if r.mode != "go":
            v, omega = self._yield_command(r, poses, rtype.max_speed_mps)
            self._set_twist(r, v, omega)
            return
        recovering = self.time_s < r.recover_until
        if r.rejoin and not recovering:
            self._back_on_path(r, (x, y))
        v, omega, arrived = r.ctrl.command(x, y, yaw, rtype.max_speed_mps)
        if arrived:
            self.sim.set_wheels(r.rid, 0.0, 0.0)
            self._arrive(r)
            r.phase = Phase.INSPECT
            r.inspect_left_s = self._dwell_s(r, r.target) if r.target != DEPOT else 0.0
            return
        action = "go" if recovering else self._traffic(r, poses)
        if action not in ("wait", "back"):
            r.wait_since = None
        elif r.wait_since is None:
            r.wait_since = self.time_s
        if action == "yield":
            v, omega = self._yield_command(r, poses, rtype.max_speed_mps)
        elif action == "back":
            # No room to step aside: make room by backing along the way it came.
            v, omega = reverse_command(r.ctrl, x, y, yaw, 0.4 * rtype.max_speed_mps)
        elif recovering:
            v, omega = -0.3 * rtype.max_speed_mps, 0.0
        elif action == "wait":
            v, omega = 0.0, 0.0
        elif action == "replanned":
            v, omega, _ = r.ctrl.command(x, y, yaw, rtype.max_speed_mps)
        self._set_twist(r, v, omega)
        # Stall: trying to move but making no progress (caught on a jamb, pushed by a robot).
        # Recover by backing off briefly, then drive back onto the path in a free line.
        if math.dist(r.last_xy, r.stall_ref) > 0.1 or action in ("wait", "yield") or recovering:
            r.stall_ref, r.stall_t = r.last_xy, self.time_s
        elif self.time_s - r.stall_t > self.traffic.stall_s:
            r.stalls += 1
            r.recover_until = self.time_s + self.traffic.recover_s
            r.rejoin = True
            r.stall_ref, r.stall_t = r.last_xy, self.time_s

    def _set_twist(self, r: _Robot, v: float, omega: float) -> None:
        rtype = self.fleet.types[r.index]
        r.v_cmd = v
        if (v == 0.0 and omega == 0.0) or r.rid in self.broken:
            self.sim.hold(r.rid)
            return
        wl, wr = wheel_speeds(
            v, omega, rtype.wheel_radius_m, rtype.wheel_separation_m, rtype.max_wheel_speed_radps
        )
        if r.wheel_noise > 0.0:  # the motors' velocity loops track their commands imperfectly
            z = r.wheel_z
            wl *= 1.0 + r.wheel_noise * max(-TRUNCATE_SIGMA, min(TRUNCATE_SIGMA, z.next()))
            wr *= 1.0 + r.wheel_noise * max(-TRUNCATE_SIGMA, min(TRUNCATE_SIGMA, z.next()))
        self.sim.set_wheels(r.rid, wl, wr)

    def _radius(self, r: _Robot) -> float:
        return self.fleet.types[r.index].footprint_radius_m

    def _traffic(self, r: _Robot, poses: dict[str, tuple[float, float, float]]) -> str:
        """What robot ``r`` does about the others: "go", "wait", "yield" (it has just been
        given a refuge), "back" (it must yield but has no refuge) or "replanned" (it now
        follows a detour round a standing robot)."""
        x, y, _ = poses[r.rid]
        pos = (x, y)
        docked = self._docked_now
        self._blocked_by.pop(r.rid, None)
        if docked[r.rid]:
            # Leave the dock one at a time, in index order (collisions are off in here).
            for o in self.robots.values():
                if o.index < r.index and o.phase == Phase.TRAVEL and o.mode == "go":
                    ox, oy, _ = poses[o.rid]
                    if docked[o.rid] and math.hypot(ox - x, oy - y) < 2.5:
                        return "wait"
            return "go"
        rr = self._radius(r)
        reach = rr + self.traffic.horizon_m
        near = []
        for o in self.robots.values():
            if o.rid == r.rid or docked[o.rid]:
                continue
            ox, oy, _ = poses[o.rid]
            need = rr + self._radius(o) + self.traffic.gap_m
            d = math.hypot(ox - x, oy - y)
            if d > reach + need + 1.0:
                self._right_of_way.pop(_pair(r.rid, o.rid), None)
            elif d <= reach + need:
                near.append((d, o, need))
        if not near:
            return "go"
        ahead = path_ahead(r.ctrl.path, r.ctrl.seg, pos, reach)
        blocker: tuple[float, _Robot, float] | None = None
        for d, o, need in near:
            if dist_to_polyline(poses[o.rid][:2], ahead) < need and (
                blocker is None or d < blocker[0]
            ):
                blocker = (d, o, need)
        if blocker is None:
            return "go"
        _, o, need = blocker
        opos = poses[o.rid][:2]
        self._blocked_by[r.rid] = o.rid
        if self._holds_knot(r) and o.mode == "go" and self._start_yield(o, r, poses):
            self._right_of_way[_pair(r.rid, o.rid)] = r.rid
            return "wait"  # the robot in its way steps aside first
        if o.phase == Phase.TRAVEL and o.mode == "go":
            o_ahead = path_ahead(
                o.ctrl.path, o.ctrl.seg, opos, self._radius(o) + self.traffic.horizon_m
            )
            waiting_long = self._waited(r, self.traffic.deadlock_s)
            if dist_to_polyline(pos, o_ahead) >= need and not (o.v_cmd == 0.0 and waiting_long):
                return "wait"  # it drives on, out of the way: follow it
            # Head-on (or crossing): one of the two steps aside.
            if self._holder(r, o, poses) == r.rid:
                stuck = self._waited(r, 2 * self.traffic.deadlock_s)
                if not stuck:
                    return "wait"
                if not self._start_yield(r, o, poses):
                    return "back"  # no refuge either: make room along the way it came
                # Right of way that has not moved the other robot for this long is given up.
                self._right_of_way[_pair(r.rid, o.rid)] = o.rid
                return "yield"
            if self._start_yield(r, o, poses):
                return "yield"
            if self._start_yield(o, r, poses):
                # No room here, but the other robot has room: it steps aside instead.
                self._right_of_way[_pair(r.rid, o.rid)] = r.rid
                return "wait"
            return "back"
        if o.mode == "yield" and o.yield_to == r.rid:
            return "wait"  # it is making room for us
        if r.target != DEPOT and math.dist(opos, self.world.locations[r.target].at) < need:
            return "wait"  # it stands where we are going: wait for it to leave
        if o.phase != Phase.TRAVEL or o.mode == "hold":
            detour = detour_path(
                pos, r.ctrl.path, r.ctrl.seg, rr, opos, need, self.world.clearance_map()
            )
            if detour is not None:
                r.ctrl = PurePursuit(detour, self.ctrl_settings)
                return "replanned"
            if o.mode == "hold" and o.yield_to == r.rid:
                # Its refuge turned out to be in our way after all: it looks for another.
                self._start_yield(o, r, poses)
        return "wait"

    def _waited(self, r: _Robot, seconds: float) -> bool:
        """Whether ``r`` has been waiting for another robot for more than ``seconds``."""
        return r.wait_since is not None and self.time_s - r.wait_since > seconds

    def _holds_knot(self, r: _Robot) -> bool:
        """Whether ``r`` has right of way in a waiting cycle of three or more robots.

        Head-on pairs are resolved pair by pair (:meth:`_holder`); three robots meeting at a
        junction from three sides each wait for the next, and pairwise yields (a step back
        each) let the knot re-form. When every robot of such a cycle has stood for
        ``deadlock_s``, its lowest-index member holds the knot: the robot in its way steps
        aside for it, and the others follow in turn.
        """
        if not self._waited(r, self.traffic.deadlock_s):
            return False
        cycle = [r]
        nxt = self._blocked_by.get(r.rid)
        while nxt is not None and nxt != r.rid:
            o = self.robots[nxt]
            if o in cycle or o.phase != Phase.TRAVEL or o.mode != "go":
                return False
            if not self._waited(o, self.traffic.deadlock_s):
                return False
            cycle.append(o)
            nxt = self._blocked_by.get(nxt)
        return nxt == r.rid and len(cycle) >= 3 and r.index == min(c.index for c in cycle)

    def _holder(self, a: _Robot, b: _Robot, poses: dict[str, tuple[float, float, float]]) -> str:
        """The robot with right of way in a head-on meeting of ``a`` and ``b``.

        Leaving a point goes before arriving at it; otherwise the lower index goes first;
        but if the robot that should step aside has no room to and the other has, they swap.
        Once given, right of way holds until the two part.
        """
        pair = _pair(a.rid, b.rid)
        if pair in self._right_of_way:
            return self._right_of_way[pair]
        ax, ay, _ = poses[a.rid]
        bx, by, _ = poses[b.rid]
        if self._near_point(a, ax, ay, b.target):
            holder, other = a, b
        elif self._near_point(b, bx, by, a.target):
            holder, other = b, a
        else:
            holder, other = (a, b) if a.index < b.index else (b, a)
        if (
            self._refuge_for(other, holder, poses) is None
            and self._refuge_for(holder, other, poses) is not None
        ):
            holder = other
        self._right_of_way[pair] = holder.rid
        return holder.rid

    def _refuge_for(
        self, r: _Robot, holder: _Robot, poses: dict[str, tuple[float, float, float]],
        avoid: Point | None = None,
    ) -> Point | None:
        """Where ``r`` can wait out of the way of ``holder``'s next few metres."""
        pos = poses[r.rid][:2]
        hpos = poses[holder.rid][:2]
        rr = self._radius(r)
        keep_off = path_ahead(holder.ctrl.path, holder.ctrl.seg, hpos, 6.0)
        others = [
            (poses[o.rid][:2], rr + self._radius(o) + self.traffic.gap_m)
            for o in self.robots.values()
            if o.rid != r.rid and not self._docked_now[o.rid]
        ]
        return find_refuge(
            pos, rr, keep_off, rr + self._radius(holder) + self.traffic.gap_m, others,
            self.world.clearance_map(), avoid,
        )

    def _start_yield(
        self, r: _Robot, holder: _Robot, poses: dict[str, tuple[float, float, float]],
        avoid: Point | None = None,
    ) -> bool:
        refuge = self._refuge_for(r, holder, poses, avoid)
        if refuge is None:
            return False
        # Stepping aside for the same robot again (another refuge) keeps the clock running.
        if r.mode == "go" or r.yield_to != holder.rid:
            r.hold_since = self.time_s
        r.mode, r.yield_to, r.refuge = "yield", holder.rid, refuge
        r.stall_ref, r.stall_t = r.last_xy, self.time_s
        return True

    def _still_yielding(self, r: _Robot, poses: dict[str, tuple[float, float, float]]) -> bool:
        """Whether ``r`` must stay out of the way: the robot it yields to is still coming."""
        h = self.robots[r.yield_to]
        if h.phase != Phase.TRAVEL or h.mode != "go" or h.ctrl is None:
            return False
        if self.time_s - r.hold_since > self.traffic.hold_max_s:
            return False
        pos, hpos = poses[r.rid][:2], poses[h.rid][:2]
        need = self._radius(r) + self._radius(h) + self.traffic.gap_m
        if math.dist(pos, hpos) < need + 0.3:
            return True
        return dist_to_polyline(pos, path_ahead(h.ctrl.path, h.ctrl.seg, hpos, 6.0)) < need

    def _yield_command(
        self, r: _Robot, poses: dict[str, tuple[float, float, float]], max_speed: float
    ) -> tuple[float, float]:
        """Drive to the refuge (forwards or backwards, whichever faces it), then hold."""
        x, y, yaw = poses[r.rid]
        if r.mode == "hold":
            return 0.0, 0.0
        tx, ty = r.refuge
        d = math.hypot(tx - x, ty - y)
        stuck = self.time_s - r.stall_t > self.traffic.stall_s
        if math.dist(r.last_xy, r.stall_ref) > 0.1:
            r.stall_ref, r.stall_t = r.last_xy, self.time_s
        if stuck and self._start_yield(r, self.robots[r.yield_to], poses, avoid=r.refuge):
            tx, ty = r.refuge  # the refuge could not be reached: try another
            d = math.hypot(tx - x, ty - y)
        elif d < 0.12 or stuck:
            r.mode = "hold"
            return 0.0, 0.0
        return goto_command(x, y, yaw, tx, ty, 0.5 * max_speed, self.ctrl_settings)

    def _back_on_path(self, r: _Robot, pos: Point) -> None:
        """Leave yielding and steer back onto the path in a wall-free straight line."""
        r.mode, r.yield_to, r.refuge, r.rejoin = "go", None, None, False
        path = rejoin_path(
            pos, r.ctrl.path, max(0, r.ctrl.seg - 1), self._radius(r), self.world.clearance_map()
        )
        if path is not None:
            r.ctrl = PurePursuit(path, self.ctrl_settings)
        r.stall_ref, r.stall_t = pos, self.time_s

    def _near_point(self, r: _Robot, x: float, y: float, point: str | None) -> bool:
        """Whether robot ``r`` (at x, y) is at or within 2 m of ``point``, a patrol point."""
        if point is None or point == DEPOT or r.location != point:
            return False
        px, py = self.world.locations[point].at
        return math.hypot(x - px, y - py) < 2.0

    def _in_dock(self, x: float, y: float) -> bool:
        dx, dy = self.world.depot.at
        return math.hypot(x - dx, y - dy) < self.traffic.dock_radius_m

    def _update_docking(self) -> None:
        for a, b, _ in self._pairs:
            ra, rb = self.robots[a], self.robots[b]
            docked = self._docked_now[a] or self._docked_now[b]
            pair = (a, b)
            if not docked and pair in self._docked_pairs:
                # Collisions come back only once the two are apart: switched on while they
                # overlap, the solver would fling them apart.
                apart = self._radius(ra) + self._radius(rb) + 0.05
                docked = math.dist(ra.last_xy, rb.last_xy) < apart
            if docked != (pair in self._docked_pairs):
                ba, bb = self.sim.robots[a].body, self.sim.robots[b].body
                for la in range(-1, p.getNumJoints(ba, physicsClientId=self.sim.client)):
                    for lb in range(-1, p.getNumJoints(bb, physicsClientId=self.sim.client)):
                        p.setCollisionFilterPair(
                            ba, bb, la, lb, int(not docked), physicsClientId=self.sim.client
                        )
                if docked:
                    self._docked_pairs.add(pair)
                else:
                    self._docked_pairs.discard(pair)

    def _count_contacts(self, poses: dict[str, tuple[float, float, float]]) -> None:
        for a, b, touch_m in self._pairs:
            if (a, b) in self._docked_pairs:
                continue
            (xa, ya, _), (xb, yb, _) = poses[a], poses[b]
            touching = (xa - xb) ** 2 + (ya - yb) ** 2 < touch_m * touch_m
            if touching and (a, b) not in self._in_contact:
                self.contacts += 1
                self._in_contact.add((a, b))
            elif not touching:
                self._in_contact.discard((a, b))

    def close(self) -> None:
        if self._owns_sim:
            self.sim.close()

    # -- reports ------------------------------------------------------------------------------

    def robot_report(self, rid: str) -> dict:
        r = self.robots[rid]
        return {
            "type": r.rtype_name,
            "success": r.phase != Phase.FAILED,
            "failure": r.failure,
            "energy_used_pct": round(r.battery.used_pct, 6),
            "battery_left_pct": round(r.battery.left_pct, 6),
            "risk": round(r.dose.risk, 8),
            "distance_m": round(r.distance_m, 6),
            "sim_time_s": round(
                max((o.start_time_s + o.duration_s for o in r.options), default=0.0), 6
            ),
            "stalls": r.stalls,
            "options": [
                {
                    k: (round(v, 6) if isinstance(v, float) else v)
                    for k, v in asdict(o).items()
                    if k != "robot"
                }
                for o in r.options
            ],
        }


def _pair(a: str, b: str) -> tuple[str, str]:
    """The key of a robot pair, whichever robot asks."""
    return (a, b) if a < b else (b, a)


def run_routes(
    world: World,
    fleet: Fleet,
    option_paths: dict[str, OptionPaths],
    routes: dict[str, list[str]],
    seed: int = 0,
    recorder_factory=None,
    frame_every_s: float = 0.5,
    **kwargs,
) -> dict:
    """Drive each robot along its route of targets, all robots at once; returns the report.

    Args:
        world: the world.
        fleet: the fleet; ``routes`` is keyed by its robot ids.
        option_paths: planned paths per robot type.
        routes: targets per robot, e.g. ``{"robot_0": ["p1", "p2", "depot"]}``.
        seed: physics noise seed.
        recorder_factory: optional callable ``(client_id) -> recorder`` with
            ``capture(mission)`` and ``close()`` (a video); ``capture`` gets this
            ``MissionSim`` at every frame, from the start, to read the robots' state off it.
        frame_every_s: simulated seconds between video frames.
    """
    wall0 = time.perf_counter()
    ms = MissionSim(world, fleet, option_paths, seed=seed, **kwargs)
    recorder = recorder_factory(ms.sim.client) if recorder_factory else None
    queues = {rid: list(routes.get(rid, [])) for rid in ms.robots}
    try:

        def dispatch() -> None:
            for rid, r in ms.robots.items():
                if r.phase == Phase.IDLE and queues[rid]:
                    ms.start_option(rid, queues[rid].pop(0))

        dispatch()
        if recorder is not None:
            recorder.capture(ms)  # the start: every robot at the depot
        while True:
            if recorder is not None:
                ended = run_with_frames(ms, recorder, frame_every_s)
            else:
                ended = ms.run_until_decision()
            if not ended:
                break
            dispatch()
        report = {
            "world": world.name,
            "fleet": fleet.spec,
            "seed": seed,
            "physics_hz": ms.physics.physics_hz,
            "solver_iterations": ms.physics.solver_iterations,
            "control_hz": round(1.0 / ms.dt_ctrl, 6),
            "physics_steps": ms.sim.steps,
            "noise": "on" if ms.noise else "off",
            "noise_draw": ms.draw.to_dict(),
            "sim_time_s": round(ms.time_s, 6),
            "robot_contacts": ms.contacts,
            "success": all(
                r.phase != Phase.FAILED and not queues[rid] for rid, r in ms.robots.items()
            ),
            "team_risk": round(sum(r.dose.risk for r in ms.robots.values()), 8),
            "robots": {rid: ms.robot_report(rid) for rid in ms.robots},
        }
    finally:
        if recorder is not None:
            report_renderer = getattr(recorder, "renderer", None)
            recorder.close()
        ms.close()
    if recorder is not None:
        report["video_renderer"] = report_renderer
    report["wall_time_s"] = round(time.perf_counter() - wall0, 3)
    return report


def run_with_frames(ms: MissionSim, recorder, frame_every_s: float) -> list[OptionRecord]:
    """``ms.run_until_decision()`` with a video frame (``recorder.capture(ms)``) every
    ``frame_every_s`` of simulated time on the way (and when an option ends)."""
    end = ms.time_s
    while True:
        if not any(r.phase in (Phase.TRAVEL, Phase.INSPECT) for r in ms.robots.values()):
            return []  # nothing moves: no frame (the last one already shows this instant)
        end += max(ms.dt_ctrl, frame_every_s)
        ended = ms.run_until_decision(max_time_s=min(end, ms.world.mission.mission_time_limit_s))
        recorder.capture(ms)
        if ended or ms.time_s >= ms.world.mission.mission_time_limit_s:
            return ended
        if not any(r.phase in (Phase.TRAVEL, Phase.INSPECT) for r in ms.robots.values()):
            return ended
