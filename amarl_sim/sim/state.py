"""The mission's record of each robot: its phase, its executed options, its live state.

Shared by the mission loop (:mod:`amarl_sim.sim.mission`) and the traffic rules
(:mod:`amarl_sim.sim.traffic`), which read and steer the same robots.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from amarl_sim.geometry import Point
from amarl_sim.models.battery import Battery
from amarl_sim.models.noise import Localisation, NormalBuffer
from amarl_sim.models.radiation import DoseMeter
from amarl_sim.sim.controller import PurePursuit
from amarl_sim.world import DEPOT


class Phase(StrEnum):
    """What a robot is doing: waiting for an option, driving to its target, inspecting (or
    waiting at the depot), or out of the mission."""

    IDLE = "idle"
    TRAVEL = "travel"
    INSPECT = "inspect"
    FAILED = "failed"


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
class MissionRobot:
    """What the mission knows of one robot: its phase, option, battery, dose, traffic mode and
    noise streams (read by the traffic rules, :mod:`amarl_sim.sim.traffic`)."""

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
    best_left_m: float = float("inf")  # the least straight distance to its target so far
    progress_t: float = 0.0  # when it last came 0.5 m closer to its target
    failure: str = ""
    options: list[OptionRecord] = field(default_factory=list)
    wheel_noise: float = 0.0  # relative spread of the wheel speeds about their command
    wheel_z: NormalBuffer | None = None
    localisation: Localisation | None = None  # the controller's pose error
    inspection_rng: np.random.Generator | None = None
    #: The factor of the robot's next inspection time, drawn ahead of its arrival by the
    #: compiled loop (amarl_sim/sim/compiled.py), which cannot draw: the same k-th draw of
    #: ``inspection_rng`` for the k-th inspection. None: not drawn yet.
    next_dwell_factor: float | None = None
