"""Writing one shard: scenarios in, ``<name>.tracks.parquet`` + ``<name>.map.parquet`` out.

Row groups hold whole scenarios (about ``ROW_GROUP_ROWS`` rows each). Both files are written to
temporary names and renamed; the tracks file is renamed last and is the commit point, so a crash
never leaves a shard that looks complete. Output is byte-identical for identical input.

Under an ``s3://`` prefix the shard is written to local temporary files and uploaded map first,
tracks last (each object appears whole or not at all, so the tracks object is still the commit point).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from storage import uri as _uri
from storage.errors import DataError, EmptyInputError
from storage.scenario import Scenario
from storage.shards.convert import scenario_meta, scenario_to_tables
from storage.shards.format import (
    COMPRESSION,
    DICT_COLUMNS,
    INDEX_KEY,
    MAP_SCHEMA,
    MAP_SUFFIX,
    ROW_GROUP_ROWS,
    SCHEMA_VERSION,
    TRACK_SCHEMA,
    TRACKS_SUFFIX,
)
from storage.uri import sha256_file


@dataclass
class ShardInfo:
    """What the manifest and the catalogue know about one shard."""

    name: str
    tracks: str  # file names relative to the corpus directory
    map: str
    scenarios: int
    agents: int
    scored_agents: int
    bytes: int
    sha256: str  # of the tracks file (the commit point; the map checksum is inside its index)
    source: str = ""
    behaviours: dict[str, int] = field(default_factory=dict)


class _RowGroups:
    """Scenario rows pending for the next row group of both files, and the index built on the way."""

    def __init__(self, tracks: pq.ParquetWriter, maps: pq.ParquetWriter, where: Path):
        self.tracks, self.maps, self.where = tracks, maps, where
        self.pend_t: list[pa.Table] = []
        self.pend_m: list[pa.Table] = []
        self.rows_t = self.rows_m = self.group = 0
        self.index: list[dict] = []
        self.agents = self.scored = 0
        self.behaviours: dict[str, int] = {}
        self.sources: set[str] = set()
        self.seen: set[str] = set()

    def add(self, scn: Scenario) -> None:
        scn.validate()
        if scn.scenario_id in self.seen:
            raise DataError(self.where, f"duplicate scenario_id {scn.scenario_id!r} in one shard")
        self.seen.add(scn.scenario_id)
        t_tab, m_tab = scenario_to_tables(scn)
        meta = scenario_meta(scn)
        meta.update(row_group=self.group, row_offset=self.rows_t, num_rows=t_tab.num_rows,
                    map_offset=self.rows_m, map_rows=m_tab.num_rows)
        self.index.append(meta)
        self.pend_t.append(t_tab)
        self.rows_t += t_tab.num_rows
        if m_tab.num_rows:
            self.pend_m.append(m_tab)
            self.rows_m += m_tab.num_rows
        self.agents += scn.num_agents
        self.scored += int(scn.scored_mask.sum())
        self.sources.add(scn.source)
        if scn.behaviour is not None:
            for b in scn.behaviour[scn.scored_mask]:
                if b:
                    self.behaviours[str(b)] = self.behaviours.get(str(b), 0) + 1

    def flush(self) -> None:
        if not self.pend_t:
            return
        self.tracks.write_table(pa.concat_tables(self.pend_t), row_group_size=max(self.rows_t, 1))
        # Keep map row groups aligned with track row groups (an empty group is allowed).
        self.maps.write_table(pa.concat_tables(self.pend_m) if self.pend_m else MAP_SCHEMA.empty_table(),
                              row_group_size=max(self.rows_m, 1))
        self.pend_t, self.pend_m, self.rows_t, self.rows_m = [], [], 0, 0
        self.group += 1


def write_shard(path_prefix: Path | str, scenarios: Iterable[Scenario],
                row_group_rows: int = ROW_GROUP_ROWS) -> ShardInfo:
    """Write ``scenarios`` as shard ``path_prefix`` (``<prefix>.tracks.parquet`` + ``.map.parquet``).

    Atomic: nothing is visible under the final names until every scenario has been written.
    Raises EmptyInputError when ``scenarios`` is empty (no empty shard is left behind).
    ``path_prefix`` may be an ``s3://`` URI: the files are written locally, then uploaded (tracks last).
    """
    if _uri.is_remote(path_prefix):
        dest = _uri.normalize(path_prefix)
        work = Path(tempfile.mkdtemp(prefix=".curator-shard-"))
        try:
            return _write_shard_remote(dest, work / _uri.name(dest), scenarios, row_group_rows)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    path_prefix = Path(_uri.normalize(path_prefix))
    directory, name = path_prefix.parent, path_prefix.name
    directory.mkdir(parents=True, exist_ok=True)
    tracks_path, map_path = directory / f"{name}{TRACKS_SUFFIX}", directory / f"{name}{MAP_SUFFIX}"
    tmp_tracks = directory / f".{name}{TRACKS_SUFFIX}.tmp-{os.getpid()}"
    tmp_map = directory / f".{name}{MAP_SUFFIX}.tmp-{os.getpid()}"
    try:
        with pq.ParquetWriter(tmp_tracks, TRACK_SCHEMA, compression=COMPRESSION,
                              use_dictionary=DICT_COLUMNS, write_statistics=["scenario_id"]) as tw, \
                pq.ParquetWriter(tmp_map, MAP_SCHEMA, compression=COMPRESSION,
                                 use_dictionary=["scenario_id"], write_statistics=["scenario_id"]) as mw:
            groups = _RowGroups(tw, mw, path_prefix)
            for scn in scenarios:
                groups.add(scn)
                if groups.rows_t >= row_group_rows:
                    groups.flush()
            groups.flush()
            if not groups.index:
                raise EmptyInputError(path_prefix, "no scenarios to write")
            tw.add_key_value_metadata({INDEX_KEY: json.dumps(
                {"schema_version": SCHEMA_VERSION, "map_file": map_path.name, "scenarios": groups.index},
                sort_keys=True, separators=(",", ":"))})
        os.replace(tmp_map, map_path)
        os.replace(tmp_tracks, tracks_path)  # commit point
    except BaseException:
        tmp_tracks.unlink(missing_ok=True)
        tmp_map.unlink(missing_ok=True)
        raise
    return ShardInfo(
        name=name,
        tracks=tracks_path.name,
        map=map_path.name,
        scenarios=len(groups.index),
        agents=groups.agents,
        scored_agents=groups.scored,
        bytes=tracks_path.stat().st_size + map_path.stat().st_size,
        sha256=sha256_file(tracks_path),
        source=",".join(sorted(groups.sources)),
        behaviours=dict(sorted(groups.behaviours.items())),
    )


def _write_shard_remote(dest_prefix: str, local_prefix: Path, scenarios: Iterable[Scenario],
                        row_group_rows: int) -> ShardInfo:
    """Write the shard under the local scratch prefix, then upload map, then tracks (the commit point)."""
    try:
        info = write_shard(local_prefix, scenarios, row_group_rows)
    except DataError as e:  # name the destination, not the scratch file
        raise type(e)(dest_prefix, e.problem, e.field) from None
    dest_dir = _uri.parent(dest_prefix)
    local_dir = local_prefix.parent
    _uri.put_file(local_dir / info.map, _uri.join(dest_dir, info.map))
    _uri.put_file(local_dir / info.tracks, _uri.join(dest_dir, info.tracks))  # commit point
    return info
