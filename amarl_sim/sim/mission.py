"""Multi-robot option execution: robots drive their planned paths at the same time.

``MissionSim`` owns a :class:`PlantSim` and advances it until some robot's option ends (the
decision points of the learners); ``run_routes`` drives fixed routes to the end (``amarl
rollout``). Battery and dose are integrated at the control rate from the physics state.

Dock: a robot waiting at the depot sits in the plant's shielded robot bay on the dock's power:
it takes no dose and its battery neither drains nor charges. Everywhere else (driving out of
or into the dock included) idle, drive and inspection draw come from its battery and the dose
rate of the sources applies.

Traffic: the robot-robot rules (who waits, who steps aside and where, the dock's collisions)
are :class:`~amarl_sim.sim.traffic.TrafficRules`, set by ``TrafficSettings``. Stall: a robot
that tries to drive but makes no progress for ``stall_s`` backs off for ``recover_s`` and then
rejoins its path in a straight, wall-free line.

Contacts (two footprints closer than 0.8 of their radii together) and stalls are counted;
an option that does not finish within the world's option time limit fails with its reason.
``benchmarks/traffic.py`` runs random free-roaming missions to measure all this.
"""

from __future__ import annotations

import math
import time
from dataclasses import fields, replace

import numpy as np

from amarl_sim.fleet import Fleet
from amarl_sim.geometry import Point
from amarl_sim.models.battery import Battery, electrical_power_w, two_wheel_drive_power_w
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
    reverse_command,
    wheel_speeds,
)
from amarl_sim.sim.physics import PhysicsSettings, PlantSim
from amarl_sim.sim.state import MissionRobot, OptionRecord, Phase
from amarl_sim.sim.traffic import TrafficRules, TrafficSettings, rejoin_path
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import DEPOT, World

#: Physics seeds are 32-bit: the noise streams (``models.noise.stream``) take the seed as one
#: 32-bit word, so a larger or negative one would wrap onto another seed's disturbances.
MAX_SEED = 2**32 - 1
#: Episode ``e`` of a training or play run with seed ``s`` has physics seed ``s x 100003 + e``.
RUN_SEED_STRIDE = 100_003
#: The fields of an option record a robot's report gives, in the record's order.
_REPORTED_OPTION_FIELDS = tuple(f.name for f in fields(OptionRecord) if f.name != "robot")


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
            it is emptied and built again first (:meth:`PlantSim.reset`), and stays open on
            :meth:`close` (its owner closes it).
        stop_at_limits: an empty battery or the damage dose ends a robot's mission (the plant
            as it is). ``False`` for calibration only: neither changes how a robot drives, so
            its options cost the same, and the calibration can drive a robot further.
        compiled: run the plain control ticks compiled (:mod:`amarl_sim.sim.compiled`: the
            same floats, several times faster). ``None``: where numba is installed and the
            environment does not set ``AMARL_PLAIN_LOOP``; ``True``: or a RuntimeError saying
            why not; ``False``: the Python loop only.
        keep_bodies: reset ``sim`` keeping its robots' bodies where the fleet's types are those
            it last loaded (no URDF loaded again). Not exact over many episodes, so off: a
            kept plant's floats part from a rebuilt one's at a contact of Map B RL's episode
            15 (seed 0), probably because Bullet keeps the bodies' contact manifolds across
            ``restoreState`` in the order their history made, and solves contacts in that
            order (docs/physics.md, "The third pass").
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
        compiled: bool | None = None,
        keep_bodies: bool = False,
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
            sim.reset(fleet.types if keep_bodies else None)
            self.sim, self._owns_sim = sim, False
        self.time_s = 0.0
        self.dt_ctrl = self.physics.dt_s * self.physics.control_every
        self._geometry_of: Fleet | None = None  # the fleet _wheel_geometry was read from
        self._wheel_geometry: tuple[tuple[float, float, float], ...] = ()
        self.robots: dict[str, MissionRobot] = {}
        #: Robots whose drive has failed (a runtime scenario): their wheels stay held.
        self.broken: set[str] = set()
        self._place_fleet()
        self.rules = TrafficRules(
            world, fleet, self.robots, self.traffic, self.ctrl_settings, lambda: self.time_s,
            stopped=self.broken,
        )
        self.rules.observe({rid: r.last_xy for rid, r in self.robots.items()})
        self._switch_dock_collisions()
        #: The compiled loop of the plain ticks (None: the Python loop makes every tick).
        self.compiled = self._compiled_loop(compiled)

    def _compiled_loop(self, wanted: bool | None):
        if wanted is False:
            return None
        from amarl_sim.sim import compiled as compiled_mod  # numba loads on first use

        if wanted is None and (compiled_mod.UNAVAILABLE or compiled_mod.plain_loop_asked()):
            return None
        if compiled_mod.UNAVAILABLE:
            raise RuntimeError(f"compiled=True: {compiled_mod.UNAVAILABLE}")
        return compiled_mod.CompiledLoop(self, strict=bool(wanted))

    @property
    def contacts(self) -> int:
        """Robot-robot contacts so far (two footprints closer than 0.8 of their radii)."""
        return self.rules.contacts

    # -- set-up -----------------------------------------------------------------------------

    def _depot_slots(self) -> list[Point]:
        """The robots' places at the depot: a row (east-west, else north-south) where it lies
        within the docking zone; else the most compact grid that does (a fleet of six in a
        3 m spine: two columns of three), so that no robot waits at the depot outside it, in
        the other robots' way with collisions on; else the same, the places closer together,
        5 cm at a time down to footprints that touch (eight robots in Map E's spine: a grid of
        three by three 0.85 m apart; collisions are off in the dock); else a row, wherever it
        fits."""
        n = len(self.fleet.types)
        cmap = self.world.clearance_map()
        dx, dy = self.world.depot.at
        need = max(t.footprint_radius_m for t in self.fleet.types)
        dock = self.traffic.dock_radius_m

        def free(slots: list[Point]) -> bool:
            return all(cmap.clearance(*s) >= need for s in slots)

        def reach(slots: list[Point]) -> float:
            return max(math.hypot(x - dx, y - dy) for x, y in slots) + need

        def rows(gap: float) -> list[list[Point]]:
            return [[(dx + ax * (i - (n - 1) / 2) * gap, dy + ay * (i - (n - 1) / 2) * gap)
                     for i in range(n)] for ax, ay in ((1.0, 0.0), (0.0, 1.0))]

        def in_dock(gap: float) -> list[Point] | None:
            for slots in rows(gap):
                if free(slots) and reach(slots) <= dock:
                    return slots
            grids = []
            for cols in range(2, n):
                lines = -(-n // cols)
                for across, along in ((cols, lines), (lines, cols)):
                    slots = [(dx + (i % across - (across - 1) / 2) * gap,
                              dy + (i // across - (along - 1) / 2) * gap) for i in range(n)]
                    if free(slots) and reach(slots) <= dock:
                        grids.append((reach(slots), cols, slots))
            return min(grids, key=lambda g: g[:2])[2] if grids else None

        spacing = self.traffic.slot_spacing_m
        gaps = [spacing]
        while gaps[-1] - 0.05 >= 2 * need - 1e-9:
            gaps.append(round(gaps[-1] - 0.05, 6))
        for gap in gaps:
            slots = in_dock(gap)
            if slots is not None:
                return slots
        for slots in rows(spacing):
            if free(slots):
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
            self.robots[rid] = MissionRobot(
                rid, i, rtype.name, Battery(capacity), meter, slots[i], location=start,
                last_xy=(x, y), yaw=yaw, stall_ref=(x, y),
                wheel_noise=noise.wheel_speed_noise,
                wheel_z=NormalBuffer(stream(self.seed, "wheel_speed", i)),
                localisation=Localisation(noise, dt, stream(self.seed, "localisation", i)),
                inspection_rng=stream(self.seed, "inspection", i),
            )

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
        r.best_left_m, r.progress_t = math.inf, self.time_s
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
        # A robot farther than 2 m from the path's start (six robots in a row along Map E's
        # spine stood 2.25 m off before their places became a grid) looks as far as it stands
        # off, and failing that drives to the path's start first: the path's second vertex
        # may lie beyond a wall from there.
        cmap, radius = self.world.clearance_map(), self._radius(r)
        off_m = math.dist(r.last_xy, planned[0])
        path = rejoin_path(r.last_xy, planned, 0, radius, cmap, search_m=2.0) or (
            rejoin_path(r.last_xy, planned, 0, radius, cmap, search_m=off_m + 2.0)
            if off_m > 1.0 else None
        ) or [r.last_xy, *planned]
        if target == DEPOT:
            path.append(r.slot)
        r.ctrl = PurePursuit(path, self.ctrl_settings)
        r.phase = Phase.TRAVEL

    def _arrive(self, r: MissionRobot) -> None:
        r.arrive_t, r.arrive_j, r.arrive_dose = self.time_s, r.battery.drawn_j, r.dose.dose_gy

    def _dwell_s(self, r: MissionRobot, target: str) -> float:
        """An inspection's duration (its noise drawn), or a short wait at the depot."""
        if target == DEPOT:
            return 1.0
        f = self.dwell_factor(r)
        r.next_dwell_factor = None  # used: the next inspection draws its own
        return self.world.mission.inspection_s * f

    def dwell_factor(self, r: MissionRobot) -> float:
        """The factor of ``r``'s next inspection time: drawn from its stream where it has not
        been yet, and kept until an inspection uses it."""
        if r.next_dwell_factor is None:
            r.next_dwell_factor = factor(r.inspection_rng, self._world_noise.inspection_time_spread)
        return r.next_dwell_factor

    def _finish(self, r: MissionRobot, success: bool, reason: str) -> OptionRecord:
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
        self.rules.forget(r.rid)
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
        every, dt, sim = self.physics.control_every, self.dt_ctrl, self.sim
        busy, robots = (Phase.TRAVEL, Phase.INSPECT), self.robots.values()
        while not ended:
            for r in robots:
                if r.phase in busy:
                    break
            else:
                return ended  # no robot is busy
            if self.time_s >= limit:
                return ended
            if self.compiled is not None and self.compiled.run(limit, ended):
                continue  # plain ticks ran compiled, up to one that is not (or the limit)
            ended = self._control_tick()
            sim.step(every)
            self.time_s += dt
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
        # The phases, the sim and the models' functions are bound to locals once per tick:
        # this loop runs for every robot at the control rate, where each attribute lookup of
        # an enum member costs about 0.1 us (docs/physics.md, "Speed").
        ended = []
        dt = self.dt_ctrl
        sim = self.sim
        travel, inspect, idle, failed = Phase.TRAVEL, Phase.INSPECT, Phase.IDLE, Phase.FAILED
        option_limit_s = self.world.mission.option_time_limit_s
        types = self.fleet.types
        stop_at_limits = self.stop_at_limits
        hypot = math.hypot
        poses = sim.poses()
        self.rules.observe(poses)
        # What the controllers see: each robot's localised pose (dose and energy follow the
        # true motion).
        seen = {
            rid: (r.localisation.seen(*poses[rid]) if r.localisation.active else poses[rid])
            for rid, r in self.robots.items()
        }
        for rid, r in self.robots.items():
            phase = r.phase
            if phase != travel:
                sim.hold(rid)  # idle, inspecting or failed: stand still
                if phase == failed:
                    continue
            x, y, yaw = poses[rid]
            lx, ly = r.last_xy
            r.distance_m += hypot(x - lx, y - ly)
            r.last_xy, r.yaw = (x, y), yaw
            docked = r.location == DEPOT and (phase == idle or r.target == DEPOT)
            if docked and phase != travel:
                r.dose.start(x, y)  # the dock is the plant's shielded robot bay
            else:
                r.dose.advance(x, y, dt)
            rtype = types[r.index]
            terms = sim.drive_terms(rid)
            if terms is None:
                drive = 0.0  # wheels held still: no mechanical work
            else:
                wl, wr, tl, tr = terms
                drive = two_wheel_drive_power_w(tl, tr, wl, wr, rtype.motor_efficiency)
            power = electrical_power_w(
                drive, rtype.idle_power_w, rtype.inspection_power_w,
                inspecting=phase == inspect and r.target != DEPOT,
            )
            if not docked or phase == travel:
                r.battery.draw(power, dt)  # a robot waiting in the dock runs on the dock's power
            if phase == idle:
                continue
            if stop_at_limits and r.battery.empty:
                ended.append(self._finish(r, False, "battery empty"))
            elif stop_at_limits and r.dose.damaged:
                ended.append(self._finish(r, False, "damaged by radiation"))
            elif self.time_s - r.opt_start_t > option_limit_s:
                why = "stalled" if r.stalls else "option time limit"
                ended.append(self._finish(r, False, why))
            elif phase == inspect:
                r.inspect_left_s -= dt
                if r.inspect_left_s <= 1e-9:
                    ended.append(self._finish(r, True, "done"))
            else:
                self._drive(r, seen)
                if r.phase == inspect and r.inspect_left_s <= 0.0:
                    ended.append(self._finish(r, True, "done"))
        self._switch_dock_collisions()
        self.rules.count_contacts(poses)
        return ended

    def _drive(self, r: MissionRobot, poses: dict[str, tuple[float, float, float]]) -> None:
        rtype = self.fleet.types[r.index]
        x, y, yaw = poses[r.rid]
        rules = self.rules
        rules.release(r, poses)  # a robot that stepped aside goes back once it may
        if r.mode != "go":
            v, omega = rules.yield_command(r, poses, rtype.max_speed_mps)
            self._set_twist(r, v, omega)
            return
        recovering = self.time_s < r.recover_until
        if r.rejoin and not recovering:
            rules.back_on_path(r, (x, y))
        v, omega, arrived = r.ctrl.command(x, y, yaw, rtype.max_speed_mps)
        if arrived:
            self.sim.set_wheels(r.rid, 0.0, 0.0)
            self._arrive(r)
            r.phase = Phase.INSPECT
            r.inspect_left_s = self._dwell_s(r, r.target) if r.target != DEPOT else 0.0
            return
        if self.rules.tracks_progress:
            tx, ty = self.world.locations[r.target].at
            left = math.hypot(tx - x, ty - y)
            if left < r.best_left_m - 0.5:
                r.best_left_m, r.progress_t = left, self.time_s
        action = "go" if recovering else rules.decide(r, poses)
        if action not in ("wait", "back"):
            r.wait_since = None
        elif r.wait_since is None:
            r.wait_since = self.time_s
        if action == "yield":
            v, omega = rules.yield_command(r, poses, rtype.max_speed_mps)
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

    def _set_twist(self, r: MissionRobot, v: float, omega: float) -> None:
        r.v_cmd = v
        if (v == 0.0 and omega == 0.0) or r.rid in self.broken:
            self.sim.hold(r.rid)
            return
        if self._geometry_of is not self.fleet:  # a runtime scenario may replace the fleet
            # Each robot's wheel radius, separation and top wheel speed, as wheel_speeds()
            # takes them (the last is a property of the type: read once, not at every tick).
            self._wheel_geometry = tuple(
                (t.wheel_radius_m, t.wheel_separation_m, t.max_wheel_speed_radps)
                for t in self.fleet.types
            )
            self._geometry_of = self.fleet
        wl, wr = wheel_speeds(v, omega, *self._wheel_geometry[r.index])
        if r.wheel_noise > 0.0:  # the motors' velocity loops track their commands imperfectly
            zl, zr = r.wheel_z.next2()
            cut = TRUNCATE_SIGMA
            zl = cut if zl > cut else (-cut if zl < -cut else zl)
            zr = cut if zr > cut else (-cut if zr < -cut else zr)
            wl *= 1.0 + r.wheel_noise * zl
            wr *= 1.0 + r.wheel_noise * zr
        self.sim.set_wheels(r.rid, wl, wr)

    def _radius(self, r: MissionRobot) -> float:
        return self.fleet.types[r.index].footprint_radius_m

    def _switch_dock_collisions(self) -> None:
        """Switch the robot pairs' collisions in the plant as the dock rules say."""
        for a, b, collide in self.rules.docking_changes():
            self.sim.set_robot_collisions(a, b, collide)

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
            # Each record's fields read off it in their order: asdict() deep-copies each of
            # these strings, floats and flags (a Map B episode's report: 2.9 ms, now 1.0 ms).
            "options": [
                {
                    k: (round(v, 6) if isinstance(v, float) else v)
                    for k, v in ((k, getattr(o, k)) for k in _REPORTED_OPTION_FIELDS)
                }
                for o in r.options
            ],
        }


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
            "jam_tokens": ms.rules.tokens_taken,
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
