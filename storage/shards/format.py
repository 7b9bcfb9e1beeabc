"""The on-disk format of a shard: file names, Arrow schemas, footer index key, Parquet settings.

A shard ``<name>`` is two Parquet files written side by side:

* ``<name>.tracks.parquet`` — agent states in the Argoverse 2 long layout (one row per valid
  (track, timestep): scenario_id, track_id, object_type, object_category, timestep, observed,
  position_x/y, heading, velocity_x/y, focal_track_id, city) plus ``agent_index`` (dense agent
  number inside the scene) and ``behaviour`` (ground-truth label, "" when unknown). Its footer holds
  the scenario index (``curator.index``: per scenario the row group, row offset and row count, and
  scene metadata), so one scenario is read by decoding one row group, not the shard.
* ``<name>.map.parquet`` — map polylines, one row per lane centerline or pedestrian crossing, with
  the same row-group alignment.
"""

from __future__ import annotations

import pyarrow as pa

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

DICT_COLUMNS = ["scenario_id", "track_id", "object_type", "behaviour", "focal_track_id", "city"]
