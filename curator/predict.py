"""Inference: scenarios -> per-agent predictions and uncertainties as Arrow tables.

The same row builder is used by ``curator predict`` and (later) by the scoring pipeline, so a
prediction file and a score file describe agents identically.
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from model.checkpoint import LoadedModel, load_model
from model.device import encode_decode
from model.error_regression import pool_latent
from model.features import build_features, collate, to_world
from model.metrics import agent_metrics
from model.uncertainty import compute_uncertainty
from storage.errors import DataError, EmptyInputError
from storage.scenario import Scenario
from storage.shards import ShardReader, iter_corpus, shard_paths


def _chunks(it: Iterable[Scenario], n: int) -> Iterator[list[Scenario]]:
    buf: list[Scenario] = []
    for s in it:
        buf.append(s)
        if len(buf) == n:
            yield buf
            buf = []
    if buf:
        yield buf


def check_horizon(lm: LoadedModel, scn: Scenario, where=None) -> None:
    mc = lm.model_config
    if (scn.num_observed, scn.num_future) != (mc.num_observed, mc.num_future):
        raise DataError(where or scn.shard or scn.scenario_id,
                        f"model {lm.path} expects {mc.num_observed}+{mc.num_future} steps, scenario "
                        f"{scn.scenario_id} has {scn.num_observed}+{scn.num_future}")


def _prefetch(it: Iterator, depth: int = 2) -> Iterator:
    """Run ``it`` (shard reading + feature building, numpy) in a background thread, ``depth`` items
    ahead, so it overlaps with the model's forward pass. Exceptions surface in the caller."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=depth)
    done = object()
    stop = threading.Event()

    def work() -> None:
        try:
            for item in it:
                if stop.is_set():
                    return
                q.put((True, item))
            q.put((True, done))
        except BaseException as exc:  # re-raised in the consumer
            q.put((False, exc))

    t = threading.Thread(target=work, daemon=True, name="curator-prefetch")
    t.start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is done:
                return
            yield item
    finally:
        stop.set()
        while t.is_alive():  # unblock a producer waiting on a full queue
            try:
                q.get_nowait()
            except queue.Empty:
                t.join(0.05)


@torch.no_grad()
def predict_tables(lm: LoadedModel, scenarios: Iterable[Scenario], batch_size: int = 32,
                   include_modes: bool = True, scored_only: bool = False,
                   include_latent: bool = False) -> Iterator[pa.Table]:
    """One Arrow table per batch of scenes: one row per agent present at the last observed step.

    ``include_latent`` adds the agent's local embedding (``latent``, fixed-size list of D floats),
    used by diversity-aware selection, error regression and t-SNE plots. A model with a fitted
    latent density (``lm.novelty``) adds ``novelty`` (-log density; high = unlike the training set).
    """
    model = lm.model
    k = lm.model_config.num_modes

    def prepare(chunk: list[Scenario]):
        for s in chunk:
            check_horizon(lm, s)
        return chunk, collate([build_features(s, lm.feature_config) for s in chunk])

    for chunk, b in _prefetch(map(prepare, _chunks(scenarios, batch_size))):
        local_embed, global_embed, out = encode_decode(model, b)  # on the model's device, back on the CPU
        unc = compute_uncertainty(out)
        present = b.obs_valid[:, -1]
        keep = present & (b.scored if scored_only else torch.ones_like(present))
        idx = torch.nonzero(keep).squeeze(-1)
        if idx.numel() == 0:
            continue
        scn_of = b.batch[idx].numpy()
        agent_idx = b.agent_index[idx].numpy()
        sids = np.asarray(b.scenario_ids, dtype=object)[scn_of]
        track_ids = np.array([chunk[s].track_ids[a] for s, a in zip(scn_of, agent_idx)], dtype=object).astype(str)
        behaviour = np.array([(chunk[s].behaviour[a] if chunk[s].behaviour is not None else "")
                              for s, a in zip(scn_of, agent_idx)], dtype=object).astype(str)
        cols: dict[str, pa.Array] = {
            "scenario_id": pa.array(sids.astype(str)),
            "track_id": pa.array(track_ids),
            "agent_index": pa.array(agent_idx.astype(np.int32)),
            "shard": pa.array([chunk[s].shard for s in scn_of]),
            "size_bytes": pa.array([chunk[s].size_bytes for s in scn_of], pa.int64()),
            "source": pa.array([chunk[s].source for s in scn_of]),
            "rarity": pa.array([chunk[s].rarity for s in scn_of]),
            "scored": pa.array(b.scored[idx].numpy()),
            "focal": pa.array(b.focal[idx].numpy()),
            "agent_type": pa.array(b.agent_type[idx].numpy().astype(np.int8)),
            "behaviour": pa.array(behaviour),
            "u_agent": pa.array(unc.u_agent[idx].numpy().astype(np.float64)),
            "u_agent_prob": pa.array(unc.u_agent_prob[idx].numpy().astype(np.float64)),
            "u_top": pa.array(unc.u_top[idx].numpy().astype(np.float64)),
            "aleatoric": pa.array(unc.aleatoric_mean[idx].numpy().astype(np.float64)),
            "epistemic": pa.array(unc.epistemic_mean[idx].numpy().astype(np.float64)),
            "u_cls": pa.array(unc.u_cls[idx].numpy().astype(np.float64)),
            "mode_probs": pa.FixedSizeListArray.from_arrays(pa.array(out.pi[idx].numpy().astype(np.float32).ravel()), k),
        }
        yv = b.y_valid[idx]
        has_gt = yv.any(-1)
        m = agent_metrics(out.loc[idx], b.y[idx], yv, out.pi[idx])
        for name in ("minADE", "minFDE", "wADE", "wFDE"):
            vals = np.where(has_gt.numpy(), m[name], np.nan)
            cols[name] = pa.array(vals, mask=~has_gt.numpy())
        if lm.novelty is not None:
            pooled = pool_latent(local_embed, global_embed, out.pi)[idx].numpy()
            cols["novelty"] = pa.array(lm.novelty.novelty(pooled).astype(np.float64))
        if include_latent:
            lat = local_embed[idx].numpy().astype(np.float32)
            cols["latent"] = pa.FixedSizeListArray.from_arrays(pa.array(lat.ravel()), lat.shape[1])
        if include_modes:
            world = np.asarray(to_world(out.loc.numpy(), b))[idx.numpy()].astype(np.float32)  # [n, K, T, 2]
            t = world.shape[2]
            cols["modes_world"] = pa.FixedSizeListArray.from_arrays(pa.array(world.ravel()), k * t * 2)
        yield pa.table(cols)


def _counted(scenarios: Iterable[Scenario], on_scenario: Callable[[], None]) -> Iterator[Scenario]:
    for scn in scenarios:
        yield scn
        on_scenario()


def corpus_size(data: Path) -> int:
    """Scenarios in a corpus or shard, from the shard footers (no track is decoded)."""
    return sum(len(ShardReader(p).index) for p in shard_paths(data))


def predict(model_path: Path, data: Path, out_file: Path, batch_size: int = 32, progress: bool = True,
            device: str | None = None) -> dict:
    """``curator predict``: write predictions + uncertainties for every agent of a corpus (Parquet).

    ``progress`` shows a tqdm bar of scenarios on stderr (like ``train``)."""
    lm = load_model(model_path, device=device)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=corpus_size(data), desc="predict", unit="scn", file=sys.stderr, dynamic_ncols=True)
    try:
        return _predict_to(lm, data, out_file, batch_size, (lambda: bar.update(1)) if bar else (lambda: None))
    finally:
        if bar is not None:
            bar.close()


def _predict_to(lm: LoadedModel, data: Path, out_file: Path, batch_size: int,
                on_scenario: Callable[[], None]) -> dict:
    out_file = Path(out_file)
    out_file.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out_file.name}.", suffix=".tmp", dir=out_file.parent)
    os.close(fd)
    rows = 0
    writer = None
    try:
        for table in predict_tables(lm, _counted(iter_corpus(data), on_scenario), batch_size=batch_size):
            if writer is None:
                md = {b"curator.model": str(lm.path).encode(),
                      b"curator.modes_shape": f"K={lm.model_config.num_modes},T={lm.model_config.num_future},2".encode()}
                writer = pq.ParquetWriter(tmp, table.schema.with_metadata(md), compression="zstd")
            writer.write_table(table.replace_schema_metadata(writer.schema.metadata))
            rows += table.num_rows
        if writer is None:
            raise EmptyInputError(data, "no agents to predict")
        writer.close()
        os.replace(tmp, out_file)
    except BaseException:
        if writer is not None:
            writer.close()
        Path(tmp).unlink(missing_ok=True)
        raise
    return {"out": str(out_file), "agents": rows, "model": str(lm.path), "head": lm.head}
