"""DFSM models: fit one on the team's datasets as a job, list them, read one, download its file.

``POST /v1/models`` takes ``{"name": ..., "dataset_ids": [...], "fit": {FitSpec fields}}``,
validates it before anything is stored (422: a detail starting with the path of the field,
``fit.margn: unknown field; ...`` or ``dataset_ids[1]: ...``, or FastAPI's list for a body
of the wrong shape, e.g. an empty ``dataset_ids``; 404 ``Dataset not found
(dataset_ids[0]: 42)`` for a dataset that is missing or another team's), creates the model
(``queued``), commits, sends its fit job (a ``lofi`` Celery task, or the in-process executor)
and answers 201 at once. Clients then poll ``GET /v1/models/{id}`` until ``done`` (summary
and full fit report) or ``failed`` (``error`` says why, naming the file), and download the
``.dfsm.npz`` from ``GET /v1/models/{id}/file`` (409 until it is done). Every id of another
team is 404 ``Model not found``, as a missing one.

The list also shows the models studies fitted on their own HF runs (``study_id`` set).
"""
from __future__ import annotations

import logging

from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from .. import idempotency as idem
from ..orchestration import models as svc
from ..store import repository as repo
from ..deps import ArtifactsDep, CurrentTeam, IdPath, INT32_MAX, PaginationDep, SessionDep, SettingsDep
from ..schemas.common import ErrorPublic
from ..schemas.models import ModelCreate, ModelDetailPublic, ModelPublic, ModelsPublic
from .studies import get_dispatcher
from service.orchestration.model_fits import MODEL_EXT, MODEL_KIND
from ..uploads import UploadError, parse_upload

__all__ = ["router"]

logger = logging.getLogger(__name__)

#: The app's dispatcher (Celery or the in-process executor; created with the studies router).
DispatcherDep = Annotated[Any, Depends(get_dispatcher)]

router = APIRouter(prefix="/models", tags=["models"], responses={401: {"model": ErrorPublic}})

_NOT_FOUND = {404: {"model": ErrorPublic, "description": "Missing, or another team's: `Model not found`."}}


@router.post("", response_model=ModelDetailPublic, status_code=status.HTTP_201_CREATED,
             responses={404: {"model": ErrorPublic, "description": "A dataset id that is missing or another "
                                                                   "team's: `Dataset not found (dataset_ids[i]: id)`."},
                        422: {"model": ErrorPublic, "description": "Invalid request; the detail starts with the "
                                                                   "path of the field."}})
def create_model(body: ModelCreate, team: CurrentTeam, session: SessionDep, dispatcher: DispatcherDep,
                 response: Response, idempotency_key: idem.IdempotencyKeyHeader = None) -> ModelDetailPublic:
    """Fit a DFSM on the team's datasets; it is queued at once and fitted in the background (poll it).
    With an ``Idempotency-Key``, a retry returns the first model (``Idempotent-Replayed: true``)."""
    key = idem.check_key(idempotency_key)
    digest = idem.request_hash(body.model_dump(mode="json")) if key else None
    first = idem.lookup(session, team.id, "models", key, digest) if key else None
    row = None
    if first is None:
        row = svc.submit_model(session, team.id, body.dataset_ids, name=body.name, fit=body.fit)
        if key and not idem.remember(session, team.id, "models", key, digest, row.id):
            first = idem.lookup(session, team.id, "models", key, digest)
    if first is not None:
        response.headers["Location"] = f"/v1/models/{first}"
        response.headers[idem.REPLAYED_HEADER] = "true"
        return ModelDetailPublic.of(repo.get_model(session, first, team_id=team.id))
    session.commit()
    svc.send_fit(dispatcher, row.id)  # only after the commit
    response.headers["Location"] = f"/v1/models/{row.id}"
    return ModelDetailPublic.of(row)


def _store_upload(session, store, team_id: int, staged, name: str):
    """Check an uploaded ``.dfsm.npz`` by loading it, store it content-addressed, record it ``done``."""
    from dfsm_core.dfsm import DFSM

    if not staged.filename.endswith(".npz"):
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT,
                            detail=f"file: {staged.filename}: expected a model file written by `dfsm fit` (.dfsm.npz)")
    try:
        model = DFSM.load(staged.path)
    except Exception as exc:  # noqa: BLE001 - hostile or foreign bytes are bad input, never a 500
        msg = str(exc).replace(str(staged.path), staged.filename)
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT,
                            detail=f"file: {staged.filename}: not a DFSM model file ({msg})") from None
    rel = store.content_name(MODEL_KIND, staged.sha256, MODEL_EXT)
    store.put(staged.path, rel)
    row = repo.create_model(session, team_id, name or staged.filename[:200],
                            {"uploaded": {"filename": staged.filename, "sha256": staged.sha256}, "dataset_ids": []})
    repo.finish_model(session, row.id, "done", fit_report=dict(model.report or {}), artifact_path=rel,
                      fingerprint=model.fingerprint())
    session.commit()
    session.refresh(row)
    return ModelDetailPublic.of(row)


@router.post("/upload", response_model=ModelDetailPublic, status_code=status.HTTP_201_CREATED,
             openapi_extra={"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
                 "type": "object", "required": ["file"], "properties": {
                     "file": {"type": "string", "format": "binary", "description": "A `.dfsm.npz` model file."},
                     "name": {"type": "string", "description": "Display name (default: the file name)."}}}}}}},
             responses={413: {"model": ErrorPublic}, 422: {"model": ErrorPublic,
                                                           "description": "Not a DFSM model file."}})
async def upload_model(request: Request, team: CurrentTeam, session: SessionDep, store: ArtifactsDep,
                       settings: SettingsDep) -> ModelDetailPublic:
    """Store a DFSM fitted elsewhere (``dfsm fit -o m.dfsm.npz``): it is checked by loading it and
    recorded ``done`` with its fit report; studies use it with ``dfsm: {model_id: N}``."""
    with store.staging() as folder:
        try:
            parsed = await parse_upload(request, folder, settings.max_upload_bytes)
            files = parsed.check_parts("file", ("name",))
        except UploadError as exc:
            raise HTTPException(exc.status_code, detail=exc.detail) from None
        if len(files) != 1:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail="file: upload exactly one model file")
        name = (parsed.fields.get("name") or [""])[0].strip()
        return await run_in_threadpool(_store_upload, session, store, team.id, files[0], name)


@router.get("", response_model=ModelsPublic)
def list_models(team: CurrentTeam, session: SessionDep, page: PaginationDep) -> ModelsPublic:
    """The team's models, newest first: ``{data: [...], count: N}`` (summaries; the full report is
    ``GET /v1/models/{id}``)."""
    rows, count = repo.list_models(session, team.id, offset=page.offset, limit=page.limit)
    return ModelsPublic(data=[ModelPublic.of(r) for r in rows], count=count)


@router.get("/{model_id}", response_model=ModelDetailPublic, responses=_NOT_FOUND)
def read_model(model_id: IdPath, team: CurrentTeam, session: SessionDep) -> ModelDetailPublic:
    """One of the team's models: status, spec, summary and full fit report once done, error if failed."""
    return ModelDetailPublic.of(repo.get_model(session, model_id, team_id=team.id))


@router.get("/{model_id}/file", response_class=FileResponse,
            responses={**_NOT_FOUND,
                       200: {"content": {"application/octet-stream": {}},
                             "description": "The model file (`DFSM.load` reads it)."},
                       409: {"model": ErrorPublic, "description": "The model is not done (the detail says its "
                                                                  "status, and why a failed one failed)."}})
def download_model(model_id: IdPath, team: CurrentTeam, session: SessionDep, store: ArtifactsDep) -> FileResponse:
    """The fitted model as a ``.dfsm.npz`` file (``dfsm_core.dfsm.DFSM.load``)."""
    row = svc.model_file(session, team.id, model_id)
    path = store.path(row.artifact_path)
    if not path.is_file():
        logger.error("model %s: artifact %s is missing from the artifact folder", model_id, row.artifact_path)
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND,
                            detail=f"Model file not found: the stored file of model {model_id} is missing")
    return FileResponse(path, media_type="application/octet-stream", filename=f"model_{row.id}.dfsm.npz",
                        headers={"X-DFSM-Fingerprint": row.fingerprint or ""})
