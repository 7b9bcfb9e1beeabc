"""curator's settings, as the pipeline and the CLI import them.

The object itself is :class:`storage.settings.Settings` — it lives in the bottom layer because
storage needs it too (see that module) — and it is the only reader of the ``CURATOR_*`` variables.
The table of every setting in ``docs/configuration.md`` is generated from its fields:
``python -m curator.settings docs/configuration.md`` rewrites it (a test fails when it is stale).
"""

from __future__ import annotations

import sys
from pathlib import Path

from storage.settings import (
    DEFAULT_CATALOGUE_URL,
    DEFAULT_LEASE_S,
    DEFAULT_MAX_BODY_BYTES,
    Settings,
    env_setting,
    markdown_table,
    setting_fields,
)

TABLE_START = "<!-- settings table: generated from storage/settings.py by `python -m curator.settings` -->"
TABLE_END = "<!-- end of the settings table -->"


def with_table(doc: str) -> str:
    """``doc`` with the text between :data:`TABLE_START` and :data:`TABLE_END` replaced by the table."""
    head, start, rest = doc.partition(TABLE_START)
    _, end, tail = rest.partition(TABLE_END)
    if not start or not end:
        raise ValueError(f"the document has no {TABLE_START!r} ... {TABLE_END!r} block")
    return f"{head}{TABLE_START}\n{markdown_table()}{TABLE_END}{tail}"


__all__ = ["DEFAULT_CATALOGUE_URL", "DEFAULT_LEASE_S", "DEFAULT_MAX_BODY_BYTES", "Settings", "env_setting",
           "markdown_table", "setting_fields", "with_table"]

if __name__ == "__main__":  # python -m curator.settings docs/configuration.md
    doc = Path(sys.argv[1])
    doc.write_text(with_table(doc.read_text()))
