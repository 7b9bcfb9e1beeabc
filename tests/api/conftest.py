"""A real ``curator serve`` (uvicorn, subprocess) on 127.0.0.1 with a temp SQLite catalogue, score store,
data root and runs dir, and a short job lease (CURATOR_JOB_LEASE_S=3) so a killed server's jobs are
re-queued within seconds of the restart; likewise a killed request's Idempotency-Key claim is taken over
after 20 s (CURATOR_IDEMPOTENCY_STALE_S) instead of 5 minutes."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from storage.synthetic import SyntheticConfig

REPO = Path(__file__).resolve().parents[2]
SMALL = SyntheticConfig(num_observed=20, num_future=30, min_agents=4, max_agents=8)
MODEL = {"embed_dim": 16, "num_heads": 2, "num_temporal_layers": 1, "num_global_layers": 1}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``python -m curator.cli serve`` in a subprocess; restartable on the same port and state."""

    def __init__(self, root: Path, workers: int = 1, lease_s: float = 3.0):
        self.root = root
        self.data = root / "data"
        self.data.mkdir(parents=True, exist_ok=True)
        self.db = root / "catalogue.db"
        self.url_db = f"sqlite:///{self.db}"
        self.workers = workers
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, "CURATOR_CATALOGUE": self.url_db, "CURATOR_SCORES": str(root / "scores"),
                    "CURATOR_DATA_ROOTS": str(self.data), "CURATOR_RUNS": str(root / "runs"),
                    "CURATOR_JOB_LEASE_S": str(lease_s), "CURATOR_IDEMPOTENCY_STALE_S": "20",
                    "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self, timeout: float = 90.0) -> "Server":
        self.starts += 1
        log = open(self.root / f"server-{self.starts}.log", "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "curator.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port),
             "--workers", str(self.workers), "--log-level", "warning"],
            cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: {self.log_text()[-3000:]}")
            try:
                if httpx.get(self.base + "/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"server did not start: {self.log_text()[-3000:]}")

    def log_text(self) -> str:
        return "\n".join(p.read_text(errors="replace") for p in sorted(self.root.glob("server-*.log")))

    def kill(self) -> None:
        """kill -9: no shutdown hook runs (the embedded worker dies mid-job)."""
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.kill()


def make_keys(url_db: str) -> dict[str, str]:
    from storage.catalogue import Catalogue
    from storage.keys import create_key

    with Catalogue(url_db) as cat:
        return {scope: create_key(cat, scope, f"test-{scope}")[1] for scope in ("read", "write", "admin")}


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("api"))
    srv.keys = make_keys(srv.url_db)
    srv.start()
    yield srv
    srv.stop()


def client_for(srv: Server, scope: str = "write") -> httpx.Client:
    return httpx.Client(base_url=srv.base, headers={"Authorization": f"Bearer {srv.keys[scope]}"}, timeout=60.0)


@pytest.fixture(scope="session")
def http(server):
    with client_for(server, "write") as c:
        yield c


@pytest.fixture(scope="session")
def admin(server):
    with client_for(server, "admin") as c:
        yield c


@pytest.fixture(scope="session")
def reader(server):
    with client_for(server, "read") as c:
        yield c


def wait_job(c: httpx.Client, job_id: int, timeout: float = 120.0, until=("succeeded", "failed", "cancelled")) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        r = c.get(f"/v1/jobs/{job_id}")
        r.raise_for_status()
        job = r.json()
        if job["status"] in until:
            return job
        if time.monotonic() > deadline:
            raise TimeoutError(f"job {job_id} still {job['status']}: {job}")
        time.sleep(0.2)


@pytest.fixture(scope="session")
def corpus(server):
    from curator.corpus import generate_corpus

    out = server.data / "corpus"
    generate_corpus(out, 40, 2, seed=5, config=SMALL, workers=1)
    return out


@pytest.fixture(scope="session")
def trained(server, http, corpus):
    """The corpus registered and a tiny model trained on it, over HTTP: {"shards": [...], "model_id"}."""
    r = http.post("/v1/shards", json={"path": str(corpus)})
    assert r.status_code == 201, r.text
    shards = r.json()["shards"]
    r = http.post("/v1/training-jobs", json={"epochs": 1, "batch_size": 8, "model": MODEL})
    assert r.status_code == 202, r.text
    job = wait_job(http, r.json()["job"]["id"])
    assert job["status"] == "succeeded", job
    return {"shards": shards, "model_id": job["result"]["model_id"], "train_job": job}


@pytest.fixture(scope="session")
def scored(server, http, trained):
    r = http.post("/v1/scoring-runs", json={"model_id": trained["model_id"]})
    assert r.status_code == 202, r.text
    job = wait_job(http, r.json()["job"]["id"])
    assert job["status"] == "succeeded", job
    return {**trained, "run_id": r.json()["scoring_run_id"], "score_job": job}
