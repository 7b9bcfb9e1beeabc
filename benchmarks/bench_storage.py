"""Storage benchmarks: generation, reading, read-by-id, AV2 ingest, memory. Prints JSON.

    .venv/bin/python benchmarks/bench_storage.py [--quick] [--scenarios 10000]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from curator.corpus import generate_corpus, ingest_corpus  # noqa: E402
from storage.shards import ShardReader, iter_corpus, shard_paths  # noqa: E402

AV2_SAMPLE = REPO.parent / "shared" / "data" / "argoverse2" / "motion_forecasting" / "val"


def _read_all_peak_rss(corpus: Path) -> dict:
    """Stream a corpus in a fresh process and report its peak RSS (MiB)."""
    code = (
        "import sys,resource; sys.path.insert(0, %r)\n"
        "from storage.shards import iter_corpus\n"
        "n=sum(1 for _ in iter_corpus(%r))\n"
        "print(n, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss/1024)" % (str(REPO), str(corpus))
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    return {"scenarios": int(out[0]), "peak_rss_mib": round(float(out[1]), 1)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scenarios", type=int, default=10000)
    ap.add_argument("--av2-copies", type=int, default=2000)
    args = ap.parse_args()
    n = 1000 if args.quick else args.scenarios
    copies = 100 if args.quick else args.av2_copies
    work = Path(tempfile.mkdtemp(prefix="curator-bench-"))
    res: dict = {"cpus": os.cpu_count()}
    try:
        # -- generation (2 worker processes, shards in parallel)
        t0 = time.perf_counter()
        man = generate_corpus(work / "big", scenarios=n, shards=max(2, n // 1000), seed=0)
        dt = time.perf_counter() - t0
        total_bytes = man.to_dict()["totals"]["bytes"]
        res["generate"] = {"scenarios": n, "seconds": round(dt, 2), "scenarios_per_s": round(n / dt, 1),
                           "bytes_per_scenario": round(total_bytes / n), "workers": 2}
        t0 = time.perf_counter()
        generate_corpus(work / "one", scenarios=min(n, 500), shards=1, seed=0, workers=1)
        dt = time.perf_counter() - t0
        res["generate"]["single_process_scenarios_per_s"] = round(min(n, 500) / dt, 1)

        # -- streaming read of the whole corpus
        t0 = time.perf_counter()
        cnt = agents = 0
        for s in iter_corpus(work / "big"):
            cnt += 1
            agents += s.num_agents
        dt = time.perf_counter() - t0
        res["read"] = {"scenarios": cnt, "seconds": round(dt, 2), "scenarios_per_s": round(cnt / dt, 1),
                       "agents_per_scenario": round(agents / cnt, 1)}

        # -- one scenario by id from the middle of a shard (fresh reader each time: footer + one row group)
        p = shard_paths(work / "big")[0]
        ids = ShardReader(p).scenario_ids
        mid = ids[len(ids) // 2]
        times = []
        for _ in range(20):
            t0 = time.perf_counter()
            ShardReader(p).read(mid)
            times.append(time.perf_counter() - t0)
        times.sort()
        res["read_by_id"] = {"shard_scenarios": len(ids), "median_ms": round(1000 * times[10], 2),
                             "min_ms": round(1000 * times[0], 2)}

        # -- flat memory: peak RSS streaming 1k vs n scenarios
        generate_corpus(work / "small", scenarios=min(1000, n), shards=1, seed=0)
        res["memory"] = {"small": _read_all_peak_rss(work / "small"), "large": _read_all_peak_rss(work / "big")}

        # -- AV2 ingest: the real sample copied under many ids
        if AV2_SAMPLE.exists():
            import pyarrow as pa
            import pyarrow.parquet as pq

            src_dir = next(p for p in AV2_SAMPLE.iterdir() if p.is_dir())
            split = work / "av2split"
            split.mkdir()
            table = pq.read_table(next(src_dir.glob("scenario_*.parquet")))
            js_src = next(src_dir.glob("log_map_archive_*.json"))
            col = table.schema.get_field_index("scenario_id")
            for i in range(copies):  # the real scenario under many ids (the id lives inside the file too)
                sid = f"{i:08d}-0000-0000-0000-000000000000"
                d = split / sid
                d.mkdir()
                t = table.set_column(col, "scenario_id", pa.array([sid] * table.num_rows))
                pq.write_table(t, d / f"scenario_{sid}.parquet")
                os.symlink(js_src, d / f"log_map_archive_{sid}.json")
            for workers in (1, 2):
                t0 = time.perf_counter()
                ingest_corpus("av2", split, work / f"av2out{workers}", shard_size=500, workers=workers)
                dt = time.perf_counter() - t0
                res.setdefault("ingest_av2", {})[f"workers_{workers}"] = {
                    "scenarios": copies, "seconds": round(dt, 2), "scenarios_per_s": round(copies / dt, 1)}
            res["ingest_av2"]["estimate_250k_hours_2_workers"] = round(
                250000 / res["ingest_av2"]["workers_2"]["scenarios_per_s"] / 3600, 2)
        res["peak_rss_mib_this_process"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    finally:
        shutil.rmtree(work, ignore_errors=True)
        print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
