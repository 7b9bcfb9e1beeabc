"""``make demo``: the main job — importance-sampling protocol v2 (docs/protocol-v2.md) at demo scale.

The demo generates three synthetic corpora with separate seeds (the pool, a validation set for
early stopping and a test set), then runs :func:`curator.experiment.run_importance_sampling` on
them through the same pipeline the service uses (shards registered in a SQLite catalogue, the
scoring pipeline into a score store, selections through ``curator.select``, the evaluation suite),
all inside ``out``: ``out/catalogue.db``, ``out/scores/``, the report ``out/report.md`` +
``results.json`` + PNGs. It prints every row with its paired 95 % interval against Random and
whether it differs. The default size is meant to finish within 15 minutes on a 2-core CPU;
``paper_scale`` is a much larger run (Argoverse-2 horizons, HiVT-64, 5 seeds, three budgets; hours).
Re-running with the same ``out`` resumes (finished steps are skipped); ``fresh`` starts over.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

from storage.errors import DataError
from storage.shards import MANIFEST_NAME

# The default demo: importance-sampling protocol v2 (docs/protocol-v2.md) at demo scale — a pool,
# a validation and a test corpus generated with separate seeds (20+30 steps at 10 Hz, 4-8 agents),
# one budget (+25 % of the pool), 3 seeds, every row trained with the plateau schedule until early
# stopping ends it, a small HiVT (about 113K parameters). Sized to the 15-minute budget: measured on
# the shared 2-core box at load ~6, a 300-scene pool with 6-12 agents took ~400 s per seed.
DEMO_CORPUS = {"pool": 200, "val": 50, "test": 100, "shards": 1,
               "synthetic": {"num_observed": 20, "num_future": 30, "min_agents": 4, "max_agents": 8}}
DEMO_EXPERIMENT = {
    "seeds": 3, "seed_fraction": 0.3, "budgets": [0.25], "scenario": "iid",
    "strategies": ["random", "error", "uncertainty", "uncertainty-diverse", "novelty", "uncertainty-novelty"],
    "full": ["scratch", "base"], "epochs": 30, "patience": 3, "schedule": "plateau", "plateau_patience": 1,
    "min_delta": 5e-3, "batch_size": 16, "lr": 1e-3,
    "model": {"embed_dim": 32, "num_temporal_layers": 2, "num_global_layers": 1},
    "features": {"lane_radius": 30.0, "max_lane_vectors": 128}, "shard_size": 250,
}
# --paper-scale: Argoverse-2 horizons (50+60), HiVT-64, a 10k-scene pool, the whole learning curve
PAPER_CORPUS = {"pool": 10000, "val": 500, "test": 1000, "shards": 8, "synthetic": {}}
PAPER_EXPERIMENT = {**DEMO_EXPERIMENT, "seeds": 5, "budgets": [0.1, 0.25, 0.5], "epochs": 300, "patience": 6,
                    "plateau_patience": 2, "batch_size": 32, "model": {}, "features": {}, "shard_size": 1000}
# the corpora's generator seeds: corpus_seed + offset (separately seeded, so no scene is in two sets)
_SPLIT_SEEDS = {"pool": 0, "val": 1, "test": 2}


def default_workers() -> int:
    """2 training processes when two cores are actually free, else 1.

    Measured on the 2-core box with other jobs holding the cores (load ~6.5), one demo seed took
    294 s with 1 process and 344 s with 2 (the same CPU time, 164 vs 170 s, plus the spawn /
    import / feature cost of the workers): a second process only helps when a core is idle.
    """
    cores = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = 0.0
    return 2 if cores >= 2 and load <= cores - 1.0 else 1


def _say(t0: float, msg: str) -> None:
    print(f"[demo {time.perf_counter() - t0:6.0f}s] {msg}", flush=True)


def _corpus(out: Path, name: str, scenarios: int, spec: dict, seed: int, t0: float) -> Path:
    """Generate one corpus (reused when ``out/<name>`` already holds the same one)."""
    from curator.corpus import generate_corpus
    from storage.synthetic import SyntheticConfig

    path = out / name
    cfg = SyntheticConfig(**spec["synthetic"])
    shards = max(1, min(spec["shards"], scenarios // 100))
    want = {"seed": seed, "scenarios": scenarios, "shards": shards, "config": cfg.to_dict()}
    if (path / MANIFEST_NAME).exists():
        man = json.loads((path / MANIFEST_NAME).read_text())
        if json.loads(json.dumps(man.get("extra", {}).get("generator"))) == json.loads(json.dumps(want)):
            _say(t0, f"reusing the synthetic {name} corpus in {path}")
            return path
    _say(t0, f"generating {scenarios} synthetic {name} scenarios -> {path}")
    generate_corpus(path, scenarios=scenarios, shards=shards, seed=seed, config=cfg, force=True)
    return path


def differing_rows(res: dict) -> tuple[list[str], list[str]]:
    """(rows whose paired 95 % interval against Random excludes 0, rows whose interval contains it)."""
    vr = res["paired"].get("vs Random", {})
    yes, no = [], []
    for label in res["row_order"]:
        c = vr.get(label, {}).get("minADE")
        if c is None or c.get("ci_low") is None:
            continue
        (yes if c["ci_high"] < 0 or c["ci_low"] > 0 else no).append(label)
    return yes, no


def run_demo(out: Path = Path("demo_out"), paper_scale: bool = False, fresh: bool = False, seeds: int | None = None,
             workers: int | None = None, corpus_seed: int = 0, scenarios: int | None = None,
             overrides: dict | None = None, quiet: bool = False) -> dict:
    """Run the demo into ``out``; prints every row against Random and how to open the report / start the API.

    ``scenarios`` (the pool; validation and test sets in proportion) and ``overrides``
    (ExperimentConfig fields) resize it (tests)."""
    from curator.experiment import ExperimentConfig, run_importance_sampling, summary_markdown

    t0 = time.perf_counter()
    out = Path(out)
    if fresh and out.exists():
        if not out.is_dir():
            raise DataError(out, "--out exists and is not a directory")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = dict(PAPER_CORPUS if paper_scale else DEMO_CORPUS)
    if scenarios is not None:  # resize (tests): the pool, with validation and test sets in proportion
        spec.update(pool=scenarios, val=max(8, scenarios // 4), test=max(8, scenarios * 2 // 5))
    paths = {name: _corpus(out, name, spec[name], spec, corpus_seed + off, t0) for name, off in _SPLIT_SEEDS.items()}
    exp = dict(PAPER_EXPERIMENT if paper_scale else DEMO_EXPERIMENT)
    exp["workers"] = workers if workers is not None else default_workers()
    if seeds is not None:
        exp["seeds"] = seeds
    exp.update(overrides or {})
    exp.update(val_data=[str(paths["val"])], test_data=[str(paths["test"])])
    cfg = ExperimentConfig.from_dict({"data": [str(paths["pool"])], **exp})
    last = [-1.0]

    def on_progress(frac: float, msg: str) -> None:
        if not quiet and (frac - last[0] >= 0.01 or frac >= 1.0):
            last[0] = frac
            _say(t0, f"{100 * frac:3.0f}% {msg}")

    _say(t0, f"importance-sampling protocol v2 ({cfg.scenario}): {cfg.seeds} seeds x (Base + "
             f"{len(cfg.strategies)} strategies x {len(cfg.budget_fractions)} budget(s) + {len(cfg.full)} Full), "
             f"plateau schedule until early stopping (cap {cfg.epochs} epochs), {cfg.workers} training processes")
    res = run_importance_sampling(cfg, out, on_progress=on_progress)
    elapsed = time.perf_counter() - t0
    res["demo_elapsed_s"] = round(elapsed, 1)
    print()
    print(summary_markdown(res))
    yes, no = differing_rows(res)
    print(f"[demo] differ from Random with 95 % confidence (test minADE, paired over {len(res['seeds'])} seeds): "
          f"{', '.join(yes) if yes else 'none'}")
    print(f"[demo] not distinguishable from Random: {', '.join(no) if no else 'none'}")
    capped = [lb for lb in res["row_order"] if res["rows"][lb]["training"]["capped"]]
    print(f"[demo] rows the epoch cap ended in some seed (not converged by the protocol's rule): "
          f"{', '.join(capped) if capped else 'none'}")
    cat = f"sqlite:///{out}/catalogue.db"
    print()
    print(f"[demo] done in {elapsed:.1f} s ({elapsed / 60:.1f} min)")
    print(f"[demo] report: {out / 'report.md'} (open it in any Markdown viewer; PNGs next to it), "
          f"numbers: {out / 'results.json'}")
    print(f"[demo] catalogue {cat}, score store {out / 'scores'}; start the API on the result with:")
    print(f"  .venv/bin/curator --catalogue {cat} --scores {out}/scores serve --host 127.0.0.1 --port 8000")
    sys.stdout.flush()
    return res
