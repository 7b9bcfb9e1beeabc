"""The ``curator`` command line, run as a real subprocess."""

import json
import os
import shutil
import subprocess
import sys

import pytest

CLI = [sys.executable, "-m", "curator.cli"]


def run(*args, check=True):
    proc = subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"curator {args} failed ({proc.returncode}): {proc.stderr}")
    return proc


def last_json(stdout: str) -> dict:
    return json.loads(stdout[stdout.index("{"):])


@pytest.mark.parametrize("sub", ["", "generate", "ingest", "inspect", "demo", "train", "predict", "evaluate", "score",
                                 "select", "report", "shards", "shards add", "shards list",
                                 "selections", "selections export"])
def test_help_on_every_subcommand(sub):
    proc = run(*sub.split(), "--help")
    assert "Usage" in proc.stdout


def test_generate_is_byte_identical(tmp_path):
    a = last_json(run("generate", "--out", tmp_path / "a", "--scenarios", 120, "--shards", 4, "--seed", 1).stdout)
    run("generate", "--out", tmp_path / "b", "--scenarios", 120, "--shards", 4, "--seed", 1, "--workers", 1)
    assert a["scenarios"] == 120 and a["shards"] == 4
    files = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert len([f for f in files if f.endswith(".tracks.parquet")]) == 4
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    run("generate", "--out", tmp_path / "c", "--scenarios", 120, "--shards", 4, "--seed", 2)
    assert (tmp_path / "a/shard-00000.tracks.parquet").read_bytes() != (tmp_path / "c/shard-00000.tracks.parquet").read_bytes()
    info = last_json(run("inspect", tmp_path / "a").stdout)
    assert info["scenarios"] == 120 and info["steps"] == {"50+60@10Hz": 120}
    assert sum(info["behaviours"].values()) == info["scored_agents"]
    shard = last_json(run("inspect", tmp_path / "a" / "shard-00002.tracks.parquet").stdout)
    assert shard["kind"] == "shard" and shard["scenarios"] == 30


@pytest.mark.slow
def test_generate_2000_twice_is_byte_identical(tmp_path):
    for d in ("a", "b"):
        run("generate", "--out", tmp_path / d, "--scenarios", 2000, "--shards", 4, "--seed", 1)
    for p in sorted((tmp_path / "a").iterdir()):
        assert p.read_bytes() == (tmp_path / "b" / p.name).read_bytes(), p.name


def test_ingest_eth_ucy_zara1_counts(tmp_path, eth_ucy_dir):
    out = last_json(run("ingest", "--format", "eth-ucy", "--src", eth_ucy_dir / "zara1/test", "--out", tmp_path / "z").stdout)
    assert out["scored_agents"] == 2356
    info = last_json(run("inspect", tmp_path / "z").stdout)
    assert info["scored_agents"] == 2356 and info["steps"] == {"8+12@2.5Hz": info["scenarios"]}
    assert info["with_map"] == 0
    strict = last_json(run("ingest", "--format", "eth-ucy", "--src", eth_ucy_dir / "zara1/test", "--out",
                           tmp_path / "z2", "--min-agents", 2).stdout)
    assert strict["scored_agents"] == 2253


def test_ingest_av2_sample(tmp_path, av2_val_dir):
    out = last_json(run("ingest", "--format", "av2", "--src", av2_val_dir, "--out", tmp_path / "a").stdout)
    assert out["scenarios"] == 1 and out["agents"] == 58
    info = last_json(run("inspect", tmp_path / "a").stdout)
    assert info["agents"] == 58 and info["with_map"] == 1 and info["steps"] == {"50+60@10Hz": 1}


def _assert_clean_failure(proc, *needles):
    assert proc.returncode == 2, proc.stderr
    lines = [l for l in proc.stderr.strip().splitlines() if l.strip() and "it/s" not in l and "scn" not in l]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_bad_inputs_exit_2_with_one_line(tmp_path, eth_ucy_dir, av2_val_dir):
    _assert_clean_failure(run("inspect", tmp_path / "missing", check=False), "missing")
    (tmp_path / "empty").mkdir()
    _assert_clean_failure(run("inspect", tmp_path / "empty", check=False), "no shards")
    bad = tmp_path / "eth"
    bad.mkdir()
    (bad / "broken.txt").write_text("0\t1\t2.0\n10\t1\t2.0\t3.0\n")
    proc = run("ingest", "--format", "eth-ucy", "--src", bad, "--out", tmp_path / "o1", check=False)
    _assert_clean_failure(proc, "broken.txt")
    assert not (tmp_path / "o1").exists()
    av2 = tmp_path / "av2"
    shutil.copytree(av2_val_dir, av2)
    for js in av2.rglob("*.json"):
        js.write_text("{ this is not json")
    proc = run("ingest", "--format", "av2", "--src", av2, "--out", tmp_path / "o2", check=False)
    _assert_clean_failure(proc, ".json")
    assert not (tmp_path / "o2").exists()
    _assert_clean_failure(run("ingest", "--format", "kitti", "--src", bad, "--out", tmp_path / "o3", check=False),
                          "kitti")
    _assert_clean_failure(run("generate", "--out", tmp_path / "g", "--scenarios", 0, check=False), "scenarios")
    # an existing non-empty output is not clobbered
    run("ingest", "--format", "eth-ucy", "--src", eth_ucy_dir / "zara1/test", "--out", tmp_path / "z")
    proc = run("ingest", "--format", "eth-ucy", "--src", eth_ucy_dir / "zara1/test", "--out", tmp_path / "z", check=False)
    _assert_clean_failure(proc, "--force")


def test_a_bad_setting_exits_2_naming_its_variable(tmp_path):
    env = {**os.environ, "CURATOR_CATALOGUE": f"sqlite:///{tmp_path / 'c.db'}", "CURATOR_JOB_LEASE_S": "soon"}
    proc = subprocess.run([*CLI, "jobs", "list"], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 2
    _assert_clean_failure(proc, "CURATOR_JOB_LEASE_S")


def test_global_options_reach_the_command_without_touching_the_environment(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from curator.cli import app

    monkeypatch.delenv("CURATOR_CATALOGUE", raising=False)
    res = CliRunner().invoke(app, ["--catalogue", f"sqlite:///{tmp_path / 'flag.db'}", "keys", "list"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout) == [] and (tmp_path / "flag.db").exists()
    assert "CURATOR_CATALOGUE" not in os.environ


def test_wiring_hands_each_setting_to_its_layer(tmp_path):
    from curator.cli import wiring
    from curator.settings import Settings
    from storage.errors import InputError

    s = Settings.from_env({"CURATOR_CATALOGUE": f"sqlite:///{tmp_path / 'w.db'}", "CURATOR_JOB_LEASE_S": "7",
                           "CURATOR_RUNS": str(tmp_path / "runs"), "CURATOR_SCORES": str(tmp_path / "s"),
                           "CURATOR_DATA_ROOTS": str(tmp_path)})
    with wiring.catalogue(s) as cat:
        assert cat.data_roots == [tmp_path]
        assert wiring.job_queue(s, cat).lease_s == 7
        w = wiring.worker(s, cat)
        assert (w.lease_s, w.runs_root, w.scores_root) == (7, tmp_path / "runs", tmp_path / "s")
    local = wiring.scoring_executor("local")
    assert local.name == "local" and local.device == "cpu"
    assert wiring.scoring_executor("local", device="auto").device == "auto"
    with pytest.raises(InputError, match="unknown engine"):
        wiring.scoring_executor("spark")
    assert wiring.api_client(s) is None


def test_ingest_quarantines_a_bad_file_and_strict_refuses(tmp_path, eth_ucy_dir):
    src = tmp_path / "eth"
    shutil.copytree(eth_ucy_dir / "zara1/test", src)
    (src / "broken.txt").write_text("0\t1\t2.0\n10\t1\t2.0\t3.0\n")
    proc = run("ingest", "--format", "eth-ucy", "--src", src, "--out", tmp_path / "q")
    out = last_json(proc.stdout)
    assert out["scored_agents"] == 2356 and out["rejects"] == 1 and out["without_map"] == out["scenarios"]
    assert "1 scenario(s)/file(s) rejected" in proc.stderr and "rejects.jsonl" in proc.stderr
    info = last_json(run("inspect", tmp_path / "q").stdout)
    [rej] = info["rejects"]["first"]
    assert rej["file"].endswith("broken.txt") and "line 1" in rej["reason"] and rej["error"] == "SchemaError"
    assert info["manifest_extra"]["ingest"]["rejects"] == 1
    _assert_clean_failure(run("ingest", "--format", "eth-ucy", "--src", src, "--out", tmp_path / "s", "--strict",
                              check=False), "broken.txt")
    assert not (tmp_path / "s").exists()


def test_server_that_is_not_up_is_one_line_not_a_traceback():
    import socket

    with socket.socket() as s:  # a free loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = run("--server", f"http://127.0.0.1:{port}", "jobs", "list", check=False)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.startswith("error: cannot reach the server") and "Traceback" not in proc.stderr


def _process_state_after(args, cwd, modules=("torch",)):
    """Run the console script's ``main`` with ``args`` in a fresh interpreter; at exit, whether each
    of ``modules`` was imported and whether subnormal floats were flushed."""
    code = ("import atexit, sys; from curator.cli import main; "
            f"atexit.register(lambda: print(*(m in sys.modules for m in {list(modules)!r}), 'torch' in sys.modules "
            "and __import__('model.device').device.denormals_flushed())); "
            f"sys.argv = ['curator', *{list(args)!r}]; main()")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=cwd)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip().splitlines()[-1]


def test_light_commands_start_without_torch_and_model_commands_flush_subnormals(tmp_path):
    # catalogue and job commands never load the model's libraries (half of their start-up time)
    assert _process_state_after(["shards", "list"], tmp_path) == "False False"
    # nor the score store's query engine (storage.scores exports lazily)
    assert _process_state_after(["shards", "list"], tmp_path, ("duckdb", "pandas")) == "False False False"
    assert _process_state_after(["--catalogue", f"sqlite:///{tmp_path}/c.db", "jobs", "list"], tmp_path) \
        == "False False"
    # a command that runs a model flushes before any intra-op thread exists (model.device.flush_denormals)
    assert _process_state_after(["predict", "--help"], tmp_path) == "True True"
