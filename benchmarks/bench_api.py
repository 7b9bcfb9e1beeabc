"""REST API benchmark against a real ``curator serve`` on loopback. Prints JSON and writes
benchmarks/results/api.json.

    .venv/bin/python benchmarks/bench_api.py [--scenarios 1000000] [--agents 2] [--requests 3200]

Setup (no model runs): a scoring run of ``scenarios`` x ``agents`` synthetic agent rows written through
:mod:`storage.scores` (one immutable file per shard) plus the catalogue rows (shards, model, run).

* ``GET /v1/scores?run=&limit=100`` (top 100 by U) from 32 concurrent clients (asyncio + httpx, one
  connection each): p50/p90/p99 latency and requests/s. Also the uncached cost: distinct queries
  (each limit value is its own cache entry) and successive pages of the keyset cursor, sequentially.
* ``POST /v1/selections`` with a 25% budget of the whole pool (``scenarios`` scenarios), per strategy.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import httpx  # noqa: E402

from storage.catalogue import Catalogue, ShardORM  # noqa: E402
from storage.keys import create_key  # noqa: E402
from storage.scores import ScoreStore  # noqa: E402
from tests.helpers import synthetic_score_table  # noqa: E402


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, max(0, int(round(q / 100 * len(xs) + 0.5)) - 1))]


def ms(x: float) -> float:
    return round(1000 * x, 2)


def build(root: Path, scenarios: int, agents: int, shards: int) -> dict:
    t0 = time.perf_counter()
    cat = Catalogue(f"sqlite:///{root / 'catalogue.db'}")
    per = scenarios // shards

    def fn(s):
        now = datetime.now(timezone.utc)
        rows = [ShardORM(uri=f"file:///bench/shard-{i:05d}.tracks.parquet", name=f"shard-{i:05d}",
                         format="curator-shard-v1", source="synthetic", scenario_count=per, agent_count=per * agents,
                         scored_agent_count=per * agents, bytes=0, checksum="0" * 64, num_observed=50, num_future=60,
                         sample_rate_hz=10.0, registered_at=now) for i in range(shards)]
        s.add_all(rows)
        s.flush()
        return [r.id for r in rows]

    shard_ids = cat.transaction(fn)
    model = cat.add_model("/bench/model.pt", "evidential", config={"model": {"num_observed": 50, "num_future": 60}})
    run = cat.create_scoring_run(model.id, shard_ids)
    store = ScoreStore(root / "scores")
    rows = 0
    for sid in shard_ids:
        t = synthetic_score_table(sid, per, agents_per_scenario=agents, seed=7, id_prefix=f"s{sid:04d}-")
        info = store.write(run.id, sid, t)
        cat.mark_shard_done(run.id, sid, info["rows"], info["path"])
        rows += info["rows"]
    cat.finish_run(run.id)
    _, key = create_key(cat, "write", "bench")
    store.close()
    cat.close()
    return {"run_id": run.id, "rows": rows, "scenarios": per * shards, "shards": shards, "key": key,
            "setup_s": round(time.perf_counter() - t0, 1)}


def start_server(root: Path, url: str | None = None) -> tuple[subprocess.Popen, str]:
    """``curator serve`` (no worker) on a free loopback port over ``url`` (default: root/catalogue.db)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "CURATOR_CATALOGUE": url or f"sqlite:///{root / 'catalogue.db'}",
           "CURATOR_SCORES": str(root / "scores"), "CURATOR_DATA_ROOTS": str(root), "CURATOR_RUNS": str(root / "runs"),
           "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "curator.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
                             "--workers", "0", "--log-level", "warning"], cwd=REPO, env=env,
                            stdout=open(root / "server.log", "wb"), stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            if httpx.get(base + "/healthz", timeout=1).status_code == 200:
                return proc, base
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            raise RuntimeError((root / "server.log").read_text())
        time.sleep(0.1)
    raise RuntimeError("server did not start")


class RawConn:
    """A minimal keep-alive HTTP/1.1 client over asyncio streams: the load generator shares the CPU with
    the server, so it must cost far less per request than httpx (which would dominate the timings)."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port

    async def open(self) -> "RawConn":
        self.r, self.w = await asyncio.open_connection(self.host, self.port)
        return self

    async def get(self, target: str, headers: dict) -> tuple[int, bytes]:
        hdr = "".join(f"{k}: {v}\r\n" for k, v in headers.items())
        self.w.write(f"GET {target} HTTP/1.1\r\nHost: {self.host}\r\n{hdr}\r\n".encode())
        head = await self.r.readuntil(b"\r\n\r\n")
        lines = head.split(b"\r\n")
        status = int(lines[0].split()[1])
        n = next(int(v) for k, _, v in (ln.partition(b":") for ln in lines[1:]) if k.strip().lower() == b"content-length")
        return status, await self.r.readexactly(n)

    async def close(self) -> None:
        self.w.close()


async def load(base: str, key: str, path: str, params: dict, clients: int, total: int) -> dict:
    from urllib.parse import urlencode, urlsplit

    u = urlsplit(base)
    target = f"{path}?{urlencode(params)}"
    hdr = {"Authorization": f"Bearer {key}"}
    lat: list[float] = []
    errors = 0
    per = total // clients

    async def one(c: RawConn) -> None:
        nonlocal errors
        for _ in range(per):
            t = time.perf_counter()
            status, body = await c.get(target, hdr)
            lat.append(time.perf_counter() - t)
            if status != 200 or body.count(b'"scenario_id"') != params["limit"]:
                errors += 1

    cs = [await RawConn(u.hostname, u.port).open() for _ in range(clients)]
    try:
        await asyncio.gather(*(c.get(target, hdr) for c in cs))  # warm: connections + the first-page cache
        t0 = time.perf_counter()
        await asyncio.gather(*(one(c) for c in cs))
        wall = time.perf_counter() - t0
    finally:
        await asyncio.gather(*(c.close() for c in cs))
    return {"clients": clients, "requests": len(lat), "errors": errors, "p50_ms": ms(pct(lat, 50)),
            "p90_ms": ms(pct(lat, 90)), "p99_ms": ms(pct(lat, 99)), "max_ms": ms(max(lat)),
            "req_per_s": round(len(lat) / wall, 1)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", type=int, default=1_000_000)
    ap.add_argument("--agents", type=int, default=2, help="agent rows per scenario")
    ap.add_argument("--shards", type=int, default=10)
    ap.add_argument("--requests", type=int, default=3200)
    ap.add_argument("--clients", type=int, default=32)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "api.json")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="curator-bench-api-"))
    proc = None
    try:
        info = build(root, args.scenarios, args.agents, args.shards)
        print(f"setup: {info['rows']} agent rows, {info['scenarios']} scenarios in {info['setup_s']}s", file=sys.stderr)
        proc, base = start_server(root)
        key, run = info["key"], info["run_id"]
        res: dict = {"cpus": os.cpu_count(), "agent_rows": info["rows"], "scenarios": info["scenarios"],
                     "score_files": info["shards"], "setup_s": info["setup_s"]}
        hdr = {"Authorization": f"Bearer {key}"}
        with httpx.Client(base_url=base, headers=hdr, timeout=120) as c:
            # uncached: the first request of each distinct query, sequentially
            cold = []
            for i in range(20):
                t = time.perf_counter()
                r = c.get("/v1/scores", params={"run": run, "limit": 100 + i})
                cold.append(time.perf_counter() - t)
                assert r.status_code == 200 and len(r.json()["items"]) == 100 + i, r.text
            pages, token = [], None
            for _ in range(20):
                t = time.perf_counter()
                r = c.get("/v1/scores", params={"run": run, "limit": 100, **({"page_token": token} if token else {})})
                pages.append(time.perf_counter() - t)
                token = r.json()["next_page_token"]
            res["scores_uncached_sequential"] = {"first_page_p50_ms": ms(statistics.median(cold)),
                                                 "first_page_max_ms": ms(max(cold)),
                                                 "next_pages_p50_ms": ms(statistics.median(pages[1:])),
                                                 "next_pages_max_ms": ms(max(pages[1:]))}
            print(json.dumps(res["scores_uncached_sequential"]), file=sys.stderr)
        res["scores_top100_concurrent"] = asyncio.run(
            load(base, key, "/v1/scores", {"run": run, "limit": 100}, args.clients, args.requests))
        res["scores_top100_concurrent"]["target_p99_ms"] = 100
        print(json.dumps(res["scores_top100_concurrent"]), file=sys.stderr)
        sel = {}
        with httpx.Client(base_url=base, headers=hdr, timeout=600) as c:
            for strategy in ("uncertainty", "random"):
                times, count = [], None
                for seed in range(3):
                    t = time.perf_counter()
                    r = c.post("/v1/selections", json={"run_id": run, "strategy": strategy, "budget": "25%",
                                                       "seed": seed})
                    times.append(time.perf_counter() - t)
                    assert r.status_code in (200, 201), r.text
                    count = r.json()["count"]
                t = time.perf_counter()
                r = c.get(f"/v1/selections/{r.json()['id']}/ids", params={"format": "parquet"})
                dl = time.perf_counter() - t
                sel[strategy] = {"pool": info["scenarios"], "selected": count,
                                 "p50_ms": ms(statistics.median(times)), "max_ms": ms(max(times)),
                                 "ids_parquet_download_ms": ms(dl), "ids_parquet_bytes": len(r.content)}
                print(strategy, json.dumps(sel[strategy]), file=sys.stderr)
        res["selections_25pct"] = sel
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
        shutil.rmtree(root, ignore_errors=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
