"""The resumable runner: splits, then for every seed the seed split, the Base, the pool (shards in the
catalogue), its scores, the selections, the trainings and the evaluation; then the report.

Every finished step is recorded in ``out/state.json`` (a :class:`curator.steps.StepLog`), keyed
``splits``, ``seed<s>/split``, ``seed<s>/train/base``, ``seed<s>/pool``, ``seed<s>/score``,
``seed<s>/select/<strategy>``, ``seed<s>/train/<row>``, ``seed<s>/eval`` and ``report``. A finished
seed also leaves ``out/seed-<s>/record.json`` (and a copy in the records directory, when one is given):
the report is built from those records alone, so a seed with a record is never run again. A seed in
progress keeps its finished trainings there too (:mod:`.carry`), so a fresh machine resumes it.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from curator.experiment.carry import Carrier, carried_scratch, drop_carried
from curator.experiment.config import ExperimentConfig
from curator.experiment.evaluation import evaluate_models, merge_shares, shares, single_test_corpus
from curator.experiment.investigation import investigate
from curator.experiment.progress import Progress
from curator.experiment.report import write_report
from curator.experiment.results import build_results
from curator.experiment.seed_records import read_record, record_name, write_record
from curator.experiment.splits import budget_key, plan_splits, seed_split, write_subset_corpus
from curator.experiment.training import (TrainingPool, copy_training, history_len, longest_first, run_training,
                                         shared_scratch, task_epochs, training_result, training_task)
from curator.score import Cancelled, register_model, score
from curator.select import Manifest, select
from curator.steps import StepLog, utc_now
from curator.train import load_scene_features
from storage.catalogue import Catalogue
from storage.errors import DataError, EmptyInputError
from storage.scores import ScoreStore
from storage.uri import atomic_write_json, json_safe

STATE_NAME = "state.json"
STATE_VERSION = 1


def open_state(out: Path, cfg: ExperimentConfig) -> StepLog:
    """The step log of the experiment in ``out``; refuses one of another version or configuration."""
    path = out / STATE_NAME
    fp = cfg.fingerprint()
    log = StepLog.in_file(path, {"version": STATE_VERSION, "config": fp}, label="experiment state")
    d = log.record
    if d.get("version") != STATE_VERSION:
        raise DataError(path, f"experiment state version {d.get('version')} != {STATE_VERSION}")
    if d.get("config") != fp:
        old = d.get("config") or {}
        diff = sorted(k for k in set(old) | set(fp) if old.get(k) != fp.get(k))
        raise DataError(path, f"{out} holds an experiment with a different configuration "
                              f"({', '.join(diff)} differ); use another --out or remove it", "config")
    return log


def _seed_units(cfg: ExperimentConfig) -> float:
    """Work units of one seed (an epoch is one; the other steps are weighted by rough cost)."""
    n_rows = len(cfg.strategies) * len(cfg.budget_fractions)
    return cfg.epochs + 1 + 2 + 0.2 * n_rows + cfg.ft_epochs * n_rows + len(cfg.full) * cfg.epochs + 2


def _total_units(cfg: ExperimentConfig) -> float:
    return 2 + cfg.seeds * _seed_units(cfg) + 1


def model_names(cfg: ExperimentConfig) -> list[str]:
    """Every trained model of a seed, in table order: Base, each strategy at each budget, the Full rows."""
    return (["base"] + [cfg.row_name(s, b) for b in cfg.budget_fractions for s in cfg.strategies]
            + [f"full-{m}" for m in cfg.full])


def _supervised(items) -> int:
    """Scored agents with a fully valid future (what the Base can learn from)."""
    return int(sum(int((it.scored & it.y_valid.all(-1)).sum()) for it in items))


@dataclass
class _Seed:
    """One seed's share of the run: its directory and its labelled / unlabelled scenarios."""

    seed: int
    dir: Path
    seed_ids: list[str]
    unlabelled: list[str]
    started: list = field(default_factory=list)  # trainings running in the pool that nobody waits for yet

    def step(self, name: str) -> str:
        return f"seed{self.seed}/{name}"


class _Runner:
    def __init__(self, cfg: ExperimentConfig, out: Path, catalogue_url: str | None, scores_root: Path | None,
                 on_progress, should_cancel, data_roots: list[str | Path] | None = None,
                 records: Path | None = None, share_scratch_from: Path | None = None):
        self.cfg, self.out, self.data_roots, self.records = cfg, out, data_roots, records
        self.share_scratch_from = share_scratch_from
        self.catalogue_url = catalogue_url or f"sqlite:///{(out / 'catalogue.db').resolve()}"
        self.scores_root = Path(scores_root) if scores_root is not None else out / "scores"
        self.state = open_state(out, cfg)
        self.progress = Progress(_total_units(cfg), on_progress, should_cancel)
        self._features: dict[str, Any] | None = None
        self._cat: Catalogue | None = None
        self._pool = TrainingPool(cfg.workers, cfg.threads)
        self._sp: dict | None = None  # the splits, once planned (the trainings' carry needs them)
        self.carry = Carrier(self.records, cfg, self.state)

    # -- plumbing ---------------------------------------------------------------------------------
    def catalogue(self) -> Catalogue:
        if self._cat is None:
            # the experiment registers shards it wrote itself under `out`: allow that next to the
            # configured data roots (a server restricts registration to those)
            roots = self.data_roots
            self._cat = Catalogue(self.catalogue_url, data_roots=None if roots is None else [*roots, self.out])
        return self._cat

    def close(self) -> None:
        self._pool.close()
        if self._cat is not None:
            self._cat.close()
            self._cat = None

    def features(self, sp: dict) -> dict:
        """Features of the training pool (by id) and the validation set: built once, shared by every seed."""
        if self._features is None:
            fcfg = self.cfg.feature_config()
            pool_items = load_scene_features([Path(p) for p in self.cfg.data], fcfg, set(sp["pool"]))
            val_items = load_scene_features([Path(p) for p in sp["val_paths"]], fcfg, set(sp["val"]))
            val_items = sorted(val_items, key=lambda it: it.scenario_id)
            if not val_items:
                raise EmptyInputError(sp["val_paths"][0], "the validation set holds no scenarios")
            self._features = {"pool": {it.scenario_id: it for it in pool_items}, "val": val_items}
        return self._features

    # -- step: splits -------------------------------------------------------------------------------
    def splits(self) -> dict:
        cfg = self.cfg
        f = self.out / "splits.json"
        if self.state.done("splits") and f.exists():
            return json.loads(f.read_text())
        sp = plan_splits(cfg)
        test_path = None
        if cfg.test_data is None:
            test_path = str(self.out / "test")
            write_subset_corpus(cfg.data, set(sp["test"]), self.out / "test", "experiment-test", cfg.shard_size)
        d = {**sp, "test_paths": cfg.test_data or [test_path], "val_paths": cfg.val_data or cfg.data}
        atomic_write_json(f, d)
        self.state.finish("splits", {"n_pool": d["n_pool"], "n_seed": d["n_seed"], "n_add": d["n_add"],
                                     "n_adds": d["n_adds"], "n_seed_candidates": len(d["seed_candidates"]),
                                     "n_val": len(d["val"]), "n_test": len(d["test"]) if d["test"] else None})
        return d

    # -- trainings ------------------------------------------------------------------------------------
    def _task(self, s: _Seed, name: str, train_ids: list[str], init: Path | None, parent: str | None) -> dict:
        return training_task(self.cfg, s.dir / "models" / name, s.seed, name, train_ids, init, parent)

    def _full_task(self, s: _Seed, mode: str, base_model: Path | None) -> dict:
        """Full on the whole training pool, continued from the Base ("base") or from scratch."""
        return self._task(s, f"full-{mode}", s.seed_ids + s.unlabelled, base_model if mode == "base" else None, None)

    def _finish_training(self, step: str, task: dict) -> dict:
        result = self.state.finish(step, training_result(task))
        self.carry.keep(step, task, self._sp)
        return result

    def _take_shared_scratch(self, step: str, task: dict, sp: dict) -> bool:
        """Full from scratch copied from ``share_scratch_from`` when that run trained the same model
        (the step then finishes with ``shared_from``); False: train it here."""
        if self.share_scratch_from is None or task["name"] != "full-scratch" or self.state.done(step):
            return False
        src = (carried_scratch(self.share_scratch_from, task, sp["val"])  # a records directory
               or shared_scratch(self.share_scratch_from, task, sp["val"]))  # another run's out
        if src is None:
            return False
        copy_training(src, Path(task["out"]), {"shared_from": str(src), "at": utc_now()})
        self.state.finish(step, {**training_result(task), "shared_from": str(src)})
        self.carry.keep(step, task, sp)
        # its epochs are counted where finished steps are (_train_rows), once
        self.progress.advance(0, f"seed {task['seed']}: full-scratch shared from {src}")
        return True

    def train_inprocess(self, step: str, task: dict, sp: dict) -> dict:
        feats = self.features(sp)
        train_items = [feats["pool"][i] for i in task["train_ids"]]
        epochs = task_epochs(self.cfg, task)
        done_before = history_len(Path(task["out"]))
        progress = self.progress

        def on_epoch(row: dict) -> None:
            progress.advance(1, f"seed {task['seed']}: {task['name']} epoch {row['epoch'] + 1}/{epochs} "
                                f"(val minFDE {row.get('val_minFDE', float('nan')):.3f})")
            self.carry.snapshot(step, task, sp)
            progress.check_cancel(f"after epoch {row['epoch'] + 1} of {task['name']} (seed {task['seed']})")

        progress.advance(min(done_before, epochs), f"seed {task['seed']}: {task['name']} resumed")
        res = run_training(task, train_items, feats["val"], on_epoch)
        progress.advance(max(epochs - len(res.history), 0), f"seed {task['seed']}: {task['name']} stopped early")
        return self._finish_training(step, task)

    def _features_from(self, sp: dict) -> dict:
        paths = list(dict.fromkeys(list(self.cfg.data) + list(sp["val_paths"])))
        return {"paths": paths, "pool_ids": sp["pool"], "val_ids": sp["val"]}

    def train_parallel(self, jobs: list[tuple[str, dict]], sp: dict, started: list | None = None,
                       beside: list | None = None) -> None:
        """Run independent trainings in the worker pool (and wait for the ``started`` ones too); the
        ``beside`` ones run on after it, but their epochs are kept in flight meanwhile as well."""
        self._pool.run(jobs, self._features_from(sp), self.cfg, self.progress, self._finish_training, started,
                       on_epoch=lambda step, task: self.carry.snapshot(step, task, sp), beside=beside)

    # -- the steps of one seed ------------------------------------------------------------------------
    def _write_seed_split(self, s: _Seed) -> None:
        if not self.state.done(s.step("split")):
            s.dir.mkdir(parents=True, exist_ok=True)
            atomic_write_json(s.dir / "split.json", {"seed": s.seed, "seed_split": s.seed_ids,
                                                     "unlabelled": s.unlabelled})
            self.state.finish(s.step("split"), {"seed_split": len(s.seed_ids), "unlabelled": len(s.unlabelled)})

    def _train_base(self, s: _Seed, sp: dict) -> Path:
        step = s.step("train/base")
        base = self._task(s, "base", s.seed_ids, None, None)
        self.carry.backfill(step, base, sp)
        if not self.state.done(step) and not self.carry.take(step, base, sp, self.progress):
            feats = self.features(sp)
            if _supervised([feats["pool"][i] for i in s.seed_ids]) == 0:
                raise DataError(self.cfg.data[0], f"the seed split of seed {s.seed} ({len(s.seed_ids)} scenarios) "
                                                  f"has no scored agent with a full future: nothing to train the "
                                                  f"Base on", "seed_split")
            scratch, scratch_task = s.step("train/full-scratch"), self._full_task(s, "scratch", None)
            if "scratch" in self.cfg.full and not self._take_shared_scratch(scratch, scratch_task, sp):
                self.carry.take(scratch, scratch_task, sp, self.progress)  # finished, or resumed in flight
            if self.cfg.workers > 1 and "scratch" in self.cfg.full and not self.state.done(scratch):
                # Full from scratch does not need the Base: it starts beside it and runs on while the
                # Base's scores select the pool; _train_rows waits for it with the other rows
                s.started = self._pool.start([(scratch, scratch_task)], self._features_from(sp))
                self.train_parallel([(step, base)], sp, beside=s.started)
            else:
                self.train_inprocess(step, base, sp)
        else:
            self.progress.advance(self.cfg.epochs, f"seed {s.seed}: base (done)")
        self.progress.check_cancel(f"after the Base of seed {s.seed}")
        return Path(self.state.result(step)["model"])

    def _register_pool(self, s: _Seed) -> list[int]:
        """The unlabelled pool as shards under the seed's directory, registered in the catalogue."""
        step = s.step("pool")
        if not self.state.done(step):
            info = write_subset_corpus(self.cfg.data, set(s.unlabelled), s.dir / "pool", "experiment-pool",
                                       self.cfg.shard_size)
            recs = self.catalogue().register_corpus(s.dir / "pool", data_roots=None)
            info["shard_ids"] = [r.id for r in recs]
            self.state.finish(step, info)
        shard_ids = self.state.result(step)["shard_ids"]
        self.progress.advance(1, f"seed {s.seed}: pool registered ({len(shard_ids)} shards)")
        self.progress.check_cancel(f"after writing the pool of seed {s.seed}")
        return shard_ids

    def _score_pool(self, s: _Seed, base_model: Path, shard_ids: list[int]) -> int:
        """The Base scores the pool; the scoring run is created once (kept as the step's partial value)."""
        step = s.step("score")
        if not self.state.done(step):
            cat = self.catalogue()
            run_id = self.state.partial(step)
            if run_id is None:
                model_id = register_model(cat, base_model, stage="candidate").id
                run_id = self.state.keep_partial(step, cat.create_scoring_run(model_id, shard_ids).id)
            run = score(cat, run_id=run_id, scores_root=self.scores_root, batch_size=self.cfg.score_batch_size,
                        progress=self.cfg.progress, should_cancel=self.progress.should_cancel)
            Cancelled.if_still_running(
                run, f"experiment cancelled while scoring the pool of seed {s.seed} (run {run.id})")
            if run.status != "succeeded":
                raise DataError(s.dir / "pool", f"scoring run {run.id} {run.status}: {run.error}")
            self.state.finish(step, {"run_id": run.id, "rows": run.rows, "model_id": run.model_id})
        run_id = self.state.result(step)["run_id"]
        self.progress.advance(2, f"seed {s.seed}: pool scored (run {run_id})")
        self.progress.check_cancel(f"after scoring seed {s.seed}")
        return run_id

    def _select(self, s: _Seed, sp: dict, run_id: int) -> dict[str, Manifest]:
        """Every strategy picks each budget's count of the scored pool (manifest in the catalogue and as
        JSON), keyed by row name."""
        manifests: dict[str, Manifest] = {}
        for budget in self.cfg.budget_fractions:
            n_add = sp["n_adds"][budget_key(budget)]
            for strat in self.cfg.strategies:
                name = self.cfg.row_name(strat, budget)
                step = s.step(f"select/{name}")
                mpath = s.dir / "selections" / f"{name}.json"
                if self.state.done(step) and mpath.exists():
                    manifests[name] = Manifest.read_json(mpath)
                    continue
                man = self._select_one(s, run_id, strat, n_add, mpath)
                man.write_json(mpath)
                man.write_parquet_ids(mpath.with_suffix(".parquet"))
                manifests[name] = man
                self.state.finish(step, {"manifest": str(mpath), "content_sha256": man.content_sha256,
                                         "selection_id": man.selection_id, "selected": len(man.scenario_ids)})
                self.progress.advance(0.2, f"seed {s.seed}: selected {len(man.scenario_ids)} by {strat}")
        self.progress.check_cancel(f"after selecting for seed {s.seed}")
        return manifests

    def _select_one(self, s: _Seed, run_id: int, strat: str, n_add: int, mpath: Path) -> Manifest:
        with ScoreStore(self.scores_root) as store:
            try:
                return select(store, self.catalogue(), run_id, strat, str(n_add), seed=s.seed,
                              agg=self.cfg.agg, manifest_uri=str(mpath.resolve()))
            except DataError as e:
                raise type(e)(e.path, f"selecting {n_add} scenarios ({strat}, seed {s.seed}) from the "
                                      f"scored pool: {e.problem}", e.field) from None

    def _train_rows(self, s: _Seed, sp: dict, base_model: Path, manifests: dict[str, Manifest]) -> None:
        """The Base continued on seed split + each selection; Full on the whole training pool."""
        cfg = self.cfg
        jobs: list[tuple[str, dict]] = []
        for name, man in manifests.items():
            jobs.append((s.step(f"train/{name}"), self._task(s, name, s.seed_ids + man.scenario_ids, base_model,
                                                             f"selection {man.content_sha256[:12]}")))
        for mode in cfg.full:
            jobs.append((s.step(f"train/full-{mode}"), self._full_task(s, mode, base_model)))
        started, s.started = s.started, []
        running = {step for _, step, _ in started}
        todo = []
        for step, task in jobs:
            if step in running:
                continue
            self.carry.backfill(step, task, sp)
            if self.state.done(step) or self.carry.take(step, task, sp, self.progress) \
                    or self._take_shared_scratch(step, task, sp):
                self.progress.advance(task_epochs(cfg, task), f"{step} (done)")
            else:
                todo.append((step, task))
        if started or (cfg.workers > 1 and len(todo) > 1):
            self.train_parallel(longest_first(todo), sp, started)
        else:
            for step, task in todo:
                self.train_inprocess(step, task, sp)
                self.progress.check_cancel(f"after {step}")

    def _evaluate(self, s: _Seed, sp: dict, names: list[str]) -> dict:
        """Every model of the seed on the held-out test set (shared out to the worker processes)."""
        step = s.step("eval")
        if not self.state.done(step):
            # rows evaluated when they finished (a carried seed) are not evaluated again
            early_steps = [self.carry.eval_step(s.seed, n) for n in names]
            early = [self.state.result(e) for e in early_steps if self.state.done(e)]
            rest = [n for n, e in zip(names, early_steps) if not self.state.done(e)]
            self.state.finish(step, merge_shares(early + self._evaluate_now(s, sp, rest), names))
        self.progress.advance(2, f"seed {s.seed}: evaluated")
        return self.state.result(step)

    def _evaluate_now(self, s: _Seed, sp: dict, names: list[str]) -> list[dict]:
        if not names:
            return []
        cfg = self.cfg
        models = {n: self.state.result(s.step(f"train/{n}"))["model"] for n in names}
        test = single_test_corpus(sp)
        plots = cfg.eval_plots and s.seed == cfg.first_seed  # plots compare every model: one process
        parts = [names] if plots or cfg.workers < 2 else shares(names, cfg.workers)
        outs = [s.dir / "eval" / f"share-{i}" for i in range(len(parts))] if len(parts) > 1 else [s.dir / "eval"]
        args = [(test, {n: models[n] for n in part}, str(o), cfg.eval_batch_size, cfg.threads, plots, s.seed)
                for part, o in zip(parts, outs)]
        return self._pool.call(evaluate_models, args, self.progress) if len(parts) > 1 else [evaluate_models(*args[0])]

    def run_seed(self, sp: dict, s: _Seed) -> dict:
        """Every step of one seed; its JSON-ready result (what its record keeps)."""
        self._write_seed_split(s)
        base_model = self._train_base(s, sp)
        shard_ids = self._register_pool(s)
        run_id = self._score_pool(s, base_model, shard_ids)
        manifests = self._select(s, sp, run_id)
        self._train_rows(s, sp, base_model, manifests)
        names = model_names(self.cfg)
        ev = self._evaluate(s, sp, names)
        trainings = {n: self.state.result(s.step(f"train/{n}")) for n in names}
        return {"seed": s.seed, "metrics": ev["metrics"], "groups": ev.get("groups", {}), "run_id": run_id,
                "test_agents": ev["agents"],
                "manifests": {n: {"content_sha256": m.content_sha256, "selection_id": m.selection_id,
                                  "scenario_ids": list(m.scenario_ids)} for n, m in manifests.items()},
                "seed_ids": s.seed_ids, "unlabelled": s.unlabelled,
                "trainings": {n: {**{k: t.get(k) for k in ("epochs_run", "stopped_by", "num_train", "mode_temperature")},
                                  **({"shared_from": t["shared_from"]} if t.get("shared_from") else {})}
                              for n, t in trainings.items()},
                "histories": {n: json.loads((s.dir / "models" / n / "history.json").read_text())["history"]
                              for n in names}}

    def _seed(self, sp: dict, seed: int) -> _Seed:
        return _Seed(seed, self.out / f"seed-{seed}", *seed_split(sp, seed))

    def _record_paths(self, s: _Seed) -> list[Path]:
        return [s.dir / "record.json"] + ([self.records / record_name(s.seed)] if self.records else [])

    def find_record(self, sp: dict, s: _Seed) -> dict | None:
        """The seed's record from ``out`` or the records directory (copied to the other), or None."""
        paths = self._record_paths(s)
        for p in paths:
            rec = read_record(p, self.cfg, sp, s.seed, s.seed_ids)
            if rec is not None:
                for q in paths:
                    if not q.exists():
                        q.parent.mkdir(parents=True, exist_ok=True)
                        atomic_write_json(q, rec)
                self.progress.advance(_seed_units(self.cfg), f"seed {s.seed}: from its record {p}")
                return rec
        return None

    def seed_record(self, sp: dict, seed: int) -> dict:
        """A seed's record (:mod:`.seed_records`): the one found, else the seed is run and its record
        written to ``out`` and the records directory."""
        s = self._seed(sp, seed)
        rec = self.find_record(sp, s)
        if rec is not None:
            return rec
        res = self.run_seed(sp, s)
        rec = write_record(self._record_paths(s), self.cfg, sp,
                           {**res, "investigation": investigate(self.cfg, self.scores_root, sp, res)})
        if self.records is not None:
            drop_carried(self.records, seed)
        return rec

    # -- the whole thing --------------------------------------------------------------------------------
    def _report(self, sp: dict, per_seed: list[dict], missing: list[int] | None = None) -> dict:
        cfg = self.cfg
        inv = [r["investigation"] for r in per_seed]
        results = build_results(cfg, sp, per_seed, inv, per_seed[0]["test_agents"], catalogue=self.catalogue_url,
                                scores_root=self.scores_root, elapsed_s=self.progress.elapsed_s)
        if missing:
            results["interim"] = {"seeds_missing": missing, "seeds_planned": list(cfg.seed_values)}
        write_report(self.out, results)
        if not missing:
            self.state.finish("report", {"results": str(self.out / "results.json")})
        self.progress.advance(1, "report written")
        return results

    def run(self, report_only: bool = False) -> dict:
        prev = torch.get_num_threads()
        torch.set_num_threads(self.cfg.threads)
        try:
            self.progress.check_cancel("before it started")
            sp = self._sp = self.splits()
            self.progress.advance(2, f"splits: pool {sp['n_pool']}, seed split {sp['n_seed']}, add {sp['n_add']}, "
                                     f"val {len(sp['val'])}")
            if report_only:
                return self._interim_report(sp)
            per_seed = []
            for seed in self.cfg.seed_values:
                self.progress.check_cancel(f"before seed {seed}")
                per_seed.append(self.seed_record(sp, seed))
            self.progress.check_cancel("before the report")
            return self._report(sp, per_seed)
        except BaseException:  # a training started in the background (Full-scratch) must not outlive it
            self._pool.close(terminate=True)
            raise
        finally:
            torch.set_num_threads(prev)
            self.close()

    def _interim_report(self, sp: dict) -> dict:
        """The report of the seeds that have a record; runs nothing. Marked interim when seeds are missing."""
        found = {seed: self.find_record(sp, self._seed(sp, seed)) for seed in self.cfg.seed_values}
        per_seed = [r for r in found.values() if r is not None]
        if not per_seed:
            where = [str(self.out)] + ([str(self.records)] if self.records else [])
            raise EmptyInputError(where[-1], f"no seed record to report on (looked in {' and '.join(where)})")
        return self._report(sp, per_seed, [seed for seed, r in found.items() if r is None])


def run_importance_sampling(cfg: ExperimentConfig, out: Path, catalogue_url: str | None = None,
                            scores_root: Path | None = None, data_roots: list[str | Path] | None = None,
                            on_progress: Callable[[float, str], None] | None = None,
                            should_cancel: Callable[[], bool] | None = None,
                            records: Path | None = None, report_only: bool = False,
                            share_scratch_from: Path | None = None) -> dict:
    """Run (or resume) the experiment into ``out``; returns the results.json content.

    The catalogue defaults to ``sqlite:///<out>/catalogue.db`` and the score store to
    ``<out>/scores``; ``data_roots`` (the configured ones) may register shards, besides ``out``.
    ``on_progress(fraction, message)`` is called after every step and epoch;
    ``should_cancel()`` is polled between them and raises :class:`curator.score.Cancelled`
    (finished steps stay recorded: running again with the same ``out`` resumes).
    ``records``: a directory that keeps every finished seed's record (``seed-<s>.json``), also read
    on start, so a run carries over to a fresh ``out`` or machine (:mod:`.seed_records`).
    ``report_only``: build the report from the seeds that have a record and run nothing (an interim
    report when some are missing: ``results["interim"]`` lists them).
    ``share_scratch_from``: another experiment's ``out`` (or its records directory, which keeps them:
    :mod:`.carry`) whose Full-from-scratch models are taken
    where they are the same training (same configuration apart from scenario and selection, seed,
    pool and validation ids; :func:`.training.shared_scratch`) instead of training them again.
    """
    if isinstance(cfg, dict):
        cfg = ExperimentConfig.from_dict(cfg)
    cfg.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "config.json", cfg.to_dict())
    return _Runner(cfg, out, catalogue_url, scores_root, on_progress, should_cancel, data_roots,
                   None if records is None else Path(records),
                   None if share_scratch_from is None else Path(share_scratch_from)).run(report_only)
