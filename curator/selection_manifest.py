"""Selection budgets and manifests (split out of :mod:`curator.select`, which re-exports every name).

:func:`parse_budget` reads a count (``500``, ``"500"``), a fraction of the pool (``0.25``, ``"0.25"`` or
``"25%"``, rounded half up; a decimal of 1 or more is refused as ambiguous) or bytes (``"200MB"``,
``"1.5GiB"``), scored agents to label (``"1500 agents"``), or an explicit ``{"kind", "value"}``: the same rule for API JSON and CLI text; :class:`Manifest` is a selection's request,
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
from typing import Annotated, Any, Literal, Mapping, Sequence

import pyarrow as pa
import pyarrow.parquet as pq
from pydantic import ConfigDict, Field, StrictFloat, StrictInt
from typing_extensions import TypedDict

from storage.errors import CorruptFileError, DataError, NotFoundError, SchemaError, ValueRangeError
from storage.shards import atomic_write_bytes

MANIFEST_VERSION = 1

_UNITS = {"b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12, "pb": 10**15,
          "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40, "pib": 2**50}
_BYTES_RE = re.compile(r"^([0-9]+(?:\.[0-9]+)?|\.[0-9]+)\s*([kmgtp]?i?b)$", re.IGNORECASE)
_PCT_RE = re.compile(r"^([0-9]+(?:\.[0-9]+)?)\s*%$")
_FRACTION_RE = re.compile(r"^(?:[0-9]+\.[0-9]*|\.[0-9]+)$")
_COUNT_RE = re.compile(r"^[0-9]+$")
_AGENTS_RE = re.compile(r"^([0-9]+)\s*agents?$", re.IGNORECASE)


# --------------------------------------------------------------------------------------------
# budgets
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Budget:
    kind: str  # "count" | "fraction" | "bytes" | "agents"
    value: int | Decimal  # scenarios, fraction in (0, 1], bytes, or scored agents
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
        raise ValueError(f"a budget in {self.kind} has no scenario count")

    @property
    def cost_column(self) -> str | None:
        """The per-scenario score-file column a prefix budget adds up (None for count and fraction)."""
        return {"bytes": "size_bytes", "agents": "scored_agents"}.get(self.kind)

    def __str__(self) -> str:
        return self.text


def _budget_error(text: str, problem: str) -> ValueRangeError:
    return ValueRangeError("budget", f"{text!r}: {problem}", "budget")


BUDGET_RULE = ("a whole number (500) is a count of scenarios; a decimal below 1 (0.25) or a percentage "
               "(25%) is a fraction of the pool; a size (200MB, 1.5GiB) is bytes; '1500 agents' is scored "
               "agents to label; or {\"kind\": \"count\"|\"fraction\"|\"bytes\"|\"agents\", \"value\": ...}")
_WHOLE_POOL_HINT = "write 1 for one scenario, 100% for the whole pool"


class ExplicitBudget(TypedDict):
    """``{"kind": "count"|"fraction"|"bytes"|"agents", "value": ...}``: the value read as that kind only."""

    __pydantic_config__ = ConfigDict(extra="forbid")  # type: ignore[misc]
    kind: Literal["count", "fraction", "bytes", "agents"]
    value: StrictInt | StrictFloat | Annotated[str, Field(min_length=1, max_length=64)]


# the request field of every budget (API bodies, policy specs): JSON numbers, strings and the explicit
# object all reach parse_budget as given (strict: 1.0 stays a decimal, "7" stays a string)
BudgetValue = Annotated[
    Annotated[StrictInt, Field(ge=1, le=2**63 - 1)] | Annotated[StrictFloat, Field(gt=0, allow_inf_nan=False)]
    | Annotated[str, Field(min_length=1, max_length=64)] | ExplicitBudget,
    Field(description=f"A budget: {BUDGET_RULE}.", examples=[500, 0.25, "25%", "200MB",
                                                             {"kind": "fraction", "value": 1}])]


def parse_budget(text: str | int | float | Mapping | Budget) -> Budget:
    """A selection budget, with one meaning whatever its type (API JSON numbers and strings, CLI text):

    * a whole number, ``500`` or ``"500"``: that many scenarios;
    * a decimal below 1, ``0.25`` or ``"0.25"``, or a percentage, ``"25%"``: that fraction of the pool
      (rounded half up). A decimal of 1 or more (``"1.0"``, ``2.5``) is refused as ambiguous;
      the whole pool is ``"100%"``;
    * a size, ``"200MB"``, ``"1.5GiB"``: bytes (KB/MB/GB/TB are powers of 1000, KiB/MiB/GiB/TiB of 1024);
    * ``"1500 agents"``: scored agents to label (the labelling cost: a scenario costs its scored agents);
    * explicitly, ``{"kind": "count"|"fraction"|"bytes"|"agents", "value": ...}`` (a fraction value in (0, 1]).
    """
    if isinstance(text, Budget):
        return text
    if isinstance(text, Mapping):
        return _parse_explicit(text)
    if isinstance(text, bool):
        raise _budget_error(str(text), "not a budget")
    if isinstance(text, int):
        text = str(text)
    elif isinstance(text, float):
        if not math.isfinite(text):
            raise _budget_error(str(text), "must be finite")
        text = format(Decimal(repr(text)), "f")  # 1e-05 -> "0.00001"; 1.0 stays a decimal
    if not isinstance(text, str):
        raise _budget_error(repr(text), "not a budget")
    s = text.strip()
    if s.startswith("-"):
        raise _budget_error(text, "budget must be > 0")
    if _COUNT_RE.match(s):
        return _count(text, int(s))
    m = _PCT_RE.match(s)
    if m:
        return _fraction(text, Decimal(m.group(1)) / 100, s)
    if _FRACTION_RE.match(s):
        f = Decimal(s)
        if f >= 1:
            raise _budget_error(text, f"a decimal budget is a fraction of the pool and must be below 1 "
                                      f"({_WHOLE_POOL_HINT})")
        return _fraction(text, f, s)
    m = _AGENTS_RE.match(s)
    if m:
        return _agents(text, int(m.group(1)))
    m = _BYTES_RE.match(s)
    if m:
        unit = m.group(2).lower()
        if unit not in _UNITS:
            raise _budget_error(text, f"unknown size unit {m.group(2)!r}")
        return _bytes(text, int(Decimal(m.group(1)) * _UNITS[unit]), s)
    raise _budget_error(text, f"not a budget: {BUDGET_RULE}")


def _count(text: str, n: int) -> Budget:
    if n <= 0:
        raise _budget_error(text, "budget must be > 0")
    return Budget("count", n, str(n))


def _fraction(text: str, f: Decimal, shown: str) -> Budget:
    if f <= 0:
        raise _budget_error(text, "budget must be > 0")
    if f > 1:
        raise _budget_error(text, "a fraction budget must be at most 1 (the whole pool)")
    return Budget("fraction", f, shown)


def _bytes(text: str, b: int, shown: str) -> Budget:
    if b <= 0:
        raise _budget_error(text, "budget must be > 0")
    return Budget("bytes", b, shown)


def _agents(text: str, n: int) -> Budget:
    if n <= 0:
        raise _budget_error(text, "budget must be > 0")
    return Budget("agents", n, f"{n} agents")


def _parse_explicit(spec: Mapping) -> Budget:
    """``{"kind", "value"}``: the value read as that kind only."""
    shown = json.dumps(dict(spec), sort_keys=True, default=str)
    if set(spec) != {"kind", "value"}:
        raise _budget_error(shown, "an explicit budget has exactly the keys kind and value")
    kind, value = spec["kind"], spec["value"]
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise _budget_error(shown, "value must be a number or a string")
    text = value.strip() if isinstance(value, str) else value
    if kind == "count":
        return _count(shown, _whole(text, shown, "a count is a whole number of scenarios"))
    if kind == "fraction":
        if isinstance(text, float) and not math.isfinite(text):
            raise _budget_error(shown, "must be finite")
        try:
            f = Decimal(repr(text) if isinstance(text, float) else str(text))
        except InvalidOperation:
            raise _budget_error(shown, "a fraction is a number in (0, 1]") from None
        if not f.is_finite():
            raise _budget_error(shown, "must be finite")
        return _fraction(shown, f, shown)
    if kind == "bytes":
        if isinstance(text, int):
            return _bytes(shown, text, shown)
        b = parse_budget(text) if isinstance(text, str) and _BYTES_RE.match(text) else None
        if b is None:
            raise _budget_error(shown, "bytes are a whole number or a size such as 200MB")
        return b
    if kind == "agents":
        return _agents(shown, _whole(text, shown, "agents are a whole number of scored agents"))
    raise _budget_error(shown, "kind must be count, fraction, bytes or agents")


def _whole(value: int | float | str, shown: str, problem: str) -> int:
    """An explicit budget's whole-number value (an integral float counts), else ``problem``."""
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if not (isinstance(value, int) or (isinstance(value, str) and _COUNT_RE.match(value))):
        raise _budget_error(shown, problem)
    return int(value)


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

    def write_ids(self, path: str | Path) -> Path:
        """The ordered ids in the format of ``path``'s extension: ``.parquet`` (one ``scenario_id``
        column, :meth:`write_parquet_ids`), ``.txt`` (one id a line) or ``.json`` (a list); every one
        is what ``train --subset`` reads. (A full training manifest: :mod:`curator.selection_export`.)"""
        path = check_ids_path(path)
        suffix = path.suffix.lower()
        if suffix == ".parquet":
            return self.write_parquet_ids(path)
        text = ("".join(f"{i}\n" for i in self.scenario_ids) if suffix == ".txt"
                else json.dumps(self.scenario_ids) + "\n")
        atomic_write_bytes(path, text.encode())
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


IDS_SUFFIXES = (".parquet", ".txt", ".json")


def check_ids_path(path: str | Path) -> Path:
    """``path`` when its extension is one :meth:`Manifest.write_ids` writes, else a ValueRangeError."""
    path = Path(path)
    if path.suffix.lower() not in IDS_SUFFIXES:
        raise ValueRangeError(path, f"--ids-out needs a .parquet, .txt or .json file, not "
                                    f"{path.suffix or '(no extension)'!r} (for a CSV/JSONL training manifest use "
                                    f"--export)", "ids_out")
    return path


def _manifest_ids(path: Path) -> list[str]:
    """The ``scenario_id`` column of an exported training manifest (CSV with a header, or JSONL)."""
    if path.suffix.lower() == ".csv":
        import pyarrow.csv as pacsv

        try:
            t = pacsv.read_csv(path, convert_options=pacsv.ConvertOptions(column_types={"scenario_id": pa.string()}))
        except (pa.ArrowException, OSError) as e:
            raise CorruptFileError(path, f"not a CSV manifest ({e})") from None
        if "scenario_id" not in t.column_names:
            raise SchemaError(path, "CSV manifest has no scenario_id column", "scenario_id")
        return [str(x) for x in t.column("scenario_id").to_pylist()]
    ids = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                ids.append(str(json.loads(line)["scenario_id"]))
            except (ValueError, KeyError, TypeError) as e:
                raise SchemaError(path, f"line {i}: not a manifest row with a scenario_id ({e})", "scenario_id") from None
    return ids


def read_subset_ids(path: str | Path) -> list[str]:
    """Scenario ids for ``train --subset``: a ``write_parquet_ids`` file or an exported training
    manifest (Parquet, CSV or JSONL: its ``scenario_id`` column), a manifest JSON (hash checked), a
    JSON list (or an object with ``selected_ids`` / ``ids`` / ``scenario_ids``), or text with one id
    per line."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "subset file does not exist")
    if path.suffix.lower() in (".csv", ".jsonl", ".ndjson"):
        return _manifest_ids(path)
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
