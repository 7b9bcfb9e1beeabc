"""``make demo``: the main job — the importance-sampling experiment on a fresh synthetic corpus.

The demo generates the synthetic long-tail corpus, then runs :func:`curator.experiment.
run_importance_sampling` on it through the same pipeline the service uses (shards registered in a
SQLite catalogue, the scoring pipeline into a score store, selections through ``curator.select``,
the evaluation suite), all inside ``out``: ``out/catalogue.db``, ``out/scores/``, the report
``out/report.md`` + ``results.json`` + PNGs. The default size finishes within 15 minutes on a
2-core CPU; ``paper_scale`` is a much larger run (Argoverse-2 horizons, HiVT-64; hours).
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

# the default demo: 20+30 steps at 10 Hz, 6-12 agents, a small HiVT (about 113K parameters)
DEMO_CORPUS = {"scenarios": 700, "shards": 2,
               "synthetic": {"num_observed": 20, "num_future": 30, "min_agents": 6, "max_agents": 12}}
DEMO_EXPERIMENT = {
    "seeds": 3, "epochs": 5, "patience": 4, "batch_size": 16, "lr": 1e-3, "test_fraction": 0.2, "val_fraction": 0.1,
    "model": {"embed_dim": 32, "num_temporal_layers": 2, "num_global_layers": 1},
    "features": {"lane_radius": 30.0, "max_lane_vectors": 256}, "shard_size": 250,
}
# --paper-scale: Argoverse-2 horizons (50+60), HiVT-64, a 10k-scene corpus
PAPER_CORPUS = {"scenarios": 10000, "shards": 8, "synthetic": {}}
PAPER_EXPERIMENT = {"seeds": 3, "epochs": 32, "patience": 6, "batch_size": 32, "lr": 5e-4, "test_fraction": 0.1,
                    "val_fraction": 0.05, "model": {}, "features": {}, "shard_size": 1000}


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


def _corpus(out: Path, spec: dict, seed: int, t0: float) -> Path:
    """Generate the corpus (reused when ``out/corpus`` already holds the same one)."""
    from curator.corpus import generate_corpus
    from storage.synthetic import SyntheticConfig

    path = out / "corpus"
    cfg = SyntheticConfig(**spec["synthetic"])
    want = {"seed": seed, "scenarios": spec["scenarios"], "shards": spec["shards"], "config": cfg.to_dict()}
    if (path / MANIFEST_NAME).exists():
        man = json.loads((path / MANIFEST_NAME).read_text())
        if json.loads(json.dumps(man.get("extra", {}).get("generator"))) == json.loads(json.dumps(want)):
            _say(t0, f"reusing the synthetic corpus in {path}")
            return path
    _say(t0, f"generating {spec['scenarios']} synthetic scenarios -> {path}")
    generate_corpus(path, scenarios=spec["scenarios"], shards=spec["shards"], seed=seed, config=cfg, force=True)
    return path


def run_demo(out: Path = Path("demo_out"), paper_scale: bool = False, fresh: bool = False, seeds: int | None = None,
             workers: int | None = None, corpus_seed: int = 0, scenarios: int | None = None,
             overrides: dict | None = None, quiet: bool = False) -> dict:
    """Run the demo into ``out``; prints the table and how to open the report / start the API.

    ``scenarios`` and ``overrides`` (ExperimentConfig fields) resize it (tests)."""
    from curator.experiment import ExperimentConfig, run_importance_sampling, table_markdown

    t0 = time.perf_counter()
    out = Path(out)
    if fresh and out.exists():
        if not out.is_dir():
            raise DataError(out, "--out exists and is not a directory")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = dict(PAPER_CORPUS if paper_scale else DEMO_CORPUS)
    if scenarios is not None:
        spec["scenarios"] = scenarios
    corpus = _corpus(out, spec, corpus_seed, t0)
    exp = dict(PAPER_EXPERIMENT if paper_scale else DEMO_EXPERIMENT)
    exp["workers"] = workers if workers is not None else default_workers()
    if seeds is not None:
        exp["seeds"] = seeds
    exp.update(overrides or {})
    cfg = ExperimentConfig.from_dict({"data": [str(corpus)], **exp})
    last = [-1.0]

    def on_progress(frac: float, msg: str) -> None:
        if not quiet and (frac - last[0] >= 0.01 or frac >= 1.0):
            last[0] = frac
            _say(t0, f"{100 * frac:3.0f}% {msg}")

    _say(t0, f"importance-sampling experiment: {cfg.seeds} seeds x (Base + {len(cfg.strategies)} strategies + "
             f"{len(cfg.full)} Full), {cfg.epochs} epochs each, {cfg.workers} training processes")
    res = run_importance_sampling(cfg, out, on_progress=on_progress)
    elapsed = time.perf_counter() - t0
    res["demo_elapsed_s"] = round(elapsed, 1)
    print()
    print(table_markdown(res))
    for f in res.get("findings", [])[:12]:
        print(f"  - {f}")
    cat = f"sqlite:///{out}/catalogue.db"
    print()
    print(f"[demo] done in {elapsed:.1f} s ({elapsed / 60:.1f} min)")
    print(f"[demo] report: {out / 'report.md'} (open it in any Markdown viewer; PNGs next to it), "
          f"numbers: {out / 'results.json'}")
    print(f"[demo] catalogue {cat}, score store {out / 'scores'}; start the API on the result with:")
    print(f"  .venv/bin/curator --catalogue {cat} --scores {out}/scores serve --host 127.0.0.1 --port 8000")
    sys.stdout.flush()
    return res
