"""The ``curator`` command line: the composition root, and the only code that imports every layer.

Thin: parse arguments, build what a command needs from the settings (:mod:`curator.cli.wiring`),
call the pipeline, print. One module per command group:

=============================  ==============================================================
:mod:`~curator.cli.app`        the root Typer app; the global options become one ``Settings``
:mod:`~curator.cli.data`       ``generate``, ``ingest``, ``inspect``
:mod:`~curator.cli.modelling`  ``train``, ``predict``, ``evaluate``
:mod:`~curator.cli.reference`  ``reference list|train|ship|refit-novelty``: the shipped reference models
:mod:`~curator.cli.catalogue`  ``shards add|list``, ``score``, ``select``, ``report``
:mod:`~curator.cli.experiment` ``experiment importance-sampling``, ``demo``
:mod:`~curator.cli.service`    ``serve``, ``worker``, ``scheduler``, ``jobs list|show|cancel``
:mod:`~curator.cli.admin`      ``policy``, ``models``, ``retention``, ``keys``
:mod:`~curator.cli.wiring`     catalogue, score store, queue, worker, scheduler, executor, app
:mod:`~curator.cli.errors`     errors -> one line on stderr and an exit code (bad input: 2)
=============================  ==============================================================

Commands import the pipeline inside their bodies so that ``curator --help`` and the light commands
start without loading torch, SQLAlchemy or FastAPI.
"""

from __future__ import annotations

from curator.cli.app import OWNS_PROCESS, app

# the command modules register their commands on `app` when imported: this order is the --help order
# isort: off
from curator.cli import data, modelling, reference, catalogue, experiment, service, admin  # noqa: F401,E402
# isort: on
from curator.cli.errors import run_app  # noqa: E402


def main() -> None:
    """The console script ``curator``."""
    run_app(app, obj=OWNS_PROCESS)


__all__ = ["app", "main"]
