"""Who is in which set: held-out validation and test scenarios, the training pool, and each seed's
labelled seed split and unlabelled pool; plus writing a subset of a corpus as a corpus of its own.

Every permutation is of the sorted scenario ids with a fixed seed tuple, so the splits depend on the
configuration only (not on file order or on the process)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from curator.experiment.config import ExperimentConfig
from curator.experiment.locations import scenario_index
from storage.errors import DataError, EmptyInputError
from storage.shards import ShardReader, iter_corpus, shard_paths, write_corpus

# the second element of each permutation's seed, so the draws of one ``split_seed`` are independent
_HELD_OUT, _MAX_VAL, _MAX_POOL, _SEED_SPLIT = 0xE1, 0xE2, 0xE3, 0x5EED


def scenario_ids(paths: list[str]) -> list[str]:
    """Every scenario id of the corpora ``paths``, in file order; DataError on a duplicate id."""
    ids: list[str] = []
    for p in paths:
        if not Path(p).exists():
            raise DataError(p, "corpus does not exist", "data")
        for sp in shard_paths(Path(p)):
            ids.extend(ShardReader(sp).scenario_ids)
    if len(set(ids)) != len(ids):
        seen, dup = set(), None
        for i in ids:
            if i in seen:
                dup = i
                break
            seen.add(i)
        raise DataError(paths[0], f"scenario id {dup!r} occurs twice in {paths}; ids must be unique", "scenario_id")
    return ids


def permuted(ids: list[str], *seed: int) -> list[str]:
    s = sorted(ids)
    return [s[i] for i in np.random.default_rng(list(seed)).permutation(len(s))]


def _held_out(cfg: ExperimentConfig, ids: list[str]) -> tuple[list[str], list[str], list[str]]:
    """(validation, test, rest of ``ids``): drawn from ``data`` unless given as corpora of their own."""
    perm = permuted(ids, cfg.split_seed, _HELD_OUT)
    test: list[str] = []
    if cfg.test_data is None:
        n_test = max(1, int(round(cfg.test_fraction * len(perm))))
        test, perm = perm[:n_test], perm[n_test:]
    if cfg.val_data is None:
        n_val = max(1, int(round(cfg.val_fraction * len(perm))))
        val, perm = perm[:n_val], perm[n_val:]
    else:
        val = scenario_ids(cfg.val_data)
        if set(val) & set(ids):
            raise DataError(cfg.val_data[0], "validation scenarios also occur in the training data", "val_data")
    if cfg.test_data is not None:
        if set(scenario_ids(cfg.test_data)) & set(ids):
            raise DataError(cfg.test_data[0], "test scenarios also occur in the training data", "test_data")
    return val, test, perm


def _split_sizes(cfg: ExperimentConfig, n_pool: int) -> tuple[int, dict[str, int]]:
    """(seed split, {budget key: added per strategy}) scenario counts for a training pool of ``n_pool``."""
    n_seed = int(round(cfg.seed_fraction * n_pool))
    if n_seed < 1:
        raise DataError(cfg.data[0], f"the training pool ({n_pool} scenarios) x seed_fraction "
                                     f"{cfg.seed_fraction:g} leaves an empty seed split", "seed_fraction")
    field = "add_fraction" if cfg.budgets is None else "budgets"
    adds = {}
    for frac in cfg.budget_fractions:
        n_add = int(round(frac * n_pool))
        if n_add < 1:
            raise DataError(cfg.data[0], f"{field} {frac:g} of the training pool ({n_pool} "
                                         f"scenarios) selects no scenario", field)
        if n_add > n_pool - n_seed:
            raise DataError(cfg.data[0], f"the unlabelled pool has {n_pool - n_seed} scenarios, fewer than the "
                                         f"{n_add} requested ({field} {frac:g} of a training pool of "
                                         f"{n_pool})", field)
        adds[budget_key(frac)] = n_add
    return n_seed, adds


def budget_key(frac: float) -> str:
    """A budget as a JSON key (``"0.25"``)."""
    return f"{frac:g}"


def _seed_candidates(cfg: ExperimentConfig, pool: list[str], locations: dict[str, str], n_seed: int) -> list[str]:
    """The pool scenarios the seed split may be drawn from: all (i.i.d.) or those at ``seed_locations`` (shift)."""
    if cfg.scenario != "shift":
        return pool
    present = {locations[i] for i in pool}
    missing = sorted(set(cfg.seed_locations) - present)
    if missing:
        raise DataError(cfg.data[0], f"seed location(s) {', '.join(missing)} do not occur in the training pool "
                                     f"(its locations: {', '.join(sorted(present))})", "seed_locations")
    allowed = set(cfg.seed_locations)
    cand = [i for i in pool if locations[i] in allowed]
    if len(cand) < n_seed:
        raise DataError(cfg.data[0], f"the seed locations hold {len(cand)} pool scenarios, fewer than the seed "
                                     f"split's {n_seed}", "seed_locations")
    return cand


def plan_splits(cfg: ExperimentConfig) -> dict:
    """The seed-independent sets: ``pool``, ``val``, ``test`` (ids, sorted; ``test`` empty when
    ``test_data`` is given), ``seed_candidates`` (the pool ids a seed split may draw from), the
    sizes ``n_pool``, ``n_seed``, ``n_adds`` (per budget key) and ``n_add`` (the headline budget's),
    and ``locations`` of the pool scenarios."""
    ids = scenario_ids(cfg.data)
    if not ids:
        raise EmptyInputError(cfg.data[0], "the training data hold no scenarios")
    val, test, pool = _held_out(cfg, ids)
    if cfg.max_val is not None and len(val) > cfg.max_val:
        val = permuted(val, cfg.split_seed, _MAX_VAL)[: cfg.max_val]
    if cfg.max_pool is not None and len(pool) > cfg.max_pool:
        pool = permuted(pool, cfg.split_seed, _MAX_POOL)[: cfg.max_pool]
    n_seed, n_adds = _split_sizes(cfg, len(pool))
    pool = sorted(pool)
    index = scenario_index(cfg.data)
    locations = {i: index[i]["location"] for i in pool}
    return {"pool": pool, "val": sorted(val), "test": sorted(test), "n_pool": len(pool), "n_seed": n_seed,
            "n_adds": n_adds, "n_add": n_adds[budget_key(cfg.headline_budget)],
            "seed_candidates": sorted(_seed_candidates(cfg, pool, locations, n_seed)), "locations": locations}


def seed_split(splits: dict, seed: int) -> tuple[list[str], list[str]]:
    """(labelled seed split, unlabelled pool) of the training pool for ``seed``, both sorted. The seed
    split is a seeded draw of ``seed_candidates`` (the whole pool, or the shift scenario's locations);
    the unlabelled pool is everything else."""
    perm = permuted(splits.get("seed_candidates", splits["pool"]), seed, _SEED_SPLIT)
    chosen = set(perm[: splits["n_seed"]])
    return sorted(chosen), sorted(i for i in splits["pool"] if i not in chosen)


def write_subset_corpus(paths: list[str], ids: set[str], out: Path, source: str, shard_size: int) -> dict:
    """Scenarios ``ids`` of ``paths`` -> a corpus at ``out`` (staging dir + rename: all or nothing)."""
    staging = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        def wanted():
            for p in paths:
                for scn in iter_corpus(Path(p)):
                    if scn.scenario_id in ids:
                        yield scn

        man = write_corpus(staging, wanted(), source=source, shard_size=shard_size,
                           extra={"experiment_subset_of": [str(Path(p).resolve()) for p in paths]})
        if out.exists():
            shutil.rmtree(out)
        os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if man.scenarios != len(ids):
        raise DataError(out, f"wrote {man.scenarios} scenarios, expected {len(ids)}")
    return {"path": str(out), "scenarios": man.scenarios, "shards": len(man.shards)}


__all__ = ["budget_key", "permuted", "plan_splits", "scenario_ids", "seed_split", "write_subset_corpus"]
