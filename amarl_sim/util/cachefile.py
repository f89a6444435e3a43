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
import errno
import json
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from amarl_sim.util.errors import ConfigError

#: Where the cache lives when ``$AMARL_CACHE_DIR`` is unset (or empty).
DEFAULT_CACHE_DIR = Path.home() / ".cache" / "amarl_sim"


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
    # Empty is unset: Path("") is the current folder, which would fill with cache entries.
    return Path(os.environ.get("AMARL_CACHE_DIR") or DEFAULT_CACHE_DIR)


def unusable_folder(folder: Path, exc: OSError) -> ConfigError:
    """The error for a folder that could not be made or written in (``exc``), saying what is
    in the way; one in the cache is named as ``$AMARL_CACHE_DIR``."""
    cache = cache_dir()
    in_cache = folder == cache or cache in folder.parents
    source = "$AMARL_CACHE_DIR" if in_cache else str(folder)
    elsewhere = (f"point $AMARL_CACHE_DIR at another folder (one that does not exist yet is "
                 f"made), or unset it for {DEFAULT_CACHE_DIR}")
    # The nearest of the folder and its parents that exists: if a file, it blocks the folder.
    there = next((p for p in (folder, *folder.parents) if _exists(p)), None)
    if there is not None and not there.is_dir():
        if not in_cache:
            fix = "remove it, or write somewhere else"
        elif cache in there.parents:  # a file where the cache keeps one of its folders
            fix = "remove it; the cache makes its folders again"
        else:
            fix = elsewhere
        return ConfigError(source, str(there), "a file, not a folder", fix)
    # A file that exists but cannot be opened (a lock of another user's), else the folder
    # that the new folder or file could not be made in.
    blocked = exc.filename if exc.filename and _exists(Path(exc.filename)) else there or folder
    fix = "make it writable for this user" + (f", or {elsewhere}" if in_cache else "")
    return ConfigError(source, str(blocked), f"cannot write there: {exc.strerror or exc}", fix)


def _exists(path: Path) -> bool:
    try:
        return path.exists()
    except OSError:  # a parent this user may not search: as good as absent to it
        return False


@contextlib.contextmanager
def entry_lock(path: str | Path, what: str = "") -> Iterator[None]:
    """Hold ``<path>.lock`` for the block; when another process holds it, say so on stderr
    (``what``: the entry in words) and wait for it."""
    from filelock import FileLock, Timeout

    path = Path(path)
    lock = FileLock(str(path) + ".lock")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock.acquire(timeout=0)
    except Timeout:
        print(f"waiting for another process to finish {what or path.name} ...", file=sys.stderr,
              flush=True)
        lock.acquire()
    except (FileExistsError, NotADirectoryError, PermissionError) as exc:
        raise unusable_folder(path.parent, exc) from None
    except OSError as exc:
        if exc.errno != errno.EROFS:
            raise
        raise unusable_folder(path.parent, exc) from None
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
