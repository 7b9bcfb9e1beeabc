"""Corpora: a directory (or ``s3://`` prefix) of shards plus ``manifest.json`` (shard list, counts,
bytes, schema version, source), replaced atomically; streaming a corpus in and out."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

from storage import uri as _uri
from storage.errors import CorruptFileError, EmptyInputError, NotFoundError, SchemaError
from storage.scenario import Scenario, update_content_digest
from storage.shards.format import MANIFEST_NAME, SCHEMA_VERSION, TRACKS_SUFFIX
from storage.shards.reader import ShardReader
from storage.shards.writer import ShardInfo, write_shard
from storage.uri import atomic_write_json

@dataclass
class CorpusManifest:
    source: str
    shards: list[ShardInfo]
    schema_version: int = SCHEMA_VERSION
    extra: dict = field(default_factory=dict)  # generator config, ingest source path, ...

    @property
    def scenarios(self) -> int:
        return sum(s.scenarios for s in self.shards)

    def to_dict(self) -> dict:
        behaviours: dict[str, int] = {}
        for s in self.shards:
            for k, v in s.behaviours.items():
                behaviours[k] = behaviours.get(k, 0) + v
        return {
            "schema_version": self.schema_version,
            "source": self.source,
            "totals": {
                "shards": len(self.shards),
                "scenarios": self.scenarios,
                "agents": sum(s.agents for s in self.shards),
                "scored_agents": sum(s.scored_agents for s in self.shards),
                "bytes": sum(s.bytes for s in self.shards),
                "behaviours": dict(sorted(behaviours.items())),
            },
            "shards": [asdict(s) for s in self.shards],
            "extra": self.extra,
        }

    def write(self, corpus_dir: Path | str) -> Path | str:
        path = _uri.join(corpus_dir, MANIFEST_NAME)
        atomic_write_json(path, self.to_dict())
        return path

    @staticmethod
    def load(corpus_dir: Path | str) -> "CorpusManifest":
        path = _uri.join(corpus_dir, MANIFEST_NAME)
        if not _uri.exists(path):
            raise NotFoundError(path, "corpus manifest not found (is this a corpus directory?)")
        try:
            d = json.loads(_uri.read_bytes(path).decode())
            if d.get("schema_version") != SCHEMA_VERSION:
                raise SchemaError(path, f"schema version {d.get('schema_version')} != {SCHEMA_VERSION}",
                                  "schema_version")
            shards = [ShardInfo(**s) for s in d["shards"]]
            return CorpusManifest(source=d["source"], shards=shards, extra=d.get("extra", {}))
        except (ValueError, KeyError, TypeError) as exc:
            raise CorruptFileError(path, f"manifest does not parse ({exc})") from None


def shard_name(i: int) -> str:
    return f"shard-{i:05d}"


def write_corpus(out_dir: Path | str, scenarios: Iterable[Scenario], source: str, shard_size: int = 1000,
                 extra: dict | None = None, progress=None) -> CorpusManifest:
    """Stream ``scenarios`` into shards of ``shard_size`` scenarios under ``out_dir``, then the manifest.

    Memory holds one shard's pending row group at a time. ``progress`` is called with the number of
    scenarios written so far after each shard. ``out_dir`` may be an ``s3://`` prefix.
    """
    out_dir = _uri.normalize(out_dir)
    if isinstance(out_dir, Path):
        out_dir.mkdir(parents=True, exist_ok=True)
    it = iter(scenarios)
    infos: list[ShardInfo] = []
    written = 0
    while True:
        first = next(it, None)
        if first is None:
            break

        def chunk(first=first):
            yield first
            for _ in range(shard_size - 1):
                nxt = next(it, None)
                if nxt is None:
                    return
                yield nxt

        info = write_shard(_uri.join(out_dir, shard_name(len(infos))), chunk())
        infos.append(info)
        written += info.scenarios
        if progress:
            progress(written)
    if not infos:
        raise EmptyInputError(out_dir, "no scenarios to write")
    manifest = CorpusManifest(source=source, shards=infos, extra=extra or {})
    manifest.write(out_dir)
    return manifest


def shard_paths(path: Path | str) -> list[Path] | list[str]:
    """Tracks files of a shard path, or of every shard of a corpus directory (manifest order).
    For an ``s3://`` location: URI strings (a "directory" is a key prefix)."""
    if _uri.is_remote(path):
        return _remote_shard_paths(_uri.normalize(path))
    path = Path(_uri.normalize(path))
    if path.is_dir():
        if (path / MANIFEST_NAME).exists():
            man = CorpusManifest.load(path)
            return [path / s.tracks for s in man.shards]
        found = sorted(path.glob(f"*{TRACKS_SUFFIX}"))
        if not found:
            raise EmptyInputError(path, "directory holds no shards (no manifest.json, no *.tracks.parquet)")
        return found
    if path.name.endswith(TRACKS_SUFFIX) and path.exists():
        return [path]
    cand = Path(str(path) + TRACKS_SUFFIX)
    if cand.exists():
        return [cand]
    raise NotFoundError(path, "no such shard or corpus directory")


def _remote_shard_paths(path: str) -> list[str]:
    if path.endswith(TRACKS_SUFFIX) and _uri.is_file(path):
        return [path]
    if _uri.is_file(_uri.join(path, MANIFEST_NAME)):
        man = CorpusManifest.load(path)
        return [_uri.join(path, s.tracks) for s in man.shards]
    listing = _uri.list_dir(path)
    if listing:
        found = [_uri.join(path, n) for n, _, is_file in listing
                 if is_file and n.endswith(TRACKS_SUFFIX) and not n.startswith(".")]
        if not found:
            raise EmptyInputError(path, "prefix holds no shards (no manifest.json, no *.tracks.parquet)")
        return found
    if _uri.is_file(path + TRACKS_SUFFIX):
        return [path + TRACKS_SUFFIX]
    raise NotFoundError(path, "no such shard or corpus prefix")


def iter_corpus(path: Path | str) -> Iterator[Scenario]:
    """Stream every scenario of a corpus directory (or one shard) in stored order."""
    for p in shard_paths(path):
        yield from ShardReader(p)


def corpus_digest(path: Path | str) -> str:
    """SHA-256 of a corpus's scenarios by content, in stored order (not of its files: the same
    scenarios written by another Parquet writer give the same digest)."""
    h = hashlib.sha256()
    for scenario in iter_corpus(path):
        update_content_digest(h, scenario)
    return h.hexdigest()


def read_scenario(path: Path | str, scenario_id: str) -> Scenario:
    for p in shard_paths(path):
        r = ShardReader(p)
        if scenario_id in r:
            return r.read(scenario_id)
    raise NotFoundError(path, f"scenario {scenario_id!r} not found")
