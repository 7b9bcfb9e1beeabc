"""Training on several processes (PyTorch DDP over gloo) and deep ensembles, on top of
:func:`curator.train.train`.

:func:`curator.train.train` itself notices when it runs as one rank of a process group
(:func:`_dist_rank_world`) and averages its logged losses over the ranks (:func:`_all_reduce_mean`);
this module starts such groups (:func:`train_distributed`, or a launcher via
:func:`init_from_launcher_env`). The names are re-exported by :mod:`curator.train`.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from model.device import flush_denormals
from storage.errors import DataError
from storage.shards import atomic_write_json

if TYPE_CHECKING:
    from curator.train import TrainConfig, TrainResult


def _dist_rank_world() -> tuple[int, int]:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _all_reduce_mean(sums: dict[str, float]) -> dict[str, float]:
    import torch.distributed as dist

    keys = sorted(sums)
    t = torch.tensor([sums[k] for k in keys], dtype=torch.float64)
    dist.all_reduce(t)
    t /= dist.get_world_size()
    return dict(zip(keys, t.tolist()))


def init_from_launcher_env() -> bool:
    """Join the process group a launcher described in the environment (``torchrun`` sets RANK,
    WORLD_SIZE, MASTER_ADDR, MASTER_PORT); True when this process is one rank of several."""
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return dist.is_initialized()
    dist.init_process_group("gloo")
    return True


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_rank(rank: int, world: int, port: int, threads: int, args: tuple, kwargs: dict) -> None:
    import torch.distributed as dist

    from curator.train import train

    flush_denormals()  # before the intra-op threads exist (they inherit it)
    torch.set_num_threads(threads)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        train(*args, **kwargs)
    finally:
        dist.destroy_process_group()


def train_distributed(world_size: int, data: Path | list[Path], out: Path, threads_per_rank: int = 1,
                      **kwargs) -> TrainResult:
    """:func:`train` on ``world_size`` processes of this machine (PyTorch DDP over gloo, loopback).

    The checkpoints are the ones a single-process run writes (rank 0 writes them). For several
    machines, run the same ``train`` under ``torchrun`` (it sets up the process group) or Ray Train's
    TorchTrainer; nothing here is specific to one host but the loopback rendezvous. ``on_epoch`` and
    in-memory ``train_items`` are not available across processes: pass corpus paths.
    """
    import torch.multiprocessing as tmp

    from curator.train import TrainConfig, train

    if world_size < 1:
        raise DataError(None, "world_size must be >= 1", "world_size")
    if kwargs.get("on_epoch") or kwargs.get("train_items") is not None:
        raise DataError(None, "distributed training takes corpus paths, not in-memory items or callbacks")
    if world_size == 1:
        return train(data, out, **kwargs)
    kwargs = {**kwargs, "progress": kwargs.get("progress", False)}
    cfg = kwargs.get("config") or TrainConfig()
    kwargs["config"] = TrainConfig(**{**cfg.to_dict(), "threads": threads_per_rank})
    tmp.start_processes(_ddp_rank, args=(world_size, _free_port(), threads_per_rank, (data, out), kwargs),
                        nprocs=world_size, join=True, start_method="spawn")
    return _result_from_run_dir(Path(out))


def _result_from_run_dir(out: Path) -> TrainResult:
    from curator.train import TrainResult

    hist = json.loads((out / "history.json").read_text()) if (out / "history.json").exists() else {}
    conf = json.loads((out / "config.json").read_text())
    return TrainResult(run_dir=out, model_path=out / "model.pt", history=hist.get("history", []),
                       best=hist.get("best", {}), num_train=conf["num_train"], num_val=conf["num_val"],
                       parameters=conf["parameters"])


def train_ensemble(n: int, data, out: Path, head: str = "evidential", config: TrainConfig | None = None,
                   **kw) -> TrainResult:
    """N independently seeded members in ``out/member-<i>/``, plus ``out/ensemble.json``."""
    from curator.train import TrainConfig, TrainResult, train

    cfg = config or TrainConfig()
    members, results = [], []
    for i in range(n):
        mcfg = TrainConfig(**{**cfg.to_dict(), "seed": cfg.seed + 1000 * i})
        r = train(data, Path(out) / f"member-{i}", head=head, config=mcfg, **kw)
        members.append(r.model_path)
        results.append(r)
    atomic_write_json(Path(out) / "ensemble.json", {
        "kind": "deep-ensemble", "head": head, "members": [str(p.relative_to(out)) for p in members],
        "seeds": [cfg.seed + 1000 * i for i in range(n)]})
    first = results[0]
    return TrainResult(run_dir=Path(out), model_path=Path(out) / "ensemble.json", history=first.history,
                       best=first.best, num_train=first.num_train, num_val=first.num_val,
                       parameters=sum(r.parameters for r in results), members=members)


__all__ = ["train_distributed", "train_ensemble", "init_from_launcher_env"]
