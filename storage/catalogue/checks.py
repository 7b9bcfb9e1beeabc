"""Argument checks shared by the catalogue's methods: bad input is refused before it reaches SQL."""

from __future__ import annotations

import json
import numbers
from collections.abc import Sequence
from typing import Any

from storage.errors import ValueRangeError

MAX_PAGE = 10_000


def record_id(value: Any, name: str) -> int:
    """Record ids are positive integers (a string of digits is accepted); anything else is refused."""
    if isinstance(value, str) and value.isascii() and value.isdigit():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 1 <= int(value) <= 2**63 - 1:
        raise ValueRangeError(name, f"{name}={str(value)[:40]!r} is not a record id (a positive integer)", name)
    return int(value)


def check_choice(value: str, choices: Sequence[str], name: str) -> None:
    if value not in choices:
        raise ValueRangeError("catalogue", f"{name}={value!r} is not one of {', '.join(choices)}", name)


def check_limit(limit: int) -> int:
    """A page size in 1..10000."""
    if not isinstance(limit, int) or not 1 <= limit <= MAX_PAGE:
        raise ValueRangeError("catalogue", f"limit={limit!r} must be an integer in 1..{MAX_PAGE}", "limit")
    return limit


def json_value(obj: Any, name: str) -> Any:
    """``obj`` as plain JSON data (a deep copy), refusing NaN and what JSON cannot hold."""
    try:
        return json.loads(json.dumps(obj, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueRangeError("catalogue", f"{name} is not JSON-serialisable ({e})", name) from None
