"""The built wheel carries the package and its data: ``worlds/`` and ``assets/urdf/`` live at the
repository's top level and are mapped into the package only by ``pyproject.toml``.

The wheel is built from a clean copy of what it is built from (an in-tree build reuses
``build/lib``, which can hold files the configuration no longer maps), installed into a fresh
venv outside the repository, and run from a folder outside it. The third-party dependencies
come from this interpreter's site-packages through a ``.pth`` file (installing them would take
minutes); the package itself only from the wheel.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: What the build reads: the package, its mapped data folders, and the metadata files.
BUILD_INPUTS = ("pyproject.toml", "README.md", "LICENSE", "amarl_sim", "worlds", "assets")
#: Checkout folder -> where its files sit in the wheel.
DATA_FOLDERS = {"worlds": "amarl_sim/assets/worlds", "assets/urdf": "amarl_sim/assets/urdf"}


def _run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: float = 120):
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def _expected_members() -> set[str]:
    members = {p.relative_to(ROOT).as_posix() for p in (ROOT / "amarl_sim").rglob("*.py")}
    for folder, inside in DATA_FOLDERS.items():
        for p in (ROOT / folder).rglob("*"):
            if p.is_file():
                members.add(f"{inside}/{p.relative_to(ROOT / folder).as_posix()}")
    return members


def test_wheel_installs_and_runs_outside_the_checkout(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    src = tmp_path / "src"
    src.mkdir()
    for name in BUILD_INPUTS:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(ROOT / name, src / name)
    dist = tmp_path / "dist"
    built = _run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-q",
                  "-w", str(dist)], tmp_path, env, timeout=300)
    assert built.returncode == 0, built.stderr[-3000:]
    (wheel,) = dist.glob("amarl_sim-*.whl")

    # Every module and every data file of the checkout is in the wheel, at its mapped place.
    members = set(zipfile.ZipFile(wheel).namelist())
    missing = _expected_members() - members
    assert not missing, f"missing from the wheel: {sorted(missing)}"
    assert {"amarl_sim/assets/worlds/map_c.yaml", "amarl_sim/assets/worlds/fleets/default.yaml",
            "amarl_sim/assets/urdf/runner.urdf"} <= members

    venv = tmp_path / "venv"
    made = _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp_path, env)
    assert made.returncode == 0, made.stderr
    python = venv / "bin" / "python"
    site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     tmp_path, env).stdout.strip())
    installed = _run([sys.executable, "-m", "pip", "--python", str(python), "install",
                      "--no-deps", "--no-index", "-q", str(wheel)], tmp_path, env)
    assert installed.returncode == 0, installed.stderr[-3000:]
    # Then the dependencies from this interpreter's site-packages, after the venv's own (where
    # the wheel went): a copy of amarl_sim installed there is shadowed, and the check below
    # says so. Not before the install: pip would see that copy and skip the wheel.
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "_amarl_test_deps.pth").write_text("\n".join(sorted(deps)) + "\n")

    elsewhere = tmp_path / "elsewhere"  # no checkout here or above it
    elsewhere.mkdir()
    amarl = str(venv / "bin" / "amarl")
    where = _run([str(python), "-c", "import json, amarl_sim.assets as a; print(json.dumps("
                  "[a.__file__, str(a.world_path('C')), str(a.urdf_path('scutum'))]))"],
                 elsewhere, env)
    assert where.returncode == 0, where.stderr
    for path in json.loads(where.stdout):
        assert Path(path).is_relative_to(site / "amarl_sim"), path

    worlds = _run([amarl, "worlds", "--json"], elsewhere, env)
    assert worlds.returncode == 0, worlds.stderr
    assert [w["name"] for w in json.loads(worlds.stdout)] == ["C", "A", "B", "E"]

    rolled = _run([amarl, "rollout", "C", "--fleet", "runner", "--route", "robot_0=p1,depot",
                   "--seed", "0", "--json"], elsewhere, env)
    assert rolled.returncode == 0, rolled.stderr[-3000:]
    report = json.loads(rolled.stdout)
    assert report["robots"]["robot_0"]["options"][0]["target"] == "p1"
    assert report["robots"]["robot_0"]["distance_m"] > 1.0

    # Without the data the installed package fails, naming the folder: nothing outside the
    # wheel (the checkout, say) stands in for it.
    shutil.rmtree(site / "amarl_sim" / "assets" / "worlds")
    broken = _run([amarl, "worlds"], elsewhere, env)
    assert broken.returncode != 0
    assert "bundled worlds folder is missing" in broken.stderr
