"""Corpus-level pipeline steps: generate the synthetic corpus, ingest real data, inspect.

These are the functions behind ``curator generate | ingest | inspect``; the CLI only parses
arguments and prints.
"""

from __future__ import annotations

import os
import shutil
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from storage.errors import DataError, EmptyInputError
from storage.scenario import Scenario
from storage.shards.rejects import REJECTS_NAME, REPAIRS_NAME, IngestLog, read_jsonl
from storage.shards import (
    MANIFEST_NAME,
    CorpusManifest,
    ShardInfo,
    ShardReader,
    shard_name,
    shard_paths,
    write_corpus,
    write_shard,
)

INGEST_FORMATS = ("av2", "eth-ucy")


class OutputExistsError(DataError):
    pass


def _staging_dir(out: Path, force: bool) -> Path:
    """A sibling temp directory; the result only appears under ``out`` once complete."""
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not force:
        raise OutputExistsError(out, "output directory exists and is not empty (pass --force to replace it)")
    staging = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    return staging


def _publish(staging: Path, out: Path) -> None:
    out = Path(out)
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        os.replace(out, old)
    os.replace(staging, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# generate
# ---------------------------------------------------------------------------------------------
def _generate_one_shard(args: tuple) -> ShardInfo:
    from storage.synthetic import SyntheticConfig, generate_scenarios

    out, i, start, count, seed, cfg_dict = args
    cfg = SyntheticConfig.from_dict(cfg_dict)
    return write_shard(Path(out) / shard_name(i), generate_scenarios(count, seed, cfg, start=start))


def generate_corpus(out: Path, scenarios: int, shards: int, seed: int, config=None, workers: int | None = None,
                    force: bool = False, progress: Callable[[int], None] | None = None) -> CorpusManifest:
    """Write a synthetic corpus of ``scenarios`` scenes in ``shards`` shards.

    Scenario ``i`` depends only on (seed, i), so shards are generated in parallel processes and the
    result is byte-identical for the same arguments whatever the worker count.
    """
    from storage.synthetic import SyntheticConfig

    if scenarios <= 0 or shards <= 0:
        raise DataError(None, f"--scenarios ({scenarios}) and --shards ({shards}) must be > 0")
    shards = min(shards, scenarios)
    cfg = config or SyntheticConfig()
    base, rem = divmod(scenarios, shards)
    counts = [base + (1 if i < rem else 0) for i in range(shards)]
    starts = [sum(counts[:i]) for i in range(shards)]
    staging = _staging_dir(out, force)
    try:
        jobs = [(str(staging), i, starts[i], counts[i], seed, cfg.to_dict()) for i in range(shards)]
        workers = workers or min(os.cpu_count() or 1, shards, 2)
        infos: list[ShardInfo] = []
        if workers > 1:
            with ProcessPoolExecutor(max_workers=workers) as ex:
                for info in ex.map(_generate_one_shard, jobs):
                    infos.append(info)
                    if progress:
                        progress(sum(s.scenarios for s in infos))
        else:
            for job in jobs:
                infos.append(_generate_one_shard(job))
                if progress:
                    progress(sum(s.scenarios for s in infos))
        manifest = CorpusManifest(
            source="synthetic", shards=infos,
            extra={"generator": {"seed": seed, "scenarios": scenarios, "shards": shards, "config": cfg.to_dict()}},
        )
        manifest.write(staging)
        _publish(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return manifest


# ---------------------------------------------------------------------------------------------
# ingest
# ---------------------------------------------------------------------------------------------
def iter_source(fmt: str, src: Path, workers: int = 2, min_agents: int = 1, stride: int = 1,
                log: IngestLog | None = None) -> Iterator[Scenario]:
    """Scenarios of a real source; ``stride`` (ETH/UCY) is the step between window starts: 1 is
    Social-GAN's protocol, 20 gives windows that share no frame (a pool without near-duplicates).
    With ``log``, bad scenarios are quarantined into it (see :mod:`storage.shards.rejects`)."""
    if fmt == "av2":
        from storage.av2 import iter_av2_scenarios

        return iter_av2_scenarios(Path(src), workers=workers, log=log)
    if fmt == "eth-ucy":
        from storage.eth_ucy import iter_eth_ucy_scenarios

        return iter_eth_ucy_scenarios(Path(src), min_agents=min_agents, skip=stride, log=log)
    raise DataError(None, f"unknown format {fmt!r}; choose one of {', '.join(INGEST_FORMATS)}", "format")


class _Tally:
    """Counts what streams into the shards (scenarios without a map) and, in quarantine mode, turns a
    repeated scenario id into a reject instead of a failed shard."""

    def __init__(self, log: IngestLog | None):
        self.log, self.without_map, self.seen = log, 0, set()

    def __call__(self, scenarios: Iterator[Scenario]) -> Iterator[Scenario]:
        for scn in scenarios:
            if self.log is not None:
                if scn.scenario_id in self.seen:
                    self.log.reject(DataError(None, f"scenario_id {scn.scenario_id!r} was already ingested "
                                                    f"from another file", "scenario_id"), scn.scenario_id)
                    continue
                self.seen.add(scn.scenario_id)
            self.without_map += scn.map is None
            yield scn


def _all_rejected(log: IngestLog) -> DataError:
    """Every scenario was rejected: the first one's error, saying so (nothing is written)."""
    first = log.rejects[0].to_error()
    return type(first)(first.path, f"{first.problem} (all {len(log.rejects)} scenario(s)/file(s) were rejected; "
                                   f"nothing ingested)", first.field)


def ingest_corpus(fmt: str, src: Path, out: Path, shard_size: int = 1000, workers: int = 2, min_agents: int = 1,
                  force: bool = False, progress: Callable[[int], None] | None = None,
                  stride: int = 1, strict: bool = False) -> CorpusManifest:
    """Convert a real dataset to shards. Streams; on any error nothing appears under ``out``.

    By default a bad scenario is quarantined: skipped, and recorded (file, scenario, track, reason)
    in ``out/rejects.jsonl``; object_type flicker within a track is repaired to the track's majority
    type (``out/repairs.jsonl``). ``strict`` refuses the whole corpus on the first problem instead.
    The manifest's ``extra["ingest"]`` counts scenarios, rejects, flicker repairs and scenarios
    without a map."""
    if shard_size <= 0:
        raise DataError(None, f"--shard-size must be > 0, got {shard_size}", "shard_size")
    if not Path(src).exists():
        raise DataError(src, "source path does not exist")
    if stride < 1:
        raise DataError(None, f"--stride must be >= 1, got {stride}", "stride")
    log = None if strict else IngestLog()
    tally = _Tally(log)
    it = tally(iter_source(fmt, src, workers=workers, min_agents=min_agents, stride=stride, log=log))
    staging = _staging_dir(out, force)
    try:
        info = {"format": fmt, "src": str(Path(src).resolve()), "min_agents": min_agents, "stride": stride,
                "strict": strict}
        try:
            manifest = write_corpus(staging, it, source=fmt, shard_size=shard_size, extra={"ingest": info},
                                    progress=progress)
        except EmptyInputError:
            if log is not None and log.rejects:
                raise _all_rejected(log) from None
            raise
        info.update(scenarios=manifest.scenarios, without_map=tally.without_map,
                    **(log.summary() if log is not None else {}))
        if log is not None:
            log.write(staging)
        manifest.write(staging)
        _publish(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return manifest


# ---------------------------------------------------------------------------------------------
# inspect
# ---------------------------------------------------------------------------------------------
def _shard_summary(reader: ShardReader) -> dict:
    idx = reader.index
    behaviours: Counter[str] = Counter()
    tab = pq.read_table(reader.path, columns=["scenario_id", "agent_index", "object_category", "behaviour"])
    tab = tab.filter(pa.compute.greater_equal(tab["object_category"], 2))
    if tab.num_rows:
        per_agent = tab.group_by(["scenario_id", "agent_index"]).aggregate([("behaviour", "min")])
        behaviours.update(b for b in per_agent["behaviour_min"].to_pylist() if b)
    steps = Counter(f"{m['num_observed']}+{m['num_steps'] - m['num_observed']}@{m['sample_rate_hz']:g}Hz" for m in idx)
    return {
        "scenarios": len(idx),
        "agents": sum(m["num_agents"] for m in idx),
        "scored_agents": sum(m["num_scored"] for m in idx),
        "bytes": reader.path.stat().st_size + reader.map_path.stat().st_size,
        "steps": dict(steps),
        "with_map": sum(bool(m["has_map"]) for m in idx),
        "sources": dict(Counter(m["source"] for m in idx)),
        "rarity": dict(Counter(m["rarity"] for m in idx if m["rarity"])),
        "behaviours": dict(sorted(behaviours.items())),
    }


def _quarantine_summary(corpus: Path, shown: int = 20) -> dict:
    """What the ingest left out or repaired (from ``rejects.jsonl`` / ``repairs.jsonl``), if anything."""
    out: dict = {}
    for key, name in (("rejects", REJECTS_NAME), ("flicker_repairs", REPAIRS_NAME)):
        if (corpus / name).exists():
            rows = read_jsonl(corpus / name)
            out[key] = {"count": len(rows), "report": str(corpus / name), "first": rows[:shown]}
    return out


def inspect_path(path: Path) -> dict:
    """JSON-able summary of a shard or a corpus directory (reads footers and a few columns only)."""
    path = Path(path)
    paths = shard_paths(path)
    per = [(p, _shard_summary(ShardReader(p))) for p in paths]
    if not per:
        raise EmptyInputError(path, "no shards")
    total: dict = {"path": str(path), "kind": "corpus" if path.is_dir() else "shard", "shards": len(per)}
    for key in ("scenarios", "agents", "scored_agents", "bytes", "with_map"):
        total[key] = sum(s[key] for _, s in per)
    for key in ("steps", "sources", "rarity", "behaviours"):
        c: Counter = Counter()
        for _, s in per:
            c.update(s[key])
        total[key] = dict(sorted(c.items()))
    total["bytes_per_scenario"] = round(total["bytes"] / max(total["scenarios"], 1), 1)
    total["agents_per_scenario"] = round(total["agents"] / max(total["scenarios"], 1), 2)
    if (path / MANIFEST_NAME).exists() if path.is_dir() else False:
        man = CorpusManifest.load(path)
        total["source"] = man.source
        total["manifest_extra"] = man.extra
    if path.is_dir():
        total.update(_quarantine_summary(path))
    if len(per) > 1:
        total["per_shard"] = {p.name: {k: s[k] for k in ("scenarios", "agents", "bytes")} for p, s in per}
    return total
