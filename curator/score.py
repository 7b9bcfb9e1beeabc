"""The scoring pipeline: registered shards -> model -> immutable per-shard score files + catalogue.

One shard is one task (:class:`ShardTask`; memory is flat in the number of shards), run by an
executor — in this process (:class:`LocalExecutor`) or on a Ray cluster (``curator.score_ray``):
scenarios stream out of the shard,
through the model in batches, into one Parquet score file written atomically; then the catalogue
marks the shard done. A crash between the two is harmless: on resume a shard whose score file
already exists is adopted (its row count read back) rather than scored again, so no row is ever
written twice. A corrupt shard is marked failed with the reason and the run goes on; resuming the
run after the shard is fixed scores only what is missing.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from curator.predict import predict_tables
from curator.settings import Settings
from model.checkpoint import LoadedModel, load_model
from storage.catalogue import Catalogue, ModelRecord, RunRecord
from storage.errors import Cancelled, CorruptFileError, DataError, NotFoundError
from storage.scores import ScoreStore, score_file_rows, score_path
from storage.shards import ShardReader, sha256_file
from storage.uri import from_uri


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
            "aleatoric", "epistemic", "u_cls", "u_top", "novelty",
            "mode_probs", "minADE", "minFDE", "wADE", "wFDE", "latent",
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


@dataclass(frozen=True)
class ShardTask:
    """One unit of scoring work: everything an executor (local loop or a Ray actor) needs, as plain data."""

    run_id: int
    model_id: int
    model_uri: str
    shard_id: int
    shard_uri: str
    checksum: str
    scenario_count: int
    scores_root: str
    batch_size: int = 32
    with_latent: bool = True


@dataclass(frozen=True)
class ShardOutcome:
    shard_id: int
    rows: int | None = None
    path: str | None = None
    error: str | None = None  # a DataError's message: the shard is marked failed, the run goes on
    adopted: bool = False  # the score file existed already (written before a crash)
    seconds: float | None = None  # wall time of scoring this shard (benchmarks, capacity planning)


def run_shard_task(task: ShardTask, lm: LoadedModel | None = None, should_cancel: Callable[[], bool] | None = None,
                   on_batch: Callable[[int], None] | None = None) -> ShardOutcome:
    """Score one shard into its immutable score file; adopt a file that already exists (never rewrite)."""
    path = score_path(Path(task.scores_root), task.run_id, task.shard_id)
    if (adopted_rows := score_file_rows(path)) is not None:  # local or s3:// score root
        return ShardOutcome(task.shard_id, adopted_rows, str(path), adopted=True)
    shard_path = from_uri(task.shard_uri)
    t0 = time.perf_counter()
    try:
        if sha256_file(shard_path) != task.checksum:
            raise CorruptFileError(shard_path, "checksum differs from the one registered (file changed or "
                                               "corrupted since `shards add`)")
        lm = lm or load_model(Path(task.model_uri))
        table = score_shard(lm, shard_path, task.shard_id, task.batch_size, should_cancel, on_batch, task.with_latent)
        if not table.num_rows:
            raise DataError(shard_path, "no agents scored")
        info = ScoreStore(Path(task.scores_root)).write(task.run_id, task.shard_id, table,
                                                        {"model_id": task.model_id})
    except DataError as exc:
        return ShardOutcome(task.shard_id, error=str(exc))
    return ShardOutcome(task.shard_id, info["rows"], info["path"], seconds=time.perf_counter() - t0)


class LocalExecutor:
    """Scores shard tasks one after another in this process (the default engine), with the model
    on ``device`` (``model.device.resolve_device``)."""

    name = "local"

    def __init__(self, device: str | None = None) -> None:
        self.device = device

    def run(self, tasks: Sequence[ShardTask], should_cancel: Callable[[], bool] | None = None,
            on_batch: Callable[[ShardTask, int], None] | None = None) -> Iterator[ShardOutcome]:
        lm = None
        for t in tasks:
            if lm is None and score_file_rows(score_path(Path(t.scores_root), t.run_id, t.shard_id)) is None:
                lm = load_model(Path(t.model_uri), device=self.device)
            yield run_shard_task(t, lm, should_cancel,
                                 None if on_batch is None else (lambda n, t=t: on_batch(t, n)))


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
    executor=None,
) -> RunRecord:
    """Create (or resume, with ``run_id``) a scoring run and score its pending shards.

    ``executor`` runs the per-shard tasks: :class:`LocalExecutor` (default) or a distributed one
    (``curator.score_ray.RayExecutor``); either way this process alone writes the catalogue, one shard
    at a time as outcomes arrive. Returns the final run record; failed shards are listed in it with
    their error. A cancelled run stays ``running`` (resumable).
    """
    root = Path(scores_root) if scores_root else Settings().scores_root  # the CLI and jobs pass theirs
    executor = executor or LocalExecutor()
    run, model = _open_run(catalogue, model_path, shard_ids, run_id)
    load_model(Path(model.uri))  # fail fast (bad checkpoint) before any shard is touched
    run = catalogue.start_run(run.id)
    tasks = _pending_tasks(catalogue, run, model, root, batch_size, with_latent)
    tracker = _RunProgress(run.id, run.shard_count, run.shards_done, on_progress)
    if progress:
        tracker.open_bar(sum(t.scenario_count for t in tasks), f"score run {run.id} ({executor.name})")
    by_id = {t.shard_id: t for t in tasks}
    try:
        for outcome in executor.run(tasks, should_cancel, tracker.on_batch):
            if outcome.error is not None:
                catalogue.mark_shard_failed(run.id, outcome.shard_id, outcome.error)
            else:
                catalogue.mark_shard_done(run.id, outcome.shard_id, outcome.rows, outcome.path)
            tracker.on_outcome(outcome, by_id[outcome.shard_id].scenario_count)
            if should_cancel is not None and should_cancel():
                raise Cancelled(f"cancelled after shard {outcome.shard_id}")
    except Cancelled:
        tracker.close()
        return catalogue.get_run(run.id)  # stays "running": resumable
    tracker.close()
    return catalogue.finish_run(run.id)


def _open_run(catalogue: Catalogue, model_path: Path | None, shard_ids: Sequence[int] | None,
              run_id: int | None) -> tuple[RunRecord, ModelRecord]:
    """A new scoring run (of ``model_path``, or the production model, over ``shard_ids`` or every
    shard), or the reopened run ``run_id``; with its model record."""
    if run_id is None:
        if model_path is None:  # the default: the registry's production model
            prod = catalogue.list_models(stage="production", limit=1)
            if not prod:
                raise DataError(None, "score needs --model (or --run to resume a run): no production model is "
                                      "registered (curator models promote ID --reason ...)", "model")
            model = prod[0]
        else:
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
    return run, model


def _pending_tasks(catalogue: Catalogue, run: RunRecord, model: ModelRecord, root: Path, batch_size: int,
                   with_latent: bool) -> list[ShardTask]:
    """One task per shard of ``run`` still pending, in the run's shard order."""
    tasks = []
    for rs in run.shards:
        if rs.status != "pending":
            continue
        shard = catalogue.get_shard(rs.shard_id)
        tasks.append(ShardTask(run.id, model.id, model.uri, shard.id, shard.uri, shard.checksum, shard.scenario_count,
                               str(root), batch_size, with_latent))
    return tasks


class _RunProgress:
    """A scoring run's progress: shards done, scenarios finished, the tqdm bar and ``on_progress``."""

    def __init__(self, run_id: int, total: int, done: int,
                 on_progress: Callable[[ScoreProgress], None] | None) -> None:
        self.run_id, self.total, self.done, self.on_progress = run_id, total, done, on_progress
        self.finished_scenarios = 0
        self.bar = None

    def open_bar(self, scenarios: int, desc: str) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=scenarios, desc=desc, unit="scn", file=sys.stderr, dynamic_ncols=True)

    def on_batch(self, task: ShardTask, n: int) -> None:
        if self.bar is not None:
            self.bar.update(self.finished_scenarios + n - self.bar.n)
        if self.on_progress is not None:
            self.on_progress(ScoreProgress(self.run_id, self.done, self.total, self.finished_scenarios + n,
                                           task.shard_id, f"shard {task.shard_id}"))

    def on_outcome(self, outcome: ShardOutcome, scenarios: int) -> None:
        if outcome.error is None:
            self.done += 1
        self.finished_scenarios += scenarios
        if self.bar is not None:
            self.bar.update(self.finished_scenarios - self.bar.n)
        if self.on_progress is not None:
            self.on_progress(ScoreProgress(self.run_id, self.done, self.total, self.finished_scenarios,
                                           outcome.shard_id,
                                           f"shard {outcome.shard_id} {'failed' if outcome.error else 'done'}"))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _all_shards(cat: Catalogue) -> list:
    return list(cat.iter_shards(state="active"))
