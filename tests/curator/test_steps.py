"""The checkpointed-step log shared by the experiment runner and curation rounds: finished steps are
skipped on resume, partial values survive until their step finishes, the file is written atomically
and the callback gets snapshots."""

from __future__ import annotations

import json

import pytest

from curator.steps import StepLog
from storage.errors import DataError


def test_file_log_resumes_and_skips_finished_steps(tmp_path):
    path = tmp_path / "state.json"
    log = StepLog.in_file(path, {"version": 1, "config": {"a": 1}})
    assert json.loads(path.read_text()) == {"version": 1, "config": {"a": 1}, "steps": {},
                                            "created_at": log.record["created_at"]}
    calls = []
    result, ran = log.run("one", lambda: calls.append(1) or {"x": 1})
    assert ran and result["x"] == 1 and "finished_at" in result
    log.keep_partial("two", 42)

    again = StepLog.in_file(path, {"version": 2})  # an existing file wins over the header
    assert again.record["version"] == 1 and again.done("one") and not again.done("two")
    assert again.run("one", lambda: calls.append(2) or {"x": 2}) == (again.result("one"), False)
    assert calls == [1] and again.partial("two") == 42
    again.finish("two", {"y": 2})
    assert again.partial("two") is None
    on_disk = json.loads(path.read_text())
    assert on_disk["steps"]["two"]["y"] == 2 and on_disk["partial"] == {}
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]  # no temporary file left behind


def test_unreadable_state_names_the_file(tmp_path):
    path = tmp_path / "state.json"
    path.write_text("{not json")
    with pytest.raises(DataError, match="experiment state does not parse"):
        StepLog.in_file(path, label="experiment state")


def test_callback_gets_snapshots_not_the_live_record():
    saved: list[dict] = []
    log = StepLog({}, saved.append)
    log.keep_partial("score", 7)
    log.finish("score", {"run_id": 7})
    assert saved[0] == {"steps": {}, "partial": {"score": 7}}
    assert saved[1]["steps"]["score"]["run_id"] == 7 and saved[1]["partial"] == {}
    saved[1]["steps"].clear()
    assert log.done("score")
