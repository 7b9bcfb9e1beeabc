"""A small typed client for the curator REST API (httpx).

    from curator.client import CuratorClient
    with CuratorClient("http://127.0.0.1:8000", api_key="cur_...") as c:
        shards = c.register_shards("/data/corpus")["shards"]
        job = c.wait_for_job(c.create_training_job(epochs=8)["job"]["id"], timeout=3600)
        run = c.create_scoring_run(job["result"]["model_id"])
        c.wait_for_job(run["job"]["id"])
        top = c.scores(run["scoring_run_id"], limit=100)["items"]
        sel = c.create_selection(run["scoring_run_id"], "uncertainty-diverse", "10%")

Every method returns the decoded JSON body (``dict``) of the endpoint it names, or ``bytes`` for
downloads. A non-2xx answer raises :class:`CuratorAPIError` carrying the problem document
(``status``, ``title``, ``detail``, ``type``). The key comes from ``api_key`` or ``$CURATOR_API_KEY``.
POSTs send an ``Idempotency-Key`` (a fresh UUID unless one is given), so :meth:`_post` can retry a
request whose connection broke without doing the work twice.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator, Sequence
from typing import Any, Literal
from urllib.parse import quote

import httpx

from curator.settings import env_setting

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
JobKind = Literal["train", "score", "retrain", "evaluate", "importance-sampling"]
Strategy = Literal["uncertainty", "random", "error", "uncertainty-diverse", "novelty", "uncertainty-novelty"]
FINISHED = ("succeeded", "failed", "cancelled")


class CuratorAPIError(Exception):
    """A non-2xx answer; ``problem`` is the RFC 9457 body (or a synthetic one for non-JSON answers)."""

    def __init__(self, status: int, problem: dict):
        self.status = int(status)
        self.problem = problem
        self.title = problem.get("title")
        self.detail = problem.get("detail")
        self.type = problem.get("type")
        super().__init__(f"{self.status} {self.title}: {self.detail}" if self.detail else f"{self.status} {self.title}")


class JobFailed(CuratorAPIError):
    """:meth:`CuratorClient.wait_for_job` with ``raise_on_failure``: the job failed or was cancelled."""


class CuratorClient:
    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = 60.0, retries: int = 2,
                 transport: httpx.BaseTransport | None = None):
        key = api_key if api_key is not None else env_setting("api_key")  # $CURATOR_API_KEY
        headers = {"Accept": "application/json", "User-Agent": "curator-client/1"}
        if key:
            headers["Authorization"] = f"Bearer {key}"
        self.retries = int(retries)
        self._http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout,
                                  transport=transport)

    # -- plumbing ----------------------------------------------------------------------------------
    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "CuratorClient":
        return self

    def __exit__(self, *a) -> None:
        self.close()

    @staticmethod
    def _raise(r: httpx.Response) -> None:
        if r.is_success:
            return
        try:
            body = r.json()
            if not isinstance(body, dict):
                raise ValueError
        except ValueError:
            body = {"type": "about:blank", "title": r.reason_phrase, "status": r.status_code,
                    "detail": r.text[:500] or None}
        raise CuratorAPIError(r.status_code, body)

    def _get(self, path: str, params: dict | None = None, raw: bool = False, headers: dict | None = None):
        params = {k: v for k, v in (params or {}).items() if v is not None}
        r = self._http.get(path, params=params, headers=headers)
        self._raise(r)
        return r.content if raw else r.json()

    def _post(self, path: str, body: Any = None, idempotency_key: str | None = None,
              params: dict | None = None) -> dict:
        headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
        for attempt in range(self.retries + 1):
            try:
                r = self._http.post(path, json=body, headers=headers, params=params)
            except (httpx.ConnectError, httpx.RemoteProtocolError, httpx.ReadError):
                if attempt >= self.retries:
                    raise
                time.sleep(0.5 * (attempt + 1))
                continue
            if r.status_code == 409 and (r.headers.get("retry-after") and attempt < self.retries):
                time.sleep(float(r.headers["retry-after"]))  # the first try is still in progress
                continue
            self._raise(r)
            return r.json()
        raise AssertionError("unreachable")

    @staticmethod
    def _pages(fetch, **params) -> Iterator[dict]:
        token = None
        while True:
            page = fetch(page_token=token, **params)
            yield from page["items"]
            token = page.get("next_page_token")
            if not token:
                return

    # -- service -----------------------------------------------------------------------------------
    def health(self) -> dict:
        return self._get("/healthz")

    def metrics(self) -> str:
        return self._get("/metrics", raw=True).decode()

    def openapi(self) -> dict:
        return self._get("/openapi.json")

    # -- shards ------------------------------------------------------------------------------------
    def register_shards(self, path: str, idempotency_key: str | None = None) -> dict:
        """Register a shard file or a corpus directory (a path on the server, under its data roots)."""
        return self._post("/v1/shards", {"path": str(path)}, idempotency_key)

    def list_shards(self, limit: int = 100, page_token: str | None = None) -> dict:
        return self._get("/v1/shards", {"limit": limit, "page_token": page_token})

    def iter_shards(self, limit: int = 100) -> Iterator[dict]:
        return self._pages(self.list_shards, limit=limit)

    def get_shard(self, shard_id: int) -> dict:
        return self._get(f"/v1/shards/{int(shard_id)}")

    # -- models ------------------------------------------------------------------------------------
    def list_models(self, limit: int = 100, page_token: str | None = None, stage: str | None = None) -> dict:
        return self._get("/v1/models", {"limit": limit, "page_token": page_token, "stage": stage})

    def get_model(self, model_id: int) -> dict:
        return self._get(f"/v1/models/{int(model_id)}")

    # -- scoring -----------------------------------------------------------------------------------
    def create_scoring_run(self, model_id: int, shard_ids: Sequence[int] | None = None, batch_size: int = 32,
                           idempotency_key: str | None = None) -> dict:
        """Queue a scoring run: ``{"job": {...}, "scoring_run_id": int}``."""
        body = {"model_id": int(model_id), "batch_size": int(batch_size)}
        if shard_ids:
            body["shard_ids"] = [int(i) for i in shard_ids]
        return self._post("/v1/scoring-runs", body, idempotency_key)

    def get_scoring_run(self, run_id: int) -> dict:
        return self._get(f"/v1/scoring-runs/{int(run_id)}")

    def list_scoring_runs(self, limit: int = 100, page_token: str | None = None, model_id: int | None = None) -> dict:
        return self._get("/v1/scoring-runs", {"limit": limit, "page_token": page_token, "model_id": model_id})

    def scores(self, run: int, order: Literal["desc", "asc"] = "desc", limit: int = 100,
               page_token: str | None = None, behaviour: str | Sequence[str] | None = None,
               shard: int | Sequence[int] | None = None, field: str = "u_agent") -> dict:
        return self._get("/v1/scores", {"run": int(run), "order": order, "limit": limit, "page_token": page_token,
                                        "behaviour": behaviour, "shard": shard, "field": field})

    def iter_scores(self, run: int, limit: int = 1000, **kw) -> Iterator[dict]:
        return self._pages(self.scores, run=run, limit=limit, **kw)

    def scenario(self, scenario_id: str, run: int) -> dict:
        return self._get(f"/v1/scenarios/{quote(scenario_id, safe='')}", {"run": int(run)})

    def scenario_plot(self, scenario_id: str, run: int) -> bytes:
        """The scene's trajectory plot (PNG bytes)."""
        return self._get(f"/v1/scenarios/{quote(scenario_id, safe='')}",
                         {"run": int(run), "plot": "png"}, raw=True)

    # -- selections --------------------------------------------------------------------------------
    def create_selection(self, run_id: int, strategy: Strategy, budget: str | int | float | dict, seed: int = 0,
                         filters: dict | None = None, agg: str = "max", include_ids: bool = False,
                         idempotency_key: str | None = None) -> dict:
        """``budget``: 500 scenarios, 0.25 / "25%" of the pool, "200MB", "1500 agents" (scored agents to
        label), or {"kind", "value"} (the rule of :func:`curator.selection_manifest.parse_budget`, which the
        server applies)."""
        body = {"run_id": int(run_id), "strategy": strategy, "budget": budget, "seed": int(seed), "agg": agg,
                "include_ids": bool(include_ids)}
        if filters:
            body["filters"] = filters
        return self._post("/v1/selections", body, idempotency_key)

    def get_selection(self, selection_id: int) -> dict:
        return self._get(f"/v1/selections/{int(selection_id)}")

    def list_selections(self, limit: int = 100, page_token: str | None = None, run_id: int | None = None) -> dict:
        return self._get("/v1/selections", {"limit": limit, "page_token": page_token, "run_id": run_id})

    def selection_ids(self, selection_id: int, limit: int = 1000, page_token: str | None = None) -> dict:
        return self._get(f"/v1/selections/{int(selection_id)}/ids", {"limit": limit, "page_token": page_token})

    def all_selection_ids(self, selection_id: int) -> list[str]:
        return list(self._pages(self.selection_ids, selection_id=selection_id, limit=1000))

    def selection_parquet(self, selection_id: int) -> bytes:
        """The ids as a one-column Parquet file (what ``curator train --subset`` reads)."""
        return self._get(f"/v1/selections/{int(selection_id)}/ids", {"format": "parquet"}, raw=True)

    # -- jobs that create things -------------------------------------------------------------------
    def create_training_job(self, epochs: int = 8, init_model: int | None = None, selection: int | None = None,
                            selections: Sequence[int] | None = None, shard_ids: Sequence[int] | None = None,
                            head: str = "evidential", batch_size: int = 32, lr: float = 5e-4, seed: int = 0,
                            model: dict | None = None, idempotency_key: str | None = None, **train: Any) -> dict:
        """From scratch, or ``init_model`` + ``selection(s)`` (a retrain job). ``train``: weight_decay,
        patience, val_fraction, threads."""
        body = {"epochs": int(epochs), "head": head, "batch_size": int(batch_size), "lr": float(lr),
                "seed": int(seed), "model": dict(model or {}), **train}
        for k, v in (("init_model", init_model), ("selection", selection),
                     ("selections", list(selections) if selections else None),
                     ("shard_ids", list(shard_ids) if shard_ids else None)):
            if v is not None:
                body[k] = v
        return self._post("/v1/training-jobs", body, idempotency_key)

    def create_evaluation(self, data: str, model_ids: Sequence[int], baselines: Sequence[str] = (),
                          mc_passes: int = 5, seed: int = 0, idempotency_key: str | None = None) -> dict:
        return self._post("/v1/evaluations", {"data": str(data), "model_ids": [int(i) for i in model_ids],
                                              "baselines": list(baselines), "mc_passes": int(mc_passes),
                                              "seed": int(seed)}, idempotency_key)

    def create_importance_sampling(self, config: dict, idempotency_key: str | None = None) -> dict:
        """``config``: a :class:`curator.experiment.ExperimentConfig` as a dict."""
        return self._post("/v1/experiments/importance-sampling", dict(config), idempotency_key)

    # -- jobs --------------------------------------------------------------------------------------
    def list_jobs(self, status: JobStatus | None = None, kind: JobKind | None = None, limit: int = 100,
                  page_token: str | None = None) -> dict:
        return self._get("/v1/jobs", {"status": status, "kind": kind, "limit": limit, "page_token": page_token})

    def iter_jobs(self, status: JobStatus | None = None, kind: JobKind | None = None, limit: int = 100
                  ) -> Iterator[dict]:
        return self._pages(self.list_jobs, status=status, kind=kind, limit=limit)

    def get_job(self, job_id: int) -> dict:
        return self._get(f"/v1/jobs/{int(job_id)}")

    def cancel_job(self, job_id: int) -> dict:
        return self._post(f"/v1/jobs/{int(job_id)}/cancel")

    def wait_for_job(self, job_id: int, timeout: float | None = 600.0, poll: float = 0.5,
                     raise_on_failure: bool = False) -> dict:
        """Poll until the job finishes; returns its final record. ``TimeoutError`` after ``timeout``
        seconds (None: no limit); with ``raise_on_failure``, a failed / cancelled job raises JobFailed."""
        deadline = None if timeout is None else time.monotonic() + timeout
        delay = min(0.1, poll)
        while True:
            job = self.get_job(job_id)
            if job["status"] in FINISHED:
                if raise_on_failure and job["status"] != "succeeded":
                    raise JobFailed(409, {"title": f"job {job_id} {job['status']}", "status": 409,
                                          "detail": job.get("error") or job.get("message"), "job": job})
                return job
            if deadline is not None and time.monotonic() >= deadline:
                raise TimeoutError(f"job {job_id} still {job['status']} after {timeout}s "
                                   f"({job.get('progress', 0):.0%}: {job.get('message')})")
            time.sleep(delay)
            delay = min(delay * 1.5, poll)

    # -- keys (admin) ------------------------------------------------------------------------------
    def list_keys(self, include_revoked: bool = False) -> dict:
        return self._get("/v1/keys", {"include_revoked": str(include_revoked).lower()})

    def create_key(self, scope: Literal["read", "write", "admin"], name: str = "") -> dict:
        r = self._http.post("/v1/keys", json={"scope": scope, "name": name})
        self._raise(r)
        return r.json()

    def revoke_key(self, key_id: int) -> dict:
        return self._post(f"/v1/keys/{int(key_id)}/revoke")
