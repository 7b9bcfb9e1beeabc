"""The web dashboard at ``/ui``: static HTML + plain JavaScript + CSS from ``api/ui/`` (no build step).

The page holds no secret and gets no data from here: the browser asks for the API key once per
session (``sessionStorage``) and calls the public ``/v1`` endpoints with it as a Bearer header, like
any other client. Only the files in ``api/ui/`` are served (a fixed list, no paths), with a strict
Content-Security-Policy (scripts and styles from this origin only, images from here or ``blob:``).

This router also carries the small read-only ``/v1`` endpoints the dashboard needs
(:mod:`api.routers.dashboard`, :mod:`api.routers.scene_view`, :mod:`api.routers.selection_view`), so
the app registers them with one ``include_router``.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, RedirectResponse

from api.problems import Problem
from api.routers import dashboard, scene_view, selection_view

UI_DIR = Path(__file__).resolve().parents[1] / "ui"
TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
         ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml", ".png": "image/png",
         ".ico": "image/x-icon"}
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
       "connect-src 'self'; font-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
HEADERS = {"Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer",
           "Cache-Control": "no-cache"}

router = APIRouter()
router.include_router(dashboard.router)
router.include_router(scene_view.router)
router.include_router(selection_view.router)


def _files() -> dict[str, Path]:
    """The servable files: plain files directly in api/ui with a known type (read once per request:
    a handful of stat calls)."""
    if not UI_DIR.is_dir():
        return {}
    return {p.name: p for p in UI_DIR.iterdir() if p.is_file() and not p.is_symlink() and p.suffix in TYPES}


@router.get("/ui", include_in_schema=False)
def ui_root() -> RedirectResponse:
    return RedirectResponse("/ui/", status_code=307)


@router.get("/ui/", include_in_schema=False)
def ui_index() -> FileResponse:
    return ui_file("index.html")


@router.get("/ui/{name}", include_in_schema=False)
def ui_file(name: str) -> FileResponse:
    p = _files().get(name)
    if p is None:
        raise Problem(404, f"no dashboard file {name!r}")
    return FileResponse(p, media_type=TYPES[p.suffix], headers=HEADERS)
