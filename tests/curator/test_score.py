"""Scoring pipeline end to end: register, score, resume, corrupt shard, select, report (real SQLite,
real Parquet, real model)."""

import json
import shutil
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from curator.score import score
from storage.catalogue import Catalogue
from storage.shards import write_corpus
from storage.synthetic import SyntheticConfig, generate_scenarios
from tests.helpers import tiny_corpus_and_model


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("score")
    _, model = tiny_corpus_and_model(d, scenarios=36, seed=3)
    return d, model


def test_score_resume_and_corrupt_shard(setup, tmp_path):
    d, model = setup
    corpus = tmp_path / "corpus"
    shutil.copytree(d / "corpus", corpus)
    good = (corpus / "shard-00001.tracks.parquet").read_bytes()
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    shards = cat.register_corpus(corpus)
    # the disk corrupts the middle shard after registration (Parquet itself would decode garbage)
    (corpus / "shard-00001.tracks.parquet").write_bytes(good[:2000] + b"\0" * 100 + good[2100:])
    run = score(cat, model, scores_root=tmp_path / "scores", progress=False)
    assert run.status == "failed" and run.shards_done == 2 and run.shards_failed == 1
    failed = [s for s in run.shards if s.status == "failed"]
    assert failed[0].shard_id == shards[1].id and "shard-00001" in failed[0].error
    assert "checksum" in failed[0].error
    rows_before = run.rows
    # fix the shard and resume: only the failed shard is scored, nothing duplicated
    files_before = {p: p.stat().st_mtime_ns for p in (tmp_path / "scores").rglob("*.parquet")}
    (corpus / "shard-00001.tracks.parquet").write_bytes(good)
    run2 = score(cat, run_id=run.id, scores_root=tmp_path / "scores", progress=False)
    assert run2.status == "succeeded" and run2.shards_done == 3
    for p, m in files_before.items():
        assert p.stat().st_mtime_ns == m  # done shards were not rewritten
    total = sum(pq.ParquetFile(p).metadata.num_rows for p in (tmp_path / "scores").rglob("*.parquet"))
    assert total == run2.rows > rows_before
    keys = set()
    for p in (tmp_path / "scores").rglob("*.parquet"):
        t = pq.read_table(p, columns=["scenario_id", "track_id"])
        keys |= set(zip(*[t.column(c).to_pylist() for c in ("scenario_id", "track_id")]))
    assert len(keys) == total  # no duplicated rows


def test_crash_between_write_and_catalogue_is_adopted(setup, tmp_path):
    d, model = setup
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    cat.register_corpus(d / "corpus")
    calls = []

    def die_after_first_shard(p):
        calls.append(p)
        if "done" in p.message:
            raise KeyboardInterrupt  # the worker dies right after shard 1 was recorded

    with pytest.raises(KeyboardInterrupt):
        score(cat, model, scores_root=tmp_path / "scores", progress=False, on_progress=die_after_first_shard)
    run_id = cat.list_runs()[0].id
    assert cat.get_run(run_id).shards_done == 1
    run = score(cat, run_id=run_id, scores_root=tmp_path / "scores", progress=False)
    assert run.status == "succeeded" and run.shards_done == 3


def test_horizon_mismatch_is_refused(setup, tmp_path):
    d, model = setup
    write_corpus(tmp_path / "other", generate_scenarios(3, seed=1, config=SyntheticConfig(num_observed=10,
                                                                                            num_future=20)),
                 source="synthetic")
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    cat.register_corpus(tmp_path / "other")
    with pytest.raises(Exception, match="num_observed|expects"):
        score(cat, model, scores_root=tmp_path / "scores", progress=False)


def test_cli_shards_score_select_report(setup, tmp_path):
    d, model = setup
    env_args = ["--catalogue", f"sqlite:///{tmp_path / 'c.db'}", "--scores", str(tmp_path / "scores")]
    cli = [sys.executable, "-m", "curator.cli", *env_args]

    def run(*a, check=True):
        p = subprocess.run([*cli, *map(str, a)], capture_output=True, text=True, timeout=600)
        if check:
            assert p.returncode == 0, p.stderr
        return p

    reg = json.loads(run("shards", "add", d / "corpus").stdout)
    assert reg["scenarios"] == 36 and len(reg["shards"]) == 3
    listed = json.loads(run("shards", "list").stdout)
    assert [s["id"] for s in listed["shards"]] == [s["id"] for s in reg["shards"]]
    out = run("score", "--model", model).stdout.strip().splitlines()
    run_id = int(out[-1])
    manifests = {}
    for strategy in ("uncertainty", "random", "error", "uncertainty-diverse"):
        p = run("select", "--run", run_id, "--strategy", strategy, "--budget", "0.25", "--seed", 1,
                "--ids-out", tmp_path / f"{strategy}.parquet")
        man = json.loads(p.stdout)
        assert len(man["scenario_ids"]) == 9 and len(man["content_sha256"]) == 64
        manifests[strategy] = man
        again = json.loads(run("select", "--run", run_id, "--strategy", strategy, "--budget", "0.25",
                               "--seed", 1).stdout)
        assert again == man  # same request -> same manifest
    assert manifests["uncertainty"]["scenario_ids"] != manifests["random"]["scenario_ids"]
    rep = json.loads(run("report", "--run", run_id, "--out", tmp_path / "rep").stdout)
    assert rep["scenarios"] == 36 and rep["enrichment"]["behaviours"]
    assert (tmp_path / "rep" / f"run{run_id}_scores.png").exists()
    bad = run("select", "--run", run_id, "--strategy", "nope", "--budget", "5", check=False)
    assert bad.returncode == 2 and "nope" in bad.stderr
    bad = run("select", "--run", run_id, "--strategy", "random", "--budget", "5000", check=False)
    assert bad.returncode == 2
    by_agents = run("select", "--run", run_id, "--strategy", "uncertainty", "--budget", "20 agents")
    counts = json.loads(by_agents.stdout)["counts"]
    assert counts["agents_selected"] <= 20 and f"({counts['agents_selected']} scored agents)" in by_agents.stderr
    bad = run("select", "--run", run_id, "--strategy", "random", "--budget", "100000 agents", check=False)
    assert bad.returncode == 2 and "more than the pool" in bad.stderr
    # the selection trains through --subset
    p = run("train", "--data", d / "corpus", "--head", "evidential", "--out", tmp_path / "r2", "--epochs", 1,
            "--embed-dim", 16, "--subset", tmp_path / "uncertainty.parquet")
    assert json.loads(p.stdout)["num_train"] + json.loads(p.stdout)["num_val"] == 9


def test_cli_evaluate_writes_the_table(setup, tmp_path):
    d, model = setup
    p = subprocess.run([sys.executable, "-m", "curator.cli", "evaluate", "--data", str(d / "corpus"), "--model",
                        str(model), "--baselines", "mc-dropout", "--out", str(tmp_path / "rep")],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert "MC Dropout" in p.stdout and "minADE" in p.stdout
    m = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert len(m["rows"] if "rows" in m else m) >= 2
    assert (tmp_path / "rep" / "table.csv").exists()
    bad = subprocess.run([sys.executable, "-m", "curator.cli", "evaluate", "--data", str(d / "corpus"), "--model",
                          str(model), "--baselines", "ensemble", "--out", str(tmp_path / "rep2")],
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "ensemble" in bad.stderr


def test_run_u_quality_matches_an_independent_computation_and_cli_warns(setup, tmp_path):
    import numpy as np
    import pandas as pd
    from scipy import stats

    from curator.signal_report import run_u_quality
    from model.metrics import r_auc, r_auc_references
    from storage.scores import ScoreStore

    d, model = setup
    url = f"sqlite:///{tmp_path / 'c.db'}"
    with Catalogue(url) as cat:
        cat.register_corpus(d / "corpus")
        run = score(cat, model, scores_root=tmp_path / "scores", progress=False)
    with ScoreStore(tmp_path / "scores") as store:
        q = run_u_quality(store, run.id)
    df = pd.concat([pq.read_table(p).to_pandas() for p in (tmp_path / "scores").rglob("*.parquet")])
    df = df[df.scored & df.minADE.notna()]
    sig = q["signal"]
    assert sig == ("u_top" if "u_top" in df else "u_agent") and q["labelled_agents"] == len(df) > 0
    rho = stats.spearmanr(df[sig], df.minADE).statistic
    assert q["spearman_minADE"] == pytest.approx(rho)
    assert q["spearman_minFDE"] == pytest.approx(stats.spearmanr(df[sig], df.minFDE).statistic)
    ref = r_auc_references(df.minADE.to_numpy())
    gap = (ref["random"] - r_auc(df.minADE.to_numpy(), df[sig].to_numpy())) / (ref["random"] - ref["oracle"])
    assert q["gap_closure_minADE"] == pytest.approx(gap)
    per = df.groupby("scenario_id").agg(u=(sig, "max"), e=("minADE", "mean"))
    assert q["spearman_minADE_scenario"] == pytest.approx(stats.spearmanr(per.u, per.e).statistic)
    assert (q["warning"] is not None) == (rho < 0.1) and q["ranks_errors"] == (rho >= 0.1)
    # the CLI's score and report print it, and the warning when U does not rank errors
    cli = [sys.executable, "-m", "curator.cli", "--catalogue", url, "--scores", str(tmp_path / "scores")]
    p = subprocess.run([*cli, "report", "--run", str(run.id)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    assert rep["u_quality"]["spearman_minADE"] == pytest.approx(rho)
    assert f"Spearman(U, minADE) = {rho:.3f}" in p.stderr
    assert ("WARNING: U does not rank errors" in p.stderr) == (rho < 0.1)
    p = subprocess.run([*cli, "score", "--model", str(model)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert f"Spearman(U, minADE) = {rho:.3f}" in p.stderr  # same model, same shards: same numbers
    out = p.stdout.strip()
    assert json.loads(out[:out.rindex("}") + 1])["u_quality"]["labelled_agents"] == len(df)
    assert np.isfinite(q["gap_closure_minADE"])
