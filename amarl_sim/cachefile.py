"""Atomic file writes, safe for writers in several processes at once.

A file written here is either absent or complete for every reader: the text goes to a
temporary file with a unique name in the same folder, is flushed to disk, and is renamed over
the target (``os.replace`` is atomic on POSIX). Two processes writing the same cache entry at
once each rename their own complete file; the last rename wins, and both hold the same
content when the entry is keyed by its inputs.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically, creating its folder if needed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes it private; a cache or run file is not
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path
