"""Reading one shard: a scenario by id (decoding one row group) or all of them, group by group.

Local paths, ``file://`` and ``s3://`` locations are read alike; remote footers and row groups are
fetched with ranged reads. Parquet has no page checksums, so whatever breaks while decoding (flipped
bytes, offsets past the end, invalid UTF-8) is reported as a :class:`~storage.errors.CorruptFileError`.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from storage import uri as _uri
from storage.errors import CorruptFileError, DataError, NotFoundError, SchemaError
from storage.scenario import AGENT_TYPE_CODE, Scenario, VectorMap
from storage.shards.convert import decode_strings, map_from_rows, tracks_to_scenario
from storage.shards.format import DICT_COLUMNS, INDEX_KEY, MAP_SCHEMA, SCHEMA_VERSION, TRACK_SCHEMA, TRACKS_SUFFIX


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
        self._tracks = _open_parquet(path, DICT_COLUMNS)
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

    def __contains__(self, scenario_id: object) -> bool:
        return scenario_id in self._by_id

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
            tc[name] = decode_strings(tt.column(name))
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
                vmap = map_from_rows(mc, m["map_offset"], m["map_offset"] + m["map_rows"]) if m["map_rows"] else \
                    VectorMap.from_polylines([])
            scn = tracks_to_scenario(tc, lo, lo + m["num_rows"], m, vmap, self.name, self.path)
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
