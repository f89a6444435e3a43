"""Robot types and fleets: the physical and electrical parameters of each kind of robot.

A fleet file (YAML) names robot types; a fleet is an ordered list of types, one per robot
(``runner,runner,scutum``). Every number carries its unit in its name and is validated on
construction; the URDF a type names must exist and agree with the type's mass and wheels.
Pure module: no engine imports (the URDF is read as XML).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from amarl_sim.models.noise import RobotNoise, parse_noise
from amarl_sim.util.errors import ConfigError
from amarl_sim.util.yamlfile import read_yaml

GRAVITY = 9.81  # m/s^2


@dataclass(frozen=True)
class RobotType:
    """One kind of differential-drive robot.

    Args:
        name: the type's name (``runner``, ``scutum``).
        urdf: path of its URDF (chassis, two revolute wheel joints, casters).
        mass_kg: total mass; must match the URDF's links within 1%.
        wheel_radius_m: driven wheel radius; must match the URDF.
        wheel_separation_m: distance between the wheel centres; must match the URDF.
        footprint_radius_m: radius of the circle that contains the robot, for planning.
        max_speed_mps: top cruise speed the controller commands.
        max_wheel_torque_nm: motor torque limit per wheel.
        rolling_friction_m: rolling-resistance arm of the wheels (torque = arm x normal load),
            so a heavier robot needs more torque to roll.
        wheel_joint_damping_nms: drivetrain viscous loss per wheel joint.
        battery_capacity_wh: usable battery energy.
        motor_efficiency: electrical-to-mechanical efficiency of the drive, in (0, 1].
        idle_power_w: electrical draw of computers and sensors whenever the robot is on.
        inspection_power_w: extra draw while inspecting at a patrol point.
        shielding_factor: fraction of the ambient dose rate that reaches the electronics.
        damage_dose_gy: accumulated dose at which the robot counts as damaged (risk 1.0).
        noise: the type's disturbances (:mod:`amarl_sim.models.noise`); the defaults when the
            fleet file gives none.
    """

    name: str
    urdf: str
    mass_kg: float
    wheel_radius_m: float
    wheel_separation_m: float
    footprint_radius_m: float
    max_speed_mps: float
    max_wheel_torque_nm: float
    rolling_friction_m: float
    wheel_joint_damping_nms: float
    battery_capacity_wh: float
    motor_efficiency: float
    idle_power_w: float
    inspection_power_w: float
    shielding_factor: float
    damage_dose_gy: float
    noise: RobotNoise = field(default_factory=RobotNoise)

    @property
    def max_wheel_speed_radps(self) -> float:
        return self.max_speed_mps / self.wheel_radius_m

    @property
    def capacity_j(self) -> float:
        return self.battery_capacity_wh * 3600.0

    @property
    def wheel_rolling_torque_nm(self) -> float:
        """Rolling resistance of one wheel while it turns: the arm x its load, half the weight
        (the free-rolling casters carry next to none)."""
        return self.rolling_friction_m * self.mass_kg * GRAVITY / 2.0


#: (field, lower bound, lower bound open?, upper bound)
_RANGES: dict[str, tuple[float, bool, float]] = {
    "mass_kg": (0.0, True, 1000.0),
    "wheel_radius_m": (0.0, True, 1.0),
    "wheel_separation_m": (0.0, True, 3.0),
    "footprint_radius_m": (0.05, False, 3.0),
    "max_speed_mps": (0.0, True, 5.0),
    "max_wheel_torque_nm": (0.0, True, 1000.0),
    "rolling_friction_m": (0.0, False, 0.5),
    "wheel_joint_damping_nms": (0.0, False, 10.0),
    "battery_capacity_wh": (0.0, True, 1e5),
    "motor_efficiency": (0.0, True, 1.0),
    "idle_power_w": (0.0, False, 1e4),
    "inspection_power_w": (0.0, False, 1e4),
    "shielding_factor": (0.0, True, 1.0),
    "damage_dose_gy": (0.0, True, 1e6),
}
_TYPE_FIELDS = {f.name for f in fields(RobotType)} - {"name"}
_OPTIONAL_FIELDS = {"noise"}
#: A robot type's name: it appears in ``--fleet runner,scutum`` lists and in table keys.
_TYPE_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_-]{0,31}")


@dataclass(frozen=True)
class Fleet:
    """An ordered team: robot ids ``robot_0 ...`` mapped to their types."""

    types: tuple[RobotType, ...]
    source_file: str

    @property
    def robot_ids(self) -> tuple[str, ...]:
        return tuple(f"robot_{i}" for i in range(len(self.types)))

    def type_of(self, robot_id: str) -> RobotType:
        return self.types[self.robot_ids.index(robot_id)]

    @property
    def spec(self) -> str:
        """The fleet as the CLI writes it: ``runner,runner,scutum``."""
        return ",".join(t.name for t in self.types)

    @property
    def hash(self) -> str:
        data = [asdict(t) | {"urdf": Path(t.urdf).name} for t in self.types]
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def load_robot_types(path: str | Path) -> dict[str, RobotType]:
    """Read and validate every robot type of a fleet file.

    Raises:
        ConfigError: naming the file and field and what would fix it.
    """
    path = Path(path)
    src = str(path)
    raw = read_yaml(path, "fleet")
    if not isinstance(raw, dict) or set(raw) != {"robot_types"}:
        got = "an empty file" if raw is None else (
            f"fields {', '.join(sorted(map(str, raw)))}" if isinstance(raw, dict) else "no mapping"
        )
        raise ConfigError(src, "(top level)", f"expected exactly one field, robot_types; got {got}",
                          "see docs/worlds.md, Fleet file")
    specs = raw["robot_types"]
    if specs is not None and not isinstance(specs, dict):
        raise ConfigError(src, "robot_types", "expected a mapping from type names to parameters",
                          "e.g. robot_types: {runner: {urdf: runner.urdf, ...}}")
    types = {}
    for name, spec in (specs or {}).items():
        if not isinstance(name, str) or not _TYPE_NAME.fullmatch(name):
            raise ConfigError(
                src, f"robot_types.{name}", "not a usable robot type name",
                "use up to 32 letters, digits, _ and -, starting with a letter",
            )
        types[name] = _parse_type(name, spec, path)
    if not types:
        raise ConfigError(src, "robot_types", "no robot types defined")
    return types


def _finite(v: int | float) -> bool:
    try:
        return math.isfinite(v)
    except OverflowError:  # an integer too large for a float
        return False


def _parse_type(name: str, spec: Any, path: Path) -> RobotType:
    src = str(path)
    base = f"robot_types.{name}"
    if not isinstance(spec, dict):
        raise ConfigError(src, base, "expected a mapping of parameters")
    unknown = sorted(str(k) for k in set(spec) - _TYPE_FIELDS)
    if unknown:
        raise ConfigError(
            src,
            f"{base}.{unknown[0]}",
            "unknown field",
            f"use one of: {', '.join(sorted(_TYPE_FIELDS))}",
        )
    missing = sorted(_TYPE_FIELDS - _OPTIONAL_FIELDS - set(spec))
    if missing:
        raise ConfigError(src, f"{base}.{missing[0]}", "missing required field",
                          f"add {missing[0]}: <value> (the bundled fleets/default.yaml has every "
                          "field)")
    values: dict[str, Any] = {"name": name}
    for fname, (lo, lo_open, hi) in _RANGES.items():
        v = spec[fname]
        if isinstance(v, bool) or not isinstance(v, int | float) or not _finite(v):
            raise ConfigError(src, f"{base}.{fname}", f"expected a finite number, got {v!r}"[:120],
                              f"give a number, {'>' if lo_open else '>='} {lo} and <= {hi}")
        if v < lo or (lo_open and v == lo) or v > hi:
            op = ">" if lo_open else ">="
            raise ConfigError(
                src, f"{base}.{fname}", f"{v} is out of range", f"use {op} {lo} and <= {hi}"
            )
        values[fname] = float(v)
    if not isinstance(spec["urdf"], str) or not spec["urdf"].strip():
        raise ConfigError(
            src, f"{base}.urdf", f"expected the URDF's file name, got {spec['urdf']!r}"
        )
    urdf = Path(spec["urdf"])
    if not urdf.is_absolute():
        urdf = path.parent / urdf
        if not urdf.exists():
            from amarl_sim import assets  # bundled URDFs are found by name from any fleet file

            bundled = assets.urdf_path(urdf.name, must_exist=False)
            urdf = bundled if bundled.exists() else urdf
    if not urdf.is_file():
        raise ConfigError(
            src, f"{base}.urdf", f"URDF {spec['urdf']!r} not found (looked for {urdf})",
            "give a path relative to the fleet file or the name of a bundled URDF",
        )
    values["urdf"] = str(urdf)
    values["noise"] = parse_noise(RobotNoise, spec.get("noise"), src, f"{base}.noise")
    robot = RobotType(**values)
    _check_urdf(robot, src, base)
    return robot


def urdf_facts(urdf_path: str | Path) -> dict[str, float]:
    """Total mass, wheel radius and wheel separation read from a URDF."""
    root = ET.parse(urdf_path).getroot()
    mass = sum(float(m.get("value")) for m in root.iter("mass"))
    links = {ln.get("name"): ln for ln in root.iter("link")}
    joints = {j.get("name"): j for j in root.iter("joint")}
    out = {"mass_kg": mass}
    ys = []
    for side in ("left", "right"):
        joint = joints.get(f"{side}_wheel_joint")
        if joint is None or joint.get("type") not in ("continuous", "revolute"):
            raise ValueError(f"{urdf_path}: needs a revolute joint named {side}_wheel_joint")
        child = joint.find("child").get("link")
        geom = links[child].find("visual/geometry/cylinder")
        if geom is None:
            raise ValueError(f"{urdf_path}: link {child} needs a cylinder visual")
        out["wheel_radius_m"] = float(geom.get("radius"))
        ys.append(float(joint.find("origin").get("xyz").split()[1]))
    out["wheel_separation_m"] = abs(ys[0] - ys[1])
    return out


def urdf_reach_m(urdf_path: str | Path) -> float:
    """How far the URDF's collision shapes reach from the base's vertical axis, in the plane:
    over every link (placed by its joints' origins) every box (its half-diagonal over its two
    largest sides, whatever its rotation), sphere and cylinder (the larger of its radius and
    half its length). What a footprint circle must hold."""
    root = ET.parse(urdf_path).getroot()
    offset = {}  # link -> (x, y) of its frame in the base's

    def xy(element) -> tuple[float, float]:
        origin = element.find("origin") if element is not None else None
        if origin is None or origin.get("xyz") is None:
            return 0.0, 0.0
        x, y, *_ = (float(v) for v in origin.get("xyz").split())
        return x, y

    joints = [(j.find("parent").get("link"), j.find("child").get("link"), xy(j))
              for j in root.iter("joint")]
    children = {child for _, child, _ in joints}
    for link in root.iter("link"):
        if link.get("name") not in children:
            offset[link.get("name")] = (0.0, 0.0)  # the base
    for _ in joints:  # chains are short: settle them by repetition
        for parent, child, (dx, dy) in joints:
            if parent in offset:
                offset[child] = (offset[parent][0] + dx, offset[parent][1] + dy)
    reach = 0.0
    for link in root.iter("link"):
        bx, by = offset.get(link.get("name"), (0.0, 0.0))
        for col in link.findall("collision"):
            cx, cy = xy(col)
            geom = col.find("geometry")
            if geom is None or len(geom) == 0:
                continue
            shape = geom[0]
            if shape.tag == "box":
                a, b = sorted(float(v) for v in shape.get("size").split())[1:]
                extent = math.hypot(a / 2, b / 2)
            elif shape.tag == "sphere":
                extent = float(shape.get("radius"))
            elif shape.tag == "cylinder":
                extent = max(float(shape.get("radius")), float(shape.get("length")) / 2)
            else:
                continue  # a mesh: not measured here
            reach = max(reach, math.hypot(bx + cx, by + cy) + extent)
    return reach


def _check_urdf(robot: RobotType, src: str, base: str) -> None:
    try:
        facts = urdf_facts(robot.urdf)
    except (ET.ParseError, ValueError, AttributeError, KeyError, TypeError, IndexError) as exc:
        raise ConfigError(src, f"{base}.urdf", f"unusable URDF: {exc}") from None
    except OSError as exc:
        raise ConfigError(src, f"{base}.urdf", f"cannot read the URDF: {exc.strerror}") from None
    for key, value in facts.items():
        declared = getattr(robot, key)
        if abs(value - declared) > 0.01 * max(abs(value), 1e-9):
            raise ConfigError(
                src, f"{base}.{key}",
                f"{declared} disagrees with the URDF ({value:.4g} in {Path(robot.urdf).name})",
                "make the fleet file and the URDF agree",
            )
    reach = urdf_reach_m(robot.urdf)
    if robot.footprint_radius_m < reach - 1e-3:
        raise ConfigError(
            src, f"{base}.footprint_radius_m",
            f"{robot.footprint_radius_m:g} m is less than the {reach:.3f} m the collision shapes "
            f"of {Path(robot.urdf).name} reach from its centre: paths planned with it would "
            "bring the robot into the walls",
            f"use at least {math.ceil(reach * 100) / 100:g}",
        )


def make_fleet(spec: str | list[str], types: dict[str, RobotType], source: str) -> Fleet:
    """Build a fleet from ``"runner,runner,scutum"`` (or a list of type names)."""
    names = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else list(spec)
    if not names or any(not n for n in names):
        raise ConfigError(source, "fleet", f"empty robot type in {spec!r}", "e.g. runner,runner")
    for n in names:
        if n not in types:
            raise ConfigError(
                source, "fleet", f"unknown robot type {n!r}", f"use one of: {', '.join(types)}"
            )
    return Fleet(tuple(types[n] for n in names), source)
