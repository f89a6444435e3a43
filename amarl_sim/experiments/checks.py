"""Checks a run makes before its planning, calibration or workers start.

The output folder, a folder that already holds a run (same settings, or which differ) or
another kind of output (a training run, a reproduce grid, a paper folder: :func:`folder_kinds`),
the run's own files when it resumes, an allocation file given by ``--allocation``, and, when
AMARL synthesises its own allocation, that synthesis found one. (The table beside an
allocation is checked by :func:`amarl_sim.synthesis.checks.check_allocation_table`.)
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path
from typing import Any

from amarl_sim.fleet import Fleet
from amarl_sim.util.errors import ConfigError, NoSafePolicyError
from amarl_sim.util.jsonfile import read_json
from amarl_sim.world import World

_DELETE = "delete the run folder to start afresh"


def read_json_file(path: Path, what: str, fix: str = _DELETE) -> Any:
    """The JSON content of a file the run wrote or was given, or a ConfigError naming it (by
    default, the fix is to delete the run folder)."""
    return read_json(path, what, fix)


def setting_differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    """The settings that differ between two run configs, as ``field (old there, new now)``."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new), key=str):
            sub = f"{prefix}.{key}" if prefix else str(key)
            if key not in old:
                out.append(f"{sub} (not there, {new[key]!r} now)")
            elif key not in new:
                out.append(f"{sub} ({old[key]!r} there, not now)")
            else:
                out.extend(setting_differences(old[key], new[key], sub))
        return out
    return [] if old == new else [f"{prefix} ({old!r} there, {new!r} now)"]


class FolderKind(StrEnum):
    """What an output folder holds, as the messages name it."""

    TRAINING_RUN = "a training run"  # amarl train: config.json, checkpoint.json, episodes.csv
    REPRODUCE_GRID = "a reproduce grid"  # amarl reproduce: runs/, synthesis/, summary.md
    PAPER = "a paper folder"  # amarl paper: map_<x>/ grids, report.md
    SYNTHESIS = "a synthesis"  # amarl synth: model.prism, pareto.csv, allocation.json


#: The entries that tell a folder's kind, besides a paper's ``map_<x>/`` folders. A training
#: run writes ``config.json`` before anything else; a grid may hold ``synthesis/`` alone (it
#: synthesises before its runs start), which an AMARL training run has as well.
_RUN_MARKS = ("config.json", "checkpoint.json", "episodes.csv")
_GRID_MARKS = ("runs", "summary.md", "grid.log")
_PAPER_MARKS = ("report.md", "report.html")
#: ``amarl synth``'s own files: a training run keeps copies of its allocation.json and
#: abstraction.json, but its model is in its ``synthesis/`` folder.
_SYNTH_MARKS = ("model.prism", "model.props", "pareto.csv")


def folder_kinds(folder: Path) -> dict[FolderKind, list[str]]:
    """The kinds of output ``folder`` holds (none when it is empty or absent), each with the
    entries that tell it. They are told by the files each command writes, not by a record of
    their own, so that folders written before this check are told too."""
    try:
        names = {p.name: p.is_dir() for p in Path(folder).iterdir()}
    except OSError:
        return {}
    kinds: dict[FolderKind, list[str]] = {}
    run = [n for n in _RUN_MARKS if n in names]
    if run:
        kinds[FolderKind.TRAINING_RUN] = run
    maps = sorted(n + "/" for n, is_dir in names.items() if is_dir and n.startswith("map_"))
    # A paper's top folder has its map grids, its lock and grid.log (report.md at the end);
    # a demo folder has a map grid too, with neither beside it.
    paper = [n for n in _PAPER_MARKS if n in names]
    if paper or (maps and (".lock" in names or "grid.log" in names)):
        kinds[FolderKind.PAPER] = paper + maps
        return kinds
    synth = [n for n in _SYNTH_MARKS if n in names]
    if synth:
        kinds[FolderKind.SYNTHESIS] = synth
    grid = [n + "/" * names[n] for n in _GRID_MARKS if n in names]
    if not grid and not run and names.get("synthesis"):
        grid = ["synthesis/"]
    if grid:
        kinds[FolderKind.REPRODUCE_GRID] = grid
    return kinds


def check_folder_kind(folder: Path, kind: FolderKind, option: str = "--out") -> None:
    """Raise if ``folder`` holds another kind of output than ``kind``, which the command would
    write over (figures, summaries, records).

    Raises:
        ConfigError: naming the folder, what it holds and the entries that tell it.
    """
    others = {k: v for k, v in folder_kinds(folder).items() if k != kind}
    if not others:
        return
    found, marks = next(iter(others.items()))
    raise ConfigError(
        str(folder), "(folder)",
        f"this folder holds {found} ({', '.join(marks)}), not {kind}: writing {kind} into "
        "it would overwrite its files",
        f"use another {option}: a new folder, or one that holds {kind} of these settings",
    )


def _other_provenance(prov: dict[str, Any], world: World,
                      fleet: Fleet) -> tuple[str, str, str] | None:
    """``(key, recorded, this one's)`` for the first of the world's and fleet's content hashes
    that an allocation's provenance records differently; None where they agree or are not
    recorded."""
    for key, mine in (("world_hash", world.hash), ("fleet_hash", fleet.hash)):
        if prov.get(key) and prov[key] != mine:
            return key, prov[key], mine
    return None


def check_synthesis_folder(folder: Path, world: World, fleet: Fleet) -> None:
    """Raise if ``folder`` holds another kind of output than a synthesis, or a synthesis of
    another world or fleet, which ``amarl synth`` would write over (a run given its
    allocation.json with ``--allocation`` would then read another mission's)."""
    check_folder_kind(folder, FolderKind.SYNTHESIS)
    path = Path(folder) / "allocation.json"
    if not path.is_file():
        return
    try:
        prov = json.loads(path.read_text()).get("provenance", {})
    except (OSError, ValueError, AttributeError):
        prov = {}
    if not isinstance(prov, dict):
        return
    other = _other_provenance(prov, world, fleet)
    if other is not None:
        key, theirs, mine = other
        raise ConfigError(
            str(path), f"provenance.{key}",
            f"this folder holds a synthesis for another {key.split('_')[0]} "
            f"({theirs} != {mine}): writing this one would overwrite it",
            f"use another --out, or delete {path} to write over it",
        )


def check_same_settings(
    cfg_file: Path,
    record: dict[str, Any],
    upgrade: Callable[[Any], Any] | None = None,
    kind: FolderKind = FolderKind.TRAINING_RUN,
) -> None:
    """Raise if the folder of ``cfg_file`` (a run folder's config.json) holds another kind of
    output than ``kind``, or other settings than ``record``; ``upgrade`` turns a record an
    older version wrote into today's form first."""
    check_folder_kind(cfg_file.parent, kind)
    if not cfg_file.exists():
        return
    old = read_json_file(cfg_file, "run config")
    if upgrade is not None and isinstance(old, dict):
        old = upgrade(old)
    diffs = setting_differences(old, json.loads(json.dumps(record)))
    if diffs:
        shown = "; ".join(diffs[:6]) + ("; ..." if len(diffs) > 6 else "")
        raise ConfigError(
            str(cfg_file), diffs[0].split(" (")[0],
            f"this folder holds a run with other settings: {shown}",
            "rerun with the folder's settings to resume it, use another --out, or delete the "
            "folder",
        )


def check_same_learner_settings(out: Path, record: dict[str, Any]) -> None:
    """Raise if a run folder with a checkpoint holds a ``learner_config.json`` other than
    ``record``, the learner settings this run resolves to now (its config's fields over the
    learner's defaults). ``config.json`` holds the settings given, not the defaults they fill:
    a learner's defaults changed since the run began would else go on from the checkpoint
    with other settings, or call a finished run of the old ones done."""
    path = out / "learner_config.json"
    if not (out / "checkpoint.json").exists() or not path.exists():
        return
    old = read_json_file(path, "learner settings")
    diffs = setting_differences(old, json.loads(json.dumps(record)))
    if diffs:
        shown = "; ".join(diffs[:6]) + ("; ..." if len(diffs) > 6 else "")
        raise ConfigError(
            str(path), diffs[0].split(" (")[0],
            f"this folder holds a run of other learner settings (the learner's defaults "
            f"changed since it began?): {shown}",
            "give the folder's settings (--learner-set) to resume it, use another --out, or "
            "delete the folder",
        )


def read_checkpoint(out: Path) -> tuple[int, dict | None]:
    """Episodes done and the learner state of a run folder (``0, None`` without a checkpoint)."""
    ckpt = out / "checkpoint.json"
    if not ckpt.exists():
        return 0, None
    state = read_json_file(ckpt, "checkpoint")
    done = state.get("episodes_done") if isinstance(state, dict) else None
    if isinstance(done, bool) or not isinstance(done, int) or done < 0 or "learner" not in state:
        raise ConfigError(str(ckpt), "episodes_done", "not a checkpoint this program wrote",
                          _DELETE)
    return done, state


def check_allocation_file(path: str | Path, world: World, fleet: Fleet) -> dict[str, Any]:
    """Read an allocation file (``amarl synth`` writes them) and check it fits world and fleet.

    Raises:
        ConfigError: naming the file and the field that does not fit.
    """
    path = Path(path)
    src = str(path)
    fix = "use an allocation.json written by amarl synth for this world and fleet"
    data = read_json_file(path, "allocation", fix)
    if not isinstance(data, dict):
        raise ConfigError(src, "(top level)", "expected an allocation object", fix)
    if data.get("feasible") is False:
        reasons = data.get("reasons") or ["infeasible"]
        raise NoSafePolicyError(
            src, "feasible",
            f"synthesis found no safe policy for this world: {'; '.join(map(str, reasons))}",
            "change the world's limits or the fleet and synthesise again (amarl synth)",
        )
    prov = data.get("provenance", {})
    if not isinstance(prov, dict):
        raise ConfigError(src, "provenance", "expected an object", fix)
    other = _other_provenance(prov, world, fleet)
    if other is not None:
        key, theirs, mine = other
        raise ConfigError(
            src, f"provenance.{key}",
            f"the allocation was made for another {key.split('_')[0]} ({theirs} != {mine})",
            "synthesise an allocation for this world and fleet (amarl synth)",
        )
    robots = data.get("robots")
    if not isinstance(robots, list):
        raise ConfigError(src, "robots", "expected a list of robots", fix)
    seen = []
    for i, r in enumerate(robots):
        rp = f"robots[{i}]"
        if not isinstance(r, dict) or not isinstance(r.get("robot_id"), str):
            raise ConfigError(src, rp, "expected an object with a robot_id", fix)
        if r["robot_id"] in seen:
            raise ConfigError(src, rp + ".robot_id", f"{r['robot_id']} is listed twice", fix)
        seen.append(r["robot_id"])
        points = r.get("points")
        if not isinstance(points, list) or any(p not in world.patrol_points for p in points):
            raise ConfigError(src, rp + ".points", f"expected patrol points of {world.name} "
                              f"({', '.join(world.patrol_points)}), got {points!r}"[:200],
                              fix)
        visits = r.get("visits", {})
        v_max = world.mission.visits_per_point
        if not isinstance(visits, dict) or any(
            p not in world.patrol_points or isinstance(v, bool) or not isinstance(v, int)
            or not 1 <= v <= v_max
            for p, v in visits.items()
        ):
            raise ConfigError(src, rp + ".visits", f"expected point -> visits, whole numbers "
                              f"1..{v_max} (the world's visits_per_point)", fix)
    if sorted(seen) != sorted(fleet.robot_ids):
        raise ConfigError(src, "robots", f"robots {sorted(seen)} differ from the fleet's "
                          f"{list(fleet.robot_ids)}", "synthesise for this fleet")
    return data


def _round_up(x: float, digits: int = 3) -> float:
    """``x`` rounded up to ``digits`` significant digits (a bound the fix may quote)."""
    if x <= 0:
        return x
    scale = 10 ** (digits - 1 - math.floor(math.log10(x)))
    return math.ceil(x * scale) / scale


def require_feasible(result: Any, world: World) -> None:
    """Raise :class:`NoSafePolicyError` when synthesis found no allocation within the limits.

    The message is synthesis's own (the limits it cannot meet, the least achievable risk and
    battery); the fix says which field of the world to change and to what.
    """
    if result.allocation is not None:
        return
    inf = result.infeasibility
    said = inf.describe() if inf is not None else "infeasible"
    m = world.mission
    fixes = []
    field = "mission.max_risk"
    if inf is not None and inf.best_risk is not None and inf.best_risk > m.max_risk:
        fixes.append(f"raise mission.max_risk to at least {_round_up(inf.best_risk):g}")
    low = inf.best_min_battery_left_pct if inf is not None else None
    if low is not None and low < m.min_battery_pct:
        if not fixes:
            field = "mission.min_battery_pct"
        fixes.append(
            f"lower mission.min_battery_pct to at most {math.floor(max(low, 0.0) * 10) / 10:g}"
        )
    if inf is not None and any("serves" in r for r in inf.reasons):
        field = "fleet"
        fixes.append("add a robot type that can serve every point")
    fixes.append("or change the fleet (amarl synth shows what each allocation costs)")
    raise NoSafePolicyError(world.source_file, field, f"no safe policy: {said}",
                            ", ".join(fixes))
