"""``--server``: the client for the commands that can go over HTTP, and its error handling."""

from __future__ import annotations

import typer

from curator.cli import wiring
from curator.cli.app import settings_of
from curator.cli.errors import API_PROBLEM_EXIT, fail


def remote(ctx: typer.Context):
    """A :class:`curator.client.CuratorClient` when ``--server`` / ``$CURATOR_SERVER`` is set, else None."""
    return wiring.api_client(settings_of(ctx))


SERVER_UNREACHABLE_EXIT = 1


def api_call(fn, *args, **kw):
    """Run a client call; an API error prints its problem detail and exits 2 (like bad input); a
    server that cannot be reached (not started yet, wrong address, dropped connection) is one line
    and exit 1, not a traceback."""
    import httpx

    from curator.client import CuratorAPIError  # here: httpx loads only for --server

    try:
        return fn(*args, **kw)
    except CuratorAPIError as e:
        fail(e, API_PROBLEM_EXIT)
    except httpx.TransportError as e:
        fail(f"cannot reach the server ({type(e).__name__}: {e}); is `curator serve` running at --server "
             "/ CURATOR_SERVER?", SERVER_UNREACHABLE_EXIT)
