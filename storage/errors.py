"""Typed errors for bad input data.

Every reader raises a subclass of :class:`DataError` naming the offending file (and field, when
there is one) and the problem, so the CLI can print one line and exit with code 2.
"""

from __future__ import annotations

from pathlib import Path


class DataError(Exception):
    """Input data that cannot be used. ``str(err)`` is a complete one-line message."""

    def __init__(self, path: str | Path | None, problem: str, field: str | None = None):
        self.path = str(path) if path is not None else None
        self.field = field
        self.problem = problem
        where = self.path or "<input>"
        if field:
            where = f"{where} [{field}]"
        super().__init__(f"{where}: {problem}")

    def __reduce__(self):  # picklable across process pools (the default would pass only the message)
        return (type(self), (self.path, self.problem, self.field))


class SchemaError(DataError):
    """Missing, misnamed or wrongly typed columns / keys."""


class ValueRangeError(DataError):
    """Values that parse but are invalid (NaN/inf positions, negative counts, ...)."""


class CorruptFileError(DataError):
    """A file that cannot be parsed at all (truncated Parquet, broken JSON, ...)."""


class EmptyInputError(DataError):
    """A directory or file that holds no scenarios."""


class NotFoundError(DataError):
    """A path or id that does not exist."""
