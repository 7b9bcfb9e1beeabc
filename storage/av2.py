"""Argoverse 2 motion-forecasting reader: scenario Parquet + log map JSON -> :class:`Scenario`.

Layout (exactly as the downloaded dataset)::

    <split>/<scenario_id>/scenario_<scenario_id>.parquet
    <split>/<scenario_id>/log_map_archive_<scenario_id>.json      (optional here)

Why not the ``av2`` package: its ``load_argoverse_scenario_parquet`` builds one Python
``ObjectState`` per agent per time step (~6k objects per scenario, ~1.5 billion for the train
split) and pulls in heavy dependencies (av2 -> pyproj, opencv, rich, ...). This module reads the
Parquet columns with pyarrow and scatters them into dense ``[N, T]`` numpy arrays with index
arithmetic only -- no per-row Python loops -- so a single core reads hundreds of scenarios per
second, and :func:`iter_av2_scenarios` spreads folders over a process pool.

Only the per-row state columns are required (``track_id, object_type, object_category, timestep,
position_x, position_y, heading, velocity_x, velocity_y``). ``scenario_id``, ``city`` and
``num_timestamps`` are used when present (fallbacks: folder name, ``""``, ``max(timestep) + 1``);
these and ``observed`` are type-checked; the remaining metadata columns are not read. Every row
present in the file is a valid (track, step); AV2's ``observed`` flag equals ``timestep < 50``.

Every problem with the input raises a :class:`storage.errors.DataError` subclass whose message
starts with the offending file's path (and whose ``track`` attribute names the track, when one
track is at fault).

Given an :class:`~storage.shards.rejects.IngestLog` (quarantine mode), a track whose
``object_type`` flickers between frames (per-frame labels are normal in real perception logs) is
set to its majority type and recorded in the log, and :func:`iter_av2_scenarios` records a bad
scenario in the log and goes on with the next; without one (strict) both raise.
"""

from __future__ import annotations

import math
import multiprocessing
import os
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from storage.av2_map import parse_av2_map
from storage.errors import CorruptFileError, DataError, EmptyInputError, NotFoundError, SchemaError
from storage.errors import ValueRangeError
from storage.scenario import AGENT_TYPE_CODE, AGENT_TYPES, AgentType, Scenario
from storage.shards.rejects import IngestLog, Reject, Repair

__all__ = [
    "AV2_NUM_OBSERVED",
    "AV2_SAMPLE_RATE_HZ",
    "iter_av2_scenarios",
    "list_av2_scenarios",
    "parse_av2_map",
    "read_av2_scenario",
]

AV2_NUM_OBSERVED = 50  # 5 s observed at 10 Hz
AV2_SAMPLE_RATE_HZ = 10.0

_UNKNOWN_CODE = AGENT_TYPE_CODE[AgentType.UNKNOWN.value]
_TYPE_NAMES = [t.value for t in AGENT_TYPES]

_FLOAT_COLS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")
_INT_COLS = ("object_category", "timestep")
_STR_COLS = ("track_id", "object_type")
_REQUIRED = _STR_COLS + _INT_COLS + _FLOAT_COLS
_OPTIONAL = ("scenario_id", "city", "num_timestamps", "observed")


# ------------------------------------------------------------------------------------------------
# Scenario Parquet
# ------------------------------------------------------------------------------------------------
def _is_str(t: pa.DataType) -> bool:
    if pa.types.is_dictionary(t):
        t = t.value_type
    is_view = getattr(pa.types, "is_string_view", lambda _t: False)
    return pa.types.is_string(t) or pa.types.is_large_string(t) or is_view(t)


def _is_num(t: pa.DataType) -> bool:
    return pa.types.is_floating(t) or pa.types.is_integer(t)


def _check_schema(path: Path, schema: pa.Schema) -> list[str]:
    names = set(schema.names)
    for col in _REQUIRED:
        if col not in names:
            raise SchemaError(path, f"missing column {col!r} (columns: {', '.join(schema.names)})", col)
    for col in _OPTIONAL + _REQUIRED:
        if col not in names:
            continue
        t = schema.field(col).type
        if col in _FLOAT_COLS:
            ok = _is_num(t)
            want = "a numeric type"
        elif col in _INT_COLS or col == "num_timestamps":
            ok = pa.types.is_integer(t)
            want = "an integer type"
        elif col == "track_id":
            ok = _is_str(t) or pa.types.is_integer(t)
            want = "string (or integer)"
        elif col == "observed":
            ok = pa.types.is_boolean(t)
            want = "bool"
        else:
            ok = _is_str(t)
            want = "string"
        if not ok:
            raise SchemaError(path, f"column {col!r} has type {t}, expected {want}", col)
    return [c for c in _REQUIRED + _OPTIONAL if c in names]


def _find_parquet(scenario_dir: Path) -> Path:
    exact = scenario_dir / f"scenario_{scenario_dir.name}.parquet"
    if exact.is_file():
        return exact
    cands = sorted(scenario_dir.glob("scenario_*.parquet"))
    if len(cands) == 1:
        return cands[0]
    if not cands:
        raise NotFoundError(scenario_dir, "no scenario_<id>.parquet in this folder")
    raise SchemaError(scenario_dir, f"{len(cands)} scenario_*.parquet files in one folder, expected 1")


def _find_map(scenario_dir: Path) -> Path | None:
    exact = scenario_dir / f"log_map_archive_{scenario_dir.name}.json"
    if exact.is_file():
        return exact
    cands = sorted(scenario_dir.glob("log_map_archive_*.json"))
    return cands[0] if cands else None


def _read_table(path: Path, columns_of: Callable[[pa.Schema], list[str]]) -> pa.Table:
    try:
        size = path.stat().st_size
    except OSError as e:
        raise NotFoundError(path, f"cannot stat file: {e.strerror or e}") from None
    if size == 0:
        raise EmptyInputError(path, "file is empty (0 bytes)")
    try:
        pf = pq.ParquetFile(path)
    except (pa.ArrowException, OSError, ValueError) as e:
        raise CorruptFileError(path, f"not a readable Parquet file ({type(e).__name__}: {e})") from None
    cols = columns_of(pf.schema_arrow)
    try:
        table = pf.read(columns=cols, use_threads=False)
        table.validate(full=True)  # e.g. invalid UTF-8 in string columns (not checked on read)
        return table
    except (pa.ArrowException, OSError, ValueError) as e:
        raise CorruptFileError(path, f"cannot decode Parquet data ({type(e).__name__}: {e})") from None


def _track_error(cls: type[DataError], path: Path, problem: str, field: str, track) -> DataError:
    """A DataError that also names the offending track (``err.track``, kept in rejects reports)."""
    err = cls(path, problem, field)
    err.track = str(track)
    return err


def _np(col: pa.ChunkedArray, path: Path, name: str, dtype) -> np.ndarray:
    if col.null_count:
        raise ValueRangeError(path, f"{col.null_count} null value(s) in column {name!r}", name)
    return col.to_numpy().astype(dtype, copy=False)


def _single_str(table: pa.Table, name: str, path: Path, default: str) -> str:
    if name not in table.column_names:
        return default
    col = table.column(name)
    if col.null_count == len(col):
        return default
    uniq = pc.unique(col.combine_chunks().cast(pa.string()) if pa.types.is_dictionary(col.type) else col)
    uniq = [u for u in uniq.to_pylist() if u is not None]
    if len(uniq) > 1:
        raise ValueRangeError(path, f"column {name!r} holds {len(uniq)} different values in one scenario "
                                    f"({uniq[:3]}...)", name)
    return str(uniq[0]) if uniq else default


def read_av2_scenario(scenario_dir: Path, *, with_map: bool = True, log: IngestLog | None = None) -> Scenario:
    """Read one Argoverse 2 scenario folder (``<id>/scenario_<id>.parquet`` + optional map JSON).

    Returns a validated :class:`Scenario` with dense ``[N, T]`` arrays (T = ``num_timestamps``,
    110 for AV2), ``num_observed=50`` and ``sample_rate_hz=10``. Tracks keep the order in which
    they first appear in the Parquet file. ``map`` is ``None`` when the folder has no
    ``log_map_archive_*.json`` (or ``with_map=False``). With ``log``, a track whose object_type
    changes between frames gets its majority type and a :class:`Repair` in ``log.repairs`` (once
    the whole scenario has read cleanly); without, it is a ValueRangeError naming the track.
    """
    scenario_dir = Path(scenario_dir)
    if not scenario_dir.exists():
        raise NotFoundError(scenario_dir, "scenario folder does not exist")
    if scenario_dir.is_file():  # tolerate being handed the parquet itself
        path, scenario_dir = scenario_dir, scenario_dir.parent
    else:
        path = _find_parquet(scenario_dir)

    table = _read_table(path, lambda s: _check_schema(path, s))
    n_rows = table.num_rows
    if n_rows == 0:
        raise EmptyInputError(path, "Parquet file has no rows")
    track_code, track_ids = _encode_tracks(table, path)
    n = len(track_ids)
    ts, t = _time_steps(table, path, n)
    flat, valid = _scatter_index(track_code, ts, n, t, track_ids, path)
    positions, velocities, headings = _motion(table, path, flat, n * t, track_ids, track_code, ts)
    repairs: list[Repair] | None = [] if log is not None else None
    category, agent_type = _track_attributes(table, path, track_code, track_ids, n_rows, repairs)

    folder_id = scenario_dir.name
    scenario_id = _single_str(table, "scenario_id", path, folder_id)
    city = _single_str(table, "city", path, "")

    vmap = None
    if with_map:
        map_path = _find_map(scenario_dir)
        if map_path is not None:
            vmap = parse_av2_map(map_path)

    scen = Scenario(
        scenario_id=scenario_id,
        track_ids=track_ids,
        agent_type=agent_type.astype(np.int8),
        category=category.astype(np.int8),
        positions=positions.reshape(n, t, 2),
        valid=valid,
        num_observed=AV2_NUM_OBSERVED,
        sample_rate_hz=AV2_SAMPLE_RATE_HZ,
        headings=headings.reshape(n, t),
        velocities=velocities.reshape(n, t, 2),
        map=vmap,
        source="av2",
        city=city,
    )
    try:
        scen.validate(where=str(path))
    except DataError:
        raise
    except Exception as e:  # pragma: no cover - validate only raises DataError today
        raise ValueRangeError(path, f"invalid scenario ({type(e).__name__}: {e})") from None
    if log is not None:
        log.repairs.extend(Repair(str(path), scenario_id, r.track, r.chosen, r.counts) for r in repairs)
    return scen


def _encode_tracks(table: pa.Table, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the index of its track; and the track ids, in first-appearance order
    (dictionary-encoded in C++, no Python loop)."""
    tid_col = table.column("track_id")
    if tid_col.null_count:
        raise ValueRangeError(path, f"{tid_col.null_count} null value(s) in column 'track_id'", "track_id")
    tid_arr = tid_col.combine_chunks()
    if pa.types.is_dictionary(tid_arr.type):
        tid_arr = tid_arr.cast(tid_arr.type.value_type)
    if pa.types.is_integer(tid_arr.type):
        tid_arr = tid_arr.cast(pa.string())
    enc = pc.dictionary_encode(tid_arr)
    track_code = enc.indices.to_numpy().astype(np.int64)
    track_ids = np.array(enc.dictionary.to_pylist(), dtype=object)
    return track_code, track_ids


def _time_steps(table: pa.Table, path: Path, n: int) -> tuple[np.ndarray, int]:
    """Per-row timesteps and the number of time steps T (``num_timestamps`` when given)."""
    ts = _np(table.column("timestep"), path, "timestep", np.int64)
    ts_max, ts_min = int(ts.max()), int(ts.min())
    if ts_min < 0:
        raise ValueRangeError(path, f"negative timestep {ts_min}", "timestep")
    t = ts_max + 1
    if "num_timestamps" in table.column_names:
        nt = _np(table.column("num_timestamps"), path, "num_timestamps", np.int64)
        nt_max = int(nt.max())
        if int(nt.min()) != nt_max:
            raise ValueRangeError(path, "num_timestamps is not constant", "num_timestamps")
        if nt_max < t:
            raise ValueRangeError(path, f"timestep {ts_max} >= num_timestamps {nt_max}", "timestep")
        t = nt_max
    if t > 100_000 or n * t > 50_000_000:
        raise ValueRangeError(path, f"implausible size: {n} tracks x {t} time steps", "timestep")
    return ts, t


def _scatter_index(track_code: np.ndarray, ts: np.ndarray, n: int, t: int, track_ids: np.ndarray,
                   path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Each row's flat index into [N, T] and the validity mask (a duplicated pair is an error)."""
    flat = track_code * t + ts
    counts = np.bincount(flat, minlength=n * t)
    if counts.max() > 1:
        bad = int(np.flatnonzero(counts > 1)[0])
        raise _track_error(
            ValueRangeError, path,
            f"{int((counts > 1).sum())} duplicated (track_id, timestep) pair(s), first: "
            f"track {track_ids[bad // t]!r} timestep {bad % t}",
            "track_id,timestep", track_ids[bad // t],
        )
    return flat, (counts == 1).reshape(n, t)


def _motion(table: pa.Table, path: Path, flat: np.ndarray, size: int, track_ids: np.ndarray,
            track_code: np.ndarray, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions [N*T, 2], velocities [N*T, 2] and headings [N*T] (0 where no row; NaN/inf refused)."""
    vals = {}
    for name in _FLOAT_COLS:
        v = _np(table.column(name), path, name, np.float64)
        finite = np.isfinite(v)
        if not finite.all():
            i = int(np.flatnonzero(~finite)[0])
            raise _track_error(
                ValueRangeError, path,
                f"{int((~finite).sum())} NaN/inf value(s) in {name!r}, first: track "
                f"{track_ids[track_code[i]]!r} timestep {int(ts[i])}",
                name, track_ids[track_code[i]],
            )
        vals[name] = v

    positions = np.zeros((size, 2), np.float64)
    positions[flat, 0] = vals["position_x"]
    positions[flat, 1] = vals["position_y"]
    velocities = np.zeros((size, 2), np.float64)
    velocities[flat, 0] = vals["velocity_x"]
    velocities[flat, 1] = vals["velocity_y"]
    headings = np.zeros(size, np.float64)
    headings[flat] = vals["heading"]
    return positions, velocities, headings


def _track_attributes(table: pa.Table, path: Path, track_code: np.ndarray, track_ids: np.ndarray, n_rows: int,
                      repairs: list[Repair] | None) -> tuple[np.ndarray, np.ndarray]:
    """Per-track object category (from each track's first row; must be constant within a track) and
    agent type code (see :func:`_track_types`)."""
    n = len(track_ids)
    first_row = np.full(n, n_rows, np.int64)
    np.minimum.at(first_row, track_code, np.arange(n_rows, dtype=np.int64))

    cat_rows = _np(table.column("object_category"), path, "object_category", np.int64)
    if cat_rows.min() < 0 or cat_rows.max() > 3:
        raise ValueRangeError(path, f"object_category outside 0..3 (min {cat_rows.min()}, max "
                                    f"{cat_rows.max()})", "object_category")
    category = cat_rows[first_row]
    changed = np.flatnonzero(category[track_code] != cat_rows)
    if changed.size:
        tid = track_ids[track_code[changed[0]]]
        raise _track_error(ValueRangeError, path, f"object_category changes within track {tid!r} "
                                                  f"({np.unique(track_code[changed]).size} track(s) affected)",
                           "object_category", tid)
    return category, _track_types(table, path, track_code, track_ids, repairs)


def _track_types(table: pa.Table, path: Path, track_code: np.ndarray, track_ids: np.ndarray,
                 repairs: list[Repair] | None) -> np.ndarray:
    """Per-track agent type code: the type of every row of the track. A track whose type changes
    between rows gets its most frequent type (ties: the lower code) and a :class:`Repair` appended
    to ``repairs``; with ``repairs=None`` (strict) it is a ValueRangeError naming the track."""
    ot_col = table.column("object_type")
    if ot_col.null_count:
        raise ValueRangeError(path, f"{ot_col.null_count} null value(s) in column 'object_type'",
                              "object_type")
    ot_arr = ot_col.combine_chunks()
    ot_enc = ot_arr if pa.types.is_dictionary(ot_arr.type) else pc.dictionary_encode(ot_arr)
    lut = np.array([AGENT_TYPE_CODE.get(str(s).lower(), _UNKNOWN_CODE)
                    for s in ot_enc.dictionary.to_pylist()] or [_UNKNOWN_CODE], np.int64)
    type_rows = lut[ot_enc.indices.to_numpy().astype(np.int64)]
    counts = np.zeros((len(track_ids), len(_TYPE_NAMES)), np.int64)
    np.add.at(counts, (track_code, type_rows), 1)
    agent_type = counts.argmax(axis=1)
    flicker = np.flatnonzero((counts > 0).sum(axis=1) > 1)
    if flicker.size and repairs is None:
        tid = track_ids[flicker[0]]
        seen = ", ".join(f"{_TYPE_NAMES[c]} x{counts[flicker[0], c]}" for c in np.flatnonzero(counts[flicker[0]]))
        raise _track_error(ValueRangeError, path, f"object_type changes within track {tid!r} ({seen}; "
                                                  f"{flicker.size} track(s) affected)", "object_type", tid)
    for i in flicker:
        repairs.append(Repair(str(path), "", str(track_ids[i]), _TYPE_NAMES[agent_type[i]],
                              {_TYPE_NAMES[c]: int(counts[i, c]) for c in np.flatnonzero(counts[i])}))
    return agent_type


# ------------------------------------------------------------------------------------------------
# Splits
# ------------------------------------------------------------------------------------------------
def _has_parquet(d: str, name: str) -> bool:
    if os.path.isfile(os.path.join(d, f"scenario_{name}.parquet")):
        return True
    try:
        with os.scandir(d) as it:
            return any(e.name.startswith("scenario_") and e.name.endswith(".parquet") for e in it)
    except OSError:
        return False


def list_av2_scenarios(src: Path) -> list[Path]:
    """Scenario folders under ``src`` (a split folder ``<split>/<id>/...`` or one scenario folder),
    sorted by folder name. Subfolders without a ``scenario_*.parquet`` are ignored."""
    src = Path(src)
    if not src.exists():
        raise NotFoundError(src, "path does not exist")
    if src.is_file():
        if src.suffix == ".parquet":
            return [src.parent]
        raise EmptyInputError(src, "not an Argoverse 2 scenario folder or split folder")
    if _has_parquet(str(src), src.name):
        return [src]
    with os.scandir(src) as it:
        subdirs = sorted(e.name for e in it if e.is_dir() and not e.name.startswith("."))
    out = [src / name for name in subdirs if _has_parquet(os.path.join(src, name), name)]
    if not out:
        raise EmptyInputError(src, "no Argoverse 2 scenario folders (<id>/scenario_<id>.parquet) found")
    return out


def _read_one(path: Path, log: IngestLog | None) -> Scenario | None:
    """One scenario; with ``log``, a bad one is recorded there (None returned) instead of raised."""
    try:
        return read_av2_scenario(path, log=log)
    except DataError as e:
        if log is None:
            raise
        log.reject(e, scenario=path.name)
        return None


# Workers hand back a Reject rather than raise: it keeps the error's track and class.
def _read_chunk(paths: list[str], quarantine: bool) -> tuple[list[Scenario], IngestLog, Reject | None]:
    out: list[Scenario] = []
    log = IngestLog()
    for p in paths:
        if quarantine:
            if (scn := _read_one(Path(p), log)) is not None:
                out.append(scn)
            continue
        try:
            out.append(read_av2_scenario(Path(p)))
        except DataError as e:
            return out, log, Reject.of(e, scenario=Path(p).name)
    return out, log, None


def _iter_parallel(paths: list[Path], workers: int, chunksize: int | None,
                   log: IngestLog | None) -> Iterator[Scenario]:
    if chunksize is None:
        chunksize = max(1, min(32, math.ceil(len(paths) / (workers * 8))))
    chunks = [[str(p) for p in paths[i : i + chunksize]] for i in range(0, len(paths), chunksize)]
    max_in_flight = 2 * workers  # bounded: a slow consumer never lets results pile up in memory
    # ProcessPoolExecutor rather than multiprocessing.Pool: a worker that dies (e.g. cannot
    # import __main__ under spawn, or is OOM-killed) raises BrokenProcessPool instead of hanging.
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        pending: deque = deque()
        nxt = 0
        while nxt < len(chunks) or pending:
            while nxt < len(chunks) and len(pending) < max_in_flight:
                pending.append(pool.submit(_read_chunk, chunks[nxt], log is not None))
                nxt += 1
            scens, chunk_log, err = pending.popleft().result()
            if log is not None:
                log.merge(chunk_log)
            yield from scens
            if err is not None:
                raise err.to_error()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def iter_av2_scenarios(src: Path, workers: int = 1, chunksize: int | None = None,
                       log: IngestLog | None = None) -> Iterator[Scenario]:
    """Stream the scenarios under ``src`` in sorted folder order.

    ``workers > 1`` reads in a spawn-context process pool (so the caller's ``__main__`` must be
    importable, as for any spawn pool), ``chunksize`` folders per task, with at most
    ``2 * workers`` tasks in flight (results are handed over in order and never accumulate
    beyond that window). The folder list is built eagerly, so a bad ``src`` raises at call time.
    With ``log`` (quarantine), a bad scenario is recorded in ``log.rejects`` and skipped, and type
    flicker is repaired (``log.repairs``); without, the first problem raises.
    """
    paths = list_av2_scenarios(src)
    if workers is None or workers <= 1 or len(paths) == 1:
        return (scn for p in paths if (scn := _read_one(p, log)) is not None)
    return _iter_parallel(paths, int(workers), chunksize, log)
