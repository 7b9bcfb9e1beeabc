"""Load and soak: 32 concurrent clients mixing score queries, selections and job submissions against a
real ``curator serve`` on loopback, for a bounded time. Prints JSON; writes benchmarks/results/soak_<db>.json.

    .venv/bin/python benchmarks/soak_api.py [--seconds 600] [--clients 32] [--scenarios 100000]
        [--catalogue postgresql+psycopg://user:pw@127.0.0.1/db]   # default: SQLite in a temp dir

Mix per request (seeded): 80 % ``GET /v1/scores`` (top-k, k drawn from 10 sizes so the response cache
does not answer everything; every 4th follows the cursor one page), 12 % ``POST /v1/selections``
(random / uncertainty, 100 scenarios, a fresh seed: one new selection row each), 8 % ``POST
/v1/scoring-runs`` (a new queued run + job each; the server runs no worker, so they stay queued).
Reported: error rate (any non-2xx), p50/p99 per kind, requests/s, the server's RSS sampled every 10 s
(after a 30 s warm-up: first vs last vs max, so growth is visible), and catalogue size before/after with
the rows added (what explains the growth).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import sys
import tempfile
import time
from pathlib import Path

import httpx
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.bench_api import ms, pct, start_server  # noqa: E402
from storage.catalogue import Catalogue, ShardORM  # noqa: E402
from storage.keys import create_key  # noqa: E402
from storage.scores import ScoreStore  # noqa: E402
from tests.helpers import synthetic_score_table  # noqa: E402


def build(root: Path, url: str, scenarios: int, shards: int = 8) -> dict:
    from datetime import datetime, timezone

    cat = Catalogue(url)
    per = scenarios // shards

    def fn(s):
        now = datetime.now(timezone.utc)
        rows = [ShardORM(uri=f"file:///soak/{root.name}/shard-{i:05d}.tracks.parquet", name=f"shard-{i:05d}",
                         format="curator-shard-v1", source="synthetic", scenario_count=per, agent_count=per * 2,
                         scored_agent_count=per * 2, bytes=0, checksum="0" * 64, num_observed=50, num_future=60,
                         sample_rate_hz=10.0, registered_at=now) for i in range(shards)]
        s.add_all(rows)
        s.flush()
        return [r.id for r in rows]

    shard_ids = cat.transaction(fn)
    model = cat.add_model(f"/soak/{root.name}/model.pt", "evidential",
                          config={"model": {"num_observed": 50, "num_future": 60}})
    run = cat.create_scoring_run(model.id, shard_ids)
    store = ScoreStore(root / "scores")
    for sid in shard_ids:
        info = store.write(run.id, sid, synthetic_score_table(sid, per, agents_per_scenario=2, seed=7,
                                                              id_prefix=f"s{sid:04d}-"))
        cat.mark_shard_done(run.id, sid, info["rows"], info["path"])
    cat.finish_run(run.id)
    _, key = create_key(cat, "write", "soak")
    store.close()
    out = {"run_id": run.id, "model_id": model.id, "shard_ids": shard_ids, "key": key}
    cat.close()
    return out


def db_facts(url: str, root: Path) -> dict:
    cat = Catalogue(url)
    try:
        counts = cat.counts()
        if cat.dialect == "sqlite":
            db = Path(url.removeprefix("sqlite:///"))
            size = sum(p.stat().st_size for p in db.parent.glob(db.name + "*"))  # + -wal, -shm
        else:
            import sqlalchemy as sa

            with cat.engine.connect() as c:
                size = int(c.execute(sa.text("SELECT pg_database_size(current_database())")).scalar())
        return {"bytes": size, "rows": counts}
    finally:
        cat.close()


async def soak(base: str, data: dict, clients: int, seconds: float, server: psutil.Process, seed: int) -> dict:
    lat: dict[str, list[float]] = {"scores": [], "selection": [], "job": []}
    errors: dict[str, int] = {k: 0 for k in lat}
    samples: list[tuple[float, int]] = []
    t_end = time.monotonic() + seconds
    hdr = {"Authorization": f"Bearer {data['key']}"}
    sizes = [10, 20, 25, 40, 50, 60, 75, 80, 90, 100]

    async def client(i: int) -> None:
        rng = random.Random(seed * 1000 + i)
        async with httpx.AsyncClient(base_url=base, headers=hdr, timeout=60.0) as c:
            n = 0
            while time.monotonic() < t_end:
                n += 1
                x = rng.random()
                t = time.perf_counter()
                try:
                    if x < 0.80:
                        kind = "scores"
                        r = await c.get("/v1/scores", params={"run": data["run_id"], "limit": rng.choice(sizes)})
                        if r.status_code == 200 and n % 4 == 0 and r.json().get("next_page_token"):
                            r = await c.get("/v1/scores", params={"run": data["run_id"], "limit": 100,
                                                                  "page_token": r.json()["next_page_token"]})
                    elif x < 0.92:
                        kind = "selection"
                        r = await c.post("/v1/selections", json={
                            "run_id": data["run_id"], "strategy": rng.choice(["random", "uncertainty"]),
                            "budget": "100", "seed": rng.randrange(2**31)})
                    else:
                        kind = "job"
                        r = await c.post("/v1/scoring-runs", json={"model_id": data["model_id"],
                                                                   "shard_ids": [rng.choice(data["shard_ids"])]})
                    ok = 200 <= r.status_code < 300
                except httpx.HTTPError:
                    ok = False
                lat[kind].append(time.perf_counter() - t)
                if not ok:
                    errors[kind] += 1

    async def sampler() -> None:
        t0 = time.monotonic()
        while time.monotonic() < t_end:
            samples.append((round(time.monotonic() - t0, 1), server.memory_info().rss))
            await asyncio.sleep(10)

    t0 = time.perf_counter()
    await asyncio.gather(sampler(), *(client(i) for i in range(clients)))
    wall = time.perf_counter() - t0
    total = sum(len(v) for v in lat.values())
    warm = [rss for t, rss in samples if t >= 30] or [rss for _, rss in samples]
    warm_t = [t for t, _ in samples if t >= 30] or [t for t, _ in samples]
    mib = 2**20
    import numpy as np

    # the trend, not two noisy end points: least-squares slope of RSS over time after the warm-up
    slope = float(np.polyfit(np.asarray(warm_t) / 60.0, np.asarray(warm) / mib, 1)[0]) if len(warm) > 2 else None
    return {
        "seconds": round(wall, 1), "clients": clients, "requests": total, "req_per_s": round(total / wall, 1),
        "error_rate": round(sum(errors.values()) / max(total, 1), 5), "errors": errors,
        "latency": {k: {"n": len(v), "p50_ms": ms(pct(v, 50)), "p99_ms": ms(pct(v, 99)), "max_ms": ms(max(v))}
                    for k, v in lat.items() if v},
        "server_rss_mib": {"after_warmup": round(warm[0] / mib, 1), "last": round(warm[-1] / mib, 1),
                           "max": round(max(warm) / mib, 1), "min": round(min(warm) / mib, 1),
                           "trend_mib_per_min": None if slope is None else round(slope, 2),
                           "samples": [(t, round(r / mib, 1)) for t, r in samples]},
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=600)
    ap.add_argument("--clients", type=int, default=32)
    ap.add_argument("--scenarios", type=int, default=100_000)
    ap.add_argument("--catalogue", default=None, help="SQLAlchemy URL (default: SQLite in the temp dir)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="curator-soak-"))
    url = args.catalogue or f"sqlite:///{root / 'catalogue.db'}"
    data = build(root, url, args.scenarios)
    before = db_facts(url, root)
    proc, base = start_server(root, url)
    try:
        res = asyncio.run(soak(base, data, args.clients, args.seconds, psutil.Process(proc.pid), args.seed))
    finally:
        proc.terminate()
        proc.wait(30)
    after = db_facts(url, root)
    backend = url.split(":", 1)[0].split("+")[0]
    res = {"backend": backend, "scenarios": args.scenarios, "agent_rows": args.scenarios * 2, **res,
           "catalogue": {"bytes_before": before["bytes"], "bytes_after": after["bytes"],
                         "rows_added": {k: after["rows"][k] - before["rows"].get(k, 0) for k in after["rows"]
                                        if after["rows"][k] != before["rows"].get(k, 0)}}}
    text = json.dumps(res, indent=2)
    print(text)
    out = REPO / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / f"soak_{backend}.json").write_text(text + "\n")


if __name__ == "__main__":
    main()
