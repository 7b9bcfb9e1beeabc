"""A finished seed as one small JSON record: everything the report needs from it (test metrics, the
selections, training histories, the investigation), without models, shards or scores.

A protocol-v2 run takes many hours; a record written when a seed finishes can be committed and copied
into a fresh ``--out`` on another machine, where the runner uses it instead of training the seed again.
A record is used only for the configuration, splits and data (by scenario content) it was made with
(checked on load)."""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

from curator.experiment.config import ExperimentConfig
from curator.steps import git_commit
from storage.errors import DataError
from storage.shards import MANIFEST_NAME, corpus_digest
from storage.uri import atomic_write_json, json_safe

RECORD_VERSION = 1
# where the data lies is not what the seed is: these may differ between machines
_PATH_FIELDS = ("data", "test_data", "val_data")


def record_name(seed: int) -> str:
    return f"seed-{seed}.json"


def portable_fingerprint(cfg: ExperimentConfig) -> dict:
    """The resumable fingerprint without the data paths."""
    fp = cfg.fingerprint()
    for k in _PATH_FIELDS:
        fp.pop(k, None)
    return fp


def splits_digest(sp: dict) -> str:
    """SHA-256 of the scenario ids of pool, seed candidates, validation and test (sorted)."""
    ids = {k: sorted(sp.get(k) or []) for k in ("pool", "seed_candidates", "val", "test")}
    return hashlib.sha256(json.dumps(ids, sort_keys=True).encode()).hexdigest()


def data_digest(corpora: list[str | Path]) -> str:
    """SHA-256 of the corpora by scenario content (:func:`storage.shards.corpus_digest`, computed once
    per corpus and process: reading a driving pool takes seconds)."""
    return hashlib.sha256(";".join(_corpus_digest(str(Path(c).resolve()), _mtime(c)) for c in corpora)
                          .encode()).hexdigest()


def _mtime(corpus: str | Path) -> int:
    return (Path(corpus) / MANIFEST_NAME).stat().st_mtime_ns  # a corpus written again is read again


@functools.lru_cache(maxsize=16)
def _corpus_digest(corpus: str, manifest_mtime_ns: int) -> str:
    return corpus_digest(corpus)


def run_data(cfg: ExperimentConfig, sp: dict) -> list[str]:
    """The corpora a run reads: its pool, validation and test sets."""
    return list(dict.fromkeys([*cfg.data, *sp.get("val_paths", []), *sp.get("test_paths", [])]))


def write_record(paths: list[Path], cfg: ExperimentConfig, sp: dict, record: dict) -> dict:
    """Stamp ``record`` with its version, configuration, splits and data digests; write it to every path."""
    # the commit the record was written at (a seed's trainings may have resumed across several)
    full = json_safe({**record, "record_version": RECORD_VERSION, "fingerprint": portable_fingerprint(cfg),
                      "splits_sha256": splits_digest(sp), "data_sha256": data_digest(run_data(cfg, sp)),
                      "written_at_commit": git_commit()})
    for p in paths:
        p.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(p, full)
    return full


def read_record(path: Path, cfg: ExperimentConfig, sp: dict, seed: int, seed_ids: list[str]) -> dict | None:
    """The record at ``path`` when there is one; a record of another configuration, splits or seed
    split is an error (naming what differs), never silently mixed into a run."""
    if not path.exists():
        return None
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(path, f"unreadable seed record: {e}") from None
    if rec.get("record_version") != RECORD_VERSION:
        raise DataError(path, f"seed record version {rec.get('record_version')} != {RECORD_VERSION}",
                        "record_version")
    fp = portable_fingerprint(cfg)
    old = rec.get("fingerprint") or {}
    diff = sorted(k for k in set(old) | set(fp) if old.get(k) != fp.get(k))
    if diff:
        raise DataError(path, f"seed record of another configuration ({', '.join(diff)} differ)", "fingerprint")
    if rec.get("splits_sha256") != splits_digest(sp):
        raise DataError(path, "seed record of other splits (pool / validation / test ids differ)", "splits_sha256")
    if rec.get("seed") != seed or rec.get("seed_ids") != seed_ids:
        raise DataError(path, f"seed record does not hold seed {seed}'s seed split", "seed_ids")
    # records written before the data digest existed (2026-12-24) have none to check
    if "data_sha256" in rec and rec["data_sha256"] != data_digest(run_data(cfg, sp)):
        raise DataError(path, "seed record of other data (the same scenario ids, other content)", "data_sha256")
    return rec


def train_ids(rec: dict, name: str) -> list[str]:
    """The scenarios model ``name`` of a seed was trained on (seed split + selection, or the whole pool)."""
    if name == "base":
        return rec["seed_ids"]
    if name.startswith("full-"):
        return rec["seed_ids"] + rec["unlabelled"]
    return rec["seed_ids"] + rec["manifests"][name]["scenario_ids"]


__all__ = ["data_digest", "portable_fingerprint", "read_record", "record_name", "splits_digest", "train_ids", "write_record"]
