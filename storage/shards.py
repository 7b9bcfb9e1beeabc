"""Shards: the storage unit of a corpus, and the only module that knows the on-disk schema.

A shard ``<name>`` is two Parquet files written side by side:

* ``<name>.tracks.parquet`` — agent states in the Argoverse 2 long layout (one row per valid
  (track, timestep): scenario_id, track_id, object_type, object_category, timestep, observed,
  position_x/y, heading, velocity_x/y, focal_track_id, city) plus ``agent_index`` (dense agent
  number inside the scene) and ``behaviour`` (ground-truth label, "" when unknown). Its footer holds
  the scenario index (``curator.index``: per scenario the row group, row offset and row count, and
  scene metadata), so one scenario is read by decoding one row group, not the shard.
* ``<name>.map.parquet`` — map polylines, one row per lane centerline or pedestrian crossing, with
  the same row-group alignment.

Row groups hold whole scenarios (about ``ROW_GROUP_ROWS`` rows each). Both files are written to
temporary names and renamed; the tracks file is renamed last and is the commit point, so a crash
never leaves a shard that looks complete. Output is byte-identical for identical input.

A corpus directory holds shards and ``manifest.json`` (shard list, counts, bytes, schema version,
source), also replaced atomically.

Every path argument may also be an ``s3://bucket/key`` URI (see :mod:`storage.uri`): a shard is then
written to local temporary files and uploaded map first, tracks last (each object appears whole or
not at all, so the tracks object is still the commit point); readers fetch footers and row groups
with ranged reads. Remote locations are returned as URI strings, local ones as Paths.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from storage import uri as _uri
from storage.errors import CorruptFileError, DataError, EmptyInputError, NotFoundError, SchemaError
from storage.scenario import AGENT_TYPE_CODE, AGENT_TYPES, Scenario, VectorMap
from storage.uri import atomic_write_bytes, sha256_file  # noqa: F401  (re-exported: their home is storage.uri)

SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"
TRACKS_SUFFIX = ".tracks.parquet"
MAP_SUFFIX = ".map.parquet"
INDEX_KEY = b"curator.index"
ROW_GROUP_ROWS = 65536
COMPRESSION = "zstd"

TRACK_SCHEMA = pa.schema(
    [
        ("scenario_id", pa.string()),
        ("track_id", pa.string()),
        ("agent_index", pa.int32()),
        ("object_type", pa.string()),
        ("object_category", pa.int8()),
        ("timestep", pa.int32()),
        ("observed", pa.bool_()),
        ("position_x", pa.float64()),
        ("position_y", pa.float64()),
        ("heading", pa.float64()),
        ("velocity_x", pa.float64()),
        ("velocity_y", pa.float64()),
        ("behaviour", pa.string()),
        ("focal_track_id", pa.string()),
        ("city", pa.string()),
    ]
)

MAP_SCHEMA = pa.schema(
    [
        ("scenario_id", pa.string()),
        ("kind", pa.int8()),  # 0 lane centerline, 1 pedestrian crossing
        ("feature_id", pa.int64()),
        ("is_intersection", pa.bool_()),
        ("lane_type", pa.int8()),
        ("x", pa.list_(pa.float64())),
        ("y", pa.list_(pa.float64())),
    ]
)

_DICT_COLUMNS = ["scenario_id", "track_id", "object_type", "behaviour", "focal_track_id", "city"]


# --------------------------------------------------------------------------------------------
# atomic file helpers (atomic_write_bytes and sha256_file live in storage.uri)
# --------------------------------------------------------------------------------------------
def atomic_write_json(path: Path | str, obj: object) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def _open_parquet(loc: Path | str, dictionary_columns: list[str] | None = None) -> pq.ParquetFile:
    """A ParquetFile over a local path (as before) or a remote object (ranged reads, pre-buffered),
    decoding ``dictionary_columns`` (those present) as dictionaries; CorruptFileError when unreadable."""
    try:
        if not _uri.is_remote(loc):
            if dictionary_columns is None:
                return pq.ParquetFile(loc)
            names = set(pq.read_schema(loc).names)
            return pq.ParquetFile(loc, read_dictionary=[c for c in dictionary_columns if c in names])
        src = _uri.open_input(loc)
        md = pq.read_metadata(src)
        names = set(md.schema.to_arrow_schema().names)
        rd = None if dictionary_columns is None else [c for c in dictionary_columns if c in names]
        return pq.ParquetFile(src, metadata=md, read_dictionary=rd, pre_buffer=True)
    except (pa.ArrowException, OSError, ValueError) as exc:  # ValueError: e.g. a schema name that is not UTF-8
        raise CorruptFileError(loc, f"not a readable Parquet file ({type(exc).__name__}: {str(exc)[:200]})") from None


# --------------------------------------------------------------------------------------------
# scenario <-> Arrow
# --------------------------------------------------------------------------------------------
def _scenario_meta(scn: Scenario) -> dict:
    return {
        "scenario_id": scn.scenario_id,
        "num_agents": scn.num_agents,
        "num_scored": int(scn.scored_mask.sum()),
        "num_steps": scn.num_steps,
        "num_observed": int(scn.num_observed),
        "sample_rate_hz": float(scn.sample_rate_hz),
        "source": scn.source,
        "city": scn.city,
        "rarity": scn.rarity,
        "has_heading": scn.headings is not None,
        "has_velocity": scn.velocities is not None,
        "has_map": scn.map is not None,
    }


def scenario_to_tables(scn: Scenario) -> tuple[pa.Table, pa.Table]:
    """One scenario as (tracks rows, map rows) in the shard schemas."""
    a_idx, t_idx = np.nonzero(scn.valid)  # row order: agent-major, then timestep
    n_rows = a_idx.size
    type_names = np.array([t.value for t in AGENT_TYPES], dtype=object)
    focal = scn.focal_index
    focal_id = str(scn.track_ids[focal]) if focal is not None else ""
    behaviour = scn.behaviour if scn.behaviour is not None else np.full(scn.num_agents, "", dtype=object)

    def col_or_null(arr: np.ndarray | None) -> pa.Array:
        if arr is None:
            return pa.nulls(n_rows, pa.float64())
        return pa.array(np.asarray(arr, dtype=np.float64), pa.float64())

    tracks = pa.table(
        {
            "scenario_id": pa.array(np.full(n_rows, scn.scenario_id, dtype=object), pa.string()),
            "track_id": pa.array(scn.track_ids.astype(str).astype(object)[a_idx], pa.string()),
            "agent_index": pa.array(a_idx.astype(np.int32)),
            "object_type": pa.array(type_names[scn.agent_type.astype(np.int64)][a_idx], pa.string()),
            "object_category": pa.array(scn.category.astype(np.int8)[a_idx]),
            "timestep": pa.array(t_idx.astype(np.int32)),
            "observed": pa.array(t_idx < scn.num_observed),
            "position_x": pa.array(scn.positions[a_idx, t_idx, 0].astype(np.float64)),
            "position_y": pa.array(scn.positions[a_idx, t_idx, 1].astype(np.float64)),
            "heading": col_or_null(None if scn.headings is None else scn.headings[a_idx, t_idx]),
            "velocity_x": col_or_null(None if scn.velocities is None else scn.velocities[a_idx, t_idx, 0]),
            "velocity_y": col_or_null(None if scn.velocities is None else scn.velocities[a_idx, t_idx, 1]),
            "behaviour": pa.array(np.asarray(behaviour, dtype=object)[a_idx].astype(str).astype(object),
                                  pa.string()),
            "focal_track_id": pa.array(np.full(n_rows, focal_id, dtype=object), pa.string()),
            "city": pa.array(np.full(n_rows, scn.city, dtype=object), pa.string()),
        },
        schema=TRACK_SCHEMA,
    )

    m = scn.map
    if m is None:
        maps = MAP_SCHEMA.empty_table()
    else:
        def split(points: np.ndarray, offsets: np.ndarray, axis: int) -> pa.Array:
            values = pa.array(np.ascontiguousarray(points[:, axis], dtype=np.float64))
            return pa.ListArray.from_arrays(pa.array(offsets.astype(np.int32)), values)

        n_l, n_c = m.num_lanes, m.num_crossings
        lanes = pa.table(
            {
                "scenario_id": pa.array([scn.scenario_id] * n_l, pa.string()),
                "kind": pa.array(np.zeros(n_l, np.int8)),
                "feature_id": pa.array(m.lane_ids.astype(np.int64)),
                "is_intersection": pa.array(m.is_intersection.astype(bool)),
                "lane_type": pa.array(m.lane_type.astype(np.int8)),
                "x": split(m.lane_points, m.lane_offsets, 0),
                "y": split(m.lane_points, m.lane_offsets, 1),
            },
            schema=MAP_SCHEMA,
        )
        crossings = pa.table(
            {
                "scenario_id": pa.array([scn.scenario_id] * n_c, pa.string()),
                "kind": pa.array(np.ones(n_c, np.int8)),
                "feature_id": pa.array(m.crossing_ids.astype(np.int64)),
                "is_intersection": pa.array(np.zeros(n_c, bool)),
                "lane_type": pa.array(np.full(n_c, 3, np.int8)),
                "x": split(m.crossing_points, m.crossing_offsets, 0),
                "y": split(m.crossing_points, m.crossing_offsets, 1),
            },
            schema=MAP_SCHEMA,
        )
        maps = pa.concat_tables([lanes, crossings])
    return tracks, maps


def _column(table_cols: dict, name: str, path: Path) -> np.ndarray:
    try:
        return table_cols[name]
    except KeyError:
        raise SchemaError(path, f"missing column {name!r}", name) from None


def _decode_strings(col: pa.ChunkedArray | pa.Array) -> np.ndarray:
    """Arrow string/dictionary column -> numpy object array (decoding each distinct value once)."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    if pa.types.is_dictionary(col.type):
        values = np.asarray(col.dictionary.to_pylist(), dtype=object)
        return values[col.indices.to_numpy(zero_copy_only=False)]
    return np.asarray(col.to_pylist(), dtype=object)


def _tracks_to_scenario(cols: dict, lo: int, hi: int, meta: dict, vmap: VectorMap | None,
                        shard: str, path: Path) -> Scenario:
    a = cols["agent_index"][lo:hi]
    t = cols["timestep"][lo:hi]
    n, steps = int(meta["num_agents"]), int(meta["num_steps"])
    if a.size == 0 or a.max() >= n or t.max() >= steps or a.min() < 0 or t.min() < 0:
        raise CorruptFileError(path, f"scenario {meta['scenario_id']}: agent/timestep index out of range")
    first = np.flatnonzero(np.r_[True, a[1:] != a[:-1]])  # rows are agent-major and contiguous
    positions = np.zeros((n, steps, 2))
    positions[a, t, 0] = cols["position_x"][lo:hi]
    positions[a, t, 1] = cols["position_y"][lo:hi]
    valid = np.zeros((n, steps), dtype=bool)
    valid[a, t] = True
    headings = velocities = None
    if meta["has_heading"]:
        headings = np.zeros((n, steps))
        headings[a, t] = cols["heading"][lo:hi]
    if meta["has_velocity"]:
        velocities = np.zeros((n, steps, 2))
        velocities[a, t, 0] = cols["velocity_x"][lo:hi]
        velocities[a, t, 1] = cols["velocity_y"][lo:hi]
    agent_rows = lo + first
    behaviour = cols["behaviour"][agent_rows]
    return Scenario(
        scenario_id=meta["scenario_id"],
        track_ids=cols["track_id"][agent_rows],
        agent_type=cols["object_type_code"][agent_rows],
        category=cols["object_category"][agent_rows].astype(np.int8),
        positions=positions,
        valid=valid,
        num_observed=int(meta["num_observed"]),
        sample_rate_hz=float(meta["sample_rate_hz"]),
        headings=headings,
        velocities=velocities,
        map=vmap,
        source=meta["source"],
        city=meta["city"],
        shard=shard,
        behaviour=behaviour if any(behaviour) else None,
        rarity=meta.get("rarity", ""),
        size_bytes=int(meta.get("size_bytes", 0)),
    )


def _map_from_rows(cols: dict, lo: int, hi: int) -> VectorMap:
    kind = cols["kind"][lo:hi]
    xs, ys, offs = cols["x_values"], cols["y_values"], cols["x_offsets"]
    lanes = np.flatnonzero(kind == 0) + lo
    crossings = np.flatnonzero(kind == 1) + lo

    def gather(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if rows.size == 0:
            return np.zeros((0, 2)), np.zeros(1, np.int64)
        starts, ends = offs[rows], offs[rows + 1]
        idx = np.concatenate([np.arange(s, e) for s, e in zip(starts, ends)])
        pts = np.stack([xs[idx], ys[idx]], axis=1)
        return pts, np.concatenate([[0], np.cumsum(ends - starts)]).astype(np.int64)

    lp, lo_ = gather(lanes)
    cp, co = gather(crossings)
    return VectorMap(
        lane_ids=cols["feature_id"][lanes],
        lane_points=lp,
        lane_offsets=lo_,
        is_intersection=cols["is_intersection"][lanes].astype(bool),
        lane_type=cols["lane_type"][lanes].astype(np.int8),
        crossing_ids=cols["feature_id"][crossings],
        crossing_points=cp,
        crossing_offsets=co,
    )


# --------------------------------------------------------------------------------------------
# writer
# --------------------------------------------------------------------------------------------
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
    index: list[dict] = []
    agents = scored = 0
    behaviours: dict[str, int] = {}
    sources: set[str] = set()
    seen: set[str] = set()
    try:
        with pq.ParquetWriter(tmp_tracks, TRACK_SCHEMA, compression=COMPRESSION,
                              use_dictionary=_DICT_COLUMNS, write_statistics=["scenario_id"]) as tw, \
                pq.ParquetWriter(tmp_map, MAP_SCHEMA, compression=COMPRESSION,
                                 use_dictionary=["scenario_id"], write_statistics=["scenario_id"]) as mw:
            pend_t: list[pa.Table] = []
            pend_m: list[pa.Table] = []
            rows_t = rows_m = 0
            group = 0

            def flush() -> None:
                nonlocal pend_t, pend_m, rows_t, rows_m, group
                if not pend_t:
                    return
                tw.write_table(pa.concat_tables(pend_t), row_group_size=max(rows_t, 1))
                # Keep map row groups aligned with track row groups (an empty group is allowed).
                mw.write_table(pa.concat_tables(pend_m) if pend_m else MAP_SCHEMA.empty_table(),
                               row_group_size=max(rows_m, 1))
                pend_t, pend_m, rows_t, rows_m = [], [], 0, 0
                group += 1

            for scn in scenarios:
                scn.validate()
                if scn.scenario_id in seen:
                    raise DataError(path_prefix, f"duplicate scenario_id {scn.scenario_id!r} in one shard")
                seen.add(scn.scenario_id)
                t_tab, m_tab = scenario_to_tables(scn)
                meta = _scenario_meta(scn)
                meta.update(row_group=group, row_offset=rows_t, num_rows=t_tab.num_rows,
                            map_offset=rows_m, map_rows=m_tab.num_rows)
                index.append(meta)
                pend_t.append(t_tab)
                rows_t += t_tab.num_rows
                if m_tab.num_rows:
                    pend_m.append(m_tab)
                    rows_m += m_tab.num_rows
                agents += scn.num_agents
                scored += int(scn.scored_mask.sum())
                sources.add(scn.source)
                if scn.behaviour is not None:
                    for b in scn.behaviour[scn.scored_mask]:
                        if b:
                            behaviours[str(b)] = behaviours.get(str(b), 0) + 1
                if rows_t >= row_group_rows:
                    flush()
            flush()
            if not index:
                raise EmptyInputError(path_prefix, "no scenarios to write")
            tw.add_key_value_metadata({INDEX_KEY: json.dumps(
                {"schema_version": SCHEMA_VERSION, "map_file": map_path.name, "scenarios": index},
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
        scenarios=len(index),
        agents=agents,
        scored_agents=scored,
        bytes=tracks_path.stat().st_size + map_path.stat().st_size,
        sha256=sha256_file(tracks_path),
        source=",".join(sorted(sources)),
        behaviours=dict(sorted(behaviours.items())),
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


# --------------------------------------------------------------------------------------------
# reader
# --------------------------------------------------------------------------------------------
class ShardReader:
    """Read scenarios from one shard: by id (decodes one row group) or streaming, group by group."""

    def __init__(self, tracks_path: str | Path):
        """``tracks_path``: a ``*.tracks.parquet`` file or shard prefix; local, ``file://`` or ``s3://``
        (then :attr:`path` and :attr:`map_path` are URI strings)."""
        if _uri.is_remote(tracks_path):
            path = self._locate_remote(_uri.normalize(tracks_path))
        else:
            path = Path(_uri.normalize(tracks_path))
            if path.is_dir() or not path.name.endswith(TRACKS_SUFFIX):
                candidate = Path(str(path) + TRACKS_SUFFIX)
                if candidate.exists():
                    path = candidate
            if not path.exists():
                raise NotFoundError(path, "shard file does not exist")
        self.path = path
        base = _uri.name(path)
        self.name = base[: -len(TRACKS_SUFFIX)] if base.endswith(TRACKS_SUFFIX) else Path(base).stem
        self._tracks = _open_parquet(path, _DICT_COLUMNS)
        kv = self._tracks.metadata.metadata or {}
        if INDEX_KEY not in kv:
            raise SchemaError(path, "no curator.index in the footer: not a curator shard")
        try:
            idx = json.loads(kv[INDEX_KEY])
        except ValueError as exc:
            raise CorruptFileError(path, f"scenario index does not parse ({exc})") from None
        if not isinstance(idx, dict) or not isinstance(idx.get("map_file"), str):
            raise CorruptFileError(path, "scenario index is not an object naming its map file", INDEX_KEY)
        if idx.get("schema_version") != SCHEMA_VERSION:
            raise SchemaError(path, f"schema version {idx.get('schema_version')} != {SCHEMA_VERSION}")
        names = set(self._tracks.schema_arrow.names)
        missing = [c for c in TRACK_SCHEMA.names if c not in names]
        if missing:
            raise SchemaError(path, f"missing columns {missing}", missing[0])
        self.map_path = _uri.join(_uri.parent(path), idx["map_file"]) if isinstance(path, str) else \
            path.parent / idx["map_file"]
        if not _uri.exists(self.map_path):
            raise NotFoundError(self.map_path, "map file of the shard is missing")
        self._map = _open_parquet(self.map_path)
        try:
            self.index: list[dict] = idx["scenarios"]
            self._assign_sizes()
            self._by_id = {m["scenario_id"]: i for i, m in enumerate(self.index)}
        except self._DECODE_ERRORS as exc:
            raise CorruptFileError(path, f"scenario index is malformed ({type(exc).__name__}: {str(exc)[:200]})",
                                   INDEX_KEY) from None

    @staticmethod
    def _locate_remote(path: str) -> str:
        if not path.endswith(TRACKS_SUFFIX):
            candidate = path + TRACKS_SUFFIX
            if _uri.is_file(candidate):
                return candidate
        if not _uri.is_file(path):
            raise NotFoundError(path, "shard object does not exist")
        return path

    def _assign_sizes(self) -> None:
        """Per-scenario bytes on disk: its share (by rows) of its row groups' compressed sizes."""
        tmeta, mmeta = self._tracks.metadata, self._map.metadata
        for m in self.index:
            g = m["row_group"]
            trg = tmeta.row_group(g)
            size = sum(trg.column(c).total_compressed_size for c in range(trg.num_columns))
            b = size * m["num_rows"] / max(trg.num_rows, 1)
            if m["map_rows"] and g < mmeta.num_row_groups:
                mrg = mmeta.row_group(g)
                msize = sum(mrg.column(c).total_compressed_size for c in range(mrg.num_columns))
                b += msize * m["map_rows"] / max(mrg.num_rows, 1)
            m["size_bytes"] = int(round(b))

    def __len__(self) -> int:
        return len(self.index)

    @property
    def scenario_ids(self) -> list[str]:
        return [m["scenario_id"] for m in self.index]

    # Parquet has no page checksums: flipped bytes can decode into invalid UTF-8, offsets past the
    # end, wrong lengths. Whatever breaks while decoding a row group is reported as a corrupt file.
    _DECODE_ERRORS = (pa.ArrowException, OSError, UnicodeDecodeError, ValueError, KeyError, IndexError, TypeError)

    def _decode_group(self, g: int) -> tuple[dict, dict]:
        try:
            return self._decode_group_unchecked(g)
        except DataError:
            raise
        except self._DECODE_ERRORS as exc:
            raise CorruptFileError(self.path, f"row group {g} cannot be decoded ({type(exc).__name__}: "
                                              f"{str(exc)[:200]})") from None

    def _decode_group_unchecked(self, g: int) -> tuple[dict, dict]:
        tt = self._tracks.read_row_group(g)
        mt = self._map.read_row_group(g) if g < self._map.metadata.num_row_groups else MAP_SCHEMA.empty_table()
        tc: dict = {}
        for name in ("agent_index", "timestep", "object_category", "position_x", "position_y",
                     "heading", "velocity_x", "velocity_y"):
            tc[name] = tt.column(name).to_numpy()
        for name in ("track_id", "behaviour"):
            tc[name] = _decode_strings(tt.column(name))
        ot = tt.column("object_type").combine_chunks()
        lut = np.array([AGENT_TYPE_CODE.get(v, AGENT_TYPE_CODE["unknown"]) for v in ot.dictionary.to_pylist()],
                       dtype=np.int8)
        tc["object_type_code"] = lut[ot.indices.to_numpy(zero_copy_only=False)] if len(ot) else np.zeros(0, np.int8)
        mc: dict = {}
        if mt.num_rows:
            for name in ("kind", "feature_id", "is_intersection", "lane_type"):
                mc[name] = mt.column(name).to_numpy()
            xcol = mt.column("x").combine_chunks()
            ycol = mt.column("y").combine_chunks()
            mc["x_offsets"] = xcol.offsets.to_numpy() - xcol.offsets[0].as_py()
            mc["x_values"] = xcol.flatten().to_numpy()
            mc["y_values"] = ycol.flatten().to_numpy()
        return tc, mc

    def _build(self, i: int, tc: dict, mc: dict) -> Scenario:
        m = self.index[i]
        lo = m["row_offset"]
        vmap = None
        try:
            if m["has_map"]:
                vmap = _map_from_rows(mc, m["map_offset"], m["map_offset"] + m["map_rows"]) if m["map_rows"] else \
                    VectorMap.from_polylines([])
            scn = _tracks_to_scenario(tc, lo, lo + m["num_rows"], m, vmap, self.name, self.path)
        except DataError:
            raise
        except self._DECODE_ERRORS as exc:
            raise CorruptFileError(self.path, f"scenario {m['scenario_id']} cannot be decoded "
                                              f"({type(exc).__name__}: {str(exc)[:200]})") from None
        try:
            return scn.validate()
        except DataError as exc:  # Parquet has no page checksums: catch decoded garbage here
            raise CorruptFileError(self.path, f"scenario {m['scenario_id']}: {exc.problem}", exc.field) from None

    def read(self, scenario_id: str) -> Scenario:
        """One scenario by id, decoding only its row group."""
        try:
            i = self._by_id[scenario_id]
        except KeyError:
            raise NotFoundError(self.path, f"scenario {scenario_id!r} is not in this shard") from None
        tc, mc = self._decode_group(self.index[i]["row_group"])
        return self._build(i, tc, mc)

    def __iter__(self) -> Iterator[Scenario]:
        """All scenarios in stored order; holds one row group in memory at a time."""
        by_group: dict[int, list[int]] = {}
        for i, m in enumerate(self.index):
            by_group.setdefault(m["row_group"], []).append(i)
        for g in sorted(by_group):
            tc, mc = self._decode_group(g)
            for i in by_group[g]:
                yield self._build(i, tc, mc)


# --------------------------------------------------------------------------------------------
# corpus = directory of shards + manifest
# --------------------------------------------------------------------------------------------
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


def read_scenario(path: Path | str, scenario_id: str) -> Scenario:
    for p in shard_paths(path):
        r = ShardReader(p)
        if scenario_id in r._by_id:
            return r.read(scenario_id)
    raise NotFoundError(path, f"scenario {scenario_id!r} not found")
