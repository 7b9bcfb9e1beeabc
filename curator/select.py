"""Selection: pick scenarios to label / train on from a scoring run's per-agent scores.

``select(store, catalogue, run_id, strategy, budget, seed, filters, agg)`` returns a
:class:`Manifest`: the request (scoring run, model, strategy, budget, seed, filters, aggregation,
and a digest of the score files it read), the ordered scenario ids, counts and bytes, and a SHA-256
over a canonical JSON of request + ids. The same request over the same score files gives a
byte-identical manifest (no timestamps inside; ``created_at`` lives only in the catalogue row).

Scenario score: the per-scenario aggregate of its scored agents' ``u_agent`` (``agg``: ``max``,
``mean``, or the ``focal`` agent's), computed by DuckDB (:mod:`storage.scores`); ordering ties are
broken by scenario id everywhere.

Strategies
    ``uncertainty``  the top scenarios by score: ``u_top`` (U of the model's top-probability mode) when the
                     run has it, else ``u_agent`` (the manifest's ``score_field`` says which).
    ``random``       a seeded permutation (numpy PCG64) of the pool sorted by scenario id, so the order
                     of score files and rows is irrelevant; the seed alone decides.
    ``error``        the top scenarios by ``minADE`` (needs ground truth; scenarios without it are not
                     in the pool; a run with none is refused).
    ``novelty``      the top scenarios by ``novelty`` (-log density of the agent's latent features under
                     the scoring model's training set, ``model.novelty``): data unlike what the model saw.
                     Needs a run scored by a model with a density.
    ``uncertainty-novelty``  U and novelty combined: each scenario's mean of its two percentile ranks
                     (average ranks for ties, in (0, 1]) in the pool; highest first, ties by id.
    ``uncertainty-diverse``  top-U with a diversity constraint, so near-duplicates are not all picked:
        1. candidates: the 3 x budget most uncertain scenarios (for a byte or agent budget: the top-U
           prefix holding 3 x the bytes or agents), each represented by the ``latent`` vector of its highest-U agent
           (ties: the larger track id);
        2. C = min(budget, 64) centres (byte and agent budgets: min(candidates / 3, 64)) by k-center greedy (farthest-first traversal, Euclidean) in latent
           space, starting from the most uncertain candidate; for more than 20,000 candidates the
           centres are searched in a seeded random subsample of 20,000 (the top candidate included);
        3. every candidate joins its nearest centre's cell; the selection takes cells round-robin,
           each cell yielding its members in U order (round r takes the r-th most uncertain member of
           every cell, rounds ordered by U). With budget <= 64 this is exactly k-center coverage (one
           pick per cell); above, a cluster of near-duplicates gets at most its share per round.
        Deterministic: distances are computed elementwise (no BLAS reductions) and ties go to the
        lower candidate index (= higher U, then lower id).

Budgets (:func:`parse_budget`): a count (``500``), a fraction of the pool (``0.25`` or ``"25%"``,
rounded half up; a decimal of 1 or more is refused as ambiguous), bytes (``"200MB"``, ``"1.5GiB"``: scenarios are taken in strategy order while
their ``size_bytes`` add up to at most the budget; the prefix stops at the first that does not fit), or
scored agents (``"1500 agents"``: the same prefix rule over each scenario's scored agents, counted in the
score files whatever the filters: the labelling cost, since ranked strategies otherwise favour crowded
scenes; the manifest's counts then carry ``agents_selected`` and ``agents_pool``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
import pyarrow as pa

from curator.selection_manifest import (  # noqa: F401  (re-exported: curator.select is the public home)
    MANIFEST_VERSION,
    Budget,
    Manifest,
    _budget_error,
    canonical_json,
    content_hash,
    parse_budget,
    read_subset_ids,
)
from storage.errors import EmptyInputError, SchemaError, ValueRangeError
from storage.scores import ScoreFilters, ScoreStore

if TYPE_CHECKING:  # pragma: no cover
    from storage.catalogue import Catalogue

STRATEGIES = ("uncertainty", "random", "error", "uncertainty-diverse", "novelty", "uncertainty-novelty")
# the per-agent score field each ranked strategy orders by ("uncertainty-novelty" ranks by both)
STRATEGY_FIELD = {"error": "minADE", "novelty": "novelty"}
CANDIDATE_FACTOR = 3
MAX_CENTERS = 64
CENTER_SUBSAMPLE = 20_000


# --------------------------------------------------------------------------------------------
# diversity
# --------------------------------------------------------------------------------------------
def _sqdist(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    d = x - c
    return np.einsum("ij,ij->i", d, d, optimize=False)  # elementwise products, fixed order


def diverse_order(latent: np.ndarray, n_centers: int, seed: int = 0,
                  subsample: int = CENTER_SUBSAMPLE) -> tuple[np.ndarray, dict]:
    """Order candidates (rows of ``latent``, most uncertain first) by k-center cells round-robin.

    Returns (permutation of range(m), info). See the module docstring for the method."""
    x = np.ascontiguousarray(latent, dtype=np.float32)
    m = x.shape[0]
    if m == 0:
        return np.zeros(0, np.int64), {"centers": 0}
    k = max(1, min(int(n_centers), m))
    if m > subsample:
        rng = np.random.default_rng([int(seed), 0xD1CE])
        pool = np.concatenate([[0], np.sort(rng.choice(np.arange(1, m), size=subsample - 1, replace=False))])
    else:
        pool = np.arange(m)
    xs = x[pool]
    centers = [0]
    dmin = _sqdist(xs, xs[0])
    for _ in range(k - 1):
        j = int(np.argmax(dmin))
        if dmin[j] <= 0.0:
            break  # every remaining point coincides with a centre
        centers.append(j)
        np.minimum(dmin, _sqdist(xs, xs[j]), out=dmin)
    cpts = xs[centers]
    # nearest centre for every candidate (first centre wins ties): squared distances accumulated one
    # dimension at a time (a fixed summation order, no BLAS), in chunks
    label = np.empty(m, np.int64)
    for lo in range(0, m, 65536):
        blk = x[lo:lo + 65536]
        acc = np.zeros((blk.shape[0], cpts.shape[0]), np.float32)
        for k in range(x.shape[1]):
            d = blk[:, k:k + 1] - cpts[None, :, k]
            acc += d * d
        label[lo:lo + 65536] = np.argmin(acc, axis=1)
    # rank of each candidate inside its cell (candidates are already in U order)
    order_in = np.lexsort((np.arange(m), label))
    rank = np.empty(m, np.int64)
    lab_sorted = label[order_in]
    starts = np.r_[0, np.flatnonzero(lab_sorted[1:] != lab_sorted[:-1]) + 1]
    sizes = np.diff(np.r_[starts, m])
    rank[order_in] = np.arange(m) - np.repeat(starts, sizes)
    perm = np.lexsort((np.arange(m), rank))
    return perm, {"centers": len(centers), "largest_cell": int(sizes.max()), "subsampled": bool(m > subsample)}


# --------------------------------------------------------------------------------------------
# selection
# --------------------------------------------------------------------------------------------
def _prefix_within(costs: np.ndarray, budget: int) -> int:
    """How many leading items fit into ``budget`` (bytes or agents)."""
    cum = np.cumsum(costs.astype(np.int64))
    return int(np.searchsorted(cum, budget, side="right"))


def _take_prefix(t: pa.Table, order: np.ndarray, n: int | None, b: Budget) -> pa.Table:
    """Rows ``order`` of ``t`` (which has the budget's cost column), cut to ``n`` or to the budget's prefix."""
    if n is None:
        n = _prefix_within(t.column(b.cost_column).to_numpy(zero_copy_only=False)[order], int(b.value))
    return t.take(pa.array(order[:n], pa.int64()))


def uncertainty_field(store: ScoreStore, snap) -> str:
    """What the U strategies rank by: ``u_top`` (U of the model's top mode, model.uncertainty) when the
    run's files have it, else the paper's ``u_agent`` (runs scored before u_top existed)."""
    return "u_top" if "u_top" in store.columns(snap) else "u_agent"


def _combined_pick(store: ScoreStore, snap, pool, agg: str, filters, meta, n: int | None,
                   budget: Budget) -> pa.Table:
    """``uncertainty-novelty``: order the pool by the mean percentile rank of U (the pool's field) and novelty."""
    from scipy.stats import rankdata

    t = pool.top(pool.size)  # the pool's U scores and costs in one read (novelty needs its own query)
    nov = store.scenario_scores(snap, agg=agg, filters=filters, meta=meta, field="novelty")
    by_id = [dict(zip(x.column("scenario_id").to_pylist(), x.column("score").to_numpy(zero_copy_only=False)))
             for x in (t, nov)]
    ids = sorted(set(by_id[0]) & set(by_id[1]))
    ranks = [rankdata([d[i] for i in ids]) / max(len(ids), 1) for d in by_id]
    combined = (ranks[0] + ranks[1]) / 2.0
    order = sorted(range(len(ids)), key=lambda i: (-combined[i], ids[i]))
    row_of = {sid: r for r, sid in enumerate(t.column("scenario_id").to_pylist())}
    return _take_prefix(t, np.array([row_of[ids[i]] for i in order], np.int64), n, budget)


def _check_request(strategy: str, budget, seed, filters, diversity_centers) -> tuple[Budget, int, ScoreFilters]:
    """Validate the request's arguments (in this order): strategy, budget, seed, filters, centres."""
    if strategy not in STRATEGIES:
        raise ValueRangeError("strategy", f"unknown strategy {strategy!r} (one of {', '.join(STRATEGIES)})",
                              "strategy")
    b = parse_budget(budget)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < 2**63:
        raise ValueRangeError("seed", f"seed={seed!r} must be an integer in 0..2^63-1", "seed")
    seed = int(seed)
    f = ScoreFilters.of(filters)
    if isinstance(diversity_centers, bool) or not isinstance(diversity_centers, int) or diversity_centers < 1:
        raise ValueRangeError("diversity_centers", f"{diversity_centers!r} must be a positive integer",
                              "diversity_centers")
    return b, seed, f


def _budget_count(store: ScoreStore, snap, pool, run_id: int, strategy: str, b: Budget, f: ScoreFilters,
                  meta) -> int | None:
    """Check the pool is non-empty and the budget fits it; the scenario count (None for a byte or agent budget)."""
    if pool.size == 0:
        if strategy == "error" and store.count(snap, f, meta) > 0:
            raise SchemaError(store.root / f"run={run_id}", f"scoring run {run_id} has no ground truth "
                              f"(minADE is null for every selected agent): the error strategy needs "
                              f"labelled scenarios", "minADE")
        raise EmptyInputError(store.root / f"run={run_id}", f"filters {json.dumps(f.canonical(), sort_keys=True)} "
                              f"match no scored agent in scoring run {run_id}")
    pool_desc = f"the pool ({pool.size} scenarios" + (
        f", {pool.total_bytes} bytes)" if pool.total_bytes is not None else ")")
    n: int | None = None
    if b.kind == "bytes":
        if not pool.has_bytes or pool.missing_bytes:
            raise SchemaError(store.root / f"run={run_id}", "a byte budget needs size_bytes for every "
                                                             "scenario in the score files", "size_bytes")
        if b.value > pool.total_bytes:
            raise _budget_error(b.text, f"{b.value} bytes is larger than {pool_desc}")
    elif b.kind == "agents":
        if b.value > pool.total_agents:
            raise _budget_error(b.text, f"{b.value} scored agents is more than the pool's {pool.total_agents} "
                                        f"({pool.size} scenarios)")
    else:
        n = b.count_for(pool.size)
        if n > pool.size:
            raise _budget_error(b.text, f"{n} scenarios is larger than {pool_desc}")
        if n <= 0:
            raise _budget_error(b.text, f"selects no scenario out of {pool_desc}")
    return n


def _pick_random(pool, seed: int, n: int | None, b: Budget, inputs: dict) -> pa.Table:
    """``random``: a seeded permutation of the pool sorted by scenario id."""
    t = pool.sorted_ids()
    perm = np.random.default_rng(seed).permutation(t.num_rows)
    inputs["method"] = {"rng": "numpy.PCG64", "order": "permutation of scenario ids sorted ascending"}
    return _take_prefix(t, perm, n, b)


def _pick_diverse(pool, seed: int, n: int | None, b: Budget, diversity_centers: int, inputs: dict) -> pa.Table:
    """``uncertainty-diverse``: top-U candidates ordered by k-center cells round-robin."""
    if n is not None:
        cand, lat = pool.candidates(n=min(pool.size, CANDIDATE_FACTOR * n))
    else:
        total = pool.total_bytes if b.kind == "bytes" else pool.total_agents
        cand, lat = pool.candidates(max_total=min(CANDIDATE_FACTOR * int(b.value), total), column=b.cost_column)
    expected = n if n is not None else math.ceil(len(cand) / CANDIDATE_FACTOR)
    centers = max(1, min(diversity_centers, expected))
    perm, info = diverse_order(lat, centers, seed)
    inputs["method"] = {"candidates": f"top {CANDIDATE_FACTOR}x budget by score",
                        "candidate_count": len(cand), "centers": centers, "latent_dim": int(lat.shape[1]),
                        "cells": "k-center greedy (farthest-first, euclidean) + round-robin by U",
                        "center_subsample": CENTER_SUBSAMPLE}
    return _take_prefix(cand, np.asarray(perm, np.int64), n, b)


def _pick(store: ScoreStore, snap, pool, strategy: str, agg: str, f: ScoreFilters, meta, n: int | None,
          b: Budget, seed: int, diversity_centers: int, inputs: dict) -> pa.Table:
    """The selected scenarios in order (scenario_id and the pool's cost columns), by ``strategy``."""
    if strategy in ("uncertainty", "error", "novelty"):
        return pool.top(n) if n is not None else pool.top_within(int(b.value), b.cost_column)
    if strategy == "uncertainty-novelty":
        inputs["method"] = {"combined": f"mean of percentile ranks of {pool.field} and novelty per scenario",
                            "order": "descending, ties by scenario id"}
        return _combined_pick(store, snap, pool, agg, f, meta, n, b)
    if strategy == "random":
        return _pick_random(pool, seed, n, b, inputs)
    return _pick_diverse(pool, seed, n, b, diversity_centers, inputs)


def _total(t: pa.Table, column: str) -> int:
    return int(t.column(column).to_numpy(zero_copy_only=False).astype(np.int64).sum())


def select(store: ScoreStore, catalogue: "Catalogue | None", run_id: int, strategy: str,
           budget: str | int | float | Budget, seed: int = 0, filters: ScoreFilters | Mapping | None = None,
           agg: str = "max", meta: Any = None, model_id: int | None = None, record: bool = True,
           manifest_uri: str | None = None, diversity_centers: int = MAX_CENTERS) -> Manifest:
    """Select scenarios from scoring run ``run_id`` (see the module docstring).

    With a ``catalogue``: the run must exist there (its model id goes into the manifest), shard
    metadata is joined for ``metadata`` / ``source`` filters, and the selection is stored with
    ``create_selection`` (``record=False`` skips that). Raises ValueRangeError for a bad strategy,
    budget or filter, EmptyInputError when the filters match nothing, SchemaError when the strategy
    needs a column the score files lack (latent, size_bytes) or the error strategy has no ground truth.
    """
    b, seed, f = _check_request(strategy, budget, seed, filters, diversity_centers)
    snap = store.snapshot(run_id)
    if catalogue is not None:
        run = catalogue.get_run(run_id)
        if model_id is None:
            model_id = run.model_id
        if meta is None:
            meta = catalogue.shard_meta(snap.shard_ids)
    field_ = STRATEGY_FIELD.get(strategy) or uncertainty_field(store, snap)
    inputs: dict[str, Any] = {
        "scoring_run": int(run_id), "model_id": model_id, "strategy": strategy, "budget": b.canonical(),
        "seed": seed, "filters": f.canonical(), "agg": agg, "score_field": field_,
        "score_snapshot": {"files": len(snap.files), "digest": snap.digest},
    }
    with store.scenario_pool(snap, agg=agg, field=field_, filters=f, meta=meta,
                             latent=strategy == "uncertainty-diverse", scored_agents=b.kind == "agents") as pool:
        n = _budget_count(store, snap, pool, run_id, strategy, b, f, meta)
        picked = _pick(store, snap, pool, strategy, agg, f, meta, n, b, seed, diversity_centers, inputs)
        ids = picked.column("scenario_id").to_pylist()
        if not ids:
            raise _budget_error(b.text, "is smaller than the first scenario it would select")
        counts = {"selected": len(ids), "pool": pool.size}
        if pool.has_agents:
            counts.update(agents_selected=_total(picked, "scored_agents"), agents_pool=pool.total_agents)
        known = pool.has_bytes and pool.missing_bytes == 0
        nbytes = {"selected": _total(picked, "size_bytes") if known else None,
                  "pool": pool.total_bytes if pool.missing_bytes == 0 else None}
    man = Manifest(inputs, ids, counts, nbytes, content_hash(inputs, ids))
    if catalogue is not None and record:
        rec = catalogue.create_selection(strategy=strategy, budget=b.canonical(), seed=seed, inputs=inputs,
                                         scenario_ids=ids, content_sha256=man.content_sha256,
                                         scoring_run_id=int(run_id), model_id=model_id, bytes=nbytes["selected"],
                                         manifest_uri=manifest_uri)
        man.selection_id = rec.id
    return man


def run_select(scores_root: str | Path, run_id: int, strategy: str, budget: str, seed: int = 0,
               filters: Mapping[str, Any] | None = None, agg: str = "max", catalogue_url: str | None = None,
               use_catalogue: bool = True, out: str | Path | None = None,
               ids_out: str | Path | None = None, return_manifest: bool = False):
    """CLI entry point: select, write the manifest JSON (``out``) and the id list (``ids_out``, by extension),
    record it in the catalogue; returns a JSON-able summary."""
    from storage.catalogue import Catalogue

    cat = Catalogue(catalogue_url) if use_catalogue else None
    try:
        with ScoreStore(scores_root) as store:
            man = select(store, cat, run_id, strategy, budget, seed, filters, agg, record=False)
        if out is not None:
            man.write_json(out)
        if ids_out is not None:
            man.write_ids(ids_out)  # by extension: .parquet, .txt, .json
        if cat is not None:
            rec = cat.create_selection(strategy=strategy, budget=man.inputs["budget"], seed=seed, inputs=man.inputs,
                                       scenario_ids=man.scenario_ids, content_sha256=man.content_sha256,
                                       scoring_run_id=int(run_id), model_id=man.inputs.get("model_id"),
                                       bytes=man.bytes["selected"],
                                       manifest_uri=str(Path(out).resolve()) if out is not None else None)
            man.selection_id = rec.id
    finally:
        if cat is not None:
            cat.close()
    res = man.summary()
    res["manifest"] = str(out) if out is not None else None
    res["ids"] = str(ids_out) if ids_out is not None else None
    return (res, man) if return_manifest else res
