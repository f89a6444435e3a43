"""Checks of a synthesis's files that a run is given: the abstraction table beside an
allocation is the one the allocation was verified on.

They sit with synthesis, below the runtime and the experiments that read them (the shield's
budgets, the monitor's expectations, a policy's replay), because what they check is what
synthesis wrote: ``amarl synth`` writes an allocation and its table side by side.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.util.errors import ConfigError
from amarl_sim.util.jsonfile import read_json

#: The table ``amarl synth`` writes beside its ``allocation.json``.
TABLE_NAME = "abstraction.json"


def table_beside(allocation_file: str | Path) -> Path:
    """The abstraction table that belongs to ``allocation_file``: ``abstraction.json`` beside
    it (what ``amarl synth`` writes), else the file of the allocation's name with
    ``allocation`` read as ``abstraction``, plain or gzipped (how the results keep a pair:
    ``map_e_allocation.json`` and ``map_e_abstraction.json.gz``). The first that exists; when
    none does, ``abstraction.json`` beside it, for the message that names what is missing."""
    allocation_file = Path(allocation_file)
    plain = allocation_file.parent / TABLE_NAME
    if plain.is_file() or "allocation" not in allocation_file.name:
        return plain
    named = allocation_file.parent / allocation_file.name.replace("allocation", "abstraction")
    for candidate in (named, named.with_name(named.name + ".gz")):
        if candidate.is_file():
            return candidate
    return plain


def check_allocation_table(path: str | Path, allocation: dict[str, Any],
                           allocation_src: str | Path,
                           what: str = "the shield") -> AbstractionTable:
    """The abstraction table beside an allocation (``amarl synth`` writes both), read and checked
    to be the one the allocation was verified on: the same world, fleet, robots and basis. The
    shield's budgets and the monitor's expectations come from it, so a table of another
    synthesis would guard the robots with another plant's costs.

    Args:
        path: the table's file (``abstraction.json``).
        allocation: the allocation's content (``allocation.json``).
        allocation_src: where the allocation was read from, for messages.
        what: what needs the table, for messages.

    Raises:
        ConfigError: naming the table, the field that does not match, and the allocation.
    """
    path = Path(path)
    fix = (f"keep the {path.name} that amarl synth wrote with {Path(allocation_src).name} "
           "beside it, or synthesise again (amarl synth)")
    data = read_json(path, "abstraction table", fix)
    try:
        table = AbstractionTable.from_dict(data)
    except (KeyError, TypeError, ValueError) as exc:
        detail = f"{exc.field}: {exc.problem}" if isinstance(exc, ConfigError) else repr(exc)
        raise ConfigError(str(path), "(file)", f"{what} needs the abstraction table, and this is "
                          f"not one: {detail}", fix) from None
    prov = allocation.get("provenance", {}) if isinstance(allocation.get("provenance"), dict) else {}
    mine = {"world_hash": table.world_hash, "fleet_hash": table.fleet_hash}
    for key, value in mine.items():
        if prov.get(key) and value and prov[key] != value:
            raise ConfigError(
                str(path), key,
                f"the table is for another {key.split('_')[0]} ({value}) than the allocation "
                f"{allocation_src} ({prov[key]})", fix,
            )
    robots = [(r.get("robot_id"), r.get("robot_type")) for r in allocation.get("robots", [])
              if isinstance(r, dict)]
    if robots and all(t is not None for _, t in robots) and tuple(robots) != table.robots:
        raise ConfigError(
            str(path), "robots",
            f"the table's robots {[list(r) for r in table.robots]} are not the allocation's "
            f"{[list(r) for r in robots]} ({allocation_src})", fix,
        )
    basis = allocation.get("table_basis")
    if isinstance(basis, str) and basis != table.basis:
        raise ConfigError(
            str(path), "basis",
            f"the table's costs are {table.basis!r}, the allocation {allocation_src} was verified "
            f"on {basis!r}", fix,
        )
    # A targeted team calibration's table: the allocation may use its calibrated entries only.
    from amarl_sim.abstraction.team import require_calibrated

    types = dict(table.robots)
    require_calibrated(
        table,
        ((types.get(r.get("robot_id"), r.get("robot_type")), tuple(r.get("points", ())))
         for r in allocation.get("robots", []) if isinstance(r, dict)),
        str(allocation_src), what,
    )
    return table
