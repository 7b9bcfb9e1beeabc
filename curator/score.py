"""The scoring pipeline: registered shards -> model -> immutable per-shard score files + catalogue.

One shard at a time (memory is flat in the number of shards): scenarios stream out of the shard,
through the model in batches, into one Parquet score file written atomically; then the catalogue
marks the shard done. A crash between the two is harmless: on resume a shard whose score file
already exists is adopted (its row count read back) rather than scored again, so no row is ever
written twice. A corrupt shard is marked failed with the reason and the run goes on; resuming the
run after the shard is fixed scores only what is missing.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from curator.predict import predict_tables
from curator.settings import scores_root as default_scores_root
from model.checkpoint import LoadedModel, load_model
from storage.catalogue import Catalogue, ModelRecord, RunRecord
from storage.errors import CorruptFileError, DataError, NotFoundError
from storage.scores import ScoreStore, score_path
from storage.shards import ShardReader, sha256_file


class Cancelled(Exception):
    """Raised between batches when the caller's cancel check says stop."""


@dataclass
class ScoreProgress:
    run_id: int
    shards_done: int
    shards_total: int
    scenarios: int
    shard_id: int | None = None
    message: str = ""

    @property
    def fraction(self) -> float:
        return self.shards_done / max(self.shards_total, 1)


def register_model(cat: Catalogue, model_path: Path, parent_id: int | None = None,
                   training_selection_id: int | None = None, stage: str = "candidate") -> ModelRecord:
    """The catalogue row of a checkpoint (registered on first use)."""
    lm = load_model(model_path)
    uri = str(Path(lm.path).resolve())
    found = cat.find_model(uri)
    if found is not None:
        return found
    meta = lm.meta or {}
    return cat.add_model(uri, lm.head, config={"model": lm.model_config.to_dict(),
                                               "train": meta.get("train_config", {}),
                                               "data_hash": meta.get("data_hash")},
                         metrics={"best": meta.get("best", {})}, parent_id=parent_id,
                         training_selection_id=training_selection_id, stage=stage)


def _score_table(table: pa.Table, shard_id: int) -> pa.Table:
    """predict_tables output -> the score-store schema (drop modes, add shard_id)."""
    keep = ["scenario_id", "track_id", "agent_index", "scored", "focal", "behaviour", "u_agent", "u_agent_prob",
            "aleatoric", "epistemic", "u_cls", "mode_probs", "minADE", "minFDE", "wADE", "wFDE", "latent",
            "size_bytes", "source", "agent_type", "rarity"]
    cols = {c: table.column(c) for c in keep if c in table.column_names}
    cols["shard_id"] = pa.array([shard_id] * table.num_rows, pa.int64())
    mp = cols["mode_probs"]
    cols["mode_probs"] = mp.cast(pa.list_(pa.float32()))
    return pa.table(cols)


def score_shard(lm: LoadedModel, shard_path: Path, shard_id: int, batch_size: int = 32,
                should_cancel: Callable[[], bool] | None = None, on_batch: Callable[[int], None] | None = None,
                with_latent: bool = True) -> pa.Table:
    """Score every agent of one shard (all in memory for this one shard only)."""
    reader = ShardReader(shard_path)
    tables = []
    seen = 0

    def scenarios():
        nonlocal seen
        for scn in reader:
            seen += 1
            yield scn

    for t in predict_tables(lm, scenarios(), batch_size=batch_size, include_modes=False, include_latent=with_latent):
        tables.append(_score_table(t, shard_id))
        if on_batch is not None:
            on_batch(seen)
        if should_cancel is not None and should_cancel():
            raise Cancelled(f"cancelled while scoring shard {shard_id}")
    if not tables:
        raise DataError(shard_path, "shard has no agent present at the last observed step")
    return pa.concat_tables(tables)


def score(
    catalogue: Catalogue,
    model_path: Path | None = None,
    shard_ids: Sequence[int] | None = None,
    run_id: int | None = None,
    scores_root: Path | None = None,
    batch_size: int = 32,
    progress: bool = True,
    on_progress: Callable[[ScoreProgress], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    with_latent: bool = True,
) -> RunRecord:
    """Create (or resume, with ``run_id``) a scoring run and score its pending shards.

    Returns the final run record; failed shards are listed in it with their error.
    """
    root = default_scores_root(scores_root)
    store = ScoreStore(root)
    if run_id is None:
        if model_path is None:
            raise DataError(None, "score needs --model (or --run to resume a run)", "model")
        model = register_model(catalogue, model_path)
        if shard_ids is None:
            shard_ids = [s.id for s in _all_shards(catalogue)]
        if not shard_ids:
            raise NotFoundError(catalogue.url if hasattr(catalogue, "url") else None,
                                "no shards registered (curator shards add PATH)")
        run = catalogue.create_scoring_run(model.id, list(shard_ids))
    else:
        run = catalogue.reopen_run(run_id)
        model = catalogue.get_model(run.model_id)
    lm = load_model(model.uri)
    run = catalogue.start_run(run.id)
    pending = [rs.shard_id for rs in run.shards if rs.status == "pending"]
    total = run.shard_count
    done = run.shards_done
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(catalogue.get_shard(i).scenario_count for i in pending), desc=f"score run {run.id}",
                   unit="scn", file=sys.stderr, dynamic_ncols=True)
    scenarios_done = 0
    try:
        for shard_id in pending:
            shard = catalogue.get_shard(shard_id)
            path = score_path(root, run.id, shard_id)
            if path.exists():  # written before a crash, not yet recorded: adopt, never rewrite
                rows = pq.ParquetFile(path).metadata.num_rows
                catalogue.mark_shard_done(run.id, shard_id, rows, str(path))
                done += 1
                if bar is not None:
                    bar.update(shard.scenario_count)
                continue
            base = scenarios_done

            def on_batch(n: int, base=base, shard_id=shard_id) -> None:
                if bar is not None:
                    bar.update(base + n - bar.n)
                if on_progress is not None:
                    on_progress(ScoreProgress(run.id, done, total, base + n, shard_id, f"shard {shard_id}"))

            try:
                if sha256_file(shard.path) != shard.checksum:
                    raise CorruptFileError(shard.path, "checksum differs from the one registered (file changed or "
                                                       "corrupted since `shards add`)")
                table = score_shard(lm, shard.path, shard_id, batch_size, should_cancel, on_batch, with_latent)
                if not table.num_rows:
                    raise DataError(shard.path, "no agents scored")
                info = store.write(run.id, shard_id, table, {"model_id": model.id})
            except DataError as exc:
                catalogue.mark_shard_failed(run.id, shard_id, str(exc))
                scenarios_done += shard.scenario_count
                continue
            catalogue.mark_shard_done(run.id, shard_id, info["rows"], info["path"])
            done += 1
            scenarios_done += shard.scenario_count
            if on_progress is not None:
                on_progress(ScoreProgress(run.id, done, total, scenarios_done, shard_id, f"shard {shard_id} done"))
    except Cancelled:
        if bar is not None:
            bar.close()
        return catalogue.get_run(run.id)  # stays "running": resumable
    if bar is not None:
        bar.close()
    return catalogue.finish_run(run.id)


def _all_shards(cat: Catalogue) -> list:
    out, after = [], None
    while True:
        page = cat.list_shards(limit=1000, after_id=after)
        if not page:
            return out
        out.extend(page)
        after = page[-1].id
