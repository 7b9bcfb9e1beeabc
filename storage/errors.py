"""The one error tree of curator (the lowest layer, so every layer raises and catches the same classes).

::

    CuratorError                         exit 1
    ├── InputError (= DataError)         exit 2   what the caller gave cannot be used
    │   ├── SchemaError                           missing / misnamed / wrongly typed columns or keys
    │   ├── ValueRangeError                       values that parse but are invalid
    │   ├── CorruptFileError                      a file that cannot be parsed at all
    │   ├── EmptyInputError                       a directory or file without scenarios
    │   ├── NotFoundError                         a path or id that does not exist
    │   ├── ConflictError                         contradicts what is already recorded
    │   └── InvalidStateError (= StateError)      not allowed in the record's current state
    ├── Cancelled                        exit 130 the caller asked a pipeline to stop
    └── LeaseLost                        exit 1   a worker no longer holds its job

Not found, conflict and invalid state sit under :class:`InputError` because each names the caller's
path, id or field and retrying the same request cannot help; ``except DataError`` (the old name)
keeps catching them everywhere. :class:`Cancelled` and :class:`LeaseLost` are not about the input.

``exit_code`` is what the CLI exits with for each class; the HTTP status of each class is mapped in
one place, :mod:`api.problems`.
"""

from __future__ import annotations

from pathlib import Path


class CuratorError(Exception):
    """Every error curator raises on purpose; ``str(err)`` is a complete one-line message."""

    exit_code = 1


class InputError(CuratorError):
    """Input that cannot be used: ``path`` is the offending file or record (None when there is none),
    ``field`` the offending column, key or request field, ``problem`` what is wrong with it."""

    exit_code = 2

    def __init__(self, path: str | Path | None, problem: str, field: str | None = None):
        self.path = str(path) if path is not None else None
        self.field = field
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")

    @property
    def where(self) -> str:
        """``path [field]``, ``path``, or ``field`` alone when the error is about a request field."""
        if self.path is None:
            return self.field or "<input>"
        return f"{self.path} [{self.field}]" if self.field else self.path

    def __reduce__(self):  # picklable across process pools (the default would pass only the message)
        return (type(self), (self.path, self.problem, self.field))


DataError = InputError  # the historical name: every reader raises it or a subclass


class SchemaError(InputError):
    """Missing, misnamed or wrongly typed columns / keys."""


class ValueRangeError(InputError):
    """Values that parse but are invalid (NaN/inf positions, negative counts, ...)."""


class CorruptFileError(InputError):
    """A file that cannot be parsed at all (truncated Parquet, broken JSON, ...)."""


class EmptyInputError(InputError):
    """A directory or file that holds no scenarios."""


class NotFoundError(InputError):
    """A path or id that does not exist."""


class ConflictError(InputError):
    """The request contradicts what is already recorded (e.g. a shard whose file changed)."""


class InvalidStateError(InputError):
    """An operation not allowed in the record's current state (e.g. marking a finished run)."""


StateError = InvalidStateError  # the historical name (storage.catalogue.StateError)


class Cancelled(CuratorError):
    """Raised by a pipeline between batches, epochs or steps when its cancel check says stop."""

    exit_code = 130

    @classmethod
    def if_still_running(cls, run, message: str) -> None:
        """Raise ``Cancelled(message)`` when the scoring ``run`` (a ``RunRecord``) is still running:
        ``curator.score.score`` returns it so, resumable, when its cancel check stopped it between shards."""
        if run.status == "running":
            raise cls(message)


class LeaseLost(CuratorError):
    """This worker no longer holds the job (it was re-queued or finished elsewhere)."""

    def __init__(self, job_id: int, worker_id: str):
        self.job_id, self.worker_id = job_id, worker_id
        super().__init__(f"job {job_id}: worker {worker_id} no longer holds this job")

    def __reduce__(self):
        return (type(self), (self.job_id, self.worker_id))
