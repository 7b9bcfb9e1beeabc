"""Data commands: ``generate`` a synthetic corpus, ``ingest`` real data, ``inspect`` shards."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from curator.cli.app import app
from curator.cli.output import print_json, progress_bar
from storage.shards.rejects import REJECTS_NAME


def _print_summary(man, out: Path, t0: float, extra: dict | None = None) -> None:
    summary = man.to_dict()["totals"] | (extra or {})
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    summary["out"] = str(out)
    print_json(summary)


@app.command()
def generate(
    out: Path = typer.Option(..., "--out", help="Corpus directory to write."),
    scenarios: int = typer.Option(2000, "--scenarios", help="Number of scenarios."),
    shards: int = typer.Option(4, "--shards", help="Number of shards."),
    seed: int = typer.Option(0, "--seed", help="Seed; same seed and sizes give byte-identical shards."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Processes (default: min(2, shards))."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output directory."),
) -> None:
    """Generate the synthetic long-tail driving corpus (Argoverse-2 style, 50+60 steps at 10 Hz)."""
    from curator.corpus import generate_corpus

    t0 = time.perf_counter()
    bar, update = progress_bar(scenarios, "generate")
    with bar:
        man = generate_corpus(out, scenarios, shards, seed, workers=workers, force=force, progress=update)
    _print_summary(man, out, t0)


@app.command()
def ingest(
    fmt: str = typer.Option(..., "--format", help="Source format: av2 or eth-ucy."),
    src: Path = typer.Option(..., "--src", help="Argoverse 2 split folder, or ETH/UCY folder/file."),
    out: Path = typer.Option(..., "--out", help="Corpus directory to write."),
    shard_size: int = typer.Option(1000, "--shard-size", help="Scenarios per shard."),
    workers: int = typer.Option(2, "--workers", help="Parser processes (av2)."),
    min_agents: int = typer.Option(1, "--min-agents",
                                   help="ETH/UCY: drop windows with fewer fully present agents (2 = Social-GAN)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output directory."),
    stride: int = typer.Option(1, "--stride", help="ETH/UCY: steps between window starts (1 = Social-GAN; "
                                                   "20 = windows that share no frame)."),
    strict: bool = typer.Option(False, "--strict", help="Refuse the whole corpus on the first bad scenario "
                                                        "(default: quarantine it into OUT/rejects.jsonl)."),
) -> None:
    """Convert real data (Argoverse 2 or ETH/UCY) to curator shards.

    A bad scenario (unreadable or truncated Parquet, missing column, NaN positions, ...) is skipped and
    named with its file, track and reason in OUT/rejects.jsonl; a track whose object_type flickers
    between frames gets its majority type (OUT/repairs.jsonl). The summary counts both, and the
    scenarios without a map."""
    from curator.corpus import ingest_corpus

    t0 = time.perf_counter()
    bar, update = progress_bar(0, f"ingest {fmt}")
    with bar:
        man = ingest_corpus(fmt, src, out, shard_size=shard_size, workers=workers, min_agents=min_agents,
                            force=force, progress=update, stride=stride, strict=strict)
    counts = {k: man.extra["ingest"][k] for k in ("rejects", "flicker_repairs", "without_map")
              if k in man.extra["ingest"]}
    if counts.get("rejects"):
        typer.echo(f"warning: {counts['rejects']} scenario(s)/file(s) rejected, see {out / REJECTS_NAME}", err=True)
    _print_summary(man, out, t0, counts)


@app.command()
def inspect(path: Path = typer.Argument(..., help="A shard (*.tracks.parquet) or a corpus directory.")) -> None:
    """Print a JSON summary of a shard or corpus (scenarios, agents, steps, bytes, behaviour mix)."""
    from curator.corpus import inspect_path

    print_json(inspect_path(path))
