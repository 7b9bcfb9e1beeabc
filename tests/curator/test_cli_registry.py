"""The registry / policy / retention commands from a real shell: exit codes, JSON out, errors."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

from curator.train import TrainConfig, train
from storage.shards import write_corpus
from storage.synthetic import SyntheticConfig, generate_scenarios

REPO = Path(__file__).resolve().parents[2]
CFG = SyntheticConfig(num_observed=20, num_future=30, min_agents=6, max_agents=10)


def _cli(env, *args, ok=True):
    p = subprocess.run([sys.executable, "-m", "curator.cli", *args], env=env, capture_output=True, text=True,
                       timeout=300)
    if ok:
        assert p.returncode == 0, p.stderr[-2000:]
    return p


def test_models_retention_policy_commands(tmp_path):
    write_corpus(tmp_path / "corpus", generate_scenarios(24, seed=4, config=CFG), source="synthetic", shard_size=8)
    res = train(tmp_path / "corpus", tmp_path / "run", head="evidential", progress=False,
                config=TrainConfig(epochs=1, batch_size=8, threads=1), model_overrides={"embed_dim": 16})
    env = {**os.environ, "CURATOR_CATALOGUE": f"sqlite:///{tmp_path / 'cat.db'}",
           "CURATOR_SCORES": str(tmp_path / "scores"), "PYTHONPATH": str(REPO)}
    _cli(env, "shards", "add", str(tmp_path / "corpus"))
    run_id = int(_cli(env, "score", "--model", str(res.model_path)).stdout.strip().splitlines()[-1])
    models = json.loads(_cli(env, "models", "list").stdout)
    promoted = json.loads(_cli(env, "models", "promote", str(models[0]["id"]), "--reason", "first").stdout)
    assert promoted["stage"] == "production"
    assert json.loads(_cli(env, "models", "list", "--stage", "production").stdout)[0]["id"] == models[0]["id"]
    p = _cli(env, "models", "rollback", "--reason", "none to go back to", ok=False)
    assert p.returncode == 2 and "no earlier production model" in p.stderr

    digests = {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in (tmp_path / "corpus").glob("*.parquet")}
    plan = json.loads(_cli(env, "retention", "plan", "--budget", "300KB", "--run", str(run_id),
                           "--out", str(tmp_path / "plans")).stdout)
    assert plan["kept_bytes"] <= 300_000 and plan["drop_count"] > 0 and Path(plan["plot"]).exists()
    _cli(env, "retention", "apply", str(plan["plan_id"]), "--archive", str(tmp_path / "archive"))
    assert {f.name for f in (tmp_path / "archive").rglob("*.parquet")}
    _cli(env, "retention", "revert", str(plan["plan_id"]))
    assert {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in (tmp_path / "corpus").glob("*.parquet")} \
        == digests
    p = _cli(env, "retention", "plan", "--budget", "0.5", "--run", str(run_id), ok=False)
    assert p.returncode == 2 and "byte size" in p.stderr

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"source": str(tmp_path), "gate": {"validation": str(tmp_path)},
                               "schedule": {"cron": "61 * * * *"}}))
    p = _cli(env, "policy", "create", "--name", "n", "--spec", str(bad), ok=False)
    assert p.returncode == 2 and "schedule" in p.stderr
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"source": str(tmp_path / "incoming"), "gate": {"validation": str(tmp_path / "corpus")},
                                "schedule": {"cron": "0 2 * * *"}}))
    created = json.loads(_cli(env, "policy", "create", "--name", "nightly", "--spec", str(good)).stdout)
    assert created["spec"]["strategy"] == "uncertainty" and created["enabled"]
    listed = json.loads(_cli(env, "policy", "list").stdout)
    assert [p["name"] for p in listed] == ["nightly"] and listed[0]["rounds"] == []
