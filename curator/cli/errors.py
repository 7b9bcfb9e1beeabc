"""The one place the CLI turns errors into one-line messages and exit codes.

An error of curator's tree (:class:`storage.errors.CuratorError`) exits with its class's
``exit_code`` (bad input 2, cancelled 130, anything else of the tree 1); a problem answered by
``--server`` exits 2 like bad input, since the server refused what the caller sent; Ctrl-C exits 130.
Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys
from typing import NoReturn

import typer

from storage.errors import CuratorError

API_PROBLEM_EXIT = 2
INTERRUPTED_EXIT = 130


def fail(message: object, code: int) -> NoReturn:
    """Inside a command: print ``error: message`` on stderr and exit with ``code``."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def run_app(app: typer.Typer, **context: object) -> None:
    """Run ``app`` (``context``: the root click context's settings, e.g. ``obj``); curator's own
    errors end as one line on stderr and their exit code."""
    try:
        app(**context)
    except CuratorError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(INTERRUPTED_EXIT)
