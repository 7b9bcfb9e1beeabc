"""What the commands print: JSON on stdout, progress bars on stderr."""

from __future__ import annotations

import json
import sys

import typer


def print_json(obj) -> None:
    typer.echo(json.dumps(obj, indent=2, sort_keys=False, default=str))


def progress_bar(total: int, desc: str):
    """A tqdm bar on stderr and an ``update(done)`` callback that moves it to ``done`` items."""
    from tqdm import tqdm  # here: only the long-running data commands show one

    bar = tqdm(total=total, desc=desc, unit="scn", file=sys.stderr, dynamic_ncols=True)

    def update(done: int) -> None:
        bar.update(done - bar.n)

    return bar, update
