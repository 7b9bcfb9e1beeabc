"""``curator serve`` without CURATOR_DATA_ROOTS warns at start that shard registration will be refused."""

import os
import socket
import subprocess
import sys
import time

import httpx


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve_log(tmp_path, extra_env: dict) -> str:
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if k != "CURATOR_DATA_ROOTS"}
    env |= {"CURATOR_CATALOGUE": f"sqlite:///{tmp_path / 'c.db'}", "CURATOR_SCORES": str(tmp_path / "scores"),
            "PYTHONUNBUFFERED": "1", **extra_env}
    log = tmp_path / f"serve-{port}.log"
    with open(log, "wb") as f:
        proc = subprocess.Popen([sys.executable, "-m", "curator.cli", "serve", "--port", str(port), "--workers", "0",
                                 "--log-level", "warning"], env=env, stdout=f, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
    finally:
        proc.terminate()
        proc.wait(20)
    return log.read_text()


def test_serve_warns_without_data_roots_and_not_with_them(tmp_path):
    text = _serve_log(tmp_path, {})
    assert "warning: CURATOR_DATA_ROOTS is not set" in text and "POST /v1/shards" in text, text
    (tmp_path / "data").mkdir()
    assert "CURATOR_DATA_ROOTS is not set" not in _serve_log(tmp_path, {"CURATOR_DATA_ROOTS": str(tmp_path / "data")})
