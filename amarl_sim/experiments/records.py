"""The paper's records: one map's runs in one file, and what the report reads back from it.

A map folder is an ``amarl reproduce`` folder (``<paper>/map_<x>``, its runs under ``runs/``)
or a published one (``docs/results/map_<x>``). :func:`bundle` gathers its runs into one
deterministic gzip CSV, ``episodes.csv.gz`` (one row per run, episode and robot), beside the
allocation the AMARL runs were masked to (:func:`allocation_file`). Everything the report says
is computed from those two files, so the same code reads a fresh grid and the published
records.
"""

from __future__ import annotations

import csv
import gzip
import io
import json
from collections import defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from amarl_sim.assets import world_path
from amarl_sim.experiments.paper_grid import PAPER_GRID
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import Mission, load_world

#: The columns of ``episodes.csv.gz``: the run (learner, method, seed), then the episode's
#: fields as the run's ``episodes.csv`` has them.
RECORD_FIELDS = [
    "learner", "method", "seed", "episode", "robot", "robot_type", "mission_success", "outcome",
    "team_risk", "risk", "battery_left_pct", "battery_category",
]
BUNDLE_NAME = "episodes.csv.gz"


def run_rows(run: Path) -> list[dict[str, str]]:
    """A run folder's episodes as the records hold them (:data:`RECORD_FIELDS`; the learner,
    method and seed from the folder's name ``<world>__<method>__<learner>__seed<k>``)."""
    _, method, learner, seed = Path(run).name.split("__")
    with (Path(run) / "episodes.csv").open(newline="") as f:
        return [{"learner": learner, "method": method, "seed": seed.removeprefix("seed"),
                 **{k: r.get(k, "") for k in RECORD_FIELDS[3:]}} for r in csv.DictReader(f)]


def compress_rows(rows: list[dict[str, str]]) -> bytes:
    """Rows as the bytes of an ``episodes.csv.gz`` (deterministic: no time in the gzip)."""
    text = io.StringIO()
    writer = csv.DictWriter(text, RECORD_FIELDS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return gzip.compress(text.getvalue().encode(), mtime=0)


def bundle(map_folder: Path) -> Path:
    """Gather a reproduce folder's runs into ``episodes.csv.gz`` (deterministic bytes)."""
    rows = [row for csv_path in sorted(Path(map_folder, "runs").glob("*/episodes.csv"))
            for row in run_rows(csv_path.parent)]
    path = Path(map_folder) / BUNDLE_NAME
    path.write_bytes(compress_rows(rows))
    return path


def read_bundle(path: Path) -> list[dict[str, str]]:
    """The rows of an ``episodes.csv.gz``, as strings (columns: :data:`RECORD_FIELDS`)."""
    with gzip.open(path, "rt", newline="") as f:
        return list(csv.DictReader(f))


def bundle_runs(map_folder: Path) -> None:
    """Bundle a map folder's runs where it holds any (a grid's folder, not a published one)."""
    if (Path(map_folder) / "runs").is_dir():
        bundle(map_folder)


@dataclass
class RunRecords:
    """One run's episodes, from the bundle: per episode, the team's figures and each robot's
    (``battery`` in % left, ``category`` the battery category, ``risk`` the robot's risk)."""

    episodes: dict[int, dict[str, Any]] = field(default_factory=dict)

    def add(self, r: Mapping[str, str]) -> None:
        e = self.episodes.setdefault(int(r["episode"]), {
            "success": r["mission_success"] == "1", "outcome": r["outcome"],
            "team_risk": float(r["team_risk"]), "battery": {}, "category": {}, "risk": {},
        })
        e["battery"][r["robot"]] = float(r["battery_left_pct"])
        e["category"][r["robot"]] = r["battery_category"]
        e["risk"][r["robot"]] = float(r["risk"])

    def ordered(self) -> list[dict[str, Any]]:
        """The episodes in the order they ran."""
        return [self.episodes[k] for k in sorted(self.episodes)]


def runs_by_group(rows: Iterable[Mapping[str, str]]) -> dict[tuple[str, str], dict[int, RunRecords]]:
    """The bundle's rows as runs: (learner, method) -> seed -> the run's episodes."""
    out: dict[tuple[str, str], dict[int, RunRecords]] = defaultdict(dict)
    for r in rows:
        out[(r["learner"], r["method"])].setdefault(int(r["seed"]), RunRecords()).add(r)
    return out


def allocation_file(folder: Path) -> Path | None:
    """The allocation a map's AMARL runs were masked to: ``allocation.json`` beside the
    records (published) or the grid's ``synthesis/allocation.json``; None where no AMARL ran."""
    return next((p for p in (folder / "allocation.json", folder / "synthesis" / "allocation.json")
                 if p.exists()), None)


def read_allocation(folder: Path) -> dict[str, Any] | None:
    """The map folder's allocation (:func:`allocation_file`), or None where no AMARL ran."""
    path = allocation_file(Path(folder))
    return json.loads(path.read_text()) if path is not None else None


def map_mission(folder: Path) -> Mission:
    """The bundled world's mission of a map folder (``map_c`` or ``c``): its risk bound and
    battery minimum where no allocation says them."""
    name = folder.name.removeprefix("map_").upper()
    if name not in PAPER_GRID:
        raise ConfigError(str(folder), "(folder)", "holds records of an unknown map and no "
                          "allocation.json to take the risk bound and battery minimum from",
                          f"name it map_<x> with x one of {', '.join(PAPER_GRID).lower()}")
    return load_world(world_path(name), check_reachability=False).mission


def map_folders(source: Path) -> list[tuple[str, Path]]:
    """The paper's maps a folder holds records of, in the paper's order: (map name, folder)
    for each ``map_<x>/`` with a bundle or runs."""
    found = []
    for name in PAPER_GRID:
        folder = source / f"map_{name.lower()}"
        if (folder / BUNDLE_NAME).exists() or (folder / "runs").is_dir():
            found.append((name, folder))
    if not found:
        maps = ", ".join(f"map_{n.lower()}" for n in PAPER_GRID)
        raise ConfigError(str(source), "(folder)", f"holds no folder of the paper's maps with "
                          f"records ({maps}); the report is of the paper's grid",
                          "give an amarl paper output folder or docs/results; a grid of "
                          "another world has its own summary.md")
    return found
