"""Small read-only /v1 endpoints the web dashboard (``/ui``) needs and the other resources do not offer:
a run's score histogram, its behaviour enrichment table, and the report files of a finished job.

Like every /v1 endpoint they need a ``read`` key; the dashboard calls them with the key the user
entered, exactly as any other client could.
"""

from __future__ import annotations

import mimetypes
import re
from pathlib import Path as FsPath
from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Response
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from api.deps import Reader, State
from api.problems import Problem
from api.routers.common import PathId, problems
from api.routers.scores import _snapshot
from storage.scores import SCORE_FIELDS

router = APIRouter(tags=["dashboard"])

ScoreField = Literal[SCORE_FIELDS]  # type: ignore[valid-type]


class Histogram(BaseModel):
    model_config = {"json_schema_extra": {"examples": [{
        "run": 3, "field": "u_agent", "agents": 912, "missing": 0, "min": 0.1, "max": 4.2,
        "edges": [0.1, 0.51, 0.92], "counts": [500, 412]}]}}
    run: int
    field: str
    agents: int = Field(description="scored agents with a value of this field")
    missing: int = Field(description="scored agents without one (e.g. no ground truth for an error field)")
    min: float | None
    max: float | None
    edges: list[float] = Field(description="bins + 1 edges; bin i is [edges[i], edges[i+1]), the last one closed")
    counts: list[int]


class BehaviourRow(BaseModel):
    behaviour: str = Field(description="the label ('' for agents without one)")
    all: int
    top: int
    share_all: float
    share_top: float
    lift: float | None = Field(description="share_top / share_all")


class BehaviourMix(BaseModel):
    run: int
    field: str
    top_fraction: float
    agents: int
    top_agents: int
    behaviours: list[BehaviourRow]


class Artifact(BaseModel):
    name: str
    bytes: int
    media_type: str
    url: str


class ArtifactList(BaseModel):
    job_id: int
    report_dir: str | None
    items: list[Artifact]


@router.get("/v1/scoring-runs/{run_id}/histogram", response_model=Histogram,
            responses=problems(401, 403, 404, 422), summary="Histogram of a score over a run's scored agents")
def histogram(run_id: PathId, st: State, who: Reader,
              field: Annotated[ScoreField, Query(description="The score to bin.")] = "u_agent",
              bins: Annotated[int, Query(ge=1, le=200, description="Equal-width bins.")] = 30) -> Histogram:
    snap = _snapshot(st, run_id)
    empty = Histogram(run=run_id, field=field, agents=0, missing=0, min=None, max=None, edges=[], counts=[])
    if snap is None:
        return empty
    key = ("histogram", snap.digest, run_id, field, bins)
    hit = st.cache.get(key)
    if hit is not None:
        return hit
    out = Histogram(run=run_id, field=field, **st.store.histogram(snap, field, bins))
    st.cache.put(key, out)
    return out


@router.get("/v1/scoring-runs/{run_id}/behaviour-mix", response_model=BehaviourMix,
            responses=problems(401, 403, 404, 422),
            summary="Behaviour labels among the top fraction of agents vs the whole pool (enrichment)")
def behaviour_mix(run_id: PathId, st: State, who: Reader,
                  top_fraction: Annotated[float, Query(gt=0, le=1, description="The top share of agents.")] = 0.1,
                  field: Annotated[ScoreField, Query(description="The score that ranks agents.")] = "u_agent",
                  ) -> BehaviourMix:
    """``ScoreStore.behaviour_mix``: per behaviour label, its agents in the pool (``all``) and among the
    top ``top_fraction`` by ``field`` (``top``), their shares and the lift (top share / pool share)."""
    snap = _snapshot(st, run_id)
    if snap is None:
        return BehaviourMix(run=run_id, field=field, top_fraction=top_fraction, agents=0, top_agents=0,
                            behaviours=[])
    key = ("behaviour-mix", snap.digest, run_id, field, top_fraction)
    hit = st.cache.get(key)
    if hit is not None:
        return hit
    mix = st.store.behaviour_mix(snap, top_fraction=top_fraction, order=field)
    out = BehaviourMix(run=run_id, field=field, top_fraction=top_fraction, agents=mix["agents"],
                       top_agents=mix["top_agents"], behaviours=[BehaviourRow(**b) for b in mix["behaviours"]])
    st.cache.put(key, out)
    return out


# -- job report files ----------------------------------------------------------------------------------
ARTIFACT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
ARTIFACT_TYPES = {".png": "image/png", ".md": "text/markdown; charset=utf-8", ".json": "application/json",
                  ".csv": "text/csv; charset=utf-8", ".txt": "text/plain; charset=utf-8", ".svg": "image/svg+xml"}
MAX_ARTIFACTS = 500


def _report_dir(st, job_id: int) -> tuple[FsPath | None, str | None]:
    """The job's report directory, resolved, if its result names one inside the job's own work dir
    (``<runs_root>/jobs/job-<id>``); anything else (absent, elsewhere, a symlink out) is None."""
    rec = st.queue.get(job_id)  # NotFoundError -> 404
    raw = (rec.result or {}).get("report_dir")
    if not isinstance(raw, str) or not raw or "\x00" in raw:
        return None, None
    try:
        work = (FsPath(st.runs_root) / "jobs" / f"job-{int(job_id)}").resolve()
        d = FsPath(raw).resolve()
    except (OSError, RuntimeError):
        return None, raw
    if not (d == work or work in d.parents) or not d.is_dir():
        return None, raw
    return d, raw


def _files(d: FsPath) -> list[FsPath]:
    out = []
    for p in sorted(d.iterdir()):
        if len(out) >= MAX_ARTIFACTS:
            break
        if ARTIFACT_NAME.match(p.name) and p.suffix.lower() in ARTIFACT_TYPES and not p.is_symlink() and p.is_file():
            out.append(p)
    return out


@router.get("/v1/jobs/{job_id}/artifacts", response_model=ArtifactList, responses=problems(401, 403, 404, 422),
            summary="The report files (PNG, Markdown, JSON) a finished job wrote to its report directory")
def list_artifacts(job_id: PathId, st: State, who: Reader) -> ArtifactList:
    d, raw = _report_dir(st, job_id)
    items = [] if d is None else [
        Artifact(name=p.name, bytes=p.stat().st_size, media_type=ARTIFACT_TYPES[p.suffix.lower()],
                 url=f"/v1/jobs/{job_id}/artifacts/{p.name}") for p in _files(d)]
    return ArtifactList(job_id=job_id, report_dir=raw, items=items)


@router.get("/v1/jobs/{job_id}/artifacts/{name}", responses={
    **problems(401, 403, 404, 422),
    200: {"content": {t.split(";")[0]: {} for t in ARTIFACT_TYPES.values()}, "description": "The file."}},
    summary="One report file of a job (only plain files directly in its report directory)")
def get_artifact(job_id: PathId, st: State, who: Reader,
                 name: Annotated[str, Path(min_length=1, max_length=128)]) -> Response:
    """Only names listed by ``GET /v1/jobs/{id}/artifacts`` are served: a plain file (no symlink, no
    sub-directory, no ``..``) directly inside the job's report directory, which itself must lie in the
    job's work directory."""
    if not ARTIFACT_NAME.match(name) or FsPath(name).suffix.lower() not in ARTIFACT_TYPES:
        raise Problem(404, f"job {job_id} has no artifact {name!r}", field="name")
    d, _ = _report_dir(st, job_id)
    if d is None:
        raise Problem(404, f"job {job_id} has no report directory", field="name")
    p = d / name
    try:
        ok = not p.is_symlink() and p.is_file() and p.resolve().parent == d
    except OSError:
        ok = False
    if not ok:
        raise Problem(404, f"job {job_id} has no artifact {name!r}", field="name")
    media = ARTIFACT_TYPES.get(p.suffix.lower()) or mimetypes.guess_type(p.name)[0] or "application/octet-stream"
    return FileResponse(p, media_type=media, headers={"X-Content-Type-Options": "nosniff",
                                                      "Content-Security-Policy": "default-src 'none'; sandbox"})
