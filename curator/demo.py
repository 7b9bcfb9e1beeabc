"""``make demo``: the main job on the embedded default (the synthetic corpus)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from curator.corpus import generate_corpus, ingest_corpus, inspect_path

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    return Path(os.environ.get("CURATOR_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


def run_demo(out: Path, scenarios: int = 1000, seed: int = 0) -> dict:
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict = {}
    print(f"[demo] generating {scenarios} synthetic scenarios -> {out / 'synthetic'}", flush=True)
    generate_corpus(out / "synthetic", scenarios=scenarios, shards=4, seed=seed, force=True)
    summary["synthetic"] = inspect_path(out / "synthetic")
    shared = shared_data_dir()
    av2 = shared / "argoverse2" / "motion_forecasting" / "val"
    eth = shared / "eth_ucy" / "zara1" / "test"
    if av2.exists():
        print(f"[demo] ingesting Argoverse 2 sample {av2}", flush=True)
        ingest_corpus("av2", av2, out / "av2", force=True)
        summary["av2"] = inspect_path(out / "av2")
    if eth.exists():
        print(f"[demo] ingesting ETH/UCY {eth}", flush=True)
        ingest_corpus("eth-ucy", eth, out / "zara1-test", force=True)
        summary["eth-ucy/zara1-test"] = inspect_path(out / "zara1-test")
    if not (av2.exists() or eth.exists()):
        print(f"[demo] {shared} not found: real-data ingest skipped", flush=True)
    elapsed = time.perf_counter() - t0
    print("[demo] summary:")
    for name, s in summary.items():
        print(f"  {name:22s} scenarios={s['scenarios']:6d} agents={s['agents']:7d} "
              f"scored={s['scored_agents']:6d} bytes={s['bytes']:10d} steps={s['steps']}")
    if "synthetic" in summary:
        print("  synthetic behaviour mix:", json.dumps(summary["synthetic"]["behaviours"]))
    print(f"[demo] done in {elapsed:.1f} s; inspect with: .venv/bin/curator inspect {out / 'synthetic'}")
    return summary
