"""The root ``curator`` Typer app and its global options.

The global options become one :class:`curator.settings.Settings` (the environment, with the flags
given here on top), kept as the Typer context's ``obj``; every command reads it with
:func:`settings_of` and hands values down as arguments. Nothing is written back to ``os.environ``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from curator.settings import Settings, setting_fields

app = typer.Typer(
    name="curator",
    help="Uncertainty-driven data curation for trajectory prediction (evidential HiVT).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

_ENV = {f.name: f.metadata["env"] for f in setting_fields()}

# The console script passes this as the root context's `obj`: the process is curator's own, so it may
# set process-wide state (library callers such as tests' CliRunner pass nothing and keep IEEE floats).
OWNS_PROCESS = object()
# Commands that run a model here: their process flushes subnormal floats before any intra-op thread
# exists (model.device.flush_denormals); the others start without importing torch.
RUNS_MODELS = frozenset({"train", "predict", "evaluate", "score", "demo", "serve", "worker", "scheduler",
                         "reference", "experiment", "policy"})


def _help(text: str, setting: str) -> str:
    """``text`` and the setting's variable, as Typer prints an ``envvar`` (the variable is read by
    :meth:`Settings.from_env`, not by Typer, so that there is one reader)."""
    return f"{text} \\[env var: {_ENV[setting]}]"


@app.callback()
def _global(
    ctx: typer.Context,
    catalogue: Optional[str] = typer.Option(None, "--catalogue", help=_help(
        "Catalogue SQLAlchemy URL (default sqlite:///./curator.db).", "catalogue_url")),
    scores: Optional[Path] = typer.Option(None, "--scores", help=_help(
        "Score store root directory (default ./scores).", "scores_root")),
    server: Optional[str] = typer.Option(None, "--server", help=_help(
        "A curator API server (http://host:8000): shards add/list, score, select, train and jobs then go "
        "over HTTP.", "server_url")),
    api_key: Optional[str] = typer.Option(None, "--api-key", help=_help(
        "API key for --server (default $CURATOR_API_KEY).", "api_key")),
) -> None:
    """The settings of this invocation: the environment, overridden by the flags given."""
    if ctx.obj is OWNS_PROCESS and ctx.invoked_subcommand in RUNS_MODELS:
        from model.device import flush_denormals

        flush_denormals()
    ctx.obj = Settings.from_env().replace(catalogue_url=catalogue or None, scores_root=scores or None,
                                          server_url=server or None, api_key=api_key or None)


def command_group(name: str, help: str) -> typer.Typer:
    """A group of sub-commands of the root app: ``curator <name> ...``."""
    group = typer.Typer(help=help, no_args_is_help=True)
    app.add_typer(group, name=name)
    return group


def settings_of(ctx: typer.Context) -> Settings:
    """The settings the global options made (see the module docstring)."""
    return ctx.find_root().obj
