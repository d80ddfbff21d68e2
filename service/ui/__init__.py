"""The team dashboard at ``/ui`` and the API docs (``/docs``, ``/redoc``), all served locally.

Pages (HTML shells; ``static/dashboard.js`` draws them from the same ``/v1`` JSON every client
reads, authenticated by the session cookie of :mod:`service.ui.session`):

- ``/ui/login``: log in with the team's API key (sets the cookie); ``/ui/logout``;
- ``/ui/``: the team's studies with status and live progress;
- ``/ui/studies/{id}``: convergence history (HF and LF objective and constraint, trust radius per
  iteration), the design variables over the iterations, the optimum with its x0 baseline and
  improvement, the Pareto front of a CCD study, the map of evaluated design points (the DOE),
  and per HF evaluation its time series and PSDs beside the DFSM's;
- ``/ui/models``, ``/ui/models/{id}``: the team's DFSMs and a fit report (bins, modes, damping,
  stability).

No asset comes from a CDN: plotly.js is the ``plotly.min.js`` of the pinned ``plotly`` PyPI
package, Swagger UI and ReDoc the files of the ``fastapi-offline`` package, both installed with
the service and served from their package folders (``/ui/static/vendor/plotly.min.js``,
``/static/docs/...``). Pages send a Content-Security-Policy allowing only this origin.
"""
from __future__ import annotations

import html
import json
from importlib import resources
from pathlib import Path
from typing import Optional
from urllib.parse import quote

from fastapi import APIRouter, FastAPI, Form, Request
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles

from .session import COOKIE, MAX_AGE_S, key_row_of, make_cookie, team_of_cookie

__all__ = ["install", "router", "plotly_js_path", "docs_assets_dir"]

STATIC = Path(__file__).resolve().parent / "static"
CSP = ("default-src 'self'; img-src 'self' data: blob:; style-src 'self' 'unsafe-inline'; script-src 'self'; "
       "connect-src 'self'; frame-ancestors 'none'; base-uri 'self'; form-action 'self'")

router = APIRouter(include_in_schema=False)


def plotly_js_path() -> Path:
    """``plotly.min.js`` of the installed ``plotly`` package (pinned in pyproject.toml)."""
    return Path(str(resources.files("plotly") / "package_data" / "plotly.min.js"))


def docs_assets_dir() -> Path:
    """Swagger UI and ReDoc files of the installed ``fastapi-offline`` package."""
    return Path(str(resources.files("fastapi_offline") / "static"))


def _team(request: Request):
    st = request.app.state
    session = st.read_sessions()
    try:
        team = team_of_cookie(request.cookies.get(COOKIE), session, st.settings.pepper())
        return None if team is None else {"id": team.id, "name": team.name}
    finally:
        session.close()


def _units() -> dict:
    from dfsm_core.channels import SIGNALS
    from dfsm_core.units import METRIC_UNITS, VARIABLE_UNITS

    return {"metrics": METRIC_UNITS, "variables": VARIABLE_UNITS,
            "signals": {k: s.si_unit.replace("-", " ") for k, s in SIGNALS.items()}}


def _page(title: str, page: str, team: Optional[dict], body: str = "", **data) -> HTMLResponse:
    attrs = " ".join(f'data-{k.replace("_", "-")}="{html.escape(str(v), quote=True)}"' for k, v in data.items())
    nav = ""
    if team:
        nav = (f'<nav><a href="/ui/">Studies</a><a href="/ui/models">Models</a><a href="/docs">API</a>'
               f'<span class="team">team {html.escape(team["name"])}</span>'
               f'<form method="post" action="/ui/logout"><button type="submit">Log out</button></form></nav>')
    units = html.escape(json.dumps(_units()), quote=True)
    doc = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)} - DFSM</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<link rel="stylesheet" href="/ui/static/style.css"></head>
<body data-page="{page}" data-units="{units}" {attrs}>
<header><a class="brand" href="/ui/">DFSM studies</a>{nav}</header>
<main id="main">{body}</main>
<script src="/ui/static/vendor/plotly.min.js"></script>
<script src="/ui/static/dashboard.js"></script>
</body></html>"""
    return HTMLResponse(doc, headers={"Content-Security-Policy": CSP, "Cache-Control": "no-store",
                                      "X-Content-Type-Options": "nosniff", "Referrer-Policy": "same-origin"})


def _login_redirect(request: Request) -> RedirectResponse:
    return RedirectResponse(f"/ui/login?next={quote(request.url.path)}", status_code=303)


@router.get("/")
def root() -> RedirectResponse:
    return RedirectResponse("/ui/", status_code=307)


@router.get("/ui")
def ui_root() -> RedirectResponse:
    return RedirectResponse("/ui/", status_code=307)


@router.get("/ui/login")
def login_page(request: Request, next: str = "/ui/", error: str = "") -> HTMLResponse:
    nxt = next if next.startswith("/ui/") else "/ui/"
    msg = f'<p class="error" id="login-error">{html.escape(error)}</p>' if error else ""
    body = f"""<section class="login"><h1>Log in</h1>
<p>Paste your team's API key (<code>dfsm team create NAME</code> or <code>dfsm key create TEAM</code> prints one).
The dashboard keeps a signed session cookie for 8 hours; revoking the key ends it.</p>{msg}
<form method="post" action="/ui/login"><input type="hidden" name="next" value="{html.escape(nxt, quote=True)}">
<label>API key <input type="password" name="key" id="api-key" autocomplete="off" required size="60"></label>
<button type="submit" id="login-submit">Log in</button></form></section>"""
    return _page("Log in", "login", None, body)


@router.post("/ui/login")
def login(request: Request, key: str = Form(""), next: str = Form("/ui/")) -> Response:
    st = request.app.state
    session = st.read_sessions()
    try:
        row = key_row_of(session, key, st.settings.pepper())
        cookie = make_cookie(row, st.settings.pepper()) if row is not None else None
    finally:
        session.close()
    nxt = next if next.startswith("/ui/") else "/ui/"
    if cookie is None:
        return RedirectResponse(f"/ui/login?next={quote(nxt)}&error={quote('Invalid or revoked API key')}",
                                status_code=303)
    resp = RedirectResponse(nxt, status_code=303)
    resp.set_cookie(COOKIE, cookie, max_age=MAX_AGE_S, httponly=True, samesite="strict", path="/",
                    secure=request.url.scheme == "https")
    return resp


@router.post("/ui/logout")
def logout() -> Response:
    resp = RedirectResponse("/ui/login", status_code=303)
    resp.delete_cookie(COOKIE, path="/", httponly=True, samesite="strict")
    return resp


@router.get("/ui/")
def studies_page(request: Request) -> Response:
    team = _team(request)
    if team is None:
        return _login_redirect(request)
    return _page("Studies", "studies", team)


@router.get("/ui/studies/{study_id}")
def study_page(study_id: int, request: Request) -> Response:
    team = _team(request)
    if team is None:
        return _login_redirect(request)
    return _page(f"Study {study_id}", "study", team, study_id=study_id)


@router.get("/ui/models")
def models_page(request: Request) -> Response:
    team = _team(request)
    if team is None:
        return _login_redirect(request)
    return _page("Models", "models", team)


@router.get("/ui/models/{model_id}")
def model_page(model_id: int, request: Request) -> Response:
    team = _team(request)
    if team is None:
        return _login_redirect(request)
    return _page(f"Model {model_id}", "model", team, model_id=model_id)


@router.get("/ui/static/vendor/plotly.min.js")
def plotly_js() -> FileResponse:
    return FileResponse(plotly_js_path(), media_type="text/javascript",
                        headers={"Cache-Control": "public, max-age=86400"})


def _docs_routes(app: FastAPI) -> None:
    from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html

    @app.get("/docs", include_in_schema=False)
    def swagger() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url=app.openapi_url, title=f"{app.title} - API",
                                   swagger_js_url="/static/docs/swagger-ui-bundle.js",
                                   swagger_css_url="/static/docs/swagger-ui.css",
                                   swagger_favicon_url="/static/docs/favicon.png",
                                   # no badge from the public validator service: nothing leaves this origin
                                   swagger_ui_parameters={"validatorUrl": None})

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(openapi_url=app.openapi_url, title=f"{app.title} - ReDoc",
                              redoc_js_url="/static/docs/redoc.standalone.js",
                              redoc_favicon_url="/static/docs/favicon.png", with_google_fonts=False)


def install(app: FastAPI) -> None:
    """Add the dashboard, its static files and the local API docs to ``app``."""
    app.include_router(router)
    _docs_routes(app)
    app.mount("/ui/static", StaticFiles(directory=STATIC), name="ui-static")
    app.mount("/static/docs", StaticFiles(directory=docs_assets_dir()), name="docs-static")
