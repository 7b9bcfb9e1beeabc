"""The catalogue on real SQLite files and a real PostgreSQL (see conftest.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import sqlalchemy as sa

from storage.catalogue import (
    Base,
    Catalogue,
    ConflictError,
    StateError,
    catalogue_list_shards,
    catalogue_register,
    resolve_shard_path,
)
from storage.errors import DataError, NotFoundError, SchemaError, ValueRangeError
from storage.shards import sha256_file, write_corpus, write_shard
from tests.helpers import make_scenario

REPO = Path(__file__).resolve().parents[2]


def shard(tmp_path: Path, name: str, n: int = 3, first: int = 0, **kw):
    info = write_shard(tmp_path / name, [make_scenario(first + i, n_agents=3, **kw) for i in range(n)])
    return tmp_path / f"{name}.tracks.parquet", info


# --------------------------------------------------------------------------------------------
# schema / connection
# --------------------------------------------------------------------------------------------
def test_migrations_create_the_orm_schema_and_are_idempotent(catalogue):
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    head = catalogue.head_revision()
    assert head and catalogue.current_revision() == head
    assert catalogue.migrate() == head  # a second run is a no-op
    again = Catalogue(catalogue.url)  # opening migrates again: still fine
    again.close()
    with catalogue.engine.connect() as c:
        tables = set(sa.inspect(c).get_table_names())
        assert {"shards", "models", "scoring_runs", "scoring_run_shards", "selections", "jobs", "api_keys",
                "alembic_version"} <= tables
        diff = compare_metadata(MigrationContext.configure(c, opts={"compare_type": True}), Base.metadata)
    assert diff == []
    assert catalogue.counts() == {t: 0 for t in ("shards", "models", "scoring_runs", "scoring_run_shards",
                                                 "selections", "jobs", "api_keys", "idempotency_keys",
                                                 "model_events", "policies", "policy_rounds", "retention_plans")}
    assert catalogue.integrity_check() == []


def test_sqlite_connections_use_wal_busy_timeout_and_foreign_keys(tmp_path):
    cat = Catalogue(f"sqlite:///{tmp_path / 'c.db'}")
    with cat.engine.connect() as c:
        assert c.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert c.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert c.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 5000
    with pytest.raises(sa.exc.IntegrityError):  # foreign keys are enforced
        with cat.session() as s, s.begin():
            s.execute(sa.text("INSERT INTO scoring_runs (model_id, status, shard_count, shards_done, "
                              "shards_failed, rows, created_at) VALUES (999, 'queued', 1, 0, 0, 0, '2020-01-01')"))
    cat.close()


def test_url_comes_from_argument_then_env_then_default(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("CURATOR_CATALOGUE", raising=False)
    Catalogue().close()
    assert (tmp_path / "curator.db").exists()
    monkeypatch.setenv("CURATOR_CATALOGUE", f"sqlite:///{tmp_path / 'env.db'}")
    cat = Catalogue()
    assert cat.url.endswith("env.db") and (tmp_path / "env.db").exists()
    cat.close()
    cat = Catalogue(f"sqlite:///{tmp_path / 'arg.db'}")
    assert cat.url.endswith("arg.db")
    cat.close()
    with pytest.raises(DataError, match="not a database URL"):
        Catalogue("this is not a url")


# --------------------------------------------------------------------------------------------
# shards
# --------------------------------------------------------------------------------------------
def test_register_shard_reads_counts_from_the_footer(catalogue, tmp_path):
    path, info = shard(tmp_path, "s0", n=4)
    rec = catalogue.register_shard(path)
    assert rec.scenario_count == 4 and rec.agent_count == info.agents == 12
    assert rec.scored_agent_count == info.scored_agents
    assert rec.checksum == sha256_file(path) == info.sha256
    assert rec.bytes == info.bytes
    assert (rec.num_observed, rec.num_future, rec.sample_rate_hz) == (50, 60, 10.0)
    assert rec.source == "test" and rec.name == "s0" and rec.format == "curator-shard-v1"
    assert rec.path == path.resolve() and rec.uri.startswith("file://")
    json.dumps(rec.to_dict())
    assert catalogue.get_shard(rec.id) == rec


def test_register_is_idempotent_for_the_same_file(catalogue, tmp_path):
    path, _ = shard(tmp_path, "s0")
    a = catalogue.register_shard(path)
    b = catalogue.register_shard(path)
    c = catalogue.register_shard(tmp_path / "s0")  # the shard prefix names the same file
    assert a == b == c
    assert catalogue.counts()["shards"] == 1


def test_register_refuses_a_changed_file_under_a_known_uri(catalogue, tmp_path):
    path, _ = shard(tmp_path, "s0", n=2)
    catalogue.register_shard(path)
    shard(tmp_path, "s0", n=3, first=10)  # rewritten with other content
    with pytest.raises(ConflictError, match="immutable"):
        catalogue.register_shard(path)
    assert catalogue.counts()["shards"] == 1


def test_register_corpus_is_idempotent_and_lists_in_pages(catalogue, tmp_path):
    man = write_corpus(tmp_path / "corpus", (make_scenario(i, n_agents=3) for i in range(10)), source="test",
                       shard_size=2)
    rows = catalogue.register_corpus(tmp_path / "corpus")
    assert [r.name for r in rows] == [s.name for s in man.shards] and len(rows) == 5
    assert sum(r.scenario_count for r in rows) == 10
    assert [r.id for r in catalogue.register_corpus(tmp_path / "corpus")] == [r.id for r in rows]
    page1 = catalogue.list_shards(limit=2)
    page2 = catalogue.list_shards(limit=2, after_id=page1[-1].id)
    page3 = catalogue.list_shards(limit=2, after_id=page2[-1].id)
    assert [r.id for r in page1 + page2 + page3] == [r.id for r in rows]
    out = catalogue_list_shards(catalogue.url, limit=3)
    assert len(out["shards"]) == 3 and out["next_after_id"] == out["shards"][-1]["id"]
    res = catalogue_register(tmp_path / "corpus", url=catalogue.url)
    assert res["scenarios"] == 10 and len(res["shards"]) == 5
    json.dumps(res)


def test_register_refuses_missing_paths_and_non_shards(catalogue, tmp_path):
    with pytest.raises(NotFoundError, match="no such shard"):
        catalogue.register_shard(tmp_path / "nope.tracks.parquet")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(SchemaError, match="not a shard"):
        catalogue.register_shard(tmp_path / "notes.txt")
    fake = tmp_path / "fake.tracks.parquet"
    pq.write_table(pa.table({"x": [1, 2]}), fake)  # Parquet, but without the curator index
    with pytest.raises(SchemaError, match="not a curator shard"):
        catalogue.register_shard(fake)
    garbage = tmp_path / "garbage.tracks.parquet"
    garbage.write_bytes(b"PAR1 this is not parquet")
    with pytest.raises(DataError, match="not a readable Parquet"):
        catalogue.register_shard(garbage)
    path, _ = shard(tmp_path, "s0")
    with pytest.raises(SchemaError, match="map file"):
        catalogue.register_shard(tmp_path / "s0.map.parquet")
    with pytest.raises(SchemaError, match="is a directory"):
        catalogue.register_shard(tmp_path)
    with pytest.raises(NotFoundError):
        catalogue.register_corpus(tmp_path / "no-such-dir")
    with pytest.raises(SchemaError, match="not a directory"):
        catalogue.register_corpus(path)
    assert catalogue.counts()["shards"] == 0


def test_register_refuses_paths_outside_the_data_roots(catalogue, tmp_path):
    root = tmp_path / "root"
    outside = tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    inside_path, _ = shard(root, "in")
    out_path, _ = shard(outside, "out")
    roots = [root]
    assert catalogue.register_shard(inside_path, data_roots=roots).name == "in"
    with pytest.raises(DataError, match="outside the data roots"):
        catalogue.register_shard(out_path, data_roots=roots)
    # `..` climbing out of the root
    with pytest.raises(DataError, match="outside the data roots"):
        catalogue.register_shard(root / ".." / "outside" / "out.tracks.parquet", data_roots=roots)
    # a symlink inside the root that points outside it
    (root / "link.tracks.parquet").symlink_to(out_path)
    with pytest.raises(DataError, match="outside the data roots"):
        catalogue.register_shard(root / "link.tracks.parquet", data_roots=roots)
    # a symlinked directory escaping the root
    (root / "escape").symlink_to(outside, target_is_directory=True)
    with pytest.raises(DataError, match="outside the data roots"):
        catalogue.register_shard(root / "escape" / "out.tracks.parquet", data_roots=roots)
    with pytest.raises(DataError, match="outside the data roots"):
        catalogue.register_corpus(root / "escape", data_roots=roots)
    # a missing file outside the roots is refused as outside (no existence oracle)
    with pytest.raises(DataError, match="outside the data roots"):
        catalogue.register_shard(outside / "missing.tracks.parquet", data_roots=roots)
    # a shard whose map file is a symlink out of the root
    shard(outside, "m")
    (root / "m.tracks.parquet").write_bytes((outside / "m.tracks.parquet").read_bytes())
    (root / "m.map.parquet").symlink_to(outside / "m.map.parquet")
    with pytest.raises(DataError, match="map file .* outside the data roots"):
        catalogue.register_shard(root / "m.tracks.parquet", data_roots=roots)
    assert catalogue.counts()["shards"] == 1


def test_data_roots_from_the_constructor_and_environment(catalogue_url, tmp_path, monkeypatch):
    root = tmp_path / "root"
    root.mkdir()
    out_path, _ = shard(tmp_path, "out")
    cat = Catalogue(catalogue_url, data_roots=[root])
    with pytest.raises(DataError, match="outside the data roots"):
        cat.register_shard(out_path)
    cat.close()
    monkeypatch.setenv("CURATOR_DATA_ROOTS", str(root))
    cat = Catalogue(catalogue_url)
    with pytest.raises(DataError, match="outside the data roots"):
        cat.register_shard(out_path)
    cat.close()
    assert resolve_shard_path(out_path, data_roots=[tmp_path]) == out_path.resolve()


# --------------------------------------------------------------------------------------------
# models, runs, selections
# --------------------------------------------------------------------------------------------
def test_models_lineage_and_stages(catalogue):
    a = catalogue.add_model("runs/a/model.pt", "evidential", config={"num_observed": 50, "num_future": 60},
                            metrics={"minADE": 1.2}, stage="production")
    b = catalogue.add_model("runs/b/model.pt", "evidential", parent_id=a.id)
    assert b.parent_id == a.id and b.stage == "candidate" and b.config == {}
    assert catalogue.get_model(a.id).metrics == {"minADE": 1.2}
    catalogue.set_model_stage(b.id, "production")  # the previous production model is archived
    assert catalogue.get_model(a.id).stage == "archived"
    assert [m.id for m in catalogue.list_models(stage="production")] == [b.id]
    assert [m.id for m in catalogue.list_models(limit=1, after_id=a.id)] == [b.id]
    with pytest.raises(ValueRangeError, match="stage"):
        catalogue.add_model("x", "evidential", stage="deployed")
    with pytest.raises(NotFoundError, match="parent model 999"):
        catalogue.add_model("x", "evidential", parent_id=999)
    with pytest.raises(NotFoundError, match="selection 999"):
        catalogue.add_model("x", "evidential", training_selection_id=999)
    with pytest.raises(NotFoundError, match="model 999"):
        catalogue.get_model(999)
    with pytest.raises(ValueRangeError, match="JSON"):
        catalogue.add_model("x", "evidential", metrics={"bad": object()})
    json.dumps(b.to_dict())


def test_scoring_run_lifecycle(catalogue, tmp_path):
    s0 = catalogue.register_shard(shard(tmp_path, "s0")[0])
    s1 = catalogue.register_shard(shard(tmp_path, "s1", first=5)[0])
    s2 = catalogue.register_shard(shard(tmp_path, "s2", first=9)[0])
    m = catalogue.add_model("m.pt", "evidential", config={"model": {"num_observed": 50, "num_future": 60}})
    run = catalogue.create_scoring_run(m.id, [s0.id, s1.id, s2.id])
    assert run.status == "queued" and run.shard_count == 3 and run.shards_pending == 3
    assert [s.status for s in run.shards] == ["pending"] * 3
    run = catalogue.mark_shard_done(run.id, s0.id, 120, "scores/run=1/shard=1.parquet")
    assert run.status == "running" and run.rows == 120 and run.shards_done == 1 and run.started_at
    # a repeat of the same report is a no-op; a different one conflicts
    assert catalogue.mark_shard_done(run.id, s0.id, 120, "scores/run=1/shard=1.parquet").rows == 120
    with pytest.raises(ConflictError):
        catalogue.mark_shard_done(run.id, s0.id, 7, "elsewhere.parquet")
    run = catalogue.mark_shard_failed(run.id, s1.id, "CUDA out of memory")
    assert run.shards_failed == 1
    with pytest.raises(StateError, match="1 pending"):
        catalogue.finish_run(run.id)
    run = catalogue.mark_shard_done(run.id, s1.id, 80, "scores/s1.parquet")  # retried after the failure
    assert (run.shards_done, run.shards_failed, run.rows) == (2, 0, 200)
    run = catalogue.mark_shard_done(run.id, s2.id, 5, "scores/s2.parquet")
    run = catalogue.finish_run(run.id)
    assert run.status == "succeeded" and run.finished_at and run.shards_pending == 0
    assert {s.shard_id: s.rows for s in catalogue.get_run(run.id).shards} == {s0.id: 120, s1.id: 80, s2.id: 5}
    with pytest.raises(StateError, match="succeeded"):
        catalogue.mark_shard_failed(run.id, s2.id, "late")
    assert catalogue.finish_run(run.id).status == "succeeded"  # idempotent
    # a run closed with an error
    run2 = catalogue.create_scoring_run(m.id, [s0.id])
    run2 = catalogue.finish_run(run2.id, error="cancelled by user")
    assert run2.status == "failed" and run2.error == "cancelled by user"
    assert [r.id for r in catalogue.list_runs(model_id=m.id)] == [run.id, run2.id]
    assert catalogue.integrity_check() == []
    json.dumps(catalogue.get_run(run.id).to_dict())


def test_scoring_run_refuses_bad_requests(catalogue, tmp_path):
    s0 = catalogue.register_shard(shard(tmp_path, "s0")[0])
    m = catalogue.add_model("m.pt", "evidential")
    other = catalogue.add_model("eth.pt", "evidential", config={"num_observed": 8, "num_future": 12})
    with pytest.raises(NotFoundError, match="model 999"):
        catalogue.create_scoring_run(999, [s0.id])
    with pytest.raises(NotFoundError, match="shards \\[999\\]"):
        catalogue.create_scoring_run(m.id, [s0.id, 999])
    with pytest.raises(ValueRangeError, match="at least one"):
        catalogue.create_scoring_run(m.id, [])
    with pytest.raises(ValueRangeError, match="more than once"):
        catalogue.create_scoring_run(m.id, [s0.id, s0.id])
    with pytest.raises(DataError, match="num_observed=50, model .* expects 8"):
        catalogue.create_scoring_run(other.id, [s0.id])
    run = catalogue.create_scoring_run(m.id, [s0.id])
    with pytest.raises(NotFoundError, match="not part of scoring run"):
        catalogue.mark_shard_done(run.id, 999, 1, "x")
    with pytest.raises(NotFoundError, match="scoring run 999"):
        catalogue.get_run(999)
    with pytest.raises(ValueRangeError, match="rows"):
        catalogue.mark_shard_done(run.id, s0.id, -1, "x")
    assert catalogue.counts()["scoring_runs"] == 1


def test_selections_are_stored_and_idempotent_on_content(catalogue, tmp_path):
    s0 = catalogue.register_shard(shard(tmp_path, "s0")[0])
    m = catalogue.add_model("m.pt", "evidential")
    run = catalogue.create_scoring_run(m.id, [s0.id])
    ids = [f"scn-{i:06d}" for i in range(50_000)]
    h = "ab" * 32
    a = catalogue.create_selection("uncertainty", {"kind": "count", "value": 50_000}, 7, {"scoring_run": run.id},
                                   ids, h, scoring_run_id=run.id, model_id=m.id, bytes=123)
    assert a.created and a.count == 50_000 and a.scenario_ids is None
    b = catalogue.create_selection("uncertainty", {"kind": "count", "value": 50_000}, 7, {"scoring_run": run.id},
                                   ids, h, scoring_run_id=run.id)
    assert b.id == a.id and not b.created
    got = catalogue.get_selection(a.id)
    assert got.scenario_ids == ids and got.inputs == {"scoring_run": run.id} and got.bytes == 123
    assert catalogue.find_selection(h).id == a.id and catalogue.find_selection("cd" * 32) is None
    assert [s.id for s in catalogue.list_selections(scoring_run_id=run.id)] == [a.id]
    with pytest.raises(ValueRangeError, match="content_sha256"):
        catalogue.create_selection("random", {}, 0, {}, [], "not-a-hash")
    with pytest.raises(NotFoundError, match="scoring run 999"):
        catalogue.create_selection("random", {}, 0, {}, [], "ef" * 32, scoring_run_id=999)
    with pytest.raises(NotFoundError, match="selection 999"):
        catalogue.get_selection(999)
    trained = catalogue.add_model("m2.pt", "evidential", parent_id=m.id, training_selection_id=a.id)
    assert trained.training_selection_id == a.id
    assert catalogue.counts()["selections"] == 1


# --------------------------------------------------------------------------------------------
# concurrency
# --------------------------------------------------------------------------------------------
def test_concurrent_threads_do_not_corrupt_the_catalogue(catalogue, tmp_path):
    n_threads = 8
    paths = {t: [shard(tmp_path, f"t{t}-{k}", n=1, first=100 * t + k)[0] for k in range(2)]
             for t in range(n_threads)}
    shared_path = shard(tmp_path, "shared", n=1, first=999)[0]
    model = catalogue.add_model("m.pt", "evidential")
    errors: list[BaseException] = []
    barrier = threading.Barrier(n_threads)

    def work(t: int) -> None:
        try:
            barrier.wait()
            ids = [catalogue.register_shard(p).id for p in paths[t]]
            shared = catalogue.register_shard(shared_path)  # every thread races on this one
            run = catalogue.create_scoring_run(model.id, ids + [shared.id])
            for i, sid in enumerate(ids + [shared.id]):
                catalogue.mark_shard_done(run.id, sid, 10 + i, f"scores/{run.id}/{sid}.parquet")
            catalogue.finish_run(run.id)
            for k in range(3):  # distinct selections
                h = f"{t:02x}{k:02x}".ljust(64, "0")
                catalogue.create_selection("random", {"kind": "count", "value": 1}, t, {"t": t, "k": k},
                                           [f"scn-{t}-{k}"], h, scoring_run_id=run.id)
            for k in range(2):  # the same two selections from every thread
                catalogue.create_selection("uncertainty", {"kind": "count", "value": 1}, 0, {"shared": k},
                                           ["scn-shared"], ("f" * 63) + str(k))
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(n_threads)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors, errors
    counts = catalogue.counts()
    assert counts["shards"] == 2 * n_threads + 1
    assert counts["selections"] == 3 * n_threads + 2
    assert counts["scoring_runs"] == n_threads and counts["scoring_run_shards"] == 3 * n_threads
    assert all(r.status == "succeeded" and r.rows == 33 for r in catalogue.list_runs())
    assert catalogue.integrity_check() == []


WORKER = textwrap.dedent("""
    import sys, json
    sys.path.insert(0, {repo!r})
    from storage.catalogue import Catalogue
    url, worker, paths, shared = sys.argv[1], int(sys.argv[2]), json.loads(sys.argv[3]), sys.argv[4]
    cat = Catalogue(url)  # the first processes race on the migration of an empty database
    ids = [cat.register_shard(p).id for p in paths] + [cat.register_shard(shared).id]
    m = cat.add_model(f"m{{worker}}.pt", "evidential")
    run = cat.create_scoring_run(m.id, ids)
    for sid in ids:
        cat.mark_shard_done(run.id, sid, 5, f"s/{{sid}}")
    cat.finish_run(run.id)
    for k in range(4):
        cat.create_selection("random", {{}}, k, {{"w": worker, "k": k}}, ["a", "b"], f"{{worker:02x}}{{k:02x}}".ljust(64, "0"))
    cat.create_selection("random", {{}}, 0, {{}}, ["same"], "e" * 64)
    print("ok")
""")


def test_concurrent_processes_do_not_corrupt_the_catalogue(catalogue_url, tmp_path):
    n_proc = 4
    paths = {w: [str(shard(tmp_path, f"p{w}-{k}", n=1, first=10 * w + k)[0]) for k in range(2)] for w in range(n_proc)}
    shared_path = str(shard(tmp_path, "shared", n=1, first=777)[0])
    code = WORKER.format(repo=str(REPO))
    env = {k: v for k, v in os.environ.items() if k != "CURATOR_DATA_ROOTS"}
    procs = [subprocess.Popen([sys.executable, "-c", code, catalogue_url, str(w), json.dumps(paths[w]), shared_path],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for w in range(n_proc)]
    outs = [p.communicate(timeout=120) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err
        assert out.strip() == "ok"
    cat = Catalogue(catalogue_url)
    counts = cat.counts()
    assert counts["shards"] == 2 * n_proc + 1
    assert counts["models"] == n_proc and counts["scoring_runs"] == n_proc
    assert counts["selections"] == 4 * n_proc + 1
    assert cat.integrity_check() == []
    assert cat.current_revision() == cat.head_revision()
    cat.close()


def test_a_catalogue_from_a_newer_version_is_refused(catalogue_url):
    cat = Catalogue(catalogue_url)
    with cat.engine.begin() as c:
        c.execute(sa.text("UPDATE alembic_version SET version_num = '9999_future'"))
    cat.close()
    with pytest.raises(SchemaError, match="newer version"):
        Catalogue(catalogue_url)
