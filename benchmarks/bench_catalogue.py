"""Score-store and selection benchmarks. Prints JSON.

    .venv/bin/python benchmarks/bench_catalogue.py [--quick] [--rows 10000000] [--agents 10] [--keep DIR]

* top-1000 agents by U over ``--rows`` agent rows in Parquet score files (target < 0.5 s);
* selection of 25% of a ``rows / agents``-scenario pool (1e6 by default; target < 3 s) with the
  uncertainty, random and uncertainty-diverse strategies, and storing it in a SQLite catalogue;
* peak RSS of each, measured in a fresh process per measurement (so data generation does not count).

Score rows are synthetic (:func:`tests.helpers.synthetic_score_table`), one file per shard.
``--quick`` runs 2e5 rows.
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

RUN = 1


def _rss_mib() -> float:
    """Peak RSS of this process. VmHWM (per address space, reset by exec) rather than ru_maxrss, which on
    Linux carries over the parent's peak from before the fork+exec that started this worker."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        pass
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def generate(root: Path, rows: int, agents: int, latent_dim: int, files: int) -> dict:
    from storage.scores import ScoreStore
    from tests.helpers import synthetic_score_table

    scenarios = rows // agents
    per = -(-scenarios // files)
    st = ScoreStore(root)
    t0 = time.perf_counter()
    done = 0
    for sh in range(files):
        n = min(per, scenarios - done)
        if n <= 0:
            break
        st.write(RUN, sh, synthetic_score_table(sh, n, agents_per_scenario=agents, seed=0, latent_dim=latent_dim))
        done += n
    size = sum(p.stat().st_size for p in (root / f"run={RUN}").iterdir())
    return {"rows": done * agents, "scenarios": done, "files": len(list((root / f"run={RUN}").iterdir())),
            "bytes_on_disk": size, "latent_dim": latent_dim, "seconds": round(time.perf_counter() - t0, 1)}


def worker(kind: str, root: Path, fraction: str, strategy: str) -> dict:
    """One measurement in this (fresh) process."""
    from storage.scores import ScoreStore

    st = ScoreStore(root)
    res: dict = {}
    if kind == "top":
        t0 = time.perf_counter()
        top = st.top_agents(RUN, 1000)
        res["cold_s"] = round(time.perf_counter() - t0, 3)
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            top = st.top_agents(RUN, 1000)
            times.append(time.perf_counter() - t0)
        res["warm_s"] = round(min(times), 3)
        res["returned"] = len(top)
    elif kind == "select":
        from curator.select import select
        from storage.catalogue import Catalogue

        t0 = time.perf_counter()
        man = select(st, None, RUN, strategy, fraction, seed=0)
        res["select_s"] = round(time.perf_counter() - t0, 3)
        res["selected"] = man.counts["selected"]
        res["pool"] = man.counts["pool"]
        t0 = time.perf_counter()
        js = man.to_json()
        res["manifest_json_s"] = round(time.perf_counter() - t0, 3)
        res["manifest_bytes"] = len(js)
        if strategy == "uncertainty-diverse":
            res["method"] = man.inputs["method"]
        db = root.parent / f"catalogue-{strategy}.db"
        cat = Catalogue(f"sqlite:///{db}")
        t0 = time.perf_counter()
        cat.create_selection(strategy, man.inputs["budget"], 0, man.inputs, man.scenario_ids, man.content_sha256)
        res["catalogue_store_s"] = round(time.perf_counter() - t0, 3)
        cat.close()
    elif kind == "scenario_scores":
        t0 = time.perf_counter()
        t = st.scenario_scores(RUN, agg="max")
        res["seconds"] = round(time.perf_counter() - t0, 3)
        res["scenarios"] = t.num_rows
    res["peak_rss_mib"] = _rss_mib()
    return res


def run_worker(*args: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--worker", *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(out.stderr)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rows", type=int, default=10_000_000)
    ap.add_argument("--agents", type=int, default=10, help="agent rows per scenario")
    ap.add_argument("--files", type=int, default=20)
    ap.add_argument("--latent-dim", type=int, default=8)
    ap.add_argument("--keep", type=Path, default=None, help="reuse / keep the generated score files here")
    ap.add_argument("--worker", nargs=4, metavar=("KIND", "ROOT", "BUDGET", "STRATEGY"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        kind, root, budget, strategy = args.worker
        print(json.dumps(worker(kind, Path(root), budget, strategy)))
        return
    rows = 200_000 if args.quick else args.rows
    files = 4 if args.quick else args.files
    work = args.keep or Path(tempfile.mkdtemp(prefix="curator-bench-cat-"))
    root = work / "scores"
    res: dict = {"cpus": os.cpu_count()}
    try:
        if not (root / f"run={RUN}").exists():
            res["generate"] = generate(root, rows, args.agents, args.latent_dim, files)
        else:
            res["generate"] = {"reused": str(root)}
        res["top1000_by_u"] = run_worker("top", str(root), "-", "-")
        res["top1000_by_u"]["target_s"] = 0.5
        res["scenario_scores_max"] = run_worker("scenario_scores", str(root), "-", "-")
        res["select_25pct"] = {}
        for strategy in ("uncertainty", "random", "uncertainty-diverse"):
            r = run_worker("select", str(root), "0.25", strategy)
            r["target_s"] = 3.0
            res["select_25pct"][strategy] = r
        res["select_200MB_uncertainty"] = run_worker("select", str(root), "200MB", "uncertainty")
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
