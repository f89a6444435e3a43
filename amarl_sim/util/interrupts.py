"""Ending a command cleanly on Ctrl-C (SIGINT) or SIGTERM, and stopping worker processes.

Python turns SIGINT into ``KeyboardInterrupt``; :func:`sigterm_raises` turns SIGTERM into
:class:`Terminated` the same way, so that both unwind the stack: ``with`` blocks close and
flush the run's files, and the command line prints one line and exits 130 or 143. Runs write
each episode's rows and checkpoint before the next episode starts, so the same command
resumes them. Pool workers ignore SIGINT (:func:`quiet_worker`); the parent stops them
(:func:`stop_workers`), as a kill would, which runs resume from too.
"""

from __future__ import annotations

import multiprocessing
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

#: What the command line prints when a signal ends it.
INTERRUPTED = "interrupted; rerun the same command to resume"
#: Exit status after SIGINT and after SIGTERM (128 + the signal's number, as shells report).
EXIT_SIGINT = 128 + signal.SIGINT
EXIT_SIGTERM = 128 + signal.SIGTERM


class Terminated(BaseException):
    """SIGTERM arrived. A BaseException, like KeyboardInterrupt: ``except Exception`` lets it by."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


@contextmanager
def sigterm_raises() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` in the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can be set from the main thread only
        return
    old = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def quiet_worker() -> None:
    """Initializer of pool workers: Ctrl-C in the terminal reaches the parent, which stops them
    (each worker would otherwise print its own KeyboardInterrupt traceback)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def stop_workers(timeout_s: float = 10.0) -> None:
    """Terminate this process's multiprocessing children (pool workers) and wait for them."""
    children = multiprocessing.active_children()
    for child in children:
        child.terminate()
    for child in children:
        child.join(timeout_s)


def close_progress_bars() -> None:
    """Close open tqdm bars, so that the next line starts on a line of its own."""
    tqdm_module = sys.modules.get("tqdm")
    if tqdm_module is None:
        return
    for bar in list(getattr(tqdm_module.tqdm, "_instances", ())):
        bar.close()
