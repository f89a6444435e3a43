"""What a sweep (``amarl reproduce``, ``amarl paper``) keeps around its runs: a lock on its
folder, one progress bar for the whole grid, and ``grid.log``.

**Lock.** ``<out>/.lock`` is held (``filelock``, an OS lock, released when the process ends
however it ends) while a sweep writes into ``<out>``; a second sweep into the same folder is
refused with :class:`~amarl_sim.util.errors.FolderInUseError`, which names the holder from
``<out>/.lock.owner.json`` (what it is, pid, host, command, start time). A training run holds
``<run>/.lock`` the same way, so that a second ``amarl train`` into its folder is refused too.

**Progress.** The bar counts episodes over every run of the grid (so that its rate is
episodes per second and its ETA is the grid's), with the runs done beside it. The runs' own
checkpoints tell how far each is (``checkpoint.json`` starts with ``episodes_done``), whichever
backend or node runs them, so progress needs the run folders on shared storage and nothing
else. ``<out>/grid.log`` gets one line per run and change: started, episode k of n, finished,
and the backend's notes (retries).
"""

from __future__ import annotations

import json
import os
import re
import socket
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

from amarl_sim.util.errors import FolderInUseError

LOCK_NAME = ".lock"
OWNER_NAME = ".lock.owner.json"
LOG_NAME = "grid.log"


@contextmanager
def folder_lock(folder: Path, holder: str = "sweep") -> Iterator[None]:
    """Hold ``<folder>/.lock`` for the block; raise at once if another process holds it.

    A sweep locks its own folder and each of its training runs the run's folder below it
    (``train.run``): the locks are on different files, so that the two never wait on each
    other.

    Args:
        folder: the folder to lock (made if absent).
        holder: what takes it (``sweep``, ``training run``), recorded for the message that
            refuses the next.

    Raises:
        FolderInUseError: naming the folder and the process that holds it.
    """
    from filelock import FileLock, Timeout

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(folder / LOCK_NAME), timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise FolderInUseError(str(folder), _owner(folder), _holder(folder, holder)) from None
    try:
        owner = {"pid": os.getpid(), "host": socket.gethostname(), "holder": holder,
                 "command": " ".join(sys.argv), "since": time.strftime("%Y-%m-%d %H:%M:%S")}
        (folder / OWNER_NAME).write_text(json.dumps(owner) + "\n")
        yield
    finally:
        (folder / OWNER_NAME).unlink(missing_ok=True)
        lock.release()


@contextmanager
def folder_locks(folders: Sequence[Path]) -> Iterator[None]:
    """Hold the locks of several folders (all, or none: a refusal releases those taken)."""
    with ExitStack() as stack:
        for f in folders:
            stack.enter_context(folder_lock(f))
        yield


def _holder(folder: Path, default: str) -> str:
    """What holds the lock, as the holder recorded it (``default`` for a holder that has not
    recorded itself yet, or one from before holders were recorded)."""
    try:
        holder = json.loads((folder / OWNER_NAME).read_text())["holder"]
    except (OSError, ValueError, KeyError, TypeError):
        return default
    return holder if isinstance(holder, str) and holder else default


def _owner(folder: Path) -> str:
    try:
        o = json.loads((folder / OWNER_NAME).read_text())
        return f"pid {o['pid']} on {o['host']}, since {o['since']}: {o['command']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "a process that has not recorded itself yet (its lock is held)"


_DONE = re.compile(rb'"episodes_done":\s*(\d+)')


def episodes_done(run_folder: Path) -> int:
    """Episodes a run has checkpointed, read from the head of its ``checkpoint.json`` (the
    learner's tables after it may be large; the count comes first)."""
    try:
        with (Path(run_folder) / "checkpoint.json").open("rb") as f:
            m = _DONE.search(f.read(64))
    except OSError:
        return 0
    return int(m.group(1)) if m else 0


class GridProgress:
    """The bar and ``grid.log`` of a sweep.

    Args:
        runs: per run, its name, folder and episodes.
        log_file: ``grid.log`` (appended to: a resumed sweep continues it).
        show: draw the bar (stderr).
        desc: the bar's label.
    """

    def __init__(self, runs: Sequence[tuple[str, Path, int]], log_file: Path, show: bool,
                 desc: str) -> None:
        self.runs = list(runs)
        self.seen = {name: episodes_done(folder) for name, folder, _ in self.runs}
        self.stamp: dict[str, float] = {}
        self.first: dict[str, tuple[float, int]] = {}
        self.finished = {name for name, _, n in self.runs if self.seen[name] >= n}
        self.log = Path(log_file).open("a", buffering=1)
        self.bar: Any = None
        total = sum(n for *_, n in self.runs)
        if show:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=sum(self.seen.values()), desc=desc, unit="ep",
                            dynamic_ncols=True)
            self._postfix()

    def write(self, line: str) -> None:
        """One line into ``grid.log``, stamped with the time."""
        self.log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}\n")

    def _postfix(self) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(f"runs {len(self.finished)}/{len(self.runs)} done",
                                     refresh=False)

    def poll(self) -> None:
        """Read the runs' checkpoints; advance the bar and log each run that moved."""
        now = time.monotonic()
        for name, folder, n in self.runs:
            if name in self.finished:
                continue
            ckpt = folder / "checkpoint.json"
            try:
                mtime = ckpt.stat().st_mtime
            except OSError:
                continue
            if self.stamp.get(name) == mtime:
                continue
            self.stamp[name] = mtime
            self._advance(name, episodes_done(folder), n, now)

    def _advance(self, name: str, done: int, n: int, now: float) -> None:
        before = self.seen[name]
        if done <= before:
            return
        t0, e0 = self.first.setdefault(name, (now, before))
        rate = f", {(done - e0) / (now - t0):.2f} ep/s" if now > t0 and done > e0 else ""
        self.write(f"{name}: episode {done}/{n}{rate}")
        self.seen[name] = done
        if self.bar is not None:
            self.bar.update(done - before)

    def run_done(self, name: str) -> None:
        """A run returned: its episodes all count, and the log says so."""
        n = next(n for nm, _, n in self.runs if nm == name)
        self._advance(name, n, n, time.monotonic())
        self.finished.add(name)
        self.write(f"{name}: finished")
        self._postfix()
        if self.bar is not None:
            self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.log.close()
