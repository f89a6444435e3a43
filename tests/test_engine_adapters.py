"""The simulator reaches pybullet through one adapter (STYLE: one adapter module per engine).

Read with ``ast``: every import of pybullet anywhere in a module counts, in functions too.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "amarl_sim"


def imported_modules(path: Path) -> set[str]:
    """Top-level names of every module ``path`` imports, anywhere in the file."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module.split(".")[0])
            if node.module == "amarl_sim.sim":  # the package once re-exported pybullet
                names |= {a.name for a in node.names}
    return names


def test_only_the_physics_adapter_of_the_simulator_imports_pybullet() -> None:
    users = sorted(p.name for p in (PACKAGE / "sim").glob("*.py")
                   if "pybullet" in imported_modules(p))
    assert users == ["physics.py"]


def test_the_panels_and_the_hud_draw_without_pybullet() -> None:
    # The recorder renders the camera images; what goes over them needs numpy and OpenCV only.
    for name in ("panels.py", "hud.py", "topdown.py"):
        assert "pybullet" not in imported_modules(PACKAGE / "render" / name), name
    assert "pybullet" in imported_modules(PACKAGE / "render" / "video.py")  # the walk sees it
