"""Atomic file writes, safe for writers in several processes at once.

A file written here is either absent or complete for every reader: the text goes to a
temporary file with a unique name in the same folder, is flushed to disk, and is renamed over
the target (``os.replace`` is atomic on POSIX). Two processes writing the same cache entry at
once each rename their own complete file; the last rename wins, and both hold the same
content when the entry is keyed by its inputs.

A cache entry that takes minutes to compute (a world's planned paths, a map's calibration) is
computed under ``<entry>.lock`` (``filelock``, an OS lock the system releases when its process
ends, however it ends): a second process that wants the same entry meanwhile, a test worker or
another command, waits and reads it instead of computing it again.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically, creating its folder if needed."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically, creating its folder if needed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes it private; a cache or run file is not
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def cache_dir() -> Path:
    """Where computed entries are cached: ``$AMARL_CACHE_DIR`` or ``~/.cache/amarl_sim``."""
    return Path(os.environ.get("AMARL_CACHE_DIR", Path.home() / ".cache" / "amarl_sim"))


@contextlib.contextmanager
def entry_lock(path: str | Path, what: str = "") -> Iterator[None]:
    """Hold ``<path>.lock`` for the block; when another process holds it, say so on stderr
    (``what``: the entry in words) and wait for it."""
    from filelock import FileLock, Timeout

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(path) + ".lock")
    try:
        lock.acquire(timeout=0)
    except Timeout:
        print(f"waiting for another process to finish {what or path.name} ...", file=sys.stderr,
              flush=True)  # fmt: skip
        lock.acquire()
    try:
        yield
    finally:
        lock.release()


def cached_json(path: str | Path, compute: Callable[[], Any], what: str = "") -> Any:
    """The JSON cache entry at ``path``; when absent, ``compute()``'s result, written there.
    One process computes an entry at a time (:func:`entry_lock`); the others read it."""
    path = Path(path)
    if path.exists():
        return json.loads(path.read_text())
    with entry_lock(path, what):
        if path.exists():  # computed while this process waited
            return json.loads(path.read_text())
        data = compute()
        write_text_atomic(path, json.dumps(data))
        return data
