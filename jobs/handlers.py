"""What each job kind does: a thin adapter from a typed payload (:mod:`jobs.payloads`) to a pipeline call.

Every handler is resumable: what it has finished is recorded in the job's checkpoint (scoring run id)
or in its work directory (the training run's ``last.pt``), so an attempt after a crash continues where
the last one stopped. Each handler parses its payload with :func:`jobs.payloads.parse` (a payload that
does not fit: ValueRangeError naming the field) and returns a JSON-able result.
"""

from __future__ import annotations

import time
from pathlib import Path

from curator.score import register_model, score
from curator.train import TrainConfig, train
from jobs.context import Handler, JobContext
from jobs.payloads import (
    CurationRoundPayload,
    EvaluatePayload,
    ImportanceSamplingPayload,
    RetrainPayload,
    ScorePayload,
    TrainPayload,
    check_data_path,
    parse,
)
from storage.catalogue import resolve_roots
from storage.errors import Cancelled, DataError, ValueRangeError


def _shards(ctx: JobContext, shard_ids: list[int] | None) -> list:
    if shard_ids:
        return [ctx.catalogue.get_shard(int(i)) for i in shard_ids]
    out = list(ctx.catalogue.iter_shards(state="active"))
    if not out:
        raise DataError(None, "no shards registered: register data first (POST /v1/shards)", "shard_ids")
    return out


def _data_path(ctx: JobContext, raw: str, field: str = "data") -> Path:
    """A corpus path of the payload, which must lie inside the catalogue's data roots."""
    return check_data_path(raw, resolve_roots(ctx.catalogue.data_roots), field)


def _scoring_run_id(ctx: JobContext, p: ScorePayload) -> int:
    """The run this job scores: the one it started before a crash, the payload's, or a new one."""
    run_id = ctx.checkpoint.get("run_id") or p.run_id
    if run_id is not None:
        return int(run_id)
    cat = ctx.catalogue
    if p.model_id is not None:
        model = cat.get_model(p.model_id)
    else:
        prod = cat.list_models(stage="production", limit=1)
        if not prod:
            raise ValueRangeError(None, "no model_id and no production model to score with", "model_id")
        model = prod[0]
    return cat.create_scoring_run(model.id, [s.id for s in _shards(ctx, p.shard_ids)]).id


def score_job(ctx: JobContext) -> dict:
    p = parse(ScorePayload, ctx.job.payload)
    cat = ctx.catalogue
    executor = None  # the engine is known before anything is created
    if p.engine == "ray":
        from curator.score_ray import RayExecutor

        executor = RayExecutor(address=p.ray_address, num_actors=p.ray_actors)
    run_id = _scoring_run_id(ctx, p)
    ctx.progress(ctx.job.progress, f"scoring run {run_id}", checkpoint={"run_id": run_id})
    shards = cat.get_run(run_id).shards
    sizes = {rs.shard_id: cat.get_shard(rs.shard_id).scenario_count for rs in shards}
    total = max(sum(sizes.values()), 1)
    already = sum(sizes[rs.shard_id] for rs in shards if rs.status == "done")  # a resumed run keeps its progress

    def on_progress(sp) -> None:
        ctx.progress(0.99 * (already + sp.scenarios) / total,
                     f"run {run_id}: {sp.shards_done}/{sp.shards_total} shards ({sp.message})")

    rec = score(cat, run_id=run_id, scores_root=ctx.scores_root, batch_size=p.batch_size, progress=False,
                on_progress=on_progress, should_cancel=ctx.should_cancel, executor=executor)
    Cancelled.if_still_running(rec, f"scoring run {run_id} interrupted")
    ctx.log(f"scoring run {rec.id}: {rec.status}, {rec.rows} rows, {rec.shards_failed} shards failed")
    return {"scoring_run_id": rec.id, "rows": rec.rows, "shards_done": rec.shards_done,
            "shards_failed": rec.shards_failed, "status": rec.status}


def _selected_scenarios(ctx: JobContext, selection_ids: list[int]) -> list[str] | None:
    """The union of the selections' scenario ids (None: no selection, train on everything)."""
    if not selection_ids:
        return None
    ids: set[str] = set()
    for sid in selection_ids:
        ids.update(ctx.catalogue.get_selection(sid, include_ids=True).scenario_ids or [])
    return sorted(ids)


def train_job(ctx: JobContext) -> dict:
    p = parse(RetrainPayload if ctx.job.kind == "retrain" else TrainPayload, ctx.job.payload)
    cat = ctx.catalogue
    cfg = TrainConfig(**p.train_config_fields())
    init = Path(cat.get_model(p.init_model_id).uri) if p.init_model_id is not None else None
    sel_ids = list(p.selection_ids or [])
    subset = _selected_scenarios(ctx, sel_ids)
    data = [s.path for s in _shards(ctx, p.shard_ids)]
    out = ctx.work_dir / "run"
    resume = (out / "last.pt").exists()
    if resume:
        ctx.log(f"resuming from {out / 'last.pt'}")

    def on_epoch(row: dict) -> None:
        msg = f"epoch {row['epoch'] + 1}/{cfg.epochs} loss {row.get('train_loss', float('nan')):.3f}"
        if "val_minFDE" in row:
            msg += f" val minFDE {row['val_minFDE']:.3f}"
        ctx.log(msg)
        ctx.progress(0.98 * (row["epoch"] + 1) / max(cfg.epochs, 1), msg, checkpoint={"epoch": row["epoch"]})
        ctx.check_cancel()

    last_beat = [0.0]

    def on_batch(done: int, total: int) -> None:  # progress between epochs, at most every 2 s
        if time.monotonic() - last_beat[0] < 2.0:
            return
        last_beat[0] = time.monotonic()
        ctx.progress(0.98 * min(done / max(total, 1), 1.0), f"batch {done} of at most {total}")
        ctx.check_cancel()  # the next attempt resumes from the last finished epoch (last.pt)

    res = train(data, out, head=p.head, config=cfg, model_overrides=p.model or None, init=init, subset=subset,
                resume=resume, progress=False, on_epoch=on_epoch, on_batch=on_batch)
    model = register_model(cat, res.model_path, parent_id=p.init_model_id,
                           training_selection_id=sel_ids[0] if sel_ids else None)
    return {"model_id": model.id, "run_dir": str(res.run_dir), "best": res.best, "num_train": res.num_train}


def evaluate_job(ctx: JobContext) -> dict:
    from curator.evaluate import evaluate

    p = parse(EvaluatePayload, ctx.job.payload)
    data = _data_path(ctx, p.data)
    models = [Path(ctx.catalogue.get_model(i).uri) for i in p.model_ids]
    ctx.progress(0.05, f"evaluating {len(models)} models on {data}")
    report = evaluate(data, models, list(p.baselines), None, ctx.work_dir / "report", mc_passes=p.mc_passes,
                      seed=p.seed, progress=False)
    return {"report_dir": str(ctx.work_dir / "report"),
            "rows": [{k: r.get(k) for k in ("name", "method", "minADE", "minFDE", "wADE", "MR")}
                     for r in report["rows"]]}


def importance_sampling_job(ctx: JobContext) -> dict:
    from curator.experiment import run_importance_sampling

    p = parse(ImportanceSamplingPayload, ctx.job.payload)
    for field, path in p.corpus_paths():
        _data_path(ctx, path, field)  # every corpus the experiment reads must be inside the data roots
    out = ctx.work_dir / "experiment"
    results = run_importance_sampling(p.config(), out, catalogue_url=ctx.catalogue.url, scores_root=ctx.scores_root,
                                      data_roots=ctx.catalogue.data_roots,
                                      on_progress=lambda f, m: ctx.progress(0.99 * f, m),
                                      should_cancel=ctx.should_cancel)
    return {"report_dir": str(out), "summary": results.get("summary", {})}


def curation_round_job(ctx: JobContext) -> dict:
    from curator.policy import round_job

    p = parse(CurationRoundPayload, ctx.job.payload)
    state = ctx.checkpoint.get("round_state") or {}
    return round_job(ctx.catalogue, p.round_id, ctx.scores_root, ctx.work_dir, state,
                     save_state=lambda st: ctx.progress(None, None, checkpoint={"round_state": st}),
                     on_progress=lambda f, m: ctx.progress(f, m), should_cancel=ctx.should_cancel)


HANDLERS: dict[str, Handler] = {
    "score": score_job,
    "train": train_job,
    "retrain": train_job,
    "evaluate": evaluate_job,
    "importance-sampling": importance_sampling_job,
    "curation-round": curation_round_job,
}


def embedding_job(ctx: JobContext) -> dict:
    """A 2-D projection of a scoring run's latent vectors, cached beside its score files (issue 20)."""
    from curator.views.embeddings import compute_embedding
    from jobs.payloads import EmbeddingPayload
    from storage.scores import ScoreStore

    p = parse(EmbeddingPayload, ctx.job.payload)
    ctx.catalogue.get_run(p.run_id)  # NotFoundError when the run is gone
    sources = {s.id: s.source for s in ctx.catalogue.iter_shards()}
    with ScoreStore(ctx.scores_root) as store:
        snap = store.snapshot(p.run_id)
        ctx.progress(0.05, f"loading the {p.level} vectors of run {p.run_id}")
        res = compute_embedding(store, snap, ctx.scores_root, p.method, p.level, p.seed, p.max_points,
                                shard_sources=sources, on_progress=lambda f, m: ctx.progress(f, m))
    ctx.log(f"embedding of run {p.run_id}: {res['method']} over {res['count']} of {res['total']} {p.level} points")
    return res


HANDLERS["embedding"] = embedding_job
