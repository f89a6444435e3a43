"""Reading a JSON file that a run wrote or was given: every way it can fail is a ConfigError
naming the file and what would fix it. A name ending ``.gz`` is read through gzip (the results
keep large tables so). Pure module."""

from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any

from amarl_sim.util.errors import ConfigError


def read_json(path: str | Path, what: str, fix: str) -> Any:
    """The JSON content of ``path``, or a ConfigError naming it.

    Args:
        path: the file.
        what: what the file is, for messages (``checkpoint``, ``abstraction table``).
        fix: what the message says to do when the file is there but cannot be read or parsed.

    Raises:
        ConfigError: the file is missing, unreadable, not UTF-8 or not valid JSON.
    """
    path = Path(path)
    try:
        return json.loads(read_text(path))
    except FileNotFoundError:
        raise ConfigError(str(path), "(file)", f"no such {what}",
                          "check the path (relative paths are from the current folder)") from None
    except (OSError, EOFError, UnicodeDecodeError) as exc:  # gzip's errors are OSError, EOFError
        raise ConfigError(str(path), "(file)", f"cannot read the {what}: {exc}", fix) from None
    except json.JSONDecodeError as exc:
        raise ConfigError(str(path), f"line {exc.lineno}", f"the {what} is not valid JSON: "
                          f"{exc.msg}", fix) from None


def read_text(path: str | Path) -> str:
    """The text of ``path``, through gzip where its name ends ``.gz``."""
    path = Path(path)
    if path.suffix == ".gz":
        with gzip.open(path, "rt", encoding="utf-8") as fh:
            return fh.read()
    return path.read_text()
