"""Shards, catalogue and score store on S3, against a real S3 HTTP server (moto) on 127.0.0.1.

The server speaks the S3 REST protocol; curator reaches it through pyarrow's S3 client exactly as it
would reach AWS / MinIO, configured only by the environment (AWS_* keys, CURATOR_S3_ENDPOINT).
"""

from __future__ import annotations

import logging
import socket
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from storage import uri
from storage.catalogue import Catalogue, catalogue_register
from storage.errors import DataError, NotFoundError, ValueRangeError
from storage.scores import ScoreStore, score_file_rows, write_score_file
from storage.shards import (CorpusManifest, ShardReader, iter_corpus, read_scenario, shard_paths, write_corpus,
                            write_shard)
from storage.synthetic import SyntheticConfig, generate_scenarios
from tests.helpers import assert_same_scenario, synthetic_score_table

moto_server = pytest.importorskip("moto.server", reason="moto[server] is in the [test] extra")

BUCKET = "curator-test"
CFG = SyntheticConfig(num_observed=20, num_future=30, min_agents=6, max_agents=10)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3():
    """A moto S3 server on a free loopback port, the environment pointing at it, one empty bucket."""
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    port = _free_port()
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    mp = pytest.MonkeyPatch()
    endpoint = f"http://127.0.0.1:{port}"
    for k, v in {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_REGION": "us-east-1",
                 "CURATOR_S3_ENDPOINT": endpoint, "AWS_EC2_METADATA_DISABLED": "true",
                 "NO_PROXY": "127.0.0.1,localhost", "no_proxy": "127.0.0.1,localhost"}.items():
        mp.setenv(k, v)
    for k in ("AWS_SESSION_TOKEN", "AWS_PROFILE", "HTTP_PROXY", "HTTPS_PROXY", "http_proxy", "https_proxy"):
        mp.delenv(k, raising=False)
    import boto3

    boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1", aws_access_key_id="testing",
                 aws_secret_access_key="testing").create_bucket(Bucket=BUCKET)
    try:
        yield f"s3://{BUCKET}"
    finally:
        mp.undo()
        server.stop()


@pytest.fixture(scope="module")
def corpora(s3, tmp_path_factory):
    """The same 36 synthetic scenarios written locally and to s3://<bucket>/data/corpus (3 shards)."""
    d = tmp_path_factory.mktemp("s3corpus")
    local = d / "corpus"
    remote = f"{s3}/data/corpus"
    man_l = write_corpus(local, generate_scenarios(36, seed=3, config=CFG), source="synthetic", shard_size=12)
    man_r = write_corpus(remote, generate_scenarios(36, seed=3, config=CFG), source="synthetic", shard_size=12)
    return d, local, remote, man_l, man_r


# --------------------------------------------------------------------------------------------
# locations
# --------------------------------------------------------------------------------------------
def test_locations_normalise_and_refuse_climbing_out_of_the_bucket():
    assert uri.normalize("s3://b/a//./x/../y/") == "s3://b/a/y"
    assert uri.normalize(Path("s3://b/k")) == "s3://b/k"  # what Path() makes of an s3 URI is accepted
    assert isinstance(uri.normalize("rel/dir"), Path) and not uri.is_remote("name:with:colon")
    assert uri.normalize("file:///tmp/a%20b") == Path("/tmp/a b")
    assert uri.to_uri("s3://b/k") == "s3://b/k" and uri.to_uri("/tmp/x") == "file:///tmp/x"
    root = uri.normalize("s3://b/data")
    assert root / "run=1" == "s3://b/data/run=1" and (root / "x").parent == root and (root / "x").name == "x"
    assert uri.is_inside("s3://b/data/x", "s3://b/data") and not uri.is_inside("s3://b/data-evil/x", "s3://b/data")
    assert not uri.is_inside("s3://b/data/x", "/data") and not uri.is_inside("/data/x", "s3://b/data")
    assert uri.split_roots("s3://b/p:/local/data:file:///srv/x") == ["s3://b/p", "/local/data", "file:///srv/x"]
    with pytest.raises(ValueRangeError, match="above the bucket"):
        uri.normalize("s3://b/../other/x")
    with pytest.raises(ValueRangeError, match="unsupported URI scheme"):
        uri.normalize("gs://b/x")


def test_atomic_writes_listing_and_checksums(s3, tmp_path):
    small = f"{s3}/misc/small.bin"
    uri.atomic_write_bytes(small, b"hello")
    assert uri.read_bytes(small) == b"hello" and uri.size(small) == 5 and uri.is_file(small)
    assert uri.is_dir(f"{s3}/misc") and not uri.exists(f"{s3}/misc/nope")
    big = tmp_path / "big.bin"
    big.write_bytes(bytes(range(256)) * ((uri.SINGLE_PUT_BYTES + 4096) // 256))  # over the single-PUT size
    uri.put_file(big, f"{s3}/misc/big.bin")  # temp key + server-side copy
    assert uri.sha256_file(f"{s3}/misc/big.bin") == uri.sha256_file(big)
    names = [n for n, _, is_file in uri.list_dir(f"{s3}/misc") if is_file]
    assert names == ["big.bin", "small.bin"]  # no temporary object left behind
    with pytest.raises(NotFoundError):
        uri.read_bytes(f"{s3}/misc/nope")


# --------------------------------------------------------------------------------------------
# shards
# --------------------------------------------------------------------------------------------
def test_corpus_round_trip_equals_the_local_copy(corpora):
    d, local, remote, man_l, man_r = corpora
    assert man_r.to_dict() == man_l.to_dict()
    assert CorpusManifest.load(remote).to_dict() == man_l.to_dict()
    paths = shard_paths(remote)
    assert paths == [f"{remote}/shard-0000{i}.tracks.parquet" for i in range(3)]
    for p_l, p_r in zip(shard_paths(local), paths):  # byte-identical objects
        assert uri.sha256_file(p_r) == uri.sha256_file(p_l)
        assert uri.read_bytes(p_r.replace(".tracks.", ".map.")) == Path(str(p_l).replace(".tracks.", ".map.")).read_bytes()
    n = 0
    for a, b in zip(iter_corpus(local), iter_corpus(remote), strict=True):
        assert_same_scenario(a, b)
        assert a.size_bytes == b.size_bytes and a.shard == b.shard
        n += 1
    assert n == 36
    r = ShardReader(f"{remote}/shard-00001")  # the shard prefix works too
    assert isinstance(r.path, str) and r.path.endswith("shard-00001.tracks.parquet") and len(r) == 12
    sid = r.scenario_ids[5]
    assert_same_scenario(read_scenario(remote, sid), read_scenario(local, sid))


def test_shard_listing_without_manifest_and_missing_objects(s3, corpora):
    d, local, remote, *_ = corpora
    info = write_shard(f"{s3}/loose/one", generate_scenarios(3, seed=9, config=CFG))
    assert info.scenarios == 3
    assert shard_paths(f"{s3}/loose") == [f"{s3}/loose/one.tracks.parquet"]
    assert shard_paths(f"{s3}/loose/one") == [f"{s3}/loose/one.tracks.parquet"]
    with pytest.raises(NotFoundError):
        shard_paths(f"{s3}/nothing/here")
    with pytest.raises(NotFoundError):
        ShardReader(f"{s3}/nothing/shard")
    with pytest.raises(DataError, match="duplicate"):  # errors name the destination, nothing is uploaded
        scn = next(generate_scenarios(1, seed=9, config=CFG))
        write_shard(f"{s3}/dup/x", [scn, scn])
    assert not uri.exists(f"{s3}/dup")


# --------------------------------------------------------------------------------------------
# catalogue
# --------------------------------------------------------------------------------------------
def test_catalogue_registers_s3_shards_inside_the_roots_only(s3, corpora, tmp_path, monkeypatch):
    d, local, remote, man_l, _ = corpora
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}", data_roots=[f"{s3}/data"])
    rows = cat.register_corpus(remote)
    assert [r.uri for r in rows] == [f"{remote}/shard-0000{i}.tracks.parquet" for i in range(3)]
    assert [r.checksum for r in rows] == [s.sha256 for s in man_l.shards]
    assert sum(r.scenario_count for r in rows) == 36 and all(r.is_remote for r in rows)
    assert rows[0].bytes == man_l.shards[0].bytes
    assert rows[0].path == rows[0].uri and ShardReader(rows[0].path).name == "shard-00000"
    again = cat.register_shard(f"{s3}/data/corpus/./sub/../shard-00000")  # normalised, idempotent
    assert again.id == rows[0].id
    for outside in (f"{s3}/data/../elsewhere/shard-00000.tracks.parquet",  # '..' out of the root
                    f"{s3}/data-evil/shard-00000.tracks.parquet",  # a sibling prefix, not a child
                    f"s3://other-bucket/data/corpus/shard-00000.tracks.parquet",
                    str(local / "shard-00000.tracks.parquet")):  # a local file under s3-only roots
        with pytest.raises(DataError, match="outside the data roots"):
            cat.register_shard(outside)
    with pytest.raises(DataError, match="outside the data roots"):
        cat.register_corpus(f"{s3}/data/../loose")
    with pytest.raises(DataError, match="map file"):
        cat.register_shard(f"{remote}/shard-00000.map.parquet")
    with pytest.raises(NotFoundError):
        cat.register_shard(f"{s3}/data/corpus/shard-00009")
    # the CLI's entry point: a prefix is a corpus, a shard URI one shard; Path() mangling is tolerated
    reg = catalogue_register(Path(remote), f"sqlite:///{tmp_path / 'cat.db'}", [f"{s3}/data"])
    assert [r["id"] for r in reg["shards"]] == [r.id for r in rows] and reg["scenarios"] == 36
    with pytest.raises(DataError, match="outside the data roots"):
        catalogue_register(f"{s3}/loose", f"sqlite:///{tmp_path / 'cat.db'}", [f"{s3}/data"])
    # local shards keep working beside s3 roots; CURATOR_DATA_ROOTS may mix both
    monkeypatch.setenv("CURATOR_DATA_ROOTS", f"{s3}/data:{d}")
    cat2 = Catalogue(f"sqlite:///{tmp_path / 'cat2.db'}")
    local_row = cat2.register_shard(local / "shard-00000.tracks.parquet")
    assert local_row.uri.startswith("file://") and isinstance(local_row.path, Path) and local_row.path.exists()
    assert cat2.register_shard(f"{remote}/shard-00002").uri.startswith("s3://")
    with pytest.raises(DataError, match="outside the data roots"):
        cat2.register_shard(f"{s3}/loose/one.tracks.parquet")


# --------------------------------------------------------------------------------------------
# score store
# --------------------------------------------------------------------------------------------
def test_score_store_on_s3_matches_local(s3, tmp_path):
    local, remote = ScoreStore(tmp_path / "scores", threads=1), ScoreStore(f"{s3}/scores-syn", threads=1)
    for sid in (1, 2):
        t = synthetic_score_table(sid, 40, latent_dim=4, seed=7)
        info_l, info_r = local.write(5, sid, t), remote.write(5, sid, t)
        assert info_r["path"] == f"{s3}/scores-syn/run=5/shard={sid}.parquet"
        assert info_r["sha256"] == info_l["sha256"] and info_r["bytes"] == info_l["bytes"]
    with pytest.raises(DataError, match="immutable"):
        remote.write(5, 1, synthetic_score_table(1, 3))
    assert score_file_rows(remote.path(5, 1)) == 160 and score_file_rows(remote.path(5, 3)) is None
    assert remote.runs() == [5] == local.runs()
    snap_l, snap_r = local.snapshot(5), remote.snapshot(5)
    assert snap_r.digest == snap_l.digest and snap_r.shard_ids == (1, 2)
    assert remote.top_agents(5, k=25) == local.top_agents(5, k=25)
    assert remote.count(5, {"behaviour": "turn"}) == local.count(5, {"behaviour": "turn"})
    assert remote.scenario_scores(5, agg="mean").equals(local.scenario_scores(5, agg="mean"))
    p_l, p_r = local.page(5, limit=30), remote.page(5, limit=30)
    assert p_r == p_l
    assert remote.page(5, limit=30, page_token=p_r["next_page_token"]) == local.page(5, limit=30,
                                                                                     page_token=p_l["next_page_token"])
    assert remote.top_agents(5, k=5, filters={"shard": [2]}) == local.top_agents(5, k=5, filters={"shard": [2]})
    with remote.scenario_pool(5, latent=True) as pr, local.scenario_pool(5, latent=True) as pl:
        assert pr.top(10).equals(pl.top(10)) and pr.size == pl.size == 80
    with pytest.raises(NotFoundError):
        remote.snapshot(6)
    write_score_file(f"{s3}/scores-syn/run=6/shard=1.parquet", synthetic_score_table(1, 2))
    assert remote.runs() == [5, 6]


def test_scoring_pipeline_on_s3_matches_local(s3, corpora, tmp_path):
    import torch

    from curator.score import score
    from curator.train import TrainConfig, train

    torch.set_num_threads(1)
    d, local, remote, *_ = corpora
    res = train(local, tmp_path / "run", head="evidential", progress=False,
                config=TrainConfig(epochs=1, batch_size=8, threads=1), model_overrides={"embed_dim": 16})
    cat_l = Catalogue(f"sqlite:///{tmp_path / 'l.db'}")
    cat_l.register_corpus(local)
    run_l = score(cat_l, res.model_path, scores_root=tmp_path / "scores", progress=False)
    cat_r = Catalogue(f"sqlite:///{tmp_path / 'r.db'}", data_roots=[f"{s3}/data"])
    cat_r.register_corpus(remote)
    root = f"{s3}/runs/scores"
    run_r = score(cat_r, res.model_path, scores_root=root, progress=False)
    assert run_l.status == run_r.status == "succeeded" and run_r.rows == run_l.rows > 0
    assert all(s.score_uri.startswith(f"{root}/run={run_r.id}/shard=") for s in run_r.shards)
    with ScoreStore(tmp_path / "scores", threads=1) as sl, ScoreStore(root, threads=1) as sr:
        top_l, top_r = sl.top_agents(run_l.id, k=50), sr.top_agents(run_r.id, k=50)
        assert len(top_r) == 50 and top_r == top_l  # identical rows, identical order
        assert sr.snapshot(run_r.id).digest == sl.snapshot(run_l.id).digest
        assert sr.scenario_scores(run_r.id).equals(sl.scenario_scores(run_l.id))
    for rs in run_r.shards:  # the recorded URIs name the objects that hold the rows
        assert pq.ParquetFile(uri.open_input(rs.score_uri)).metadata.num_rows == rs.rows
    # a score file written before a crash (not yet in the catalogue) is adopted, not rewritten
    run2 = cat_r.create_scoring_run(run_r.model_id, [s.shard_id for s in run_r.shards])
    first = run_r.shards[0]
    pre = f"{root}/run={run2.id}/shard={first.shard_id}.parquet"
    uri.atomic_write_bytes(pre, uri.read_bytes(first.score_uri))
    before = uri.sha256_file(pre)
    run2 = score(cat_r, run_id=run2.id, scores_root=root, progress=False)
    assert run2.status == "succeeded" and run2.rows == run_r.rows and uri.sha256_file(pre) == before
