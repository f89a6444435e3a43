"""``amarl synth``'s synthesis, cached: the same table, method and rule give the same result.

A synthesis is a pure function of its table, its encoding, its selection rule, its battery
resolution, this package's synthesis code and Storm's version, so ``amarl synth`` keeps its
result in the cache (``<cache>/synthesis/<world>_<key>.pickle``) beside the table it was made
on: a second ``amarl synth`` of an unchanged plant reads it instead of running Storm again
(before it, Map E's compositional synthesis was all but some 7 s of a cached ``amarl synth E``,
47 to 58 s at load 7; docs/scale.md). The key holds all of those inputs (the table by its JSON
text, the code by the hash of :func:`code_sources`: every source of ``amarl_sim/synthesis``,
its PRISM writers included, and the table module), so an edit of any of them synthesises
again.
The entry is the result as the child process that ran Storm handed it back (a pickle of the
same object, Storm's schedulers left out); ``timings`` are those of the run that made it. The
runtime monitor's re-syntheses and the synthesis benchmarks do not use it.
"""

from __future__ import annotations

import functools
import hashlib
import json
import pickle
from importlib import metadata
from pathlib import Path
from typing import Any

from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.util.cachefile import cache_dir, entry_lock, write_bytes_atomic

#: Bump when what an entry holds changes shape.
CACHE_VERSION = 1


def code_sources() -> list[Path]:
    """Every source the synthesis runs: ``amarl_sim/synthesis`` with its subpackages (the
    PRISM writers) and the table module."""
    root = Path(__file__).resolve().parents[1]
    return sorted((root / "synthesis").rglob("*.py")) + [root / "abstraction" / "table.py"]


@functools.cache
def _code_hash() -> str:
    """A hash of :func:`code_sources`."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in code_sources():
        h.update(path.relative_to(root).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _storm_version() -> str:
    try:
        return metadata.version("stormpy")
    except metadata.PackageNotFoundError:
        return "unknown"


def synthesis_key(table: AbstractionTable, encoding: str, select: str,
                  **kwargs: Any) -> str:
    """The cache key of a synthesis: its inputs, the code and Storm's version."""
    data = {"table": table.to_json(indent=None), "encoding": str(encoding), "select": select,
            "kwargs": {k: kwargs[k] for k in sorted(kwargs)}, "code": _code_hash(),
            "storm": _storm_version(), "version": CACHE_VERSION}
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


def synthesise_cached(table: AbstractionTable, encoding: str = "allocation",
                      select: str = "min-risk", **kwargs: Any) -> tuple[Any, bool]:
    """``synthesise_isolated(table, encoding, select, **kwargs)``, or the result an earlier
    call with the same inputs kept; returns it and whether it came from the cache. One process
    synthesises an entry at a time (the others wait and read it); an entry that does not load
    (written by another version of a library) is made again."""
    from amarl_sim.synthesis.stage_limits import synthesise_isolated

    path = (cache_dir() / "synthesis"
            / f"{table.world}_{synthesis_key(table, encoding, select, **kwargs)}.pickle")

    def read() -> Any | None:
        try:
            return pickle.loads(path.read_bytes())
        except FileNotFoundError:
            return None
        except Exception:  # noqa: BLE001 - an unreadable entry is made again
            return None

    if (found := read()) is not None:
        return found, True
    with entry_lock(path, f"map {table.world}'s synthesis"):
        if (found := read()) is not None:  # made while this process waited
            return found, True
        result = synthesise_isolated(table, encoding=encoding, select=select, **kwargs)
        write_bytes_atomic(path, pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL))
    return result, False
