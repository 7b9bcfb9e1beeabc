"""What each job kind does: a thin adapter from a JSON payload to a pipeline call.

Every handler is resumable: what it has finished is recorded in the job's checkpoint (scoring run id)
or in its work directory (the training run's ``last.pt``), so an attempt after a crash continues where
the last one stopped. Payload schemas (the API validates them with pydantic first):

``score``      ``{"run_id": int}`` (a queued scoring run) or ``{"model_id": int | null (production),
               "shard_ids": [int] | null}``;
               optional ``batch_size``, ``engine`` (``local`` | ``ray``), ``ray_address``, ``ray_actors``.
               Result: ``{"scoring_run_id", "rows", "shards_done", "shards_failed"}``.
``train`` / ``retrain``
               ``{"head": "evidential", "shard_ids": [int] | null, "init_model_id": int | null,
               "selection_ids": [int] | null, "epochs", "batch_size", "lr", "seed", "model": {...}}``.
               ``retrain`` is ``train`` that starts from ``init_model_id`` and trains on the scenarios of
               ``selection_ids`` (their union). Result: ``{"model_id", "run_dir", "best"}``.
``evaluate``   ``{"data": path, "model_ids": [int], "baselines": [str], "mc_passes": 5}``.
               Result: ``{"report_dir", "rows": [...]}``.
``importance-sampling``
               :class:`curator.experiment.ExperimentConfig` as a dict. Result: ``{"report_dir", ...}``.
``curation-round``
               ``{"round_id": int}`` (made by the policy scheduler). Result: the round report.
"""

from __future__ import annotations

from pathlib import Path

from curator.score import Cancelled, register_model, score
from curator.train import TrainConfig, train
from jobs.worker import JobContext
from storage.catalogue import inside_roots, resolve_roots
from storage.errors import DataError, ValueRangeError

TRAIN_KEYS = ("epochs", "batch_size", "lr", "weight_decay", "patience", "seed", "val_fraction")


def _shards(ctx: JobContext, shard_ids) -> list:
    if shard_ids:
        return [ctx.catalogue.get_shard(int(i)) for i in shard_ids]
    out = list(ctx.catalogue.iter_shards(state="active"))
    if not out:
        raise DataError(None, "no shards registered: register data first (POST /v1/shards)", "shard_ids")
    return out


def _data_path(ctx: JobContext, raw: str) -> Path:
    real = Path(raw).expanduser().resolve()
    roots = resolve_roots(ctx.catalogue.data_roots)
    if not inside_roots(real, roots):
        raise DataError(raw, "outside the data roots", "data")
    if not real.exists():
        raise DataError(raw, "no such corpus directory or shard", "data")
    return real


def score_job(ctx: JobContext) -> dict:
    p = ctx.job.payload
    cat = ctx.catalogue
    executor = None  # checked before anything is created
    if p.get("engine", "local") == "ray":
        from jobs.ray_engine import RayExecutor

        executor = RayExecutor(address=p.get("ray_address"), num_actors=p.get("ray_actors"))
    elif p.get("engine", "local") != "local":
        raise ValueRangeError("engine", f"unknown engine {p['engine']!r} (local or ray)", "engine")
    run_id = ctx.checkpoint.get("run_id") or p.get("run_id")
    if run_id is None:
        prod = cat.list_models(stage="production", limit=1)
        if p.get("model_id") is None and not prod:
            raise ValueRangeError("model_id", "no model_id and no production model to score with", "model_id")
        model = cat.get_model(int(p["model_id"])) if p.get("model_id") is not None else prod[0]
        run = cat.create_scoring_run(model.id, [s.id for s in _shards(ctx, p.get("shard_ids"))])
        run_id = run.id
    ctx.progress(ctx.job.progress, f"scoring run {run_id}", checkpoint={"run_id": int(run_id)})
    shards = cat.get_run(run_id).shards
    sizes = {rs.shard_id: cat.get_shard(rs.shard_id).scenario_count for rs in shards}
    total = max(sum(sizes.values()), 1)
    already = sum(sizes[rs.shard_id] for rs in shards if rs.status == "done")  # a resumed run keeps its progress

    def on_progress(sp) -> None:
        ctx.progress(0.99 * (already + sp.scenarios) / total,
                     f"run {run_id}: {sp.shards_done}/{sp.shards_total} shards ({sp.message})")

    rec = score(cat, run_id=int(run_id), scores_root=ctx.scores_root, batch_size=int(p.get("batch_size", 32)),
                progress=False, on_progress=on_progress, should_cancel=ctx.should_cancel, executor=executor)
    if rec.status == "running":  # score() returns a still-running run when it was cancelled
        raise Cancelled(f"scoring run {run_id} interrupted")
    ctx.log(f"scoring run {rec.id}: {rec.status}, {rec.rows} rows, {rec.shards_failed} shards failed")
    return {"scoring_run_id": rec.id, "rows": rec.rows, "shards_done": rec.shards_done,
            "shards_failed": rec.shards_failed, "status": rec.status}


def train_job(ctx: JobContext) -> dict:
    p = ctx.job.payload
    cat = ctx.catalogue
    cfg = TrainConfig(**{k: p[k] for k in TRAIN_KEYS if p.get(k) is not None}, threads=p.get("threads"))
    init_id = p.get("init_model_id")
    init = Path(cat.get_model(int(init_id)).uri) if init_id is not None else None
    subset = None
    sel_ids = [int(i) for i in (p.get("selection_ids") or [])]
    if sel_ids:
        ids: set[str] = set()
        for sid in sel_ids:
            ids.update(cat.get_selection(sid, include_ids=True).scenario_ids or [])
        subset = sorted(ids)
    if ctx.job.kind == "retrain" and (init is None or not sel_ids):
        raise ValueRangeError("payload", "a retrain job needs init_model_id and selection_ids", "payload")
    data = [s.path for s in _shards(ctx, p.get("shard_ids"))]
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

    res = train(data, out, head=p.get("head", "evidential"), config=cfg, model_overrides=p.get("model") or None,
                init=init, subset=subset, resume=resume, progress=False, on_epoch=on_epoch)
    model = register_model(cat, res.model_path, parent_id=int(init_id) if init_id is not None else None,
                           training_selection_id=sel_ids[0] if sel_ids else None)
    return {"model_id": model.id, "run_dir": str(res.run_dir), "best": res.best, "num_train": res.num_train}


def evaluate_job(ctx: JobContext) -> dict:
    from curator.evaluate import evaluate

    p = ctx.job.payload
    data = _data_path(ctx, p["data"])
    models = [Path(ctx.catalogue.get_model(int(i)).uri) for i in p["model_ids"]]
    ctx.progress(0.05, f"evaluating {len(models)} models on {data}")
    report = evaluate(data, models, p.get("baselines") or [], None, ctx.work_dir / "report",
                      mc_passes=int(p.get("mc_passes", 5)), seed=int(p.get("seed", 0)), progress=False)
    return {"report_dir": str(ctx.work_dir / "report"),
            "rows": [{k: r.get(k) for k in ("name", "method", "minADE", "minFDE", "wADE", "MR")}
                     for r in report["rows"]]}


def importance_sampling_job(ctx: JobContext) -> dict:
    from curator.experiment import ExperimentConfig, run_importance_sampling

    cfg = ExperimentConfig.from_dict(ctx.job.payload)
    for p in [*cfg.data, *(cfg.val_data or []), *(cfg.test_data or [])]:
        _data_path(ctx, str(p))  # every corpus the experiment reads must be inside the data roots
    out = ctx.work_dir / "experiment"
    results = run_importance_sampling(cfg, out, catalogue_url=ctx.catalogue.url, scores_root=ctx.scores_root,
                                      on_progress=lambda f, m: ctx.progress(0.99 * f, m),
                                      should_cancel=ctx.should_cancel)
    return {"report_dir": str(out), "summary": results.get("summary", {})}


def curation_round_job(ctx: JobContext) -> dict:
    from curator.policy import round_job

    round_id = int(ctx.job.payload["round_id"])
    state = ctx.checkpoint.get("round_state") or {}
    return round_job(ctx.catalogue, round_id, ctx.scores_root, ctx.work_dir, state,
                     save_state=lambda st: ctx.progress(None, None, checkpoint={"round_state": st}),
                     on_progress=lambda f, m: ctx.progress(f, m), should_cancel=ctx.should_cancel)


HANDLERS = {
    "score": score_job,
    "train": train_job,
    "retrain": train_job,
    "evaluate": evaluate_job,
    "importance-sampling": importance_sampling_job,
    "curation-round": curation_round_job,
}
