"""Bundled worlds, fleets and URDFs, indexed like an API.

They live at the repository's top level, where a user edits them: ``worlds/`` (the plant files
and ``worlds/fleets/``) and ``assets/urdf/`` (the robots). A wheel maps those folders into this
package (``amarl_sim/assets/worlds``, ``amarl_sim/assets/urdf``; see ``pyproject.toml``), so
they resolve through ``importlib.resources`` after ``pip install`` and from the checkout's top
level when the package is imported from a source tree (an editable install, or the repository
on ``sys.path``). One copy of each file, never two that could drift.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from amarl_sim.util.errors import ConfigError

#: Bundled worlds by name: the three plant maps of the paper's Figure 2 (facts kept, layout
#: ours), and a facility-scale plant beyond the paper; file names in the worlds folder.
WORLDS: dict[str, str] = {
    "C": "map_c.yaml",  # smallest: 4 patrol points, risk bound 0.1, battery minimum 30
    "A": "map_a.yaml",  # slightly larger: 6 points, risk bound 0.2, battery minimum 20
    "B": "map_b.yaml",  # largest: 8 points, hot rooms only a Scutum can serve; 0.25, 25
    "E": "map_e.yaml",  # facility scale: 24 points in 14 rooms, 3 leaking rooms (docs/scale.md)
}
#: The fleet each bundled world is laid out for, where it is not the paper's
#: (``paper_grid.PAPER_FLEETS``): ``amarl reproduce``'s default and the hint of ``amarl synth``.
WORLD_FLEETS: dict[str, str] = {
    "E": "runner,runner,runner,runner,scutum,scutum",
}
#: The bundled fleet file, in the worlds folder: robot types ``runner`` and ``scutum``.
DEFAULT_FLEET_FILE = "fleets/default.yaml"
#: Bundled URDFs by robot type, in the URDF folder.
URDFS: dict[str, str] = {"runner": "runner.urdf", "scutum": "scutum.urdf"}

#: Where each folder sits inside an installed package and in a source checkout.
_PACKAGED = {"worlds": "worlds", "urdf": "urdf"}
_CHECKOUT = {"worlds": Path("worlds"), "urdf": Path("assets") / "urdf"}
# A source checkout's top level: this file is <top>/amarl_sim/assets/__init__.py.
_TOP = Path(__file__).resolve().parents[2]


def _folder(kind: str) -> Path:
    """The bundled folder ``worlds`` or ``urdf``: the package's own copy, else the checkout's."""
    inside = Path(str(resources.files(__name__).joinpath(_PACKAGED[kind])))
    if inside.is_dir():
        return inside
    top = _TOP / _CHECKOUT[kind]
    if top.is_dir() and (_TOP / "pyproject.toml").is_file():
        return top
    # A broken install, not a user error: say where it looked.
    raise FileNotFoundError(
        f"amarl_sim's bundled {kind} folder is missing (looked in {inside} and {top}); "
        "reinstall amarl_sim from a wheel built from the repository"
    )


def worlds_dir() -> Path:
    """The folder of the bundled worlds (``map_*.yaml``) and fleets (``fleets/``)."""
    return _folder("worlds")


def urdf_dir() -> Path:
    """The folder of the bundled URDFs."""
    return _folder("urdf")


def world_path(name_or_path: str) -> Path:
    """A bundled world by name (``C``, case-insensitive) or a path to a world file."""
    key = name_or_path.upper()
    if key in WORLDS:
        return worlds_dir() / WORLDS[key]
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    raise ConfigError(
        name_or_path, "world", "neither a bundled world nor a world file",
        f"use one of {', '.join(WORLDS)} or a path to a .yaml world file",
    )


def fleet_file_path(path: str | None = None) -> Path:
    """The given fleet file, or the bundled one."""
    return Path(path) if path else worlds_dir() / DEFAULT_FLEET_FILE


def urdf_path(name: str, must_exist: bool = True) -> Path:
    """A bundled URDF by file name (``runner.urdf``) or type name (``runner``)."""
    stem = name.removesuffix(".urdf")
    p = urdf_dir() / URDFS.get(stem, f"{stem}.urdf")
    if must_exist and not p.exists():
        raise ConfigError(name, "urdf", "no such bundled URDF", f"use one of {', '.join(URDFS)}")
    return p
