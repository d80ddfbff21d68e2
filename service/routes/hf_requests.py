"""HF requests: list what the team's ``external`` studies wait for, download, answer.

============================================  ================================================
``GET /v1/hf-requests?status=&study_id=``     the team's requests (``status=pending``: what
                                              waits for an upload), ``{data, count}``
``GET /v1/studies/{id}/hf-requests``          the same for one study
``GET /v1/hf-requests/{id}``                  one request: design point, cases (file to send
                                              per case, recorded run name), channels
``GET /v1/hf-requests/{id}/bundle``           the bundle ``.zip`` (streamed)
``POST /v1/hf-requests/{id}/results``         multipart, field ``files``: one OpenFAST output
                                              (``<case_id>.outb`` / ``.out``) per case
============================================  ================================================

The upload is streamed to a staging folder with the size cap of every upload (413 naming
``DFSM_MAX_UPLOAD_BYTES``), then validated whole (422 naming every bad file and why: a name
the request does not expect, a case without a file, a missing channel, a truncated or NaN
file, a run of another case); nothing is stored unless every file is good. A request that
is already answered is 409 (``HF request N is already answered ...``), and nothing changes.
On success the files and rows are stored in one transaction and the study resumes (its next
control step is sent through the app's dispatcher, Celery or the in-process executor).
Another team's request is 404 ``HF request not found``, like a missing one.
"""
from __future__ import annotations

from typing import Annotated, Any, Optional

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from sqlalchemy.orm import Session

from .. import hf_requests as svc
from .. import idempotency as idem
from ..store.artifacts import ArtifactStore
from ..store import repository as repo
from ..deps import ArtifactsDep, CurrentTeam, IdPath, INT32_MAX, PaginationDep, SessionDep, SettingsDep
from ..schemas.common import ErrorPublic
from ..uploads import multipart_files_body
from ..schemas.hf_requests import HFRequestPublic, HFRequestsPublic
from ..uploads import ParsedUpload, UploadError, parse_upload
from .studies import get_dispatcher

__all__ = ["router"]

router = APIRouter(tags=["hf-requests"], responses={401: {"model": ErrorPublic}})

DispatcherDep = Annotated[Any, Depends(get_dispatcher)]
_NOT_FOUND = {404: {"model": ErrorPublic, "description": "Missing, or another team's: `HF request not found`."}}
StatusQuery = Annotated[Optional[str], Query(alias="status", description="Only this status: pending, uploaded, done.")]

_UPLOAD_BODY = multipart_files_body(
    svc.FILE_FIELD, "One OpenFAST output per case of the request, named <case_id>.outb or <case_id>.out.")


def _page(session: Session, store: ArtifactStore, rows: list, count: int) -> HFRequestsPublic:
    statuses = svc.studies_of(session, [r.study_id for r in rows])
    return HFRequestsPublic(data=[svc.to_public(session, r, store, statuses.get(r.study_id)) for r in rows],
                            count=count)


@router.get("/hf-requests", response_model=HFRequestsPublic)
def list_hf_requests(team: CurrentTeam, session: SessionDep, store: ArtifactsDep, page: PaginationDep,
                     status_: StatusQuery = None,
                     study_id: Annotated[Optional[int], Query(ge=1, le=INT32_MAX, description="Only this study's.")] = None,
                     ) -> HFRequestsPublic:
    """The team's HF requests by id (``?status=pending``: the ones waiting for results)."""
    rows, count = repo.list_team_hf_requests(session, team.id, status=status_, study_id=study_id,
                                             offset=page.offset, limit=page.limit)
    return _page(session, store, rows, count)


@router.get("/studies/{study_id}/hf-requests", response_model=HFRequestsPublic,
            responses={404: {"model": ErrorPublic, "description": "`Study not found`."}})
def list_study_hf_requests(study_id: IdPath, team: CurrentTeam, session: SessionDep, store: ArtifactsDep,
                           page: PaginationDep, status_: StatusQuery = None) -> HFRequestsPublic:
    """One study's HF requests by id."""
    rows, count = repo.list_team_hf_requests(session, team.id, status=status_, study_id=study_id,
                                             offset=page.offset, limit=page.limit)
    return _page(session, store, rows, count)


@router.get("/hf-requests/{request_id}", response_model=HFRequestPublic, responses=_NOT_FOUND)
def read_hf_request(request_id: IdPath, team: CurrentTeam, session: SessionDep, store: ArtifactsDep) -> HFRequestPublic:
    """One HF request: the design point, per case the file to send back, the channels it must hold."""
    return svc.to_public(session, repo.get_hf_request(session, request_id, team_id=team.id), store)


@router.get("/hf-requests/{request_id}/bundle", response_class=FileResponse, responses={
    **_NOT_FOUND, 200: {"content": {"application/zip": {}}, "description": "The bundle (.zip)."}})
def download_bundle(request_id: IdPath, team: CurrentTeam, session: SessionDep, store: ArtifactsDep) -> FileResponse:
    """The request's bundle: ``manifest.json``, ``README.txt``, ``DISCON.IN``, the wind/wave inputs
    (or case decks) per case. Streamed from the artifact folder."""
    req = repo.get_hf_request(session, request_id, team_id=team.id)
    if not req.bundle_path or not store.exists(req.bundle_path):
        raise repo.NotFound("HF request bundle not found")
    return FileResponse(store.path(req.bundle_path), media_type="application/zip",
                        filename=f"hf_request_{req.id}.zip")


def _precheck(session: Session, team_id: int, request_id: int, key: Optional[str]) -> bool:
    """404 / 409 before the (long) upload; True when ``key`` was used before (a retry: the
    answer is decided once the body is read)."""
    repo.get_hf_request(session, request_id, team_id=team_id)
    used = bool(key) and idem.exists(session, team_id, "hf_results", key)
    if not used:
        svc.check_pending(session, team_id, request_id)
    session.rollback()  # end the read transaction before the (long) upload
    return used


def _digest(request_id: int, parsed: ParsedUpload) -> str:
    return idem.request_hash({"request_id": int(request_id),
                              "fields": {k: list(v) for k, v in sorted(parsed.fields.items())},
                              "files": [[f.field_name, f.filename, f.sha256] for f in parsed.files]})


def _ingest(session: Session, store: ArtifactStore, team_id: int, request_id: int, parsed: ParsedUpload,
            key: Optional[str] = None, response: Optional[Response] = None):
    digest = _digest(request_id, parsed) if key else None
    if key:
        first = idem.lookup(session, team_id, "hf_results", key, digest)
        if first is not None:
            response.headers[idem.REPLAYED_HEADER] = "true"
            return svc.to_public(session, repo.get_hf_request(session, first, team_id=team_id), store), []

    def remember(s: Session, rid: int) -> None:
        if key and not idem.remember(s, team_id, "hf_results", key, digest, rid):
            raise repo.Conflict(f"{idem.HEADER}: a concurrent request with this key answered HF request {rid}")

    try:
        req, targets = svc.ingest_results(session, store, team_id, request_id, parsed, before_commit=remember)
    except UploadError as exc:
        raise HTTPException(status_code=exc.status_code, detail=exc.detail) from None
    return svc.to_public(session, req, store), targets


@router.post("/hf-requests/{request_id}/results", response_model=HFRequestPublic, openapi_extra=_UPLOAD_BODY,
             responses={**_NOT_FOUND, 409: {"model": ErrorPublic, "description": "Already answered."},
                        413: {"model": ErrorPublic}, 415: {"model": ErrorPublic}, 422: {"model": ErrorPublic}})
async def upload_results(request_id: IdPath, request: Request, team: CurrentTeam, session: SessionDep,
                         store: ArtifactsDep, settings: SettingsDep, dispatcher: DispatcherDep, response: Response,
                         idempotency_key: idem.IdempotencyKeyHeader = None) -> HFRequestPublic:
    """Answer an HF request with its OpenFAST outputs (one per case); the study then resumes.
    With an ``Idempotency-Key``, a retry of the same upload returns the request (not a 409)."""
    key = idem.check_key(idempotency_key)
    await run_in_threadpool(_precheck, session, team.id, request_id, key)  # 404 / 409 before reading the body
    with store.staging() as folder:
        try:
            parsed = await parse_upload(request, folder, settings.max_upload_bytes)
        except UploadError as exc:
            raise HTTPException(status_code=exc.status_code, detail=exc.detail) from None
        public, targets = await run_in_threadpool(_ingest, session, store, team.id, request_id, parsed, key,
                                                  response)
    for sid in targets:  # after the commit
        dispatcher.advance(sid)
    return public
