"""``evaluate_request``: validate, run the rows on a fixed torch thread count, compute the metrics,
write the report."""

from __future__ import annotations

import sys
import time
from functools import partial

import torch

from curator.evaluation.figures import make_figures
from curator.evaluation.report import build_report, write_report
from curator.evaluation.request import EvaluationRequest
from curator.evaluation.rows import run_rows


def evaluate_request(req: EvaluationRequest) -> dict:
    """Run ``req``; returns the metrics.json content (plus ``"out"``). All argument problems raise
    :class:`storage.errors.DataError` subclasses before any feature building or inference."""
    t_start = time.perf_counter()
    plan = req.validate()

    def log(msg: str) -> None:
        if req.progress:
            print(f"[evaluate {time.perf_counter() - t_start:7.1f}s] {msg}", file=sys.stderr, flush=True)

    prev_threads = torch.get_num_threads()
    if req.threads:
        torch.set_num_threads(int(req.threads))
    used_threads = torch.get_num_threads()
    try:
        rows = run_rows(plan, log)
        report = build_report(plan, rows, used_threads, log)
        figures = partial(make_figures, rows, plan.scenarios, seed=req.seed) if req.plots else None
        write_report(plan.out, report, figures, t_start)
    finally:
        torch.set_num_threads(prev_threads)
    report["out"] = str(plan.out)
    return report
