"""Silence what C libraries print straight to the process's stdout and stderr descriptors.

pybullet prints a build-time banner when it is imported, its eglRenderer plugin announces its
EGL set-up, and Bullet announces solver changes; none of it goes through ``sys.stdout``, so
Python cannot redirect it. :func:`quiet_c_output` points the file descriptors at ``/dev/null``
for the duration of a block and flushes the C library's buffers before it restores them, so
that buffered text does not come out later (on a pipe, C's stdout is block-buffered).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator


def _flush_c_stdio() -> None:
    # fflush(NULL) flushes every C stream; without it, text buffered in the block reaches the
    # restored descriptor at the next flush.
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def quiet_c_output(*fds: int) -> Iterator[None]:
    """Send C-level writes to the descriptors ``fds`` (default: 1, stdout) to ``/dev/null``.

    The descriptors are the whole process's: output of other threads during the block is
    dropped too. A descriptor that is not open is left alone.
    """
    fds = fds or (1,)
    sys.stdout.flush()
    sys.stderr.flush()
    saved: list[tuple[int, int]] = []
    try:
        with open(os.devnull, "wb") as null:
            for fd in fds:
                try:
                    saved.append((fd, os.dup(fd)))
                except OSError:
                    continue  # no such descriptor: nothing to silence
                os.dup2(null.fileno(), fd)
        yield
    finally:
        _flush_c_stdio()
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)
