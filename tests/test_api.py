"""The Python API: the top-level names, and the README's "Use from Python" run as written."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

import amarl_sim

README = Path(__file__).resolve().parents[1] / "README.md"
#: The README's budgets and what this test runs instead: each must appear in the README.
TINY_BUDGETS = {"episodes=20": "episodes=2"}


def _readme_python() -> str:
    text = README.read_text()
    section = text.split("\n## Use from Python\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "the section has one Python example"
    return blocks[0]


def test_top_level_names_load_on_first_use_only() -> None:
    # Importing the package loads no engine: the CLI's quick commands stay quick.
    engines = "('pybullet', 'stormpy', 'pettingzoo', 'ompl')"
    code = f"import sys, amarl_sim; print([m for m in {engines} if m in sys.modules])"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"
    from amarl_sim import PatrolEnv, load_plant, rollout, synthesise, train
    from amarl_sim.env import PatrolEnv as env_cls
    from amarl_sim.experiments.rollout import rollout as rollout_fn
    from amarl_sim.plant import load_plant as load_fn

    assert (PatrolEnv, load_plant, rollout) == (env_cls, load_fn, rollout_fn)
    assert callable(synthesise) and callable(train)
    assert set(amarl_sim.__all__) == set(amarl_sim._EXPORTS) | {"__version__"}
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        amarl_sim.nope  # noqa: B018


def test_train_names_an_unknown_field() -> None:
    from amarl_sim import ConfigError, train

    with pytest.raises(ConfigError, match="episode: unknown field"):
        train(world="C", episode=3)


def test_the_readme_example_runs(tmp_path: Path) -> None:
    # As a user runs it: saved as a script and run by Python (worker processes import it).
    code = _readme_python()
    for budget, tiny in TINY_BUDGETS.items():
        assert budget in code, f"README's example no longer says {budget}: update this test"
        code = code.replace(budget, tiny)
    script = tmp_path / "example.py"
    script.write_text(code)
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "team risk" in r.stdout
    out = tmp_path / "runs" / "python"  # its runs/ folder lands beside it
    assert (out / "rollout_c.mp4").stat().st_size > 10_000
    assert (out / "synth" / "allocation.json").exists()
    assert len((out / "train_c" / "episodes.csv").read_text().splitlines()) == 1 + 2 * 2
