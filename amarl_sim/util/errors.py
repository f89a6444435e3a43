"""Exceptions raised for bad user input. Each message names the file, field or point at fault.

Runs execute in worker processes (a local pool or Ray): every exception of this project
pickles with its fields, so that it arrives in the command as the error it was
(``tests/test_backends.py`` round-trips each one).
"""

from __future__ import annotations


class ConfigError(ValueError):
    """A world, fleet or run configuration that cannot be used as written.

    Args:
        source: the file (or other origin) the bad value came from.
        field: dotted path of the offending field, e.g. ``patrol_points.p3.at``.
        problem: what is wrong with it.
        fix: what would make it valid.
    """

    #: Exit status of the ``amarl`` command when this error stops it.
    exit_code = 2

    def __init__(self, source: str, field: str, problem: str, fix: str = "") -> None:
        self.source = source
        self.field = field
        self.problem = problem
        self.fix = fix
        message = f"{source}: {field}: {problem}"
        if fix:
            message += f" (fix: {fix})"
        super().__init__(message)

    def __reduce__(self):
        # Runs execute in worker processes: the error must cross a pickle with its fields.
        return (type(self), (self.source, self.field, self.problem, self.fix))


class NoSafePolicyError(ConfigError):
    """The world's limits admit no allocation: synthesis found no safe policy.

    The ``amarl`` command exits with status 3 on it, as ``amarl synth`` does.
    """

    exit_code = 3


class FolderInUseError(ConfigError):
    """Another sweep (``amarl reproduce`` or ``amarl paper``), or another training run, is
    writing into the same folder.

    Args:
        folder: the output folder.
        owner: who holds it (pid, host, command, since when), as the holder recorded it.
        holder: what holds it, for the message (``sweep``, ``training run``).
    """

    def __init__(self, folder: str, owner: str, holder: str = "sweep") -> None:
        self.folder = folder
        self.owner = owner
        self.holder = holder
        super().__init__(folder, "(lock)",
                         f"another {holder} is writing into this folder: {owner}",
                         "wait for it to end (it resumes where it stopped when rerun), or use "
                         "another --out")

    def __reduce__(self):
        return (type(self), (self.folder, self.owner, self.holder))


class BackendError(RuntimeError):
    """The backend of a sweep could not start or keep its workers: a local Ray that did not
    start, a worker process that died more often than a run is retried.

    Args:
        problem: what happened.
        fix: what to do about it.
    """

    #: Exit status of the ``amarl`` command when this error stops it.
    exit_code = 4

    def __init__(self, problem: str, fix: str) -> None:
        self.problem = problem
        self.fix = fix
        super().__init__(f"{problem} (fix: {fix})")

    def __reduce__(self):
        return (type(self), (self.problem, self.fix))


class WorkerLostError(BackendError):
    """A worker process died (killed, out of memory, its node lost) more often than the
    backend retries a run; the runs resume from their checkpoints when the command is rerun.

    Args:
        what: which run or task was lost.
        detail: what the backend said about it.
    """

    def __init__(self, what: str, detail: str) -> None:
        self.what = what
        self.detail = detail
        super().__init__(f"{what}: a worker process died: {detail}",
                         "rerun the same command to resume; the worker's log says why it died")

    def __reduce__(self):
        return (type(self), (self.what, self.detail))
