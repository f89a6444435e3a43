"""The control loop's fast paths against the plain loop they replace, on a short noisy rollout.

The fast paths (one pose read of all robots per tick, the drive terms read with the brake
check, noise drawn two and three at a time, the tick's locals, pybullet's motor and read calls
with positional arguments, what is constant for a path or a mission worked out once, the
report's records read without asdict) must leave every float of a rollout as the plain
per-robot loop makes it: here the plain loop is patched back in and both runs are compared at
full precision, tick by tick. A plant loaded without visual shapes (the env's) steps the same,
and so does a plant reset with its robots' bodies kept (no URDF loaded again).
"""

from __future__ import annotations

import json
import math
import random
from dataclasses import asdict

import numpy as np
import pybullet
import pytest

from amarl_sim import env as env_mod
from amarl_sim.models import noise as noise_mod
from amarl_sim.models.battery import (
    drive_power_w,
    electrical_power_w,
    two_wheel_drive_power_w,
)
from amarl_sim.sim import controller as controller_mod
from amarl_sim.sim import mission as mission_mod
from amarl_sim.sim import physics as physics_mod
from amarl_sim.sim import traffic as traffic_mod
from amarl_sim.sim.mission import MissionSim, Phase
from amarl_sim.sim.physics import PlantSim
from amarl_sim.sim.traffic import TrafficRules
from amarl_sim.world import DEPOT

ROUTES = {"robot_0": ["p1", "p8", "depot"], "robot_1": ["p3", "depot"], "robot_2": ["p4", "depot"]}
#: Map C's patrol points are p1-p4.
ROUTES_C = {"robot_0": ["p1", "p3", "depot"], "robot_1": ["p2", "p4", "depot"]}


def _plain_poses(self: PlantSim) -> dict:
    return {rid: self.pose(rid) for rid in self.robots}


def _plain_drive_terms(self: PlantSim, rid: str):
    return None if self.braked(rid) else self.wheel_power_terms(rid)


def _plain_wheel_states(self: PlantSim, rb) -> tuple:
    if rb.read_step != self.steps:
        rb.wheel_states = pybullet.getJointStates(rb.body, rb.wheels, physicsClientId=self.client)
        rb.read_step = self.steps
    return rb.wheel_states


def _plain_velocity_motors(self: PlantSim, rb, speeds: tuple[float, float]) -> None:
    """The wheels' velocity motors by pybullet's keyword arguments and its default gains."""
    f = rb.rtype.max_wheel_torque_nm
    pybullet.setJointMotorControlArray(
        rb.body, rb.wheels, pybullet.VELOCITY_CONTROL, targetVelocities=speeds, forces=(f, f),
        physicsClientId=self.client,
    )


def _plain_rolling_torques(self: PlantSim) -> list:
    out = []
    for rb in self.robots.values():
        if rb.brake is None:
            left, right = self._wheel_states(rb)
            cap, k = rb.rolling_nm, rb.rolling_nm / physics_mod._ROLLING_SMOOTH_RADPS
            tl = -max(-cap, min(cap, k * left[1]))
            tr = -max(-cap, min(cap, k * right[1]))
            out.append((rb.body, rb.wheels, (tl, tr)))
    return out


def _plain_step(self: PlantSim, n: int = 1) -> None:
    """step with the rolling-resistance torques set by keyword, one robot at a time."""
    for _ in range(n):
        if self.steps % self.settings.control_every == 0:
            self._resist = self._rolling_torques()
        for body, wheels, forces in self._resist:
            pybullet.setJointMotorControlArray(
                body, wheels, pybullet.TORQUE_CONTROL, forces=forces, physicsClientId=self.client
            )
        pybullet.stepSimulation(physicsClientId=self.client)
        self.steps += 1


def _plain_project(self: controller_mod.PurePursuit, x: float, y: float) -> None:
    """PurePursuit._project without the segments taken out in advance."""
    path, dist = self.path, controller_mod._dist_to_segment
    while self.seg < len(path) - 2:
        if dist(x, y, path[self.seg + 1], path[self.seg + 2]) <= dist(
            x, y, path[self.seg], path[self.seg + 1]
        ):
            self.seg += 1
        else:
            break


def _plain_lookahead_point(self: controller_mod.PurePursuit, x: float, y: float):
    """PurePursuit.lookahead_point measuring every segment where it is walked."""
    self._project(x, y)
    path = self.path
    last = len(path) - 1
    ax, ay = path[self.seg]
    bx, by = path[self.seg + 1 if self.seg < last else last]
    sx, sy = bx - ax, by - ay
    seg_len = math.hypot(sx, sy)
    if seg_len < 1e-9:
        px, py = ax, ay
    else:
        t = ((x - ax) * sx + (y - ay) * sy) / seg_len
        t = 0.0 if t < 0.0 else (seg_len if t > seg_len else t)
        px, py = ax + sx * t / seg_len, ay + sy * t / seg_len
    remaining = self.s.lookahead_m
    i = self.seg
    while True:
        nx, ny = path[i + 1 if i < last else last]
        d = math.hypot(nx - px, ny - py)
        if d >= remaining or i + 1 >= last:
            if d < 1e-9:
                return (nx, ny)
            f = remaining / d if remaining < d else 1.0
            return (px + (nx - px) * f, py + (ny - py) * f)
        remaining -= d
        px, py = nx, ny
        i += 1


def _plain_observe(self: TrafficRules, positions) -> None:
    self._docked_now = {rid: self.in_dock(q[0], q[1]) for rid, q in positions.items()}


def _plain_near(self: TrafficRules, r, x: float, y: float, poses) -> list:
    """TrafficRules._near summing the radii, gaps and horizon for every pair at every call."""
    rr = self._radii[r.rid]
    reach = rr + self.settings.horizon_m
    near = []
    for o in self.robots.values():
        if o.rid == r.rid or self._docked_now[o.rid]:
            continue
        ox, oy, _ = poses[o.rid]
        need = rr + self._radii[o.rid] + self.settings.gap_m
        d = math.hypot(ox - x, oy - y)
        if d > reach + need + 1.0:
            self._right_of_way.pop(traffic_mod._pair(r.rid, o.rid), None)
        elif d <= reach + need:
            near.append((d, o, need))
    return near


def _plain_docking_changes(self: TrafficRules) -> list:
    """TrafficRules.docking_changes reading every attribute where it is used."""
    changes = []
    for a, b, _ in self._pairs:
        ra, rb = self.robots[a], self.robots[b]
        docked = self._docked_now[a] or self._docked_now[b]
        pair = (a, b)
        if not docked and pair in self._docked_pairs:
            apart = self._radii[a] + self._radii[b] + 0.05
            docked = math.dist(ra.last_xy, rb.last_xy) < apart
        if docked != (pair in self._docked_pairs):
            changes.append((a, b, not docked))
            if docked:
                self._docked_pairs.add(pair)
            else:
                self._docked_pairs.discard(pair)
    return changes


def _plain_count_contacts(self: TrafficRules, poses) -> None:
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


def _plain_set_twist(self: MissionSim, r, v: float, omega: float) -> None:
    """MissionSim._set_twist reading the wheel geometry off the robot's type at every call."""
    rtype = self.fleet.types[r.index]
    r.v_cmd = v
    if (v == 0.0 and omega == 0.0) or r.rid in self.broken:
        self.sim.hold(r.rid)
        return
    wl, wr = controller_mod.wheel_speeds(
        v, omega, rtype.wheel_radius_m, rtype.wheel_separation_m, rtype.max_wheel_speed_radps
    )
    if r.wheel_noise > 0.0:
        zl, zr = r.wheel_z.next2()
        cut = noise_mod.TRUNCATE_SIGMA
        zl = cut if zl > cut else (-cut if zl < -cut else zl)
        zr = cut if zr > cut else (-cut if zr < -cut else zr)
        wl *= 1.0 + r.wheel_noise * zl
        wr *= 1.0 + r.wheel_noise * zr
    self.sim.set_wheels(r.rid, wl, wr)


def _plain_next2(self: noise_mod.NormalBuffer) -> tuple[float, float]:
    return self.next(), self.next()


def _plain_next3(self: noise_mod.NormalBuffer) -> tuple[float, float, float]:
    return self.next(), self.next(), self.next()


def _plain_seen(self: noise_mod.Localisation, x: float, y: float, yaw: float):
    a, b, z, e = self._a, self._b, self._z, self._e
    for k, sd in enumerate(self._sd):
        e[k] = a * e[k] + b * sd * z.next()
    return x + e[0], y + e[1], yaw + e[2]


def _plain_tick(self: MissionSim) -> list:
    """The control tick as a plain per-robot loop, every lookup where it is used."""
    ended = []
    dt = self.dt_ctrl
    mission = self.world.mission
    poses = {rid: self.sim.pose(rid) for rid in self.robots}
    self.rules.observe(poses)
    seen = {
        rid: (r.localisation.seen(*poses[rid]) if r.localisation.active else poses[rid])
        for rid, r in self.robots.items()
    }
    for rid, r in self.robots.items():
        if r.phase != Phase.TRAVEL:
            self.sim.hold(rid)
        if r.phase == Phase.FAILED:
            continue
        x, y, yaw = poses[rid]
        r.distance_m += math.hypot(x - r.last_xy[0], y - r.last_xy[1])
        r.last_xy, r.yaw = (x, y), yaw
        docked = r.location == DEPOT and (r.phase == Phase.IDLE or r.target == DEPOT)
        if docked and r.phase != Phase.TRAVEL:
            r.dose.start(x, y)
        else:
            r.dose.advance(x, y, dt)
        rtype = self.fleet.types[r.index]
        if self.sim.braked(rid):
            drive = 0.0
        else:
            wl, wr, tl, tr = self.sim.wheel_power_terms(rid)
            drive = drive_power_w((tl, tr), (wl, wr), rtype.motor_efficiency)
        power = electrical_power_w(
            drive, rtype.idle_power_w, rtype.inspection_power_w,
            inspecting=r.phase == Phase.INSPECT and r.target != DEPOT,
        )
        if not docked or r.phase == Phase.TRAVEL:
            r.battery.draw(power, dt)
        if r.phase == Phase.IDLE:
            continue
        if r.battery.empty and self.stop_at_limits:
            ended.append(self._finish(r, False, "battery empty"))
        elif r.dose.damaged and self.stop_at_limits:
            ended.append(self._finish(r, False, "damaged by radiation"))
        elif self.time_s - r.opt_start_t > mission.option_time_limit_s:
            ended.append(self._finish(r, False, "stalled" if r.stalls else "option time limit"))
        elif r.phase == Phase.INSPECT:
            r.inspect_left_s -= dt
            if r.inspect_left_s <= 1e-9:
                ended.append(self._finish(r, True, "done"))
        else:
            self._drive(r, seen)
            if r.phase == Phase.INSPECT and r.inspect_left_s <= 0.0:
                ended.append(self._finish(r, True, "done"))
    self._switch_dock_collisions()
    self.rules.count_contacts(poses)
    return ended


def _trace(plant, seed: int, max_ticks: int = 900, sim: PlantSim | None = None,
           compiled: bool = False, stats: dict | None = None, keep_bodies: bool = False) -> list:
    """Every robot's full-precision state after each control tick of a short noisy rollout
    (in ``sim``, reset first, where one is given), by the Python loop or the compiled one."""
    ms = MissionSim(plant.world, plant.fleet, plant.option_paths, seed=seed, sim=sim,
                    compiled=compiled, keep_bodies=keep_bodies)
    routes = ROUTES_C if plant.world.name == "C" else ROUTES
    queues = {rid: list(routes.get(rid, ())) for rid in ms.robots}
    out = []
    try:
        for _ in range(max_ticks):
            for rid, r in ms.robots.items():
                if r.phase == Phase.IDLE and queues[rid]:
                    ms.start_option(rid, queues[rid].pop(0))
            ended = ms.run_until_decision(max_time_s=ms.time_s + ms.dt_ctrl)
            out.append((
                ms.sim.steps, ms.time_s, ms.contacts, [asdict(o) for o in ended],
                [(r.phase, r.battery.drawn_j, r.dose.dose_gy, r.distance_m, r.last_xy, r.yaw,
                  r.v_cmd, r.stalls) for r in ms.robots.values()],
                [ms.sim.pose(rid) for rid in ms.robots],
            ))
        # The robots' reports as the records write them (key order included).
        out.append([json.dumps(ms.robot_report(rid)) for rid in ms.robots])
        if stats is not None and ms.compiled is not None:
            stats.update(ticks=ms.compiled.ticks, stops=dict(ms.compiled.stops))
    finally:
        ms.close()
    return out


def _plain_robot_report(self: MissionSim, rid: str) -> dict:
    """MissionSim.robot_report with each option record through dataclasses.asdict."""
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
            {k: (round(v, 6) if isinstance(v, float) else v)
             for k, v in asdict(o).items() if k != "robot"}
            for o in r.options
        ],
    }


@pytest.mark.parametrize("seed", [4])
def test_fast_paths_match_the_plain_loop(plant_b, seed: int, monkeypatch) -> None:
    fast = _trace(plant_b, seed)
    assert any(rec[3] for rec in fast)  # options ended on the way: the loop went somewhere
    with monkeypatch.context() as m:
        m.setattr(PlantSim, "poses", _plain_poses)
        m.setattr(PlantSim, "drive_terms", _plain_drive_terms)
        m.setattr(PlantSim, "_wheel_states", _plain_wheel_states)
        m.setattr(PlantSim, "_velocity_motors", _plain_velocity_motors)
        m.setattr(PlantSim, "step", _plain_step)
        m.setattr(PlantSim, "_rolling_torques", _plain_rolling_torques)
        m.setattr(noise_mod.NormalBuffer, "next2", _plain_next2)
        m.setattr(noise_mod.NormalBuffer, "next3", _plain_next3)
        m.setattr(noise_mod.Localisation, "seen", _plain_seen)
        m.setattr(mission_mod.MissionSim, "_control_tick", _plain_tick)
        m.setattr(mission_mod.MissionSim, "_set_twist", _plain_set_twist)
        m.setattr(mission_mod.MissionSim, "robot_report", _plain_robot_report)
        m.setattr(controller_mod.PurePursuit, "_project", _plain_project)
        m.setattr(controller_mod.PurePursuit, "lookahead_point", _plain_lookahead_point)
        m.setattr(TrafficRules, "observe", _plain_observe)
        m.setattr(TrafficRules, "_near", _plain_near)
        m.setattr(TrafficRules, "docking_changes", _plain_docking_changes)
        m.setattr(TrafficRules, "count_contacts", _plain_count_contacts)
        plain = _trace(plant_b, seed)
    assert len(fast) == len(plain)
    for k, (a, b) in enumerate(zip(fast, plain, strict=True)):
        assert a == b, f"tick {k}: the fast loop and the plain one part"


def test_a_plant_without_visual_shapes_steps_the_same(plant_b) -> None:
    """The env's plant loads no visual shapes (nothing renders it): the same rollout, float
    for float, twice in the same reset client (as the env's episodes run)."""
    with PlantSim(plant_b.world) as seen, PlantSim(plant_b.world, visual_shapes=False) as bare:
        def visuals(sim: PlantSim) -> tuple:
            return pybullet.getVisualShapeData(sim.walls, physicsClientId=sim.client)

        assert visuals(bare) != visuals(seen)  # the walls' material is not loaded
        want = _trace(plant_b, 4, 300, sim=seen)
        assert _trace(plant_b, 4, 300, sim=bare) == want
        assert _trace(plant_b, 4, 300, sim=bare) == want


def test_normal_buffer_pairs_and_triples_cross_blocks() -> None:
    """next2 and next3 return what next would, also across a block's end."""
    a = noise_mod.NormalBuffer(noise_mod.stream(9, "wheel_speed", 0), block=7)
    b = noise_mod.NormalBuffer(noise_mod.stream(9, "wheel_speed", 0), block=7)
    got, want = [], []
    for k in range(40):
        got.extend(a.next2() if k % 2 else a.next3())
        want.extend(b.next() for _ in range(2 if k % 2 else 3))
    assert got == want


def test_a_topped_up_buffer_gives_the_same_numbers() -> None:
    """NormalBuffer.top_up draws the next block early: the numbers to come are the same."""
    a = noise_mod.NormalBuffer(noise_mod.stream(4, "localisation", 1), block=11)
    b = noise_mod.NormalBuffer(noise_mod.stream(4, "localisation", 1), block=11)
    got = []
    for k in range(60):
        if k % 4 == 0:
            a.top_up(5 + k % 7)
        got.extend(a.next3() if k % 3 else a.next2())
    want = [b.next() for _ in range(len(got))]
    assert got == want


def test_two_wheel_drive_power_is_drive_power() -> None:
    rng = random.Random(3)
    values = [0.0, -0.0, 1e-300, -2.5, 3.0, 0.7]
    for _ in range(2000):
        tl, tr, wl, wr = (rng.choice(values) if rng.random() < 0.3 else rng.uniform(-9, 9)
                          for _ in range(4))
        eff = rng.uniform(0.3, 1.0)
        assert two_wheel_drive_power_w(tl, tr, wl, wr, eff) == drive_power_w((tl, tr), (wl, wr), eff)


def _pursue(pursuit: controller_mod.PurePursuit, rng: random.Random) -> list:
    """Commands, lookahead points and segments of a pursuit along a noisy walk of its path."""
    out = []
    x, y = pursuit.path[0][0] + rng.gauss(0, 0.3), pursuit.path[0][1] + rng.gauss(0, 0.3)
    yaw = rng.uniform(-3, 3)
    for _ in range(40):
        out.append((pursuit.command(x, y, yaw, 1.0),
                    controller_mod.reverse_command(pursuit, x, y, yaw, 0.4),
                    pursuit.lookahead_point(x, y), pursuit.seg))
        tx, ty = pursuit.path[min(len(pursuit.path) - 1, pursuit.seg + 1)]
        x += 0.3 * (tx - x) + rng.gauss(0, 0.1)
        y += 0.3 * (ty - y) + rng.gauss(0, 0.1)
        yaw += rng.gauss(0, 0.3)
    return out


def test_pursuit_segments_match_the_plain_pursuit(monkeypatch) -> None:
    """Random paths (one point, repeated points, nearly repeated ones, short and long
    lookaheads): the pursuit with its segments taken out in advance against the plain one."""
    rng = random.Random(11)
    cases = []
    for _ in range(400):
        path = [(rng.uniform(-5, 5), rng.uniform(-5, 5)) for _ in range(rng.choice([1, 2, 3, 4, 8]))]
        if len(path) > 2 and rng.random() < 0.3:
            path[1] = path[0]
        if len(path) > 3 and rng.random() < 0.3:
            path[2] = (path[1][0] + 1e-7, path[1][1])
        cases.append((path, rng.choice([0.2, 0.6, 3.0]), rng.random()))
    settings = controller_mod.ControllerSettings

    def run() -> list:
        return [_pursue(controller_mod.PurePursuit(path, settings(lookahead_m=look)),
                        random.Random(seed)) for path, look, seed in cases]

    fast = run()
    with monkeypatch.context() as m:
        m.setattr(controller_mod.PurePursuit, "_project", _plain_project)
        m.setattr(controller_mod.PurePursuit, "lookahead_point", _plain_lookahead_point)
        plain = run()
    assert fast == plain


def test_kept_bodies_step_as_newly_loaded_ones(plant_b) -> None:
    """A plant reset with its robots' types keeps their bodies (no URDF loaded again): in
    these four chained episodes, whichever way the last one ended (mid-drive after 300 ticks,
    braked in the dock after 900), each steps float for float as in a newly built plant. Not
    over many episodes (MissionSim's keep_bodies says why), so missions do not keep them."""
    runs = [(2, 900), (4, 300), (7, 900), (4, 900)]
    with PlantSim(plant_b.world, visual_shapes=False) as sim:
        kept = []
        for k, (seed, ticks) in enumerate(runs):
            kept.append(_trace(plant_b, seed, ticks, sim=sim, keep_bodies=True))
            assert sim._reused == (k > 0)  # the first episode loads the bodies, the rest keep them
    for (seed, ticks), got in zip(runs, kept, strict=True):
        with PlantSim(plant_b.world, visual_shapes=False) as new:
            assert got == _trace(plant_b, seed, ticks, sim=new), f"seed {seed}"


def test_missions_rebuild_a_reused_plant(plant_b) -> None:
    """A mission in a reused plant (the env's) empties and rebuilds it: kept bodies parted from
    the published records at a contact of Map B RL's episode 15 (seed 0), so they are not the
    default."""
    with PlantSim(plant_b.world, visual_shapes=False) as sim:
        for _ in range(2):
            MissionSim(plant_b.world, plant_b.fleet, plant_b.option_paths, sim=sim).close()
            assert not sim._reused


def test_a_kept_body_is_placed_as_a_loaded_one(plant_b) -> None:
    """A body put at a pose the way a kept one is (centre of mass lifted, the orientation
    through _through_matrix) stands exactly as one loaded there: its base and its wheels'
    frames bit for bit, at yaws all round (both branches of Bullet's matrix-to-quaternion
    conversion), for every type of the fleet."""
    rng = random.Random(5)
    yaws = [k * math.pi / 36 for k in range(-36, 37)] + [2.0943951, -2.0943951, 3.1415926]
    yaws += [rng.uniform(-math.pi, math.pi) for _ in range(60)]
    client = pybullet.connect(pybullet.DIRECT)

    def stands(body: int) -> tuple:
        return (pybullet.getBasePositionAndOrientation(body, physicsClientId=client),
                [pybullet.getLinkState(body, link, computeForwardKinematics=1,
                                       physicsClientId=client)[:6] for link in (0, 1)])

    try:
        for urdf in sorted({t.urdf for t in plant_b.fleet.types}):
            flags = pybullet.URDF_USE_INERTIA_FROM_FILE | pybullet.URDF_IGNORE_VISUAL_SHAPES
            kept = pybullet.loadURDF(urdf, (5.0, 5.0, 0.1), flags=flags, physicsClientId=client)
            lift = pybullet.getDynamicsInfo(kept, -1, physicsClientId=client)[3][2]
            for yaw in yaws:
                x, y, z = rng.uniform(-9, 9), rng.uniform(-9, 9), 0.102
                orn = pybullet.getQuaternionFromEuler((0, 0, yaw))
                body = pybullet.loadURDF(urdf, (x, y, z), orn, flags=flags,
                                         physicsClientId=client)
                pybullet.resetBasePositionAndOrientation(
                    kept, (x, y, z + lift), physics_mod._through_matrix(orn), client
                )
                assert stands(kept) == stands(body), (urdf, yaw)
                pybullet.removeBody(body, physicsClientId=client)
    finally:
        pybullet.disconnect(client)


def _plain_battery_band(self: env_mod.PatrolEnv, rid: str) -> int:
    left = self.ms.robots[rid].battery.left_pct
    return sum(left >= b for b in env_mod.BATTERY_BANDS)


def _plain_visit_counts(self: env_mod.PatrolEnv) -> list[int]:
    return [min(self.visits[p], self.visits_needed) for p in self.points]


def _plain_state(self: env_mod.PatrolEnv):
    self._require_mission("state()")
    vec = [min(self.visits[p], self.visits_needed) for p in self.points]
    for rid in self.possible_agents:
        vec += [self.targets.index(self.ms.robots[rid].location), self._battery_band(rid)]
    return np.array(vec, dtype=np.int64)


def _env_trace(plant, seed: int, steps: int, brakes: bool = False) -> list:
    """Observations, states, rewards and infos of an env's noisy episode (random allowed
    actions), with the states as run_episode makes them; and a plain int() of each entry;
    with ``brakes``, the robots' brake records (``RobotBody.brake``) after each step."""
    env = env_mod.PatrolEnv(plant)
    rng = random.Random(seed)
    out = []
    try:
        obs, infos = env.reset(seed=seed)
        for _ in range(steps):
            state = env.state()
            assert tuple(state.tolist()) == tuple(int(v) for v in state)
            assert all(type(v) is int for v in state.tolist())
            out.append(([(a, o["observation"].tolist(), o["action_mask"].tolist())
                         for a, o in sorted(obs.items())], state.tolist(), infos))
            if not env.agents:
                break
            actions = {a: rng.choice(np.flatnonzero(obs[a]["action_mask"]).tolist())
                       for a in env.agents}
            obs, rewards, terms, truncs, infos = env.step(actions)
            out.append((rewards, terms, truncs))
            if brakes:
                out.append([(rid, rb.brake) for rid, rb in env.ms.sim.robots.items()])
        out.append(json.dumps(env.episode_report()))
    finally:
        env.close()
    return out


def test_env_observations_match_the_plain_ones(plant_b, monkeypatch) -> None:
    """The observation's and the state's visit counts and battery bands, worked out with
    fewer calls, against the plain ones over a noisy episode of random allowed actions."""
    fast = _env_trace(plant_b, 3, 60)
    with monkeypatch.context() as m:
        m.setattr(env_mod.PatrolEnv, "_battery_band", _plain_battery_band)
        m.setattr(env_mod.PatrolEnv, "_visit_counts", _plain_visit_counts)
        m.setattr(env_mod.PatrolEnv, "state", _plain_state)
        plain = _env_trace(plant_b, 3, 60)
    bands = {o[1][-2] for step in fast[::2] if isinstance(step, tuple) for o in step[0]}
    assert len(bands) > 1  # the batteries crossed a band on the way
    assert fast == plain


# -- the compiled loop (amarl_sim/sim/compiled.py) against the Python loop ----------------------

compiled_mod = pytest.importorskip("amarl_sim.sim.compiled")
needs_numba = pytest.mark.skipif(compiled_mod.UNAVAILABLE is not None,
                                 reason=str(compiled_mod.UNAVAILABLE))


@needs_numba
def test_pyhypot_is_cpythons_hypot() -> None:
    """Random pairs over many scales and ratios, signed zeros, subnormals, infinities and
    NaN: the compiled hypot gives CPython's float (libm's hypot does not, in about 0.6 %)."""
    rng = np.random.default_rng(7)
    xs, ys = [], []
    for scale in (1e-300, 1e-6, 0.01, 1.0, 3.0, 100.0, 1e200):
        x = rng.standard_normal(20_000) * scale
        xs += x.tolist()
        ys += (x * rng.choice([1e-12, 1e-3, 0.5, 1.0, 7.0, 1e9], x.size)).tolist()
    special = [0.0, -0.0, 5e-324, -1e-310, 1.0, math.inf, -math.inf, math.nan, 1e308]
    xs += [a for a in special for _ in special]
    ys += [b for _ in special for b in special]
    got = [compiled_mod.pyhypot(x, y) for x, y in zip(xs, ys, strict=True)]
    want = [math.hypot(x, y) for x, y in zip(xs, ys, strict=True)]
    assert [g for g in got if g == g] == [w for w in want if w == w]
    assert [g != g for g in got] == [w != w for w in want]


@needs_numba
@pytest.mark.parametrize("which, seed", [("c", 0), ("c", 5), ("b", 4), ("b", 9)])
def test_the_compiled_loop_makes_the_python_loops_ticks(which: str, seed: int, request) -> None:
    """Tick by tick at full precision: every robot's state, the options ended and the reports
    of a noisy rollout, the compiled loop making most of the ticks."""
    plant = request.getfixturevalue(f"plant_{which}")
    stats: dict = {}
    fast = _trace(plant, seed, compiled=True, stats=stats)
    assert stats["ticks"] > 0.5 * len(fast), stats
    plain = _trace(plant, seed)
    assert len(fast) == len(plain)
    for k, (a, b) in enumerate(zip(fast, plain, strict=True)):
        assert a == b, f"tick {k}: the compiled loop and the Python one part"


@needs_numba
def test_whole_missions_compiled_report_as_the_python_loop(plant_b) -> None:
    """run_routes to the end (the compiled loop runs many ticks a call): the same report."""
    routes = {"robot_0": ["p1", "p2", "depot", "p3"], "robot_1": ["p3", "depot", "p4"],
              "robot_2": ["p4", "depot"]}
    for seed in (0, 2):
        got = mission_mod.run_routes(plant_b.world, plant_b.fleet, plant_b.option_paths,
                                     routes, seed=seed, compiled=True)
        want = mission_mod.run_routes(plant_b.world, plant_b.fleet, plant_b.option_paths,
                                      routes, seed=seed, compiled=False)
        got.pop("wall_time_s"), want.pop("wall_time_s")
        assert got == want


@needs_numba
def test_kept_bodies_step_alike_compiled(plant_b) -> None:
    """Episodes in one kept plant, the compiled loop against the Python one."""
    runs = [(2, 900), (4, 300), (7, 600)]
    got, want = [], []
    for compiled, out in ((True, got), (False, want)):
        with PlantSim(plant_b.world, visual_shapes=False) as sim:
            for seed, ticks in runs:
                out.append(_trace(plant_b, seed, ticks, sim=sim, compiled=compiled))
    assert got == want


@needs_numba
def test_env_episodes_compiled_and_plain_alike(plant_b, monkeypatch) -> None:
    """The env's episodes (compiled by default) against the Python loop asked for by the
    environment variable."""
    fast = _env_trace(plant_b, 5, 60)
    monkeypatch.setenv(compiled_mod.PLAIN_LOOP_ENV, "1")
    env = env_mod.PatrolEnv(plant_b)
    try:
        env.reset(seed=0)
        assert env.ms.compiled is None
    finally:
        env.close()
    assert _env_trace(plant_b, 5, 60) == fast


@needs_numba
def test_a_client_out_of_reach_leaves_the_ticks_to_python(plant_c, monkeypatch) -> None:
    """Where the C API's handle cannot be found, a mission runs its Python loop (the same
    ticks) and says why; one that asked for the compiled loop gets the error."""
    def refuse(client: int, body: int) -> int:
        raise RuntimeError("no handle for this client")

    monkeypatch.setattr(compiled_mod.bullet, "client_handle", refuse)
    stats: dict = {}
    assert _trace(plant_c, 1, 300, compiled=None, stats=stats) == _trace(plant_c, 1, 300)
    assert stats["ticks"] == 0
    ms = MissionSim(plant_c.world, plant_c.fleet, plant_c.option_paths, compiled=True)
    try:
        ms.start_option("robot_0", "p1")
        with pytest.raises(RuntimeError, match="no handle"):
            ms.run_until_decision()
    finally:
        ms.close()


@needs_numba
def test_whole_env_episodes_compiled_and_plain_alike(plant_b, monkeypatch) -> None:
    """Whole episodes of random allowed actions on Map B (robots wait for each other, brake
    and are released in the compiled loop's ticks, options end done in others): the
    compiled loop's trace and the Python loop's are the same."""
    fast = _env_trace(plant_b, 0, 400, brakes=True)
    monkeypatch.setenv(compiled_mod.PLAIN_LOOP_ENV, "1")
    assert _env_trace(plant_b, 0, 400, brakes=True) == fast


def test_the_compiled_loops_copies_of_the_plants_constants() -> None:
    """The settling steps, the hold's stopped speed, the rolling resistance's smoothing and a
    braked body's sleep threshold, as PlantSim has them."""
    import inspect

    stopped = inspect.signature(PlantSim.hold).parameters["stopped_radps"].default
    assert (compiled_mod.SETTLE_STEPS, compiled_mod.STOPPED_RADPS,
            compiled_mod.ROLLING_SMOOTH_RADPS, compiled_mod.BRAKED_SLEEP) == (
        physics_mod._SETTLE_STEPS, stopped, physics_mod._ROLLING_SMOOTH_RADPS,
        physics_mod.BRAKED_SLEEP_THRESHOLD)
