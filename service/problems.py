"""One error shape for every 4xx/5xx answer: RFC 9457 problem details.

Every error the API sends is ``application/problem+json``::

    {"type": "about:blank", "title": "Unprocessable Content", "status": 422,
     "detail": "spec.variables[0].lower: lower bound 0.3 must be below upper bound 0.1",
     "field": "spec.variables[0].lower",
     "errors": [{"field": "spec.variables[0].lower", "msg": "...", "type": "value_error"}]}

- ``type`` is ``about:blank`` (the status code says what kind of problem it is) and ``title``
  the status code's phrase;
- ``detail`` is always one string, at most :data:`MAX_DETAIL` characters (a long message is
  cut, never the whole input echoed back);
- ``field`` names the offending field when there is one (``spec.x``, the query parameter
  ``after``, the path parameter ``study_id``), and ``errors`` lists every field error of a
  request that failed validation (``field``, ``msg``, ``type``; the input itself is never
  included).

This module installs the exception handlers, the ASGI middlewares that cap request bodies
(:class:`BodyLimit`) and turn any unhandled exception into a problem 500 without dropping the
connection (:class:`CatchAll`), and rewrites the OpenAPI document so that every documented
error response is the :class:`Problem` schema (:func:`problem_openapi`).
"""
from __future__ import annotations

import json
import logging
import re
from http import HTTPStatus
from typing import Any, Optional, Sequence

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

__all__ = ["Problem", "ProblemError", "PROBLEM_MEDIA", "MAX_DETAIL", "problem_response", "install_problem_handlers",
           "BodyLimit", "CatchAll", "problem_openapi", "field_of"]

logger = logging.getLogger(__name__)

PROBLEM_MEDIA = "application/problem+json"
#: Characters of ``detail`` (and of each error's ``msg``) sent at most.
MAX_DETAIL = 2000
_MAX_ERRORS = 20


class ProblemError(BaseModel):
    """One field error of a request that failed validation."""

    field: str = Field(description="The field: body fields as `spec.variables[0].lower`, query and path "
                                   "parameters by name.")
    msg: str
    type: str = Field(description="The kind of error (pydantic's error type, or `value_error`).")


class Problem(BaseModel):
    """Every error answer (RFC 9457 problem details, `application/problem+json`)."""

    model_config = ConfigDict(extra="allow", json_schema_extra={"additionalProperties": True})

    type: str = Field("about:blank", description="A URI naming the kind of problem; `about:blank`: the status "
                                                 "code says it.")
    title: str = Field(description="The status code's phrase (`Not Found`).")
    status: int = Field(description="The HTTP status code.")
    detail: str = Field(description="What went wrong, for a human; for a bad field it starts with the field.")
    field: Optional[str] = Field(None, description="The offending field, when there is one.")
    errors: Optional[list[ProblemError]] = Field(None, description="Every field error (request validation).")


def _cut(text: str, limit: int = MAX_DETAIL) -> str:
    text = str(text)
    return text if len(text) <= limit else text[: limit - 1] + "…"


_FIELD_PREFIX = re.compile(r"^([A-Za-z_][\w]*(?:\[\d+\]|\.[A-Za-z_][\w]*)*)(?: \([^)]*\))?: ")


def field_of(message: str) -> Optional[str]:
    """The field a validation message starts with (``variables[0].lower: ...`` -> that path)."""
    m = _FIELD_PREFIX.match(str(message))
    return m.group(1) if m else None


def _title(status: int) -> str:
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def problem_response(status: int, detail: Any, *, field: Optional[str] = None,
                     errors: Optional[Sequence[dict]] = None, headers: Optional[dict] = None,
                     **extra: Any) -> JSONResponse:
    """A problem-details response (``detail`` cut to :data:`MAX_DETAIL` characters)."""
    body: dict[str, Any] = {"type": "about:blank", "title": _title(status), "status": int(status),
                            "detail": _cut(detail if isinstance(detail, str) else _detail_text(detail))}
    if field:
        body["field"] = field
    if errors:
        body["errors"] = list(errors)
    body.update(extra)
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_MEDIA)


def _detail_text(detail: Any) -> str:
    if detail is None:
        return ""
    try:
        return json.dumps(detail, default=str)
    except (TypeError, ValueError):
        return str(detail)


def _loc_field(loc: Sequence[Any]) -> str:
    parts = list(loc)
    if parts and parts[0] in ("body", "query", "path", "header", "cookie"):
        parts = parts[1:]
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += ("." if out else "") + str(p)
    return out or "body"


def _validation_errors(exc: RequestValidationError) -> list[dict]:
    out = []
    for e in exc.errors()[:_MAX_ERRORS]:
        out.append({"field": _loc_field(e.get("loc", ())), "msg": _cut(e.get("msg", ""), 300),
                    "type": str(e.get("type", "value_error"))})
    return out


def _allowed_methods(request: Request) -> list[str]:
    """Every method the OpenAPI document names at the request's path (Starlette's own ``Allow``
    names only the first route that matched the path)."""
    app = request.app
    table = getattr(app.state, "_allow_table", None)
    if table is None:
        table = []
        for path, item in app.openapi().get("paths", {}).items():
            rx = re.compile("^" + re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(path)) + "$")
            methods = sorted(m.upper() for m in item if m in ("get", "post", "put", "patch", "delete"))
            table.append((rx, methods))
        app.state._allow_table = table
    found: set[str] = set()
    for rx, methods in table:
        if rx.match(request.url.path):
            found.update(methods)
    if "GET" in found:
        found.add("HEAD")
    return sorted(found)


def install_problem_handlers(app: FastAPI) -> None:
    """Problem-details handlers for HTTP errors, request validation and the service's errors."""
    from sqlalchemy.exc import DataError, OperationalError

    from .store import repository as repo

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        if exc.status_code == 405:
            allow = _allowed_methods(request)
            if request.method == "OPTIONS" and allow:
                return Response(status_code=204, headers={"Allow": ", ".join(allow + ["OPTIONS"])})
            return problem_response(405, f"method {request.method} is not allowed here; allowed: {', '.join(allow)}",
                                    headers={"Allow": ", ".join(allow)})
        detail = exc.detail if exc.detail is not None else _title(exc.status_code)
        field = getattr(exc, "field", None) or (field_of(detail) if exc.status_code == 422 else None)
        return problem_response(exc.status_code, detail, field=field, headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        errors = _validation_errors(exc)
        first = errors[0] if errors else {"field": "body", "msg": "invalid request"}
        more = len(exc.errors()) - 1
        detail = f"{first['field']}: {first['msg']}" + (f" (and {more} more error(s))" if more > 0 else "")
        return problem_response(422, detail, field=first["field"], errors=errors)

    @app.exception_handler(repo.NotFound)
    async def _not_found(request: Request, exc: repo.NotFound):
        return problem_response(404, exc.detail)

    @app.exception_handler(repo.Conflict)
    async def _conflict(request: Request, exc: repo.Conflict):
        return problem_response(409, str(exc))

    @app.exception_handler(ValueError)
    async def _bad_value(request: Request, exc: ValueError):
        # dfsm_core errors (DFSMError, DataError, DimensionError) are ValueErrors.
        msg = str(exc)
        return problem_response(422, msg, field=field_of(msg))

    @app.exception_handler(DataError)
    async def _db_range(request: Request, exc: DataError):
        # a value the database cannot store (an integer beyond its column): bad input, never a 500
        logger.warning("database refused a value on %s %s: %s", request.method, request.url.path, exc.orig)
        return problem_response(422, "a value of the request is out of the range the service stores")

    @app.exception_handler(OperationalError)
    async def _db_down(request: Request, exc: OperationalError):
        logger.error("database error on %s %s: %s", request.method, request.url.path, exc)
        return problem_response(503, "Database unavailable")


class BodyLimit:
    """ASGI middleware: refuse a request body beyond ``limit`` bytes with a problem 413, before
    the app parses it (a ``Content-Length`` beyond the limit is refused without reading a byte;
    a chunked body is counted while it streams). ``multipart/form-data`` bodies (the uploads)
    are left to the upload routes, which stream them to disk with their own cap
    (``DFSM_MAX_UPLOAD_BYTES``)."""

    def __init__(self, app, limit: int, setting: str = "DFSM_MAX_BODY_BYTES") -> None:
        self.app, self.limit, self.setting = app, int(limit), setting

    def _refuse(self):
        return problem_response(413, f"the request body is larger than the limit of {self.limit} bytes "
                                     f"({self.setting})")

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.lower(): v for k, v in scope.get("headers", ())}
        ctype = headers.get(b"content-type", b"").decode("latin-1").lower()
        if ctype.startswith("multipart/"):
            return await self.app(scope, receive, send)
        length = headers.get(b"content-length")
        if length is not None:
            try:
                n = int(length)
            except ValueError:
                n = -1
            if n < 0:
                return await problem_response(400, "invalid Content-Length header")(scope, receive, send)
            if n > self.limit:
                return await self._refuse()(scope, receive, send)
        seen = 0
        refused = False

        async def counted():
            nonlocal seen, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    # answer now; the app sees the client gone, and whatever it sends is dropped
                    refused = True
                    await self._refuse()(scope, receive, send)
                    return {"type": "http.disconnect"}
            return message

        async def guarded(message):
            if not refused:
                await send(message)

        try:
            await self.app(scope, counted, guarded)
        except Exception:  # noqa: BLE001 - the app's reaction to the disconnect we made
            if not refused:
                raise


class CatchAll:
    """ASGI middleware: an unhandled exception becomes a problem 500 (logged with its traceback,
    never sent), and the exception is not re-raised, so the server keeps the connection
    (Starlette's own handler re-raises, and uvicorn then closes a keep-alive connection)."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = False

        async def tracked(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracked)
        except Exception:  # noqa: BLE001 - logged, answered as a 500
            logger.exception("unhandled error on %s %s", scope.get("method"), scope.get("path"))
            if started:
                raise
            await problem_response(500, "Internal server error")(scope, receive, send)


# ----------------------------------------------------------------------------- OpenAPI
_REF = "#/components/schemas/Problem"
_DESCRIPTIONS = {
    "400": "Malformed request (problem details).",
    "401": "Missing, unknown or revoked API key: `Invalid or missing API key`.",
    "404": "Not found (problem details).",
    "405": "Method not allowed; the `Allow` header lists the methods.",
    "409": "Conflict (problem details).",
    "413": "The request body is larger than the limit (`DFSM_MAX_BODY_BYTES`, or `DFSM_MAX_UPLOAD_BYTES` for "
           "uploads).",
    "415": "Not the expected media type.",
    "422": "Invalid input: `detail` starts with the field, `field` names it, `errors` lists every field error.",
    "500": "Internal server error (logged; no traceback is sent).",
    "503": "Database unavailable.",
}


def problem_openapi(schema: dict, *, public_paths: Sequence[str] = ()) -> dict:
    """Rewrite FastAPI's OpenAPI document: every 4xx/5xx response is a :class:`Problem` in
    ``application/problem+json``, and each operation documents the errors it can send (401
    unless public, 404 with a path parameter, 413/422 with a body or parameters, 500, 503)."""
    comps = schema.setdefault("components", {}).setdefault("schemas", {})
    comps.pop("HTTPValidationError", None)
    comps.pop("ValidationError", None)
    comps["Problem"] = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
    pe = comps["Problem"].pop("$defs", {})
    comps.update(pe)
    problem_content = {PROBLEM_MEDIA: {"schema": {"$ref": _REF}}}
    for path, item in schema.get("paths", {}).items():
        for method, op in item.items():
            if method not in ("get", "post", "put", "patch", "delete"):
                continue
            responses = op.setdefault("responses", {})
            params = op.get("parameters", [])
            codes = {"500", "503"}
            if path not in public_paths:
                codes.add("401")
            if any(p.get("in") == "path" for p in params):
                codes.add("404")
            if params or "requestBody" in op:
                codes.add("422")
            if "requestBody" in op:
                codes.update({"400", "413"})
            for code in codes:
                responses.setdefault(code, {"description": _DESCRIPTIONS[code]})
            for code, resp in responses.items():
                if code[:1] in ("4", "5"):
                    resp["content"] = dict(problem_content)
                    if resp.get("description") in (None, "", "Validation Error"):
                        resp["description"] = _DESCRIPTIONS.get(code, "Error (problem details).")
    return schema
