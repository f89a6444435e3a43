"""Policy files: a training run's final greedy policy, to play back (``amarl play``) or to ship.

A policy file is one JSON object (the format, field by field: docs/learning.md, "Policy
files"). It names what it was trained on, world and fleet with their content hashes, and
carries everything a greedy player needs: the method, the allocation (AMARL) and, for
``amarl-shield``, the abstraction table the shield decides on; the learner, its resolved
settings and its state (``state_dict()``: the tables that ``greedy`` reads); the observation
entries the learner's states are made of. ``amarl train`` writes ``policy.json`` into its run
folder; :func:`export` makes one from any finished run folder, also from runs made before the
policy files existed.

Reading (:func:`read`) refuses, with a :class:`~amarl_sim.util.errors.ConfigError` naming the file
and field, anything but this program's format and version; :func:`check_plant` refuses a world
or fleet whose hash differs from the policy's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from amarl_sim.env import OBSERVATION_VERSION, observation_names
from amarl_sim.experiments.checks import read_json_file
from amarl_sim.experiments.methods import METHODS, Method
from amarl_sim.fleet import Fleet
from amarl_sim.learners import LEARNERS, DeepPolicy, Learner, make_learner
from amarl_sim.synthesis.checks import check_allocation_table, table_beside
from amarl_sim.util.cachefile import write_text_atomic
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import World

if TYPE_CHECKING:
    from amarl_sim.plant import PlantFiles

#: The ``format`` field of every policy file.
FORMAT = "amarl_sim.policy"
#: The layout version this program writes and reads; bumped when the layout changes.
FORMAT_VERSION = 1
#: The fix a policy file that cannot be read is given.
REEXPORT = "export it again from its run folder with this program (amarl export RUN_DIR --out FILE)"
#: The fix of a learner this process has not registered (one from outside the package).
_REGISTER = ("register it first (amarl_sim.learners.register_learner, in the process that "
             "reads it; for amarl, a plugin: docs/learners.md)")
#: The fields every policy file has, with their JSON types.
_FIELDS: tuple[tuple[tuple[str, ...], type], ...] = (
    (("world", "name"), str), (("world", "source"), str), (("world", "hash"), str),
    (("world", "visits_per_point"), int), (("fleet", "spec"), str), (("fleet", "hash"), str),
    (("fleet", "robots"), list), (("method",), str), (("learner", "name"), str),
    (("learner", "config"), dict), (("learner", "state"), dict),
    (("observation", "names"), list), (("actions",), list), (("training",), dict),
)


@dataclass(frozen=True)
class Policy:
    """A policy file as read and checked (:func:`read`); ``data`` is the whole object."""

    path: str
    data: dict[str, Any]

    @property
    def world(self) -> str:
        """The world as training named it: a bundled name or a world file."""
        return self.data["world"]["source"]

    @property
    def fleet(self) -> str:
        return self.data["fleet"]["spec"]

    @property
    def fleet_file(self) -> str | None:
        return self.data["fleet"].get("fleet_file")

    @property
    def method(self) -> Method:
        return Method(self.data["method"])

    @property
    def learner_name(self) -> str:
        return self.data["learner"]["name"]

    @property
    def observation(self) -> tuple[str, ...]:
        """The observation entries, in order, that the learner's per-robot states are made of."""
        return tuple(self.data["observation"]["names"])

    @property
    def allocation(self) -> dict[str, Any] | None:
        return self.data.get("allocation")

    @property
    def abstraction(self) -> dict[str, Any] | None:
        return (self.data.get("shield") or {}).get("abstraction")

    def quotas(self) -> dict[str, dict[str, int]] | None:
        """AMARL's share of the visits per robot (point -> visits), ``None`` for RL."""
        if self.allocation is None:
            return None
        visits = int(self.data["world"]["visits_per_point"])
        return {
            r["robot_id"]: {p: int(r.get("visits", {}).get(p, visits)) for p in r["points"]}
            for r in self.allocation["robots"]
        }

    def learner(self) -> Learner | DeepPolicy:
        """The trained learner, restored from its state (its ``greedy`` is the policy); a
        learner whose extra is not installed (a deep one's, ``[marl]``) is refused by name."""
        lrn = self.data["learner"]
        LEARNERS[lrn["name"]].require_installed(self.path)
        learner = make_learner(lrn["name"], self.data["fleet"]["robots"],
                               len(self.data["actions"]), lrn["config"])
        try:
            learner.load_state_dict(lrn["state"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(self.path, "learner.state", f"not a state of {lrn['name']}: {exc}",
                              REEXPORT) from None
        return learner


def build(run_dir: str | Path, files: PlantFiles | None = None) -> dict[str, Any]:
    """The policy of a finished run folder (``amarl train``'s), as a JSON-ready dict.

    The world and fleet hashes are the allocation's provenance where the run has one (the
    plant it was trained on); an RL run records none, so they are those of the world and
    fleet files as they are now.

    Args:
        run_dir: the run folder.
        files: the run's world and fleet as the run read them (``amarl train`` exporting the
            run it just made); ``None``: read from where the run's config names them.

    Raises:
        ConfigError: a folder that is not a finished run, or whose files are damaged.
    """
    from amarl_sim import assets
    from amarl_sim.fleet import load_robot_types, make_fleet
    from amarl_sim.world import load_world

    run = Path(run_dir)
    if not (run / "config.json").is_file():
        raise ConfigError(str(run), "config.json", "not a training run folder (no config.json)",
                          "give the folder amarl train wrote")
    cfg = read_json_file(run / "config.json", "run config")
    state_file = run / "learner_state.json"
    if not state_file.is_file():
        raise ConfigError(str(state_file), "(file)", "the run has not finished: its learner state "
                          "is written when its last episode is done",
                          "resume it with the same amarl train command")
    state = read_json_file(state_file, "learner state")
    learner_cfg = read_json_file(run / "learner_config.json", "learner settings")
    checkpoint = read_json_file(run / "checkpoint.json", "checkpoint")
    try:
        method, learner_name = str(cfg["method"]), str(cfg["learner"])
        world_source, fleet_spec = str(cfg["world"]), str(cfg["fleet"])
        fleet_file = cfg.get("fleet_file")
        if method not in METHODS:
            raise ValueError(f"method {method!r}")
        method = Method(method)
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(str(run / "config.json"), "(top level)", f"not a run config: {exc}",
                          "give the folder amarl train wrote") from None
    if learner_name not in LEARNERS:  # one registered from outside, not in this process
        raise ConfigError(str(run / "config.json"), "learner", f"unknown learner "
                          f"{learner_name!r}; this program has {', '.join(LEARNERS)}",
                          _REGISTER)
    # A world or fleet file given by a relative path was relative to where training ran.
    world_file = None if world_source.upper() in assets.WORLDS else _found(run, cfg, world_source)
    fleet_found = _found(run, cfg, fleet_file) if fleet_file else None
    if files is not None:
        world, fleet = files.world, files.fleet
    else:
        world = load_world(assets.world_path(str(world_file or world_source)),
                           check_reachability=False)
        types_file = assets.fleet_file_path(str(fleet_found or fleet_file) if fleet_file else None)
        fleet = make_fleet(fleet_spec, load_robot_types(types_file), str(types_file))
    allocation = abstraction = None
    hashes = {"world_hash": world.hash, "fleet_hash": fleet.hash}
    if method.constrained:
        allocation = read_json_file(run / "allocation.json", "allocation")
        prov = allocation.get("provenance", {}) if isinstance(allocation, dict) else {}
        hashes.update({k: prov[k] for k in hashes if isinstance(prov.get(k), str)})
    if method.shielded:
        tables = [run / "abstraction.json", run / "synthesis" / "abstraction.json"]
        if cfg.get("allocation_file"):
            tables[:0] = [table_beside(a)
                          for a in recorded_paths(run, cfg, str(cfg["allocation_file"]))]
        found = next((t for t in tables if t.is_file()), None)
        if found is None:
            raise ConfigError(str(tables[-1]), "(file)", "the shield's abstraction table is "
                              "missing", "keep abstraction.json next to allocation.json")
        check_allocation_table(found, allocation if isinstance(allocation, dict) else {},
                               run / "allocation.json")
        abstraction = read_json_file(found, "abstraction table")
    version = checkpoint.get("observation_version", 1) if isinstance(checkpoint, dict) else 1
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "world": {"name": world.name, "source": world_source, "hash": hashes["world_hash"],
                  "visits_per_point": world.mission.visits_per_point,
                  "max_risk": world.mission.max_risk,
                  "min_battery_pct": world.mission.min_battery_pct,
                  **({"file": str(world_file)} if world_file else {})},
        "fleet": {"spec": fleet.spec, "fleet_file": fleet_file, "hash": hashes["fleet_hash"],
                  "robots": list(fleet.robot_ids),
                  **({"file": str(fleet_found)} if fleet_found else {})},
        "method": method,
        "learner": {"name": learner_name, "config": learner_cfg, "state": state},
        "observation": {"version": version,
                        "names": list(observation_names(world.point_names, version))},
        "actions": list(world.locations),
        "allocation": allocation,
        "shield": {"abstraction": abstraction} if abstraction is not None else None,
        "training": {"run": run.name, "episodes": checkpoint.get("episodes_done"),
                     "seed": cfg.get("seed"), "noise": cfg.get("noise", True), "config": cfg},
    }


def _found(run: Path, cfg: dict[str, Any], recorded: str) -> Path | None:
    """The first of :func:`recorded_paths` that is a file, else the recorded relative path
    from the run folder's parents upwards (training ran in one of them, as a rule: ``--out``
    below it); absolute. None if none is."""
    tries = recorded_paths(run, cfg, recorded)
    if not Path(recorded).is_absolute():
        tries += [parent / recorded for parent in run.resolve().parents]
    return next((p.resolve() for p in tries if p.is_file()), None)


def located(policy: Policy, recorded: str | None, key: str) -> str | None:
    """A world or fleet file a policy names, where it is now: as training named it (bundled, or
    found from here), else where the export found it (``<key>.file``), else beside the policy
    file. ``key``: ``world`` or ``fleet``."""
    from amarl_sim import assets

    if recorded is None or recorded.upper() in assets.WORLDS or Path(recorded).is_file():
        return recorded
    for candidate in (policy.data.get(key, {}).get("file"), Path(policy.path).parent / recorded):
        if candidate and Path(candidate).is_file():
            return str(candidate)
    return recorded  # not found: loading it names the path as training gave it


def recorded_paths(run: Path, cfg: dict[str, Any], recorded: str) -> list[Path]:
    """Where a path a run config recorded may be now: as recorded (absolute; or relative: to
    the run folder, as the run's own copies are recorded, then to this folder), and relative to the folder training ran in, found from the run's ``out``
    (``runs/map_b/runs/B__amarl__iql__seed0`` recorded, the folder found at
    ``/data/grid/runs/map_b/runs/B__amarl__iql__seed0``: training ran in ``/data/grid``)."""
    found = [Path(recorded)] if Path(recorded).is_absolute() else [run / recorded, Path(recorded)]
    out = Path(str(cfg.get("out") or ""))
    if not Path(recorded).is_absolute() and out.parts and not out.is_absolute():
        here = run.resolve()
        tail = here.parts[len(here.parts) - len(out.parts) :]
        if len(out.parts) < len(here.parts) and tail == out.parts:
            found.append(here.parents[len(out.parts) - 1] / recorded)
    return found


def export(run_dir: str | Path, path: str | Path, files: PlantFiles | None = None) -> Path:
    """Write the policy of the finished run in ``run_dir`` to ``path`` (JSON); returns it
    (``files``: as :func:`build` takes them)."""
    from amarl_sim.util.outpaths import check_output_file

    check_output_file(str(path), "policy file", (".json",))
    data = build(run_dir, files)
    return write_text_atomic(path, json.dumps(data, separators=(",", ":")) + "\n")


def read(path: str | Path) -> Policy:
    """Read and check a policy file.

    Raises:
        ConfigError: not a policy file, another format version, or a field missing or bad.
    """
    src = str(path)
    data = read_json_file(Path(path), "policy file", "give a policy file that amarl train wrote")
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ConfigError(src, "format", f"not a policy file (format {FORMAT!r} expected)",
                          "give a policy.json written by amarl train or amarl export")
    version = data.get("format_version")
    if version != FORMAT_VERSION:
        age = "an older" if isinstance(version, int) and version < FORMAT_VERSION else "an unknown"
        raise ConfigError(src, "format_version", f"{age} format version {version!r}; this program "
                          f"reads version {FORMAT_VERSION}", REEXPORT)
    for keys, kind in _FIELDS:
        value: Any = data
        for k in keys:
            value = value.get(k) if isinstance(value, dict) else None
        if not isinstance(value, kind) or isinstance(value, bool):
            raise ConfigError(src, ".".join(keys), f"missing, or not a {kind.__name__}", REEXPORT)
    name = data["learner"]["name"]
    # A learner unknown here may be one registered by code outside this package.
    unregistered = f"unknown learner {name!r}; this program has {', '.join(LEARNERS)}"
    checks = (
        ("method", data["method"] in METHODS, f"unknown method {data['method']!r}"),
        ("learner.name", name in LEARNERS, unregistered),
        ("allocation", (data["method"] == "rl") == (data.get("allocation") is None),
         "an allocation goes with an AMARL policy, and only with one"),
        ("shield.abstraction",
         data["method"] != "amarl-shield" or isinstance((data.get("shield") or {}).get("abstraction"), dict),
         "an amarl-shield policy carries the table its shield decides on"),
    )
    for field, ok, problem in checks:
        if not ok:
            raise ConfigError(src, field, problem,
                              _REGISTER if field == "learner.name" else REEXPORT)
    return Policy(src, data)


def check_plant(policy: Policy, world: World, fleet: Fleet) -> None:
    """Refuse a world or fleet other than the one the policy was trained for.

    Raises:
        ConfigError: naming ``world.hash`` or ``fleet.hash`` and both sides.
    """
    mine = policy.data
    if mine["world"]["hash"] != world.hash:
        raise ConfigError(
            policy.path, "world.hash",
            f"the policy was trained for world {mine['world']['name']} (hash "
            f"{mine['world']['hash']}), not this {world.name} (hash {world.hash})",
            "play it on the world it was trained for, or train a policy for this one",
        )
    if mine["fleet"]["hash"] != fleet.hash:
        raise ConfigError(
            policy.path, "fleet.hash",
            f"the policy was trained for the fleet {mine['fleet']['spec']} (hash "
            f"{mine['fleet']['hash']}), not {fleet.spec} (hash {fleet.hash})",
            "play it with the fleet it was trained for, or train a policy for this one",
        )


def observation_key(policy: Policy, names: tuple[str, ...]):
    """A function from an env's observation (entries ``names``) to the policy's state keys.

    Raises:
        ConfigError: the policy's states use an entry the env does not observe.
    """
    missing = [n for n in policy.observation if n not in names]
    if missing:
        raise ConfigError(policy.path, "observation.names", f"entries {missing} are not in this "
                          f"env's observation {list(names)}", REEXPORT)
    index = [names.index(n) for n in policy.observation]

    def key(observation) -> tuple[int, ...]:
        return tuple(int(observation[i]) for i in index)

    return key


__all__ = ["FORMAT", "FORMAT_VERSION", "OBSERVATION_VERSION", "Policy", "build", "check_plant",
           "export", "observation_key", "read"]
