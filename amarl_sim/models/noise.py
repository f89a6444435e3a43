"""The plant's disturbances: what varies from mission to mission and from moment to moment.

A real plant is not the same twice. Each model below has one parameter (or two) with its unit
in its name, a default (the value every bundled world and fleet file also spells out), and a
stated physical reason. Relative spreads are standard deviations of a factor ``1 + s z`` with
``z`` standard normal, cut at three standard deviations so that every factor stays physical
(a spread is at most 0.3, so a factor stays above 0.1).

Per mission (drawn when a mission starts):

- ``WorldNoise.source_strength_spread``: each source's dose rate is its nominal strength times
  its factor for the mission: the output of a leaking loop or pump varies with the plant's
  operation.
- ``RobotNoise.rolling_resistance_spread``: each robot's rolling-resistance arm times its
  factor: floor dust, tyre wear and pressure.
- ``RobotNoise.battery_capacity_spread``: each robot's usable battery capacity times its
  factor: state of health, temperature and charge at undocking. Battery percentages are of the
  mission's capacity, as a battery management system reports them.
- ``RobotNoise.start_pose_jitter_m`` / ``start_yaw_jitter_rad``: where a robot stands in its
  dock slot (docking precision; standard deviations).

Per inspection and per control step:

- ``WorldNoise.inspection_time_spread``: each inspection lasts ``inspection_s`` times a
  factor: sensors settle, readings are repeated.
- ``RobotNoise.wheel_speed_noise``: in each control period each wheel turns at its command
  times a factor: the motor's velocity loop tracks its set point within a few per cent.
- ``RobotNoise.localisation_noise_m`` / ``localisation_noise_rad``: the pose the controller
  sees (path following and traffic rules) is the true pose plus an error that is a first-order
  Gauss-Markov process: stationary standard deviation as given, correlation time
  ``localisation_time_constant_s`` (a scan-matching localiser drifts slowly, it does not jump).
  Dose and energy come from the true motion.

Randomness: one seed drives every model, through ``numpy.random.Generator`` streams derived
from it and the stream's fixed id (``stream``): a model added later does not change the
numbers the others draw. Pure module: no engine imports.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

# numpy 2 loads numpy.random at the first ``np.random`` that runs; its compiled modules then
# register types with collections.abc and drop any exception raised meanwhile, a Ctrl-C
# included. Loaded with this module, that happens before a command starts its work.
import numpy.random  # noqa: F401

from amarl_sim.util.errors import ConfigError

#: Factors are cut at this many standard deviations.
TRUNCATE_SIGMA = 3.0
#: The largest relative spread a model accepts (a factor then stays above 0.1).
MAX_SPREAD = 0.3

#: Fixed ids of the random streams: (seed, id[, robot index]) seeds each one.
STREAMS = {
    "sources": 1,
    "inspection": 2,
    "rolling": 3,
    "capacity": 4,
    "start_pose": 5,
    "wheel_speed": 6,
    "localisation": 7,
}


@dataclass(frozen=True)
class WorldNoise:
    """Disturbances of the plant itself (a world file's ``noise:`` section).

    Args:
        source_strength_spread: relative spread of each source's strength, per mission.
        inspection_time_spread: relative spread of each inspection's duration.
    """

    source_strength_spread: float = 0.05
    inspection_time_spread: float = 0.1

    @classmethod
    def none(cls) -> WorldNoise:
        """No disturbance: the deterministic plant."""
        return cls(0.0, 0.0)


@dataclass(frozen=True)
class RobotNoise:
    """Disturbances of one robot type (a fleet file type's ``noise:`` mapping).

    Args:
        rolling_resistance_spread: relative spread of the rolling-resistance arm, per mission.
        battery_capacity_spread: relative spread of the usable capacity, per mission.
        wheel_speed_noise: relative spread of each wheel's speed about its command, per
            control period.
        localisation_noise_m: standard deviation of the position the controller sees.
        localisation_noise_rad: standard deviation of the heading the controller sees.
        localisation_time_constant_s: correlation time of the localisation error.
        start_pose_jitter_m: standard deviation of the start position in the dock slot.
        start_yaw_jitter_rad: standard deviation of the start heading.
    """

    rolling_resistance_spread: float = 0.1
    battery_capacity_spread: float = 0.02
    wheel_speed_noise: float = 0.02
    localisation_noise_m: float = 0.03
    localisation_noise_rad: float = 0.02
    localisation_time_constant_s: float = 2.0
    start_pose_jitter_m: float = 0.05
    start_yaw_jitter_rad: float = 0.05

    @classmethod
    def none(cls) -> RobotNoise:
        """No disturbance: the deterministic plant."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0)


#: Field -> (lower bound, upper bound); a relative spread is at most MAX_SPREAD.
_RANGES: dict[str, tuple[float, float]] = {
    "source_strength_spread": (0.0, MAX_SPREAD),
    "inspection_time_spread": (0.0, MAX_SPREAD),
    "rolling_resistance_spread": (0.0, MAX_SPREAD),
    "battery_capacity_spread": (0.0, MAX_SPREAD),
    "wheel_speed_noise": (0.0, MAX_SPREAD),
    "localisation_noise_m": (0.0, 0.5),
    "localisation_noise_rad": (0.0, 0.5),
    "localisation_time_constant_s": (0.01, 600.0),
    "start_pose_jitter_m": (0.0, 0.3),
    "start_yaw_jitter_rad": (0.0, 1.0),
}


def parse_noise(cls: type, raw: Any, source: str, path: str) -> Any:
    """A ``WorldNoise`` or ``RobotNoise`` from a parsed YAML mapping (missing fields default).

    Raises:
        ConfigError: not a mapping, an unknown field, or a value out of range.
    """
    if raw is None:
        return cls()
    if not isinstance(raw, Mapping):
        raise ConfigError(source, path, f"expected a mapping of noise parameters, got {raw!r}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(map(str, raw)) - known)
    if unknown:
        raise ConfigError(
            source, f"{path}.{unknown[0]}", "unknown noise parameter",
            f"use one of: {', '.join(sorted(known))} (docs/physics.md, 'Noise')",
        )
    values = {}
    for name, value in raw.items():
        lo, hi = _RANGES[name]
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            raise ConfigError(source, f"{path}.{name}", f"expected a finite number, got {value!r}")
        if not lo <= value <= hi:
            raise ConfigError(
                source, f"{path}.{name}", f"{value} is out of range", f"use {lo} to {hi}"
            )
        values[str(name)] = float(value)
    return cls(**values)


def stream(seed: int, name: str, index: int = 0) -> np.random.Generator:
    """The random stream ``name`` (a key of ``STREAMS``) of one seed, for robot ``index``."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, STREAMS[name], index])


def factor(rng: np.random.Generator, spread: float) -> float:
    """A factor ``1 + spread z``, z standard normal cut at ``TRUNCATE_SIGMA``."""
    if spread <= 0.0:
        return 1.0
    z = float(rng.standard_normal())
    return 1.0 + spread * max(-TRUNCATE_SIGMA, min(TRUNCATE_SIGMA, z))


class NormalBuffer:
    """Standard normal numbers drawn in blocks (a draw per call costs more than the rest of a
    control step's noise)."""

    def __init__(self, rng: np.random.Generator, block: int = 2048) -> None:
        self._rng = rng
        self._block = block
        self._values: list[float] = []
        self._i = 0

    def next(self) -> float:
        if self._i >= len(self._values):
            self._values = self._rng.standard_normal(self._block).tolist()
            self._i = 0
        value = self._values[self._i]
        self._i += 1
        return value

    def top_up(self, least: int) -> None:
        """Draw the next block now where fewer than ``least`` numbers are left (after the
        ones left): the numbers to come are the same, drawn earlier (the compiled loop,
        amarl_sim/sim/compiled.py, reads the block but cannot draw)."""
        if len(self._values) - self._i < least:
            self._values = self._values[self._i:] + self._rng.standard_normal(self._block).tolist()
            self._i = 0

    def next2(self) -> tuple[float, float]:
        """The next two numbers, as two calls of :meth:`next` return them."""
        i, values = self._i, self._values
        if i + 2 <= len(values):
            self._i = i + 2
            return values[i], values[i + 1]
        return self.next(), self.next()

    def next3(self) -> tuple[float, float, float]:
        """The next three numbers, as three calls of :meth:`next` return them."""
        i, values = self._i, self._values
        if i + 3 <= len(values):
            self._i = i + 3
            return values[i], values[i + 1], values[i + 2]
        return self.next(), self.next(), self.next()


class Localisation:
    """The controller's pose error of one robot: a first-order Gauss-Markov process per axis.

    Args:
        noise: the robot type's noise parameters.
        dt_s: the control period.
        rng: its random stream.
    """

    def __init__(self, noise: RobotNoise, dt_s: float, rng: np.random.Generator) -> None:
        self._sd = (noise.localisation_noise_m, noise.localisation_noise_m,
                    noise.localisation_noise_rad)
        self._a = math.exp(-dt_s / noise.localisation_time_constant_s)
        self._b = math.sqrt(1.0 - self._a * self._a)
        self._z = NormalBuffer(rng)
        # Start in the stationary distribution, so the error does not grow in at the start.
        self._e = [sd * self._z.next() for sd in self._sd]
        self.active = any(sd > 0.0 for sd in self._sd)

    def seen(self, x: float, y: float, yaw: float) -> tuple[float, float, float]:
        """Advance one control period and return the pose the controller sees."""
        a, b, e = self._a, self._b, self._e
        sx, sy, syaw = self._sd
        zx, zy, zyaw = self._z.next3()
        ex = e[0] = a * e[0] + b * sx * zx
        ey = e[1] = a * e[1] + b * sy * zy
        eyaw = e[2] = a * e[2] + b * syaw * zyaw
        return x + ex, y + ey, yaw + eyaw


@dataclass(frozen=True)
class MissionDraw:
    """What the plant drew for one mission (recorded in reports).

    Args:
        source_factors: source name -> its strength factor.
        rolling_factors: robot id -> its rolling-resistance factor.
        capacity_factors: robot id -> its battery-capacity factor.
    """

    source_factors: Mapping[str, float]
    rolling_factors: Mapping[str, float]
    capacity_factors: Mapping[str, float]

    def to_dict(self) -> dict[str, dict[str, float]]:
        return {
            "source_factors": {k: round(v, 6) for k, v in self.source_factors.items()},
            "rolling_factors": {k: round(v, 6) for k, v in self.rolling_factors.items()},
            "capacity_factors": {k: round(v, 6) for k, v in self.capacity_factors.items()},
        }


def draw_mission(
    seed: int, world_noise: WorldNoise, source_names: tuple[str, ...],
    robots: tuple[tuple[str, RobotNoise], ...],
) -> MissionDraw:
    """The per-mission factors of one seed (see the module docstring).

    Args:
        seed: the mission's seed.
        world_noise: the plant's noise parameters.
        source_names: the world's sources, in file order.
        robots: ``(robot id, its type's noise)`` in fleet order.
    """
    src = stream(seed, "sources")
    sources = {n: factor(src, world_noise.source_strength_spread) for n in source_names}
    rolling, capacity = {}, {}
    for i, (rid, noise) in enumerate(robots):
        rolling[rid] = factor(stream(seed, "rolling", i), noise.rolling_resistance_spread)
        capacity[rid] = factor(stream(seed, "capacity", i), noise.battery_capacity_spread)
    return MissionDraw(sources, rolling, capacity)


def noise_record(world_noise: WorldNoise, robot_noise: Mapping[str, RobotNoise]) -> dict:
    """The noise parameters as plain data (for cache keys and provenance)."""
    return {"world": asdict(world_noise), "types": {k: asdict(v) for k, v in robot_noise.items()}}
