"""The distributed engine: scoring on a Ray cluster with Ray Data.

:class:`RayExecutor` is a drop-in executor for :func:`curator.score.score`: the driver builds one
:class:`curator.score.ShardTask` per pending shard, Ray Data spreads them over an actor pool
(``map_batches`` with ``batch_size=1``: one shard per call, so a shard's score file is written whole by
one actor, atomically, exactly as the local pipeline does), and the outcomes stream back to the driver,
which alone writes the catalogue — shard by shard, so progress, failures and resume behave exactly as
in a local run. Actors ask for one GPU each when the cluster has GPUs, otherwise ``cpus_per_actor`` CPUs;
each loads the model once and keeps it for all the shards it is given.

``address=None`` starts (or joins) a local Ray instance with ``num_cpus`` CPUs; pass
``ray://host:10001`` or ``auto`` to use an existing cluster. Shard and score paths must then be
visible to every node (a shared filesystem or object-store URIs).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict

from curator.score import Cancelled, ShardOutcome, ShardTask, run_shard_task

_FIELDS = tuple(ShardTask.__dataclass_fields__)


class _ShardScorer:
    """A Ray actor: scores the shard tasks it is handed, one batch row at a time."""

    def __init__(self, threads: int, use_gpu: bool):
        import torch

        torch.set_num_threads(max(int(threads), 1))
        self.device = "cuda" if use_gpu and torch.cuda.is_available() else "cpu"
        self._models: dict[str, object] = {}

    def _model(self, uri: str):
        if uri not in self._models:
            from pathlib import Path

            from model.checkpoint import load_model

            lm = load_model(Path(uri))
            if self.device != "cpu":
                lm.model.to(self.device)
            self._models[uri] = lm
        return self._models[uri]

    def __call__(self, batch: dict) -> dict:
        out: dict[str, list] = {k: [] for k in ShardOutcome.__dataclass_fields__}
        out["worker_pid"] = []
        n = len(batch["shard_id"])
        for i in range(n):
            task = ShardTask(**{k: _py(batch[k][i]) for k in _FIELDS})
            res = run_shard_task(task, self._model(task.model_uri))
            for k, v in asdict(res).items():
                out[k].append(v)
            out["worker_pid"].append(os.getpid())
        return out


def _py(v):
    """numpy scalar -> Python (Ray Data hands batches over as numpy arrays)."""
    return v.item() if hasattr(v, "item") else v


class RayExecutor:
    """Runs :class:`ShardTask` s on Ray (see the module docstring)."""

    name = "ray"

    def __init__(self, address: str | None = None, num_actors: int | None = None, cpus_per_actor: float = 1,
                 num_cpus: int | None = None, use_gpu: bool | None = None):
        self.address, self.num_actors, self.cpus_per_actor = address, num_actors, cpus_per_actor
        self.num_cpus, self.use_gpu = num_cpus, use_gpu
        self.worker_pids: set[int] = set()

    def _init(self):
        import ray

        if not ray.is_initialized():
            kw = {"include_dashboard": False, "log_to_driver": False, "ignore_reinit_error": True}
            if self.address:
                ray.init(address=self.address, **kw)
            else:
                ray.init(num_cpus=self.num_cpus or os.cpu_count(), **kw)
        return ray

    def run(self, tasks: Sequence[ShardTask], should_cancel: Callable[[], bool] | None = None,
            on_batch=None) -> Iterator[ShardOutcome]:
        if not tasks:
            return
        ray = self._init()
        import ray.data

        res = ray.cluster_resources()
        gpus = int(res.get("GPU", 0))
        use_gpu = gpus > 0 if self.use_gpu is None else self.use_gpu
        if use_gpu:
            size = self.num_actors or max(gpus, 1)
        else:
            size = self.num_actors or max(int(res.get("CPU", 1) // self.cpus_per_actor), 1)
        size = max(min(size, len(tasks)), 1)
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False
        ds = ray.data.from_items([asdict(t) for t in tasks], override_num_blocks=len(tasks))
        ds = ds.map_batches(
            _ShardScorer, fn_constructor_kwargs={"threads": int(max(self.cpus_per_actor, 1)), "use_gpu": use_gpu},
            batch_size=1, compute=ray.data.ActorPoolStrategy(size=size),
            num_gpus=1 if use_gpu else 0, num_cpus=self.cpus_per_actor)
        for row in ds.iter_rows():
            self.worker_pids.add(int(row["worker_pid"]))
            yield ShardOutcome(int(row["shard_id"]), None if row["rows"] is None else int(row["rows"]),
                               row["path"], row["error"], bool(row["adopted"]),
                               None if row["seconds"] is None else float(row["seconds"]))
            if should_cancel is not None and should_cancel():
                raise Cancelled("cancelled (Ray scoring stops after the shards in flight)")

    @staticmethod
    def shutdown() -> None:
        import ray

        if ray.is_initialized():
            ray.shutdown()
