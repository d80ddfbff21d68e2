"""Studies: submit, list, read, cancel, resume; poll iterations and evaluations; the optimum.

``POST /v1/studies`` validates the specification before anything is stored (422 whose
``detail`` starts with the path of the field: ``variables[0].lower: lower bound 0.3 must be
below upper bound 0.1 (variable 'omega_pc')``), creates the study (``queued``), commits, sends
its first control step and answers 201 at once. Clients then poll ``GET /v1/studies/{id}``
and the ``?after=N`` lists (only what is new). Every id of another team is 404 with the
same detail as a missing one.

Work is sent through ``app.state.dispatcher``: Celery when ``REDIS_URL`` is set, else the
in-process executor started with the app (the embedded default; :mod:`workers.executor`).
"""
from __future__ import annotations

from contextlib import asynccontextmanager
from typing import Annotated, Any, Callable, Optional, TypeVar

from fastapi import APIRouter, Depends, FastAPI, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials
from sqlalchemy import select
from sqlalchemy.orm import Session

from .. import idempotency as idem
from ..orchestration import studies as svc
from ..store import repository as repo
from ..store.models import Evaluation, Team
from ..deps import (INT32_MAX, ArtifactsDep, CurrentTeam, IdPath, Pagination, SessionDep, SettingsDep, _bearer,
                    current_team)
from ..schemas.common import ErrorPublic
from ..schemas.studies import (
    IterationPublic,
    IterationsPublic,
    OptimumPublic,
    ParetoPointPublic,
    ParetoPublic,
    StudiesPublic,
    StudyCreate,
    StudyEvaluationPublic,
    StudyEvaluationsPublic,
    StudyPublic,
    finite_or_none,
)

__all__ = ["router", "get_dispatcher", "BearerCredentials", "ReadPage", "team_read"]

T = TypeVar("T")

#: The ``Authorization: Bearer`` credentials (the same security scheme as ``CurrentTeam``).
BearerCredentials = Annotated[Optional[HTTPAuthorizationCredentials], Depends(_bearer)]


async def team_read(request: Request, credentials: Optional[HTTPAuthorizationCredentials],
                    read: Callable[[Session, Team], T]) -> T:
    """Authenticate and run ``read(session, team)`` in one worker thread, in one session.

    The read routes are ``async`` and call this instead of depending on ``SessionDep`` and
    ``CurrentTeam``: FastAPI runs every synchronous dependency, a synchronous handler and its
    response validation each in its own round trip through the thread pool (database, session
    in and out, settings, team, handler, response: seven per poll), and those hand-offs, not
    the queries, were most of a poll's cost (3.3 ms of CPU per poll, 1.5 ms now). The checks are
    :func:`service.deps.current_team`'s (the same 401); the session is a read-only one
    (``app.state.read_sessions``, autocommit: no ``BEGIN``/``ROLLBACK`` round trips), closed
    at the end, and ``read`` builds the response model before it closes. ``read`` must not
    write.
    """
    state = request.app.state

    def work() -> T:
        session = state.read_sessions()
        try:
            return read(session, current_team(credentials, session, state.settings, request))
        finally:
            session.close()

    return await run_in_threadpool(work)


async def read_page(
    offset: Annotated[int, Query(ge=0, le=INT32_MAX, description="Rows to skip.")] = 0,
    limit: Annotated[int, Query(ge=1, le=repo.MAX_PAGE, description="Rows to return (at most 1000).")] = 100,
) -> Pagination:
    """:func:`service.deps.pagination` (the same parameters) as a coroutine: no thread hop."""
    return Pagination(offset=offset, limit=limit)


#: ``?offset=&limit=`` of the read routes (the parameters of ``PaginationDep``).
ReadPage = Annotated[Pagination, Depends(read_page)]


@asynccontextmanager
async def _lifespan(app: FastAPI):
    dispatcher = getattr(app.state, "dispatcher", None)
    owned = False
    if dispatcher is None:
        dispatcher = app.state.make_dispatcher(app.state.settings, app.state.db.sessions, app.state.artifacts)
        app.state.dispatcher = dispatcher
        owned = True
    try:
        yield
    finally:
        if owned and hasattr(dispatcher, "stop"):
            dispatcher.stop()
        if owned:
            app.state.dispatcher = None


router = APIRouter(prefix="/studies", tags=["studies"], responses={401: {"model": ErrorPublic}},
                   lifespan=_lifespan)

_NOT_FOUND = {404: {"model": ErrorPublic, "description": "Missing, or another team's: `Study not found`."}}


def get_dispatcher(request: Request) -> Any:
    """The app's dispatcher (created on first use when the app was not started with its lifespan)."""
    d = getattr(request.app.state, "dispatcher", None)
    if d is None:
        st = request.app.state
        d = st.make_dispatcher(st.settings, st.db.sessions, st.artifacts)
        st.dispatcher = d
    return d


DispatcherDep = Annotated[Any, Depends(get_dispatcher)]


@router.post("", response_model=StudyPublic, status_code=status.HTTP_201_CREATED,
             responses={422: {"model": ErrorPublic, "description": "Invalid specification; the detail starts with "
                                                                   "the path of the field."}})
def submit_study(body: StudyCreate, team: CurrentTeam, session: SessionDep, dispatcher: DispatcherDep,
                 artifacts: ArtifactsDep, settings: SettingsDep, response: Response,
                 idempotency_key: idem.IdempotencyKeyHeader = None) -> StudyPublic:
    """Submit a study; it is queued at once and runs in the background (poll it).
    ``spec.dfsm`` may be ``{model_id: N}``: a stored model of the team (``/v1/models``). Other
    file fields must be under the server's allowed folders (``DFSM_SPEC_FILE_ROOTS``, none by
    default); the work a spec asks for is bounded (``DFSM_SPEC_MAX_*``: 422 naming the field and
    the limit). With an ``Idempotency-Key``, a retry returns the first study
    (``Idempotent-Replayed: true``). The body may also be YAML (``Content-Type:
    application/yaml``): the study file as it is."""
    key = idem.check_key(idempotency_key)
    digest = idem.request_hash(body.model_dump(mode="json")) if key else None
    if key:
        first = idem.lookup(session, team.id, "studies", key, digest)
        if first is not None:
            return _replayed(response, repo.get_study(session, first, team_id=team.id, with_state=False))
    study = svc.submit_study(session, team.id, body.spec, name=body.name, artifacts=artifacts, settings=settings)
    if key and not idem.remember(session, team.id, "studies", key, digest, study.id):
        first = idem.lookup(session, team.id, "studies", key, digest)  # a concurrent retry won
        return _replayed(response, repo.get_study(session, first, team_id=team.id, with_state=False))
    session.commit()
    svc.kick(dispatcher, study.id)  # only after the commit
    response.headers["Location"] = f"/v1/studies/{study.id}"
    return StudyPublic.model_validate(study)


def _replayed(response: Response, study) -> StudyPublic:
    response.headers["Location"] = f"/v1/studies/{study.id}"
    response.headers[idem.REPLAYED_HEADER] = "true"
    return StudyPublic.model_validate(study)


@router.get("", response_model=StudiesPublic)
async def list_studies(request: Request, credentials: BearerCredentials, page: ReadPage,
                       status_: Annotated[Optional[str], Query(alias="status", description="Only this status.")] = None,
                       ) -> StudiesPublic:
    """The team's studies, newest first: ``{data: [...], count: N}``."""
    def read(session: Session, team: Team) -> StudiesPublic:
        rows, count = repo.list_studies(session, team.id, offset=page.offset, limit=page.limit, status=status_)
        return StudiesPublic(data=[StudyPublic.model_validate(r) for r in rows], count=count)

    return await team_read(request, credentials, read)


@router.get("/{study_id}", response_model=StudyPublic, responses=_NOT_FOUND)
async def read_study(study_id: IdPath, request: Request, credentials: BearerCredentials) -> StudyPublic:
    """One of the team's studies with its progress."""
    def read(session: Session, team: Team) -> StudyPublic:
        return StudyPublic.model_validate(repo.get_study(session, study_id, team_id=team.id, with_state=False))

    return await team_read(request, credentials, read)


@router.post("/{study_id}/cancel", response_model=StudyPublic, responses=_NOT_FOUND)
def cancel_study(study_id: IdPath, team: CurrentTeam, session: SessionDep, dispatcher: DispatcherDep) -> StudyPublic:
    """Cancel a study: nothing new starts, its queued work is taken out of the queues, and its
    running LF/HF work stops within a few seconds (the workers poll for it; a running HF row goes
    back to pending). A finished study keeps its
    status. A study of the team held back by the team's limit of running studies may start."""
    study = svc.cancel_study(session, team.id, study_id)
    session.commit()
    public = StudyPublic.model_validate(study)
    if public.status == "cancelled":  # nothing of it stays queued (a finished study has nothing queued)
        svc.purge_cancelled(dispatcher, session, study_id)
        session.commit()
    for sid in svc.held_studies(session, team.id):
        svc.kick(dispatcher, sid)
    return public


@router.post("/{study_id}/resume", response_model=StudyPublic,
             responses={**_NOT_FOUND, 409: {"model": ErrorPublic, "description": "Not cancelled or failed."}})
def resume_study(study_id: IdPath, team: CurrentTeam, session: SessionDep, dispatcher: DispatcherDep) -> StudyPublic:
    """Resume a cancelled or failed study from its last saved optimizer state."""
    study = svc.resume_study(session, team.id, study_id)
    session.commit()
    svc.kick(dispatcher, study.id, resumed=True)
    return StudyPublic.model_validate(study)


@router.delete("/{study_id}", status_code=status.HTTP_204_NO_CONTENT,
               responses={**_NOT_FOUND, 409: {"model": ErrorPublic, "description": "Queued or running: cancel first."}})
def delete_study(study_id: IdPath, team: CurrentTeam, session: SessionDep) -> Response:
    """Delete a finished, failed or cancelled study (its iterations, Pareto points and HF
    requests); its evaluations stay in the team's HF cache."""
    svc.delete_study(session, team.id, study_id)
    session.commit()
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{study_id}/iterations", response_model=IterationsPublic, responses=_NOT_FOUND)
async def list_iterations(study_id: IdPath, request: Request, credentials: BearerCredentials, page: ReadPage,
                          after: Annotated[Optional[int], Query(ge=0, le=INT32_MAX,
                                                                description="Only iterations with seq > after (seq = "
                                                                            "index + 1, like the evaluations' cursor: "
                                                                            "`after=0` is every iteration).")] = None,
                          ) -> IterationsPublic:
    """The study's iterations by index (poll with ``?after=<last seq>``; ``seq`` is 1-based,
    ``index`` 0-based, so ``?after=0`` includes iteration 0)."""
    def read(session: Session, team: Team) -> IterationsPublic:
        rows, count = repo.list_iterations(session, study_id, team_id=team.id,
                                           after=None if after is None else after - 1,
                                           offset=page.offset, limit=page.limit)
        return IterationsPublic(data=[IterationPublic.model_validate(r) for r in rows], count=count)

    return await team_read(request, credentials, read)


@router.get("/{study_id}/evaluations", response_model=StudyEvaluationsPublic, responses=_NOT_FOUND)
async def list_study_evaluations(study_id: IdPath, request: Request, credentials: BearerCredentials, page: ReadPage,
                                 after: Annotated[Optional[int], Query(ge=0, le=INT32_MAX, description="Only evaluations with seq > after.")] = None,
                                 ) -> StudyEvaluationsPublic:
    """Every evaluation the study used, cached ones included, in the order it used them
    (``seq``; poll with ``?after=<last seq>``)."""
    def read(session: Session, team: Team) -> StudyEvaluationsPublic:
        study = repo.get_study(session, study_id, team_id=team.id)
        ids = svc.study_rows(study)
        seqs = [(i + 1, eid) for i, eid in enumerate(ids) if after is None or i + 1 > after]
        window = seqs[page.offset:page.offset + page.limit]
        rows = {r.id: r for r in session.scalars(select(Evaluation).where(
            Evaluation.id.in_([e for _, e in window]), Evaluation.team_id == team.id))} if window else {}
        data = [StudyEvaluationPublic.of(rows[e], seq=n, cached=rows[e].study_id != study_id)
                for n, e in window if e in rows]
        return StudyEvaluationsPublic(data=data, count=len(seqs))

    return await team_read(request, credentials, read)


@router.get("/{study_id}/optimum", response_model=OptimumPublic,
            responses={404: {"model": ErrorPublic, "description": "`Study not found`, or no optimum yet (the detail "
                                                                  "says why)."}})
async def read_optimum(study_id: IdPath, request: Request, credentials: BearerCredentials) -> OptimumPublic:
    """The optimum of a finished study (404 until it is done)."""
    def read(session: Session, team: Team) -> OptimumPublic:
        study = repo.get_study(session, study_id, team_id=team.id, with_state=False)
        opt = svc.get_optimum(study)
        return OptimumPublic.model_validate({"study_id": study.id, **finite_or_none(opt)})

    return await team_read(request, credentials, read)


@router.get("/{study_id}/pareto", response_model=ParetoPublic, responses=_NOT_FOUND)
async def read_pareto(study_id: IdPath, request: Request, credentials: BearerCredentials) -> ParetoPublic:
    """The Pareto front of a multi-objective study (empty for a single-objective one)."""
    def read(session: Session, team: Team) -> ParetoPublic:
        rows = repo.list_pareto_points(session, study_id, team_id=team.id)
        return ParetoPublic(data=[ParetoPointPublic.model_validate(r) for r in rows], count=len(rows))

    return await team_read(request, credentials, read)
