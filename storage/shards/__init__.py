"""Shards: the storage unit of a corpus, and the only package that knows their on-disk schema.

A shard ``<name>`` is ``<name>.tracks.parquet`` (agent states, with the scenario index in its
footer) plus ``<name>.map.parquet`` (map polylines, row groups aligned with the tracks file); see
:mod:`~storage.shards.format`. A corpus directory holds shards and ``manifest.json``.

Every path argument may also be an ``s3://bucket/key`` URI (see :mod:`storage.uri`); remote
locations are returned as URI strings, local ones as Paths.

Modules: :mod:`~storage.shards.format` (names, schemas), :mod:`~storage.shards.convert` (scenario
<-> rows), :mod:`~storage.shards.writer`, :mod:`~storage.shards.reader` and
:mod:`~storage.shards.corpus` (manifests, streaming a corpus in and out).
"""

from storage.shards.convert import scenario_to_tables
from storage.shards.corpus import (
    CorpusManifest,
    corpus_digest,
    iter_corpus,
    read_scenario,
    shard_name,
    shard_paths,
    write_corpus,
)
from storage.shards.format import (
    COMPRESSION,
    INDEX_KEY,
    MANIFEST_NAME,
    MAP_SCHEMA,
    MAP_SUFFIX,
    ROW_GROUP_ROWS,
    SCHEMA_VERSION,
    TRACK_SCHEMA,
    TRACKS_SUFFIX,
)
from storage.shards.reader import ShardReader
from storage.shards.writer import ShardInfo, write_shard
from storage.uri import atomic_write_bytes, atomic_write_json, sha256_file  # their home is storage.uri

__all__ = [
    "COMPRESSION", "INDEX_KEY", "MANIFEST_NAME", "MAP_SCHEMA", "MAP_SUFFIX", "ROW_GROUP_ROWS", "SCHEMA_VERSION",
    "TRACKS_SUFFIX", "TRACK_SCHEMA", "CorpusManifest", "ShardInfo", "ShardReader", "atomic_write_bytes",
    "atomic_write_json", "corpus_digest", "iter_corpus", "read_scenario", "scenario_to_tables", "shard_name",
    "shard_paths", "sha256_file", "write_corpus", "write_shard",
]
