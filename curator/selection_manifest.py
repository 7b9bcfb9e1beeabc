"""Selection budgets and manifests (split out of :mod:`curator.select`, which re-exports every name).

:func:`parse_budget` reads a count (``"500"``), a fraction of the pool (``"0.25"`` or ``"25%"``,
rounded half up) or bytes (``"200MB"``, ``"1.5GiB"``); :class:`Manifest` is a selection's request,
ordered ids, counts, bytes and content hash; :func:`read_subset_ids` reads the ids ``train --subset``
takes.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from decimal import ROUND_HALF_UP, Decimal, InvalidOperation
from pathlib import Path
from typing import Any, Mapping, Sequence

import pyarrow as pa
import pyarrow.parquet as pq

from storage.errors import CorruptFileError, DataError, NotFoundError, SchemaError, ValueRangeError
from storage.shards import atomic_write_bytes

MANIFEST_VERSION = 1

_UNITS = {"b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12, "pb": 10**15,
          "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40, "pib": 2**50}
_BYTES_RE = re.compile(r"^([0-9]+(?:\.[0-9]+)?|\.[0-9]+)\s*([kmgtp]?i?b)$", re.IGNORECASE)
_PCT_RE = re.compile(r"^([0-9]+(?:\.[0-9]+)?)\s*%$")
_FRACTION_RE = re.compile(r"^(?:[0-9]+\.[0-9]*|\.[0-9]+)$")
_COUNT_RE = re.compile(r"^[0-9]+$")


# --------------------------------------------------------------------------------------------
# budgets
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Budget:
    kind: str  # "count" | "fraction" | "bytes"
    value: int | Decimal  # scenarios, fraction in (0, 1], or bytes
    text: str

    def canonical(self) -> dict:
        v = self.value if self.kind != "fraction" else format(self.value.normalize(), "f")
        return {"kind": self.kind, "value": v}

    def count_for(self, pool: int) -> int:
        """Scenarios this budget asks for out of ``pool`` (count and fraction budgets)."""
        if self.kind == "count":
            return int(self.value)
        if self.kind == "fraction":
            return int((Decimal(pool) * self.value).to_integral_value(ROUND_HALF_UP))
        raise ValueError("a byte budget has no scenario count")

    def __str__(self) -> str:
        return self.text


def _budget_error(text: str, problem: str) -> ValueRangeError:
    return ValueRangeError("budget", f"{text!r}: {problem}", "budget")


def parse_budget(text: str | int | float | Budget) -> Budget:
    """``"500"`` -> 500 scenarios; ``"0.25"`` / ``"25%"`` -> a quarter of the pool; ``"200MB"``,
    ``"1.5GiB"`` -> bytes (KB/MB/GB/TB are powers of 1000, KiB/MiB/GiB/TiB powers of 1024)."""
    if isinstance(text, Budget):
        return text
    if isinstance(text, bool):
        raise _budget_error(str(text), "not a budget")
    if isinstance(text, int):
        text = str(text)
    elif isinstance(text, float):
        if not math.isfinite(text):
            raise _budget_error(str(text), "must be finite")
        text = repr(text)
    if not isinstance(text, str):
        raise _budget_error(repr(text), "not a budget")
    s = text.strip()
    if s.startswith("-"):
        raise _budget_error(text, "budget must be > 0")
    if _COUNT_RE.match(s):
        n = int(s)
        if n <= 0:
            raise _budget_error(text, "budget must be > 0")
        return Budget("count", n, s)
    m = _PCT_RE.match(s)
    if m or _FRACTION_RE.match(s):
        try:
            f = Decimal(m.group(1)) / 100 if m else Decimal(s)
        except InvalidOperation:
            raise _budget_error(text, "not a number") from None
        if f <= 0:
            raise _budget_error(text, "budget must be > 0")
        if f > 1:
            raise _budget_error(text, "a fraction budget must be at most 1 (the whole pool)")
        return Budget("fraction", f, s)
    m = _BYTES_RE.match(s)
    if m:
        unit = m.group(2).lower()
        if unit not in _UNITS:
            raise _budget_error(text, f"unknown size unit {m.group(2)!r}")
        b = int(Decimal(m.group(1)) * _UNITS[unit])
        if b <= 0:
            raise _budget_error(text, "budget must be > 0")
        return Budget("bytes", b, s)
    raise _budget_error(text, "not a budget: expected a count (500), a fraction (0.25 or 25%) or a size "
                              "(200MB, 1.5GiB)")


# --------------------------------------------------------------------------------------------
# the manifest
# --------------------------------------------------------------------------------------------
def canonical_json(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def content_hash(inputs: dict, scenario_ids: Sequence[str]) -> str:
    return hashlib.sha256(canonical_json({"inputs": inputs, "scenario_ids": list(scenario_ids)})).hexdigest()


@dataclass
class Manifest:
    """A selection: what was asked, what was picked (in order), and a hash over both."""

    inputs: dict
    scenario_ids: list[str]
    counts: dict
    bytes: dict
    content_sha256: str
    selection_id: int | None = field(default=None, compare=False)  # catalogue row id (not serialised)

    def to_dict(self) -> dict:
        return {"version": MANIFEST_VERSION, "inputs": self.inputs, "counts": self.counts, "bytes": self.bytes,
                "content_sha256": self.content_sha256, "scenario_ids": self.scenario_ids}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True, ensure_ascii=True, allow_nan=False) + "\n"

    def summary(self) -> dict:
        """The manifest without its id list (for printing)."""
        d = self.to_dict()
        d.pop("scenario_ids")
        d["selection_id"] = self.selection_id
        return d

    def write_json(self, path: str | Path) -> Path:
        path = Path(path)
        atomic_write_bytes(path, self.to_json().encode())
        return path

    def write_parquet_ids(self, path: str | Path) -> Path:
        """The ordered ids as a one-column Parquet file (``scenario_id``), what ``train --subset`` reads."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        table = pa.table({"scenario_id": pa.array(self.scenario_ids, pa.string())}).replace_schema_metadata(
            {b"curator.selection": canonical_json({"content_sha256": self.content_sha256,
                                                   "strategy": self.inputs.get("strategy")})})
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        try:
            pq.write_table(table, tmp, compression="zstd")
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @staticmethod
    def from_dict(d: Mapping[str, Any], where: str | Path | None = None) -> "Manifest":
        try:
            if d.get("version") != MANIFEST_VERSION:
                raise SchemaError(where, f"manifest version {d.get('version')} != {MANIFEST_VERSION}", "version")
            m = Manifest(dict(d["inputs"]), list(d["scenario_ids"]), dict(d["counts"]), dict(d["bytes"]),
                         str(d["content_sha256"]))
        except (KeyError, TypeError) as e:
            raise SchemaError(where, f"not a selection manifest ({e})") from None
        if content_hash(m.inputs, m.scenario_ids) != m.content_sha256:
            raise CorruptFileError(where, "content_sha256 does not match the manifest's inputs and ids",
                                   "content_sha256")
        return m

    @staticmethod
    def read_json(path: str | Path) -> "Manifest":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise NotFoundError(path, "no such manifest") from None
        except ValueError as e:
            raise CorruptFileError(path, f"manifest does not parse ({e})") from None
        return Manifest.from_dict(d, path)


def read_subset_ids(path: str | Path) -> list[str]:
    """Scenario ids for ``train --subset``: a ``write_parquet_ids`` file, a manifest JSON (hash
    checked), a JSON list (or an object with ``selected_ids`` / ``ids`` / ``scenario_ids``), or text
    with one id per line."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "subset file does not exist")
    if path.suffix == ".parquet":
        try:
            t = pq.read_table(path, columns=["scenario_id"])
        except (pa.ArrowException, OSError) as e:
            raise CorruptFileError(path, f"not a subset file with a scenario_id column ({e})") from None
        return [str(x) for x in t.column("scenario_id").to_pylist()]
    text = path.read_text()
    if path.suffix == ".json":
        try:
            obj = json.loads(text)
        except ValueError as exc:
            raise DataError(path, f"subset JSON does not parse ({exc})") from None
        if isinstance(obj, dict) and "content_sha256" in obj:
            return Manifest.read_json(path).scenario_ids
        if isinstance(obj, dict):
            obj = obj.get("selected_ids", obj.get("ids", obj.get("scenario_ids")))
        if not isinstance(obj, list):
            raise SchemaError(path, "expected a list of scenario ids (or an object with selected_ids)")
        return [str(x) for x in obj]
    return [line.strip() for line in text.splitlines() if line.strip()]
