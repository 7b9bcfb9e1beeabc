"""Measure the near-duplicate groups on the ETH/UCY stride-1 pool: do they catch overlapping windows?

``python -m curator.views.measure_duplicates --out /tmp/dup [--splits zara1 hotel eth]
[--model reference:pedestrian] [--md docs/results/duplicates.md]``

Ingests each split's test file at stride 1 (consecutive windows share 19 of their 20 frames), scores it
with a shipped reference model (latent vectors included), then groups the scenario vectors per source
and compares the groups with the ground truth: two windows of one recording overlap when their start
frames are fewer than ``seq_len`` (20) frames apart. Reports, per threshold, the recall of overlapping
pairs (both windows in one group), by how far apart they start, the precision of grouped pairs, group
counts and what deduplication keeps."""

from __future__ import annotations

import argparse
import itertools
import json
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

SEQ_LEN = 20
DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "eth_ucy"


def prepare(out: Path, splits: list[str], model: str) -> int:
    """Shards + a scoring run (reused when ``out`` has one); returns the run id."""
    from curator.corpus import ingest_corpus
    from curator.score import score
    from storage.catalogue import Catalogue

    out.mkdir(parents=True, exist_ok=True)
    cat = Catalogue(f"sqlite:///{out / 'catalogue.db'}", data_roots=[out])
    try:
        done = [r for r in cat.list_runs() if r.status == "succeeded"]
        if done:
            return done[-1].id
        ids = []
        for name in splits:
            dest = out / "shards" / name
            if not dest.exists():
                ingest_corpus("eth-ucy", DATA / name / "test", dest, stride=1, workers=1)
            ids += [s.id for s in cat.register_corpus(dest)]
        from model.checkpoint import resolve_checkpoint

        rec = score(cat, resolve_checkpoint(model), shard_ids=ids, scores_root=out / "scores", batch_size=64,
                    progress=False)
        return rec.id
    finally:
        cat.close()


def overlap_pairs(splits: list[str], known: set[str], data: Path = DATA) -> dict[tuple[str, str], int]:
    """(a, b) -> how many frames apart their windows start, for every overlapping pair of kept windows
    (``known``: the scenario ids kept), counted in each file's sorted list of frame ids."""
    from storage.eth_ucy import list_eth_ucy_files, read_eth_ucy_file

    pairs: dict[tuple[str, str], int] = {}
    for name in splits:
        for f in list_eth_ucy_files(data / name / "test"):
            frames = np.unique(read_eth_ucy_file(f)[:, 0])
            idx = {f"{f.stem}-{int(round(fr)):06d}": i for i, fr in enumerate(frames)}
            mine = sorted((i, s) for s, i in idx.items() if s in known)
            for (ia, a), (ib, b) in itertools.combinations(mine, 2):
                if abs(ib - ia) < SEQ_LEN:
                    pairs[tuple(sorted((a, b)))] = abs(ib - ia)
    return pairs


def _nearest_overlaps(vec, truth) -> float:
    """Share of scenarios whose nearest other scenario (exact, same source) is an overlapping window."""
    from sklearn.neighbors import NearestNeighbors

    sids = vec.table.column("scenario_id").to_pylist()
    src = vec.table.column("source").to_pylist()
    hits = 0
    for key in sorted(set(src)):
        rows = [i for i, s in enumerate(src) if s == key]
        if len(rows) < 2:
            continue
        _, nb = NearestNeighbors(n_neighbors=2).fit(vec.matrix[rows]).kneighbors(vec.matrix[rows])
        hits += sum(tuple(sorted((sids[rows[a]], sids[rows[b]]))) in truth for a, b in nb)
    return hits / len(sids)


def measure(out: Path, run_id: int, splits: list[str], fractions: list[float],
            spaces: tuple[str, ...] = ("latent", "whitened")) -> dict:
    from curator.views.duplicates import AUTO_FRACTION, auto_threshold, find_duplicates
    from curator.views.vectors import in_space, load_vectors
    from storage.scores import ScoreStore

    with ScoreStore(out / "scores") as store:
        raw = load_vectors(store, store.snapshot(run_id), "scenario")
    sids = set(raw.table.column("scenario_id").to_pylist())
    truth = overlap_pairs(splits, sids)
    res = {"run_id": run_id, "scenarios": len(raw), "dim": int(raw.matrix.shape[1]), "overlap_pairs": len(truth),
           "spaces": {}}
    for space in spaces:
        vec = in_space(raw, space)
        base = auto_threshold(vec.matrix) / AUTO_FRACTION  # the median random-pair distance
        rows = []
        for frac in fractions:
            t0 = time.perf_counter()
            g = find_duplicates(vec, threshold=frac * base)
            secs = time.perf_counter() - t0
            group_of = {s: k for k, grp in enumerate(g.groups) for s in grp["scenario_ids"]}
            caught = {p for p in truth if p[0] in group_of and group_of[p[0]] == group_of.get(p[1])}
            by_gap = defaultdict(lambda: [0, 0])
            for p, gap in truth.items():
                by_gap[gap][1] += 1
                by_gap[gap][0] += p in caught
            grouped_pairs = sum(grp["size"] * (grp["size"] - 1) // 2 for grp in g.groups)
            rows.append({"fraction": frac, **g.summary(), "seconds": round(secs, 3),
                         "recall": len(caught) / max(len(truth), 1),
                         "precision": len(caught) / grouped_pairs if grouped_pairs else None,
                         "recall_by_gap": {k: v[0] / v[1] for k, v in sorted(by_gap.items())},
                         "kept_after_dedup": g.scenarios - g.summary()["duplicates"]})
        res["spaces"][space] = {"median_pair_distance": base, "nearest_is_overlap": _nearest_overlaps(vec, truth),
                                "rows": rows}
    return res


def to_markdown(res: dict, cmd: str) -> str:
    from curator.views.duplicates import AUTO_FRACTION

    lines = [f"Scenarios: {res['scenarios']} (latent dim {res['dim']}); overlapping window pairs (same recording, "
             f"starts < {SEQ_LEN} frames apart): {res['overlap_pairs']}.", ""]
    for space, sp in res["spaces"].items():
        lines += [f"**{space}** space: median distance between random scenario pairs "
                  f"{sp['median_pair_distance']:.3f}; the nearest other scenario (same source) is an overlapping "
                  f"window for {sp['nearest_is_overlap']:.1%} of scenarios.", "",
                  "| threshold (x median) | distance | groups | grouped | dropped by dedup | kept | recall, all overlaps "
                  "| recall, starts 1 / 2 / 5 / 10 / 19 frames apart | precision of grouped pairs | seconds |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for r in sp["rows"]:
            gap = r["recall_by_gap"]
            g = " / ".join(f"{gap.get(k, float('nan')):.2f}" for k in (1, 2, 5, 10, 19))
            prec = f"{r['precision']:.3f}" if r["precision"] is not None else "-"
            lines.append(f"| {r['fraction']:g}{' (default)' if (space, r['fraction']) == ('whitened', AUTO_FRACTION) else ''} | {r['threshold']:.3f} "
                         f"| {r['groups']} | {r['grouped_scenarios']} | {r['duplicates']} | {r['kept_after_dedup']} | "
                         f"{r['recall']:.3f} | {g} | {prec} | {r['seconds']} |")
        lines.append("")
    return "\n".join(lines) + f"\nCommand: `{cmd}`\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--splits", nargs="+", default=["zara1", "hotel", "eth"])
    ap.add_argument("--model", default="reference:pedestrian")
    ap.add_argument("--fractions", nargs="+", type=float, default=[0.05, 0.1, 0.2, 0.3, 0.5])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--md", type=Path, help="write the table (markdown) here")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    run_id = prepare(a.out, a.splits, a.model)
    prep = time.perf_counter() - t0
    res = measure(a.out, run_id, a.splits, a.fractions)
    res["prepare_seconds"] = round(prep, 1)
    print(json.dumps(res, indent=1))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    if a.md:
        cmd = "python -m curator.views.measure_duplicates " + " ".join(argv if argv is not None else __import__("sys").argv[1:])
        a.md.write_text(to_markdown(res, cmd))


if __name__ == "__main__":
    main()
