"""Retention plans: which stored scenarios to keep under a storage budget, and applying that reversibly.

**Plan** (:func:`plan_retention`, nothing is touched): every scenario of every active shard gets a
value — its per-scenario U (``agg`` over its agents) in a scoring run (``uncertainty``, the default),
or a seeded random draw (``random``); scenarios the run did not score have value 0 and rank last.
Protected scenarios (listed selections, shards, sources — e.g. the validation set) come first and
are always kept; the rest are taken in value order while they fit: a scenario that would pass the
budget is skipped and smaller ones after it may still fit, so kept bytes never exceed the budget.
The result is keep / drop lists, the cumulative value-vs-bytes curve (JSON + PNG), and a catalogue row.

**Apply** (:func:`apply_plan`, admin only over the API) moves each shard that loses scenarios to the
archive directory (``<archive>/plan-<id>/``): a shard that loses all of them stays there (catalogue
state ``archived``); one that keeps some is rewritten in place with only its kept scenarios (new
checksum recorded). **Revert** (:func:`revert_plan`) puts every original file back and restores the
catalogue rows; the originals' SHA-256 are checked, so a revert is byte for byte or it stops.
Remote (``s3://``) shards are planned like local ones but only local shards can be applied.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from storage.catalogue import Catalogue, ShardORM, StateError
from storage.errors import DataError, ValueRangeError
from storage.registry import PlanRecord, create_plan, get_plan, set_plan_state
from storage.scores import ScoreStore
from storage.shards import MAP_SUFFIX, TRACKS_SUFFIX, ShardReader, atomic_write_json, sha256_file, write_shard
from storage.uri import from_uri

STRATEGIES = ("uncertainty", "random")


@dataclass
class RetentionSpec:
    budget_bytes: int
    strategy: str = "uncertainty"
    run_id: int | None = None  # the scoring run whose U values rank scenarios (needed for "uncertainty")
    agg: str = "max"
    seed: int = 0
    protected_selections: list[int] = field(default_factory=list)
    protected_shards: list[int] = field(default_factory=list)
    protected_sources: list[str] = field(default_factory=list)

    def validate(self) -> "RetentionSpec":
        if isinstance(self.budget_bytes, bool) or not isinstance(self.budget_bytes, int) or self.budget_bytes < 0:
            raise ValueRangeError(None, "budget_bytes must be a non-negative integer", "budget_bytes")
        if self.strategy not in STRATEGIES:
            raise ValueRangeError(None, f"unknown strategy {self.strategy!r} (one of {', '.join(STRATEGIES)})",
                                  "strategy")
        if self.strategy == "uncertainty" and self.run_id is None:
            raise ValueRangeError(None, "the uncertainty strategy needs a scoring run (run_id)", "run_id")
        return self

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class _Item:
    scenario_id: str
    shard_id: int
    size: int
    value: float
    protected: bool


def _pool(cat: Catalogue) -> tuple[list[_Item], dict[int, object]]:
    items, shards = [], {}
    for sh in cat.iter_shards(state="active"):
        shards[sh.id] = sh
        for m in ShardReader(sh.path).index:
            items.append(_Item(m["scenario_id"], sh.id, int(m["size_bytes"]), 0.0, False))
    return items, shards


def plan_retention(cat: Catalogue, scores_root: Path, spec: RetentionSpec, out_dir: Path | None = None) -> dict:
    """Rank, pick keep / drop, store the plan; returns its summary with the curve (and PNG path)."""
    spec.validate()
    items, shards = _pool(cat)
    if not items:
        raise DataError(None, "no active shards registered: nothing to plan", "shards")
    protected: set[str] = set()
    for sid in spec.protected_selections:
        protected.update(cat.get_selection(int(sid), include_ids=True).scenario_ids or [])
    for it in items:
        if (it.scenario_id in protected or it.shard_id in spec.protected_shards
                or shards[it.shard_id].source in spec.protected_sources):
            it.protected = True
    if spec.strategy == "uncertainty":
        with ScoreStore(scores_root) as store:
            t = store.scenario_scores(int(spec.run_id), agg=spec.agg)
        value = dict(zip(t.column("scenario_id").to_pylist(), t.column("score").to_pylist()))
        for it in items:
            it.value = float(value.get(it.scenario_id, 0.0) or 0.0)
    else:
        rng = np.random.default_rng(spec.seed)
        draws = rng.random(len(items))
        for it, v in zip(sorted(items, key=lambda i: i.scenario_id), draws):
            it.value = float(v)
    order = sorted(items, key=lambda i: (not i.protected, -i.value, i.scenario_id))
    need = sum(i.size for i in order if i.protected)
    if need > spec.budget_bytes:
        raise ValueRangeError(None, f"protected scenarios alone take {need} bytes, over the budget of "
                                              f"{spec.budget_bytes}", "budget_bytes")
    keep, drop, used = [], [], 0
    curve_bytes, curve_value, total_value = [], [], 0.0
    for it in order:
        if used + it.size <= spec.budget_bytes:
            keep.append(it.scenario_id)
            used += it.size
        else:
            drop.append(it.scenario_id)
        total_value += it.value
        curve_bytes.append(it.size + (curve_bytes[-1] if curve_bytes else 0))
        curve_value.append(total_value)
    total = sum(i.size for i in items)
    rec = create_plan(cat, spec.to_dict(), spec.budget_bytes, keep, drop, used, total - used)
    summary = {"plan_id": rec.id, "status": rec.status, "budget_bytes": spec.budget_bytes, "kept_bytes": used,
               "dropped_bytes": total - used, "keep_count": len(keep), "drop_count": len(drop),
               "protected_count": sum(i.protected for i in items), "total_bytes": total,
               "kept_value_fraction": (sum(i.value for i in items if i.scenario_id in set(keep)) / total_value
                                       if total_value > 0 else None),
               "curve": {"bytes": curve_bytes, "value": curve_value}}
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out_dir / f"plan-{rec.id}.json", {**summary, "keep": keep, "drop": drop})
        summary["plot"] = str(plot_curve(summary, out_dir / f"plan-{rec.id}.png"))
    return summary


def plot_curve(summary: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    b = np.asarray(summary["curve"]["bytes"], float) / 2**20
    v = np.asarray(summary["curve"]["value"], float)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    ax.plot(b, v / max(v[-1], 1e-12), color="C0", label="cumulative value (ranked order)")
    ax.axvline(summary["budget_bytes"] / 2**20, color="C3", ls="--", label="budget")
    ax.set_xlabel("cumulative size (MiB)")
    ax.set_ylabel("fraction of total value")
    ax.set_title(f"retention plan {summary['plan_id']}: keep {summary['keep_count']}, drop {summary['drop_count']}")
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _shard_files(tracks: Path) -> list[Path]:
    base = str(tracks)[: -len(TRACKS_SUFFIX)]
    return [Path(base + MAP_SUFFIX), tracks]  # tracks last: the commit point of a shard


def _facts(row: ShardORM) -> dict:
    return {k: getattr(row, k) for k in ("uri", "checksum", "bytes", "scenario_count", "agent_count",
                                         "scored_agent_count", "state")}


def apply_plan(cat: Catalogue, plan_id: int, archive_dir: Path) -> PlanRecord:
    """Move / rewrite the shards that lose scenarios (see the module docstring); reversible."""
    plan = get_plan(cat, plan_id)
    if plan.status != "planned":
        raise StateError(f"retention plan {plan_id}", f"plan is {plan.status}; only a planned plan can be applied",
                         "status")
    drop = set(plan.drop or [])
    dest = Path(archive_dir).resolve() / f"plan-{plan_id}"
    moves: list[dict] = []
    try:
        for sh in list(cat.iter_shards(state="active")):  # listed first: apply rewrites rows as it goes
            reader = ShardReader(sh.path)
            ids = reader.scenario_ids
            if not any(i in drop for i in ids):
                continue
            if sh.is_remote:
                raise DataError(sh.uri, "applying a retention plan to remote shards is not supported", "uri")
            moves.append(_archive_shard(cat, sh, reader, drop, dest))
    except BaseException:
        _undo(cat, moves)
        raise
    return set_plan_state(cat, plan_id, "applied", moves=moves, archive_dir=str(dest), expect="planned")


def _archive_shard(cat: Catalogue, sh, reader: ShardReader, drop: set[str], dest: Path) -> dict:
    tracks = Path(from_uri(sh.uri))
    dest.mkdir(parents=True, exist_ok=True)

    def read_row(s):
        return _facts(s.get(ShardORM, sh.id))

    original = cat.transaction(read_row, readonly=True)
    archived = []
    kept = [i for i in reader.scenario_ids if i not in drop]
    scenarios = [reader.read(i) for i in kept]  # one reader: read before the files move
    for f in _shard_files(tracks):
        target = dest / f.name
        shutil.move(str(f), str(target))  # same filesystem: a rename; else copy + remove
        archived.append({"from": str(f), "to": str(target)})
    move = {"shard_id": sh.id, "original": original, "archived": archived, "rewritten": bool(kept)}
    if kept:
        info = write_shard(Path(str(tracks)[: -len(TRACKS_SUFFIX)]), scenarios)
        new = {"checksum": info.sha256, "bytes": info.bytes, "scenario_count": info.scenarios,
               "agent_count": info.agents, "scored_agent_count": info.scored_agents}
    else:
        new = {"state": "archived"}

    def fn(s):
        row = s.get(ShardORM, sh.id)
        for k, v in new.items():
            setattr(row, k, v)

    cat.transaction(fn)
    return move


def _undo(cat: Catalogue, moves: list[dict]) -> None:
    for m in reversed(moves):
        if m["rewritten"]:
            for a in m["archived"]:
                Path(a["from"]).unlink(missing_ok=True)
        for a in reversed(m["archived"]):
            if Path(a["to"]).exists():
                os.makedirs(Path(a["from"]).parent, exist_ok=True)
                shutil.move(a["to"], a["from"])
        tracks = Path(m["archived"][-1]["from"])
        if sha256_file(tracks) != m["original"]["checksum"]:
            raise DataError(tracks, "restored shard does not match its original checksum", "checksum")

        def fn(s, m=m):
            row = s.get(ShardORM, m["shard_id"])
            for k, v in m["original"].items():
                setattr(row, k, v)

        cat.transaction(fn)


def revert_plan(cat: Catalogue, plan_id: int) -> PlanRecord:
    """Put every file an applied plan moved back where it was, byte for byte, and restore the rows."""
    plan = get_plan(cat, plan_id, with_ids=False)
    if plan.status != "applied":
        raise StateError(f"retention plan {plan_id}", f"plan is {plan.status}; only an applied plan can be reverted",
                         "status")
    moves = plan.moves or []
    # checked before anything moves: undoing a shard deletes its rewritten files first, so an
    # archived file that is gone (deleted by hand, another disk) would lose that shard for good
    missing = [a["to"] for m in moves for a in m["archived"] if not Path(a["to"]).exists()]
    if missing:
        raise StateError(f"retention plan {plan_id}", f"cannot be reverted: {len(missing)} archived file(s) "
                         f"are missing (first: {missing[0]}); nothing was changed", "archive")
    _undo(cat, moves)
    return set_plan_state(cat, plan_id, "reverted", expect="applied")

