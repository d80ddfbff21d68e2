"""The FastAPI application: ``create_app(settings)``, everything under ``/v1``, docs at ``/docs``.

``create_app`` refuses to build an app on a database whose schema is missing or not at the
head of the shipped migrations (:class:`~service.store.schema.SchemaError`, whose message
names ``dfsm db upgrade``); it never creates tables itself.

Every error answer is RFC 9457 problem details (``application/problem+json``:
``type``, ``title``, ``status``, ``detail``, and ``field``/``errors`` for bad input;
:mod:`service.problems`):

- 401 ``Invalid or missing API key``;
- 404 with a fixed detail per resource (``Dataset not found``) for a missing id and for
  another team's id alike (:class:`~service.store.repository.NotFound`);
- 409 for conflicts (:class:`~service.store.repository.Conflict`, stale optimizer state, an HF
  request that is already answered, an ``Idempotency-Key`` reused with another request);
- 413 for a body beyond ``DFSM_MAX_BODY_BYTES`` (JSON; refused before it is parsed) or an
  upload beyond ``DFSM_MAX_UPLOAD_BYTES``; 415 for uploads that are not multipart;
- 422 for bad input: request validation (``errors`` names each field, never echoing the
  input), every integer beyond its column's range, and every ``ValueError``, which includes
  every error of :mod:`dfsm_core` (its message as detail, cut to 2000 characters);
- 503 ``Database unavailable`` when the database cannot be reached;
- 500 ``Internal server error`` otherwise, logged with its traceback, never sent (and the
  connection is kept).
"""
from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from typing import Optional

from fastapi import FastAPI

from . import __version__
from .store.artifacts import ArtifactStore
from .store.settings import Settings, get_settings
from .store.schema import check_schema
from .store.session import make_engine, make_read_session_factory, make_session_factory
from .deps import Database, KeyCache
from .problems import BodyLimit, CatchAll, install_problem_handlers, problem_openapi
from .routes import datasets, evaluations, health, hf_requests, studies, teams
from .routes import models as models_routes
from .wiring import make_dispatcher

__all__ = ["create_app", "API_PREFIX"]

logger = logging.getLogger(__name__)

API_PREFIX = "/v1"

DESCRIPTION = """\
Controller and control co-design studies of floating offshore wind turbines with a derivative
function surrogate model (DFSM, low fidelity) and OpenFAST (high fidelity).

Authenticate with a team API key: `Authorization: Bearer dfsm_...` (`dfsm team create NAME`).
List routes paginate with `?offset=&limit=` and answer `{"data": [...], "count": N}`.
"""


def _preload_request_imports(settings: Settings) -> None:
    """Import now what the first requests would otherwise import.

    ``POST /v1/studies`` validates the specification with the study layer, which
    :mod:`service.orchestration.studies` and :mod:`service.orchestration.study_specs` import lazily (the CLI's
    numerical commands must not pay for it), and the first Celery message loads kombu's Redis
    transport. Imported inside a request they take 1-2 s of CPU holding the GIL (NumPy,
    SciPy, Numba, the optimizer) and stall every request of the process meanwhile: polls of
    1-2 s were measured after each API process's first submission. A server imports them
    before it serves.
    """
    import dfsm_core.studies  # noqa: F401
    import service.orchestration.study_specs  # noqa: F401

    if settings.redis_url:
        import kombu.transport.redis  # noqa: F401


def _freeze_heap() -> None:
    """Move every object alive now (the preloaded NumPy, SciPy, Numba, SQLAlchemy, pydantic:
    about 200 000 objects) out of the garbage collector's reach (:func:`gc.freeze`).

    A full (generation 2) collection traverses every tracked object; with the preloaded
    libraries one took about 180 ms of CPU (measured on this 2-core machine under load),
    holding the GIL, during which the process answers nothing. Python runs one when the
    objects that survived since the last one exceed a quarter of the old ones: right after the
    imports that is soon, so the first one used to fall on an early request. Collected and
    frozen here, at start-up, a later full collection only walks what was allocated since. (In
    1530 requests of a poll/submit mix no further full collection ran, frozen or not.)
    """
    import gc

    gc.collect()
    gc.freeze()


def _shorter_gil_turns(ms: float) -> None:
    """Set the interpreter's switch interval to ``ms`` milliseconds (``DFSM_GIL_SWITCH_MS``).

    A read route's database work runs in a worker thread; each time that thread comes back
    from a query it needs the GIL, and when another thread holds it (the event loop parsing
    requests, a submit validating its spec in another worker thread) it waits until the holder
    blocks or its switch interval ends: Python's default of 5 ms per hand-off, two or three
    hand-offs per poll, is the size of the poll latency tail measured under load. Shorter turns
    cost a little throughput on CPU-bound threads, of which an API process has few.
    """
    import sys

    sys.setswitchinterval(float(ms) / 1000.0)


class _ServerTiming:
    """ASGI middleware (``DFSM_SERVER_TIMING=1``): add ``Server-Timing: app;dur=<ms>``, the time
    from the request's arrival in the app to the start of its answer, in-flight wait included.
    A client then tells the time spent in the app (handlers, database, waiting for a thread)
    from the time spent outside it (the event loop, the socket, the OS scheduler)."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        import time

        t0 = time.perf_counter()

        async def timed(message):
            if message["type"] == "http.response.start":
                dur = (time.perf_counter() - t0) * 1e3
                message = {**message, "headers": list(message.get("headers", [])) +
                           [(b"server-timing", f"app;dur={dur:.3f}".encode())]}
            await send(message)

        await self.app(scope, receive, timed)


class _InFlightLimit:
    """ASGI middleware: at most ``limit`` HTTP requests in the app at once; the others wait in
    the event loop, holding neither a thread nor a database connection.

    A synchronous route's dependencies and handler run in separate thread trips and its
    session keeps its connection in between. With more requests in flight than the pool has
    connections, every thread can end up waiting for a connection held by a request that
    waits for a thread (measured: 100 simultaneous submits to one process hung 30 s, then
    500s). With ``limit`` <= the pool's connections, each admitted request can get one.
    """

    def __init__(self, app, limit: int) -> None:
        self.app, self.limit = app, max(1, int(limit))
        self._sem = None

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        if self._sem is None:  # made in the running loop
            import anyio

            self._sem = anyio.Semaphore(self.limit)
        async with self._sem:
            await self.app(scope, receive, send)


def _pool_capacity(engine) -> int:
    """Connections ``engine``'s pool can hand out at once (pool size + overflow)."""
    pool = engine.pool
    size = getattr(pool, "size", None)
    if not callable(size):  # NullPool / StaticPool / SingletonThreadPool: no queue to exhaust
        return 40
    overflow = max(0, int(getattr(pool, "_max_overflow", 0)))
    return max(1, int(size()) + overflow)


def create_app(settings: Optional[Settings] = None) -> FastAPI:
    """Build the API for ``settings`` (default: from the environment).

    Raises
    ------
    service.store.schema.SchemaError
        The database has no schema or an old one (the message says to run ``dfsm db upgrade``).
    sqlalchemy.exc.OperationalError
        The database cannot be reached.
    """
    settings = settings or get_settings()
    _preload_request_imports(settings)
    if settings.gc_freeze and settings.env != "test":
        _freeze_heap()
    if settings.gil_switch_ms > 0 and settings.env != "test":
        _shorter_gil_turns(settings.gil_switch_ms)
    engine = make_engine(settings.database_url, **settings.engine_options())
    try:
        check_schema(engine)
    except BaseException:
        engine.dispose()
        raise
    store = ArtifactStore(settings.artifact_dir).ensure()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        try:
            yield
        finally:
            engine.dispose()

    app = FastAPI(
        title="DFSM multi-fidelity optimization service",
        version=__version__,
        description=DESCRIPTION,
        docs_url=None,  # served by service.ui with local assets (no CDN)
        redoc_url=None,
        openapi_url="/openapi.json",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.db = Database(engine=engine, sessions=make_session_factory(engine))
    app.state.read_sessions = make_read_session_factory(engine)  # the GET routes' (autocommit)
    app.state.key_cache = KeyCache(settings.key_cache_s) if settings.key_cache_s > 0 else None
    app.state.artifacts = store
    app.state.make_dispatcher = make_dispatcher  # the routes build the dispatcher with it on start
    install_problem_handlers(app)
    for module in (health, teams, datasets, studies, evaluations, hf_requests):
        app.include_router(module.router, prefix=API_PREFIX)
    app.include_router(models_routes.router, prefix=API_PREFIX)
    from .routes import analysis

    app.include_router(analysis.router, prefix=API_PREFIX)
    from . import ui

    ui.install(app)  # the dashboard at /ui, Swagger UI and ReDoc served locally
    _problem_openapi(app)
    # innermost first: the catch-all sees every exception of the app, the body limit refuses
    # an oversized body before anything reads it, the in-flight limit is outermost
    app.add_middleware(CatchAll)
    from .yaml_body import YamlBodyMiddleware

    app.add_middleware(YamlBodyMiddleware)  # POST /v1/studies also takes the study file as YAML
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    app.add_middleware(_InFlightLimit, limit=_pool_capacity(engine))
    if settings.server_timing:
        app.add_middleware(_ServerTiming)
    return app


def _problem_openapi(app: FastAPI) -> None:
    """The OpenAPI document with every error response as problem details (built once)."""
    base = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            app.openapi_schema = problem_openapi(base(), public_paths=(f"{API_PREFIX}/health",))
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
