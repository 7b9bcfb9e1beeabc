"""The composition root: builds curator's parts from one :class:`~curator.settings.Settings`.

Every command gets its catalogue, score store, job queue, worker, policy scheduler, scoring executor,
API app and HTTP client here, so each setting reaches the layer that needs it as an argument. This is
the only module (with the command modules of this package) that may import every layer:

    storage -> model -> curator (pipeline) -> jobs -> api        (each imports only layers to its left)

The imports sit inside the builders on purpose: ``curator inspect`` should not load SQLAlchemy,
FastAPI, Ray or torch. ``tests/test_layering.py`` reads function-level imports too.
"""

from __future__ import annotations

from curator.settings import Settings
from storage.errors import ValueRangeError

ENGINES = ("local", "ray")


def catalogue(settings: Settings):
    """The catalogue at ``settings.catalogue_url``, limited to ``settings.data_roots`` (when set)."""
    from storage.catalogue import Catalogue

    roots = list(settings.data_roots) if settings.data_roots else None
    return Catalogue(settings.catalogue_url, data_roots=roots)


def score_store(settings: Settings):
    from storage.scores import ScoreStore

    return ScoreStore(settings.scores_root)


def job_queue(settings: Settings, cat):
    from jobs.queue import JobQueue

    return JobQueue(cat, settings.job_lease_s)


def worker(settings: Settings, cat, concurrency: int = 1, poll_s: float = 0.5):
    """A job worker on ``cat`` (not started)."""
    from jobs.worker import Worker

    return Worker(cat, settings.scores_root, settings.runs_root, concurrency=concurrency, poll_s=poll_s,
                  lease_s=settings.job_lease_s)


def policy_scheduler(settings: Settings, cat):
    """The curation-policy scheduler on ``cat`` (not started)."""
    from jobs.scheduler import PolicyScheduler

    return PolicyScheduler(cat, job_queue(settings, cat))


def scoring_executor(engine: str, address: str | None = None, actors: int | None = None, device: str = "cpu"):
    """The local executor (this process, the model on ``device``) or a Ray executor."""
    if engine not in ENGINES:
        raise ValueRangeError(None, f"unknown engine {engine!r} (local or ray)", "engine")
    if engine == "local":
        from curator.score import LocalExecutor
        from model.device import resolve_device

        resolve_device(device)  # a clear error before the catalogue opens
        return LocalExecutor(device)
    from curator.score_ray import RayExecutor

    return RayExecutor(address=address, num_actors=actors)


def api_app(settings: Settings, workers: int = 1):
    """The REST API on ``settings``, embedding ``workers`` job-worker threads."""
    from api.app import create_app

    return create_app(settings, workers=workers)


def api_client(settings: Settings):
    """A client of ``settings.server_url`` (with ``settings.api_key``), or None when no server is set."""
    if not settings.server_url:
        return None
    from curator.client import CuratorClient

    return CuratorClient(settings.server_url, api_key=settings.api_key)
