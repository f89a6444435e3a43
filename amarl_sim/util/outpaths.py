"""Checks of output paths before any work starts: a command that will write a folder or a file
finds out at once, not after its planning and calibration, that it cannot."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from amarl_sim.util.errors import ConfigError


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_output_dir(path: str | Path, option: str = "--out") -> Path:
    """Raise unless ``path`` is a folder, or one can be made there and written in.

    Args:
        path: the output folder.
        option: what names it, for messages (``--out``).
    """
    p = Path(path)
    text = str(path)
    if not text or "\0" in text:
        raise ConfigError(option, repr(text), "not a usable folder name", "name a folder")
    if p.exists() and not p.is_dir():
        raise ConfigError(
            option, text, "is an existing file, not a folder",
            "name a new or existing folder, or move the file away",
        )
    _check_creatable(p, text, option)
    return p


def check_output_file(path: str | Path, option: str, suffixes: Sequence[str]) -> Path:
    """Raise unless a file with one of ``suffixes`` can be written at ``path``."""
    p = Path(path)
    text = str(path)
    if not p.name or "\0" in text:
        raise ConfigError(
            option, repr(text), "not a usable file name", f"name a {suffixes[0]} file"
        )
    if p.is_dir():
        raise ConfigError(option, text, "is a folder", f"name a {suffixes[0]} file")
    if p.suffix.lower() not in suffixes:
        raise ConfigError(option, text, f"unsupported file type {p.suffix or '(none)'!r}",
                          f"name a file ending in {' or '.join(suffixes)}")
    _check_creatable(p.parent, text, option)
    return p


def _check_creatable(folder: Path, text: str, option: str) -> None:
    """Raise unless ``folder`` exists or can be made, and can be written in."""
    base = _nearest_existing(folder)
    if not base.is_dir():
        raise ConfigError(
            option, text, f"{base} is a file, so no folder can be made under it",
            "name a path whose parents are folders",
        )
    if not os.access(base, os.W_OK | os.X_OK):
        raise ConfigError(option, text, f"no permission to write in {base}",
                          "name a path you can write in")
