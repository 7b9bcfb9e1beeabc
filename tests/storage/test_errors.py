"""The one error tree: categories, old names, messages, exit codes, pickling."""

from __future__ import annotations

import pickle

import pytest

from storage import errors as E


def test_the_tree():
    for cls in (E.SchemaError, E.ValueRangeError, E.CorruptFileError, E.EmptyInputError, E.NotFoundError,
                E.ConflictError, E.InvalidStateError):
        assert issubclass(cls, E.InputError) and issubclass(cls, E.DataError)  # `except DataError` still catches
    assert E.DataError is E.InputError and E.StateError is E.InvalidStateError
    for cls in (E.Cancelled, E.LeaseLost):
        assert issubclass(cls, E.CuratorError) and not issubclass(cls, E.InputError)
    assert (E.CuratorError.exit_code, E.InputError.exit_code, E.NotFoundError.exit_code, E.Cancelled.exit_code,
            E.LeaseLost.exit_code) == (1, 2, 2, 130, 1)


def test_old_import_paths():
    from curator.score import Cancelled
    from jobs.queue import IdempotencyConflict, LeaseLost
    from storage.catalogue import ConflictError, StateError

    assert Cancelled is E.Cancelled and LeaseLost is E.LeaseLost
    assert ConflictError is E.ConflictError and StateError is E.InvalidStateError
    assert issubclass(IdempotencyConflict, E.ConflictError)


def test_path_and_field_are_apart():
    e = E.ValueRangeError("/data/a.parquet", "NaN position", "x")
    assert (e.path, e.field, e.problem, str(e)) == ("/data/a.parquet", "x", "NaN position",
                                                    "/data/a.parquet [x]: NaN position")
    f = E.ValueRangeError(None, "must be in 1..1000", "limit")
    assert (f.path, f.field, str(f)) == (None, "limit", "limit: must be in 1..1000")
    assert str(E.DataError(None, "empty")) == "<input>: empty"


@pytest.mark.parametrize("err", [E.SchemaError("p", "bad", "col"), E.NotFoundError(None, "gone", "id"),
                                 E.LeaseLost(3, "w1"), E.Cancelled("stop")])
def test_errors_pickle(err):
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is type(err) and str(back) == str(err)


def test_cancelled_if_still_running():
    class Run:
        id, status = 4, "running"

    with pytest.raises(E.Cancelled, match="round 2 cancelled"):
        E.Cancelled.if_still_running(Run(), "round 2 cancelled")
    Run.status = "failed"
    E.Cancelled.if_still_running(Run(), "not raised")
