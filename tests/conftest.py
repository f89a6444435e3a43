"""Shared fixtures: a fresh path cache per test session, so tests plan like a fresh machine.

The suite runs on pytest-xdist workers (pyproject's addopts); they share the session's cache,
and a cache entry is computed by one process while the others wait (``cachefile.entry_lock``),
so a map is planned and calibrated once per session, as on a fresh machine.
"""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def _fresh_cache(tmp_path_factory: pytest.TempPathFactory) -> None:
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the session's folder, above every worker's own
    cache = root / "amarl_cache"
    cache.mkdir(exist_ok=True)
    os.environ["AMARL_CACHE_DIR"] = str(cache)


@pytest.fixture(scope="session")
def plant_c():
    from amarl_sim.plant import load_plant

    return load_plant("C", "runner,runner")


@pytest.fixture(scope="session")
def plant_b():
    from amarl_sim.plant import load_plant

    return load_plant("B", "runner,runner,scutum")
