"""The dashboard page: `router` serves `/` (index.html), `/static/<file>` and `/view-info`.

No build step: web/static holds plain HTML, CSS and JS. The page talks to the REST API only;
`/view-info` tells it where the live viser view listens (its port from the running view, or
from settings.viser_port) and whether writes need the bearer token.

Wiring: `app.include_router(web.dashboard.router)` in `server.main.create_app`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse

STATIC_DIR = Path(__file__).resolve().parent / "static"
"""Where the page's files live."""

_MEDIA_TYPES: dict[str, str] = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".ico": "image/x-icon",
}

router = APIRouter(tags=["dashboard"])

_NO_CACHE = {"Cache-Control": "no-cache"}


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    """The dashboard page."""
    return FileResponse(STATIC_DIR / "index.html", media_type=_MEDIA_TYPES[".html"], headers=_NO_CACHE)


@router.get("/static/{name}", include_in_schema=False)
def static_file(name: str) -> FileResponse:
    """One file of web/static (flat directory; no path traversal)."""
    path = (STATIC_DIR / name).resolve()
    if path.parent != STATIC_DIR or not path.is_file() or path.suffix not in _MEDIA_TYPES:
        raise HTTPException(404, "not found")
    return FileResponse(path, media_type=_MEDIA_TYPES[path.suffix], headers=_NO_CACHE)


@router.get("/view-info", summary="Where the live 3-D view listens, and whether writes need the token")
def view_info(request: Request) -> dict[str, Any]:
    """{"viser_port": int | None, "writes_require_token": bool}."""
    state = request.app.state
    settings = getattr(state, "settings", None)
    port: int | None = None
    if hasattr(state, "view"):  # set by the lifespan: the running view (its bound port) or None
        view = state.view
        port = int(view.port) if view is not None and getattr(view, "port", None) else None
    elif settings is not None and getattr(settings, "viser_port", None):
        port = int(settings.viser_port)
    requires = False
    if settings is not None:
        from server.auth import writes_require_token

        requires = writes_require_token(settings)
    return {"viser_port": port, "writes_require_token": requires}
