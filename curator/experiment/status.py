"""Where a long experiment run stands, read from its directory without changing anything: for each
seed and row, done / in flight / waiting, with the epochs run, the kept epoch and its validation
minFDE. Test figures are left out on purpose: they belong to the report, after the last seed (the
protocol's "no table before 5 seeds")."""

from __future__ import annotations

import json
import statistics
import time
from dataclasses import fields
from pathlib import Path

from curator.experiment.carry import INFLIGHT_SUFFIX, carry_dir
from curator.experiment.config import ExperimentConfig
from curator.experiment.results import kept_epoch, row_specs
from curator.experiment.runner import STATE_NAME, model_names
from curator.experiment.seed_records import record_name
from storage.errors import DataError

DONE, IN_FLIGHT, WAITING = "done", "in flight", "waiting"


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        raise DataError(path, f"not readable JSON: {e}") from e


def _config(out: Path) -> tuple[ExperimentConfig, dict]:
    state = _read_json(out / STATE_NAME)
    if state is None:
        raise DataError(out / STATE_NAME, "no experiment state here: is this an experiment's --out?")
    known = {f.name for f in fields(ExperimentConfig)}
    return ExperimentConfig(**{k: v for k, v in (state.get("config") or {}).items() if k in known}), state


def _best(history: dict) -> dict:
    best = history.get("best") or {}
    return {"kept_epoch": best.get("epoch"), "val_minFDE": best.get("val_minFDE", best.get("minFDE"))}


def _from_history(history: dict) -> dict:
    rows = history.get("history") or []
    last = rows[-1] if rows else {}
    return {"epochs": len(rows), **_best(history), "stopped_by": history.get("stopped_by"),
            "lr": last.get("lr"), "epochs_since_gain": last.get("epochs_since_gain"), "history": rows}


def _done_row(state: dict, seed: int, row: str) -> dict | None:
    step = (state.get("steps") or {}).get(f"seed{seed}/train/{row}")
    if step is None:
        return None
    return {"state": DONE, "epochs": step.get("epochs_run"), **_best(step),
            "stopped_by": step.get("stopped_by"),
            "evaluated": f"seed{seed}/eval/{row}" in state["steps"] or row == "base"}


def _history_path(out: Path, seed: int, row: str) -> Path:
    return out / f"seed-{seed}" / "models" / row / "history.json"


def _done_history(out: Path, seed: int, row: str) -> list[dict]:
    return (_read_json(_history_path(out, seed, row)) or {}).get("history") or []


def _carried_row(records: Path, seed: int, row: str) -> dict | None:
    d = carry_dir(records, seed)
    entry = _read_json(d / f"{row}.json")
    if entry is not None:
        return {"state": DONE, **_from_history(entry.get("history") or {}), "evaluated": row == "base"
                or entry.get("evaluation") is not None, "from": "records"}
    snap = _read_json(d / f"{row}{INFLIGHT_SUFFIX}" / "identity.json")
    if snap is not None:
        return {"state": IN_FLIGHT, "epochs": snap.get("epochs"), "from": "records"}
    return None


def _local_row(out: Path, seed: int, row: str, now: float) -> dict | None:
    path = _history_path(out, seed, row)
    history = _read_json(path)
    if history is None:
        return None
    return {"state": IN_FLIGHT, **_from_history(history), "idle_s": round(now - path.stat().st_mtime)}


def _seed_from_record(rec: dict, names: list[str]) -> list[dict]:
    rows = []
    for n in names:
        t, h = (rec.get("trainings") or {}).get(n, {}), (rec.get("histories") or {}).get(n) or []
        best = kept_epoch(h) or {}
        rows.append({"row": n, "state": DONE, "epochs": t.get("epochs_run", len(h)),
                     "kept_epoch": best.get("epoch"), "val_minFDE": best.get("val_minFDE"),
                     "stopped_by": t.get("stopped_by"), "evaluated": True, "from": "record", "history": h})
    return rows


def _seed_rows(out: Path, state: dict, records: Path | None, seed: int, names: list[str],
               now: float) -> list[dict]:
    paths = [out / f"seed-{seed}" / "record.json"] + ([records / record_name(seed)] if records else [])
    for rec_path in paths:
        rec = _read_json(rec_path)
        if rec is not None:
            return _seed_from_record(rec, names)
    return [{"row": n, **_row(out, state, records, seed, n, now)} for n in names]


def _row(out: Path, state: dict, records: Path | None, seed: int, row: str, now: float) -> dict:
    done = _done_row(state, seed, row)
    if done is not None:
        return {**done, "history": _done_history(out, seed, row)}
    carried = _carried_row(records, seed, row) if records else None
    if carried is not None and carried["state"] == DONE:
        return carried
    local = _local_row(out, seed, row, now)  # this machine's run may be ahead of the carried snapshot
    if local is not None and (carried is None or local["epochs"] >= (carried.get("epochs") or 0)):
        return local
    return carried or {"state": WAITING}


def run_status(out: Path, seeds: int = 5, records: Path | None = None, histories: bool = False,
               workers: int = 1) -> dict:
    """The state of the run in ``out`` (and its ``records`` directory) over ``seeds`` seeds; with
    ``histories`` every started row keeps its epochs' rows (``history``) for :func:`plot_status`;
    ``workers`` (the run's, not kept in its state) turns the training-hours left into wall hours."""
    out = Path(out)
    cfg, state = _config(out)
    names, now = model_names(cfg), time.time()
    per_seed = [{"seed": s, "rows": _seed_rows(out, state, records, s, names, now)}
                for s in range(cfg.first_seed, cfg.first_seed + seeds)]
    for p in per_seed:
        for r in p["rows"]:
            if r.get("history"):  # training time spent so far, for planning a run that outlives sessions
                r["train_hours"] = round(sum(e.get("seconds") or 0.0 for e in r["history"]) / 3600, 2)
    if not histories:
        drop_histories(per_seed)
    counts = {k: sum(r["state"] == k for p in per_seed for r in p["rows"])
              for k in (DONE, IN_FLIGHT, WAITING)}
    hours = round(sum(r.get("train_hours") or 0.0 for p in per_seed for r in p["rows"]), 1)
    return {"out": str(out), "scenario": cfg.scenario, "rows_per_seed": len(names), "seeds": per_seed,
            "trainings": counts, "train_hours": hours, "left": hours_left(per_seed, workers, row_sizes(cfg)),
            "report": "report" in (state.get("steps") or {})}


def _budget(row: str) -> str:
    return row.rsplit("+", 1)[1] if "+" in row else row


def row_sizes(cfg: ExperimentConfig) -> dict[str, float]:
    """Each row's training set as a fraction of the pool: the seed split, plus the budget for a
    strategy's row, the whole pool for the Full rows (an epoch's cost grows with it)."""
    return {r["model"]: cfg.seed_fraction + r["budget"] for r in row_specs(cfg)}


def hours_left(per_seed: list[dict], workers: int = 1, sizes: dict[str, float] | None = None) -> dict | None:
    """A rough estimate of the training time still to come: each row not done is taken to need what
    the finished rows of its name needed (median over seeds), else those of its budget (``+25``),
    else all finished rows, per unit of training set when ``sizes`` (:func:`row_sizes`) are given
    (a +10 % row is not priced as a +50 % one); a row in flight, that less what it has spent. None
    before a row is done."""
    done = [(r["row"], r["train_hours"]) for p in per_seed for r in p["rows"]
            if r["state"] == DONE and r.get("train_hours") is not None]
    if not done:
        return None
    by_row, by_budget = {}, {}
    for row, h in done:
        by_row.setdefault(row, []).append(h)
        by_budget.setdefault(_budget(row), []).append(h)
    sizes = sizes or {}
    per_size = [h / sizes[row] for row, h in done if sizes.get(row)]
    overall = statistics.median(h for _, h in done)
    left = 0.0
    for r in (r for p in per_seed for r in p["rows"] if r["state"] != DONE):
        need = by_row.get(r["row"]) or by_budget.get(_budget(r["row"]))
        if need:
            need_h = statistics.median(need)
        elif per_size and sizes.get(r["row"]):
            need_h = statistics.median(per_size) * sizes[r["row"]]
        else:
            need_h = overall
        left += max(need_h - (r.get("train_hours") or 0.0), 0.0)
    return {"train_hours": round(left, 1), "wall_hours": round(left / max(workers, 1), 1), "workers": workers}


def drop_histories(per_seed: list[dict]) -> None:
    """Remove the epochs' rows kept for :func:`plot_status` (``status["seeds"]``), in place."""
    for p in per_seed:
        for r in p["rows"]:
            r.pop("history", None)


def _fmt(v, spec: str = "") -> str:
    return "-" if v is None else format(v, spec)


def status_markdown(status: dict) -> str:
    """One table per seed with rows not waiting, plus the counts."""
    c = status["trainings"]
    lines = [f"run {status['out']} ({status['scenario']}): {c[DONE]} trainings done, "
             f"{c[IN_FLIGHT]} in flight, {c[WAITING]} waiting ({status['rows_per_seed']} per seed); "
             f"{status['train_hours']} training-hours so far (one process each)"]
    if status.get("left") and status["trainings"][DONE] < sum(c.values()):
        left = status["left"]
        lines.append(f"left (rough: each row as its finished peers took): ~{left['train_hours']} "
                     f"training-hours, ~{left['wall_hours']} h at --workers {left['workers']} with a core each")
    for p in status["seeds"]:
        started = [r for r in p["rows"] if r["state"] != WAITING]
        if not started:
            lines.append(f"\nseed {p['seed']}: waiting")
            continue
        done = sum(r["state"] == DONE for r in p["rows"])
        lines += [f"\nseed {p['seed']}: {done} of {len(p['rows'])} done",
                  "| row | state | epochs | kept epoch | val minFDE | stopped by / lr | hours | last epoch |",
                  "|---|---|---:|---:|---:|---|---:|---:|"]
        for r in started:
            how = r.get("stopped_by") if r["state"] == DONE else _fmt(r.get("lr"), "g")
            idle = f"{r['idle_s'] // 60} min ago" if r["state"] == IN_FLIGHT and "idle_s" in r else "-"
            lines.append(f"| {r['row']} | {r['state']} | {_fmt(r.get('epochs'))} | "
                         f"{_fmt(r.get('kept_epoch'))} | {_fmt(r.get('val_minFDE'), '.3f')} | {how or '-'} | "
                         f"{_fmt(r.get('train_hours'))} | {idle} |")
        waiting = [r["row"] for r in p["rows"] if r["state"] == WAITING]
        if waiting:
            lines.append(f"waiting: {', '.join(waiting)}")
    return "\n".join(lines)


def plot_status(status: dict, path: Path) -> Path:
    """Validation minFDE per epoch of every started row (all seeds; thick: the first), from a
    :func:`run_status` with ``histories``: which rows are past a knee, which still gain."""
    from curator.experiment.report import plot_validation_curves

    curves: dict[str, dict[str, list[dict]]] = {}
    for p in status["seeds"]:
        for r in p["rows"]:
            if r.get("history"):
                curves.setdefault(r["row"], {})[str(p["seed"])] = r["history"]
    if not curves:
        raise DataError(Path(status["out"]), "no training has finished an epoch yet: nothing to plot")
    return plot_validation_curves([(name, name, per_seed) for name, per_seed in curves.items()], Path(path),
                                  f"Validation curves so far ({status['trainings'][DONE]} trainings done, "
                                  f"{status['trainings'][IN_FLIGHT]} in flight)")
