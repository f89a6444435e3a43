"""Exceptions raised for bad user input. Each message names the file, field or point at fault."""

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
