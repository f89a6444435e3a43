"""``amarl synth``'s synthesis cache: the same table, method and rule read the result made
before, with the same outputs; anything else that the result depends on synthesises again."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from test_compositional import _bench_table

from amarl_sim.synthesis import cache, stage_limits, write_outputs


@pytest.fixture
def counted(tmp_path, monkeypatch):
    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path / "cache"))
    calls = []
    real = stage_limits.synthesise_isolated

    def counting(*args, **kwargs):
        calls.append((args, kwargs))
        return real(*args, **kwargs)

    monkeypatch.setattr(stage_limits, "synthesise_isolated", counting)
    return calls


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def test_the_same_synthesis_comes_from_the_cache_with_the_same_outputs(tmp_path, counted) -> None:
    table = _bench_table(2, 3)
    first, hit = cache.synthesise_cached(table, "allocation", "min-risk",
                                         battery_resolution_pct=0.1)
    assert not hit and len(counted) == 1 and first.feasible
    again, hit = cache.synthesise_cached(table, "allocation", "min-risk",
                                         battery_resolution_pct=0.1)
    assert hit and len(counted) == 1  # Storm not run again
    assert again.allocation == first.allocation and again.checks == first.checks
    write_outputs(first, tmp_path / "made")
    write_outputs(again, tmp_path / "cached")
    assert _files(tmp_path / "made") == _files(tmp_path / "cached")


def test_what_the_result_depends_on_synthesises_again(tmp_path, counted) -> None:
    table = _bench_table(2, 3)
    cache.synthesise_cached(table, "allocation", "min-risk", battery_resolution_pct=0.1)
    cache.synthesise_cached(table, "allocation", "min-energy", battery_resolution_pct=0.1)
    cache.synthesise_cached(table, "compositional", "min-risk", battery_resolution_pct=0.1)
    cache.synthesise_cached(table, "allocation", "min-risk", battery_resolution_pct=1.0)
    cheaper = dataclasses.replace(table, max_risk=0.3)
    cache.synthesise_cached(cheaper, "allocation", "min-risk", battery_resolution_pct=0.1)
    assert len(counted) == 5
    keys = {cache.synthesis_key(t, e, s, battery_resolution_pct=b) for t, e, s, b in (
        (table, "allocation", "min-risk", 0.1), (table, "allocation", "min-energy", 0.1),
        (table, "compositional", "min-risk", 0.1), (table, "allocation", "min-risk", 1.0),
        (cheaper, "allocation", "min-risk", 0.1))}
    assert len(keys) == 5
    entries = sorted((tmp_path / "cache" / "synthesis").glob("ring_*.pickle"))
    assert len(entries) == 5


def test_an_entry_that_does_not_load_is_made_again(tmp_path, counted) -> None:
    table = _bench_table(2, 3)
    cache.synthesise_cached(table, "allocation", "min-risk")
    (entry,) = (tmp_path / "cache" / "synthesis").glob("ring_*.pickle")
    entry.write_bytes(b"not a pickle")
    result, hit = cache.synthesise_cached(table, "allocation", "min-risk")
    assert not hit and result.feasible and len(counted) == 2
    assert cache.synthesise_cached(table, "allocation", "min-risk")[1]  # whole again


def test_the_key_covers_every_source_of_the_synthesis() -> None:
    root = Path(cache.__file__).resolve().parents[1]
    sources = {p.relative_to(root).as_posix() for p in cache.code_sources()}
    every = {p.relative_to(root).as_posix() for p in (root / "synthesis").rglob("*.py")}
    assert every <= sources and "abstraction/table.py" in sources
    assert any(s.startswith("synthesis/prism/") for s in sources)  # the model writers
