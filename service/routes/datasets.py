"""Datasets: upload OpenFAST outputs or CSV/Parquet tables, list them, read one.

``POST /v1/datasets`` takes ``multipart/form-data``:

- ``files`` (one or more parts): ``.outb``/``.out`` OpenFAST outputs, or ``.csv``/``.parquet``
  tables (one kind per dataset);
- ``name`` (optional): the dataset's name, default the first file's stem;
- ``signals`` (optional, repeatable or comma-separated): canonical signals every file must
  hold (``wind,gen_speed,...``); without it every known signal a file holds is recorded.

The body is streamed to a staging folder with a size cap (413 naming the limit). Every file
is then validated with :func:`dfsm_core.io.read_run`; on the first error the answer is 422
with its message (naming the file and the channel) and nothing is stored: no rows, no
artifact files. Only when all files are valid are they moved to content-addressed names in
the artifact folder and the rows inserted, in one transaction.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Optional

from fastapi import APIRouter, HTTPException, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.orm import Session

from .. import idempotency as idem
from ..store.artifacts import ArtifactStore
from ..store import repository as repo
from ..store.models import DatasetKind
from ..deps import ArtifactsDep, CurrentTeam, IdPath, INT32_MAX, PaginationDep, SessionDep, SettingsDep
from ..schemas.common import ErrorPublic
from ..schemas.datasets import DatasetPublic, DatasetsPublic
from ..uploads import ParsedUpload, StagedFile, UploadError, multipart_files_body, parse_upload

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/datasets", tags=["datasets"], responses={401: {"model": ErrorPublic}})

FILE_FIELD = "files"
TEXT_FIELDS = ("name", "signals")
_KIND_OF_EXT = {".outb": DatasetKind.OPENFAST, ".out": DatasetKind.OPENFAST,
                ".csv": DatasetKind.CSV, ".parquet": DatasetKind.CSV}

_UPLOAD_BODY = multipart_files_body(
    FILE_FIELD, "OpenFAST .outb/.out files, or CSV/Parquet tables.",
    name={"type": "string", "maxLength": 200, "description": "Dataset name."},
    signals={"type": "array", "items": {"type": "string"}, "description": "Canonical signals every file must hold."})


def _fail(detail: str, code: int = status.HTTP_422_UNPROCESSABLE_CONTENT) -> HTTPException:
    return HTTPException(status_code=code, detail=detail)


def _form(parsed: ParsedUpload) -> tuple[str, Optional[list[str]]]:
    try:
        parsed.check_parts(FILE_FIELD, TEXT_FIELDS)
    except UploadError as exc:
        raise _fail(exc.detail, exc.status_code) from None
    names = parsed.fields.get("name", [])
    if len(names) > 1:
        raise _fail("form field 'name' given more than once")
    name = (names[0] if names else "").strip() or Path(parsed.files[0].filename).stem
    if len(name) > 200:
        raise _fail(f"form field 'name' is {len(name)} characters long; at most 200")
    signals = None
    if "signals" in parsed.fields:
        signals = [s.strip() for v in parsed.fields["signals"] for s in v.replace(";", ",").split(",") if s.strip()]
        signals = list(dict.fromkeys(signals)) or None
    return name, signals


def _validate(staged: StagedFile, signals: Optional[list[str]]) -> repo.NewDatasetFile:
    """read_run on one staged file; ValueError messages name the client's file, not the stage."""
    from dfsm_core.io import EXTENSIONS, read_run

    ext = os.path.splitext(staged.filename)[1].lower()
    if ext not in EXTENSIONS:
        raise _fail(f"{staged.filename}: unknown file extension {ext or '(none)'!r}; expected one of "
                    f"{', '.join(EXTENSIONS)}")
    try:
        ts = read_run(staged.path, signals)
    except ValueError as exc:
        raise _fail(str(exc).replace(str(staged.path), staged.filename)) from None
    except Exception:  # noqa: BLE001 - a reader crash on hostile bytes is still bad input
        logger.exception("reading uploaded file %s failed unexpectedly", staged.filename)
        raise _fail(f"{staged.filename}: the file could not be read as {ext} (corrupt or not that format)") from None
    mean_wind = ts.meta.get("mean_wind")
    return repo.NewDatasetFile(
        filename=staged.filename, format=str(ts.meta.get("format") or ext.lstrip(".")),
        artifact_path=ArtifactStore.content_name("datasets", staged.sha256, ext), sha256=staged.sha256,
        size_bytes=staged.size, channels=dict(ts.meta.get("channels") or {}), n_samples=ts.n_t, dt=ts.dt,
        duration=ts.duration, mean_wind=None if mean_wind is None else float(mean_wind),
    )


def upload_digest(parsed: ParsedUpload) -> str:
    """SHA-256 of an upload's content (text fields, file names and file contents), for
    ``Idempotency-Key``."""
    return idem.request_hash({"fields": {k: list(v) for k, v in sorted(parsed.fields.items())},
                              "files": [[f.field_name, f.filename, f.sha256] for f in parsed.files]})


def _ingest(session: Session, store: ArtifactStore, team_id: int, parsed: ParsedUpload,
            key: Optional[str] = None, response: Optional[Response] = None) -> DatasetPublic:
    digest = upload_digest(parsed) if key else None
    if key:
        first = idem.lookup(session, team_id, "datasets", key, digest)
        if first is not None:
            response.headers[idem.REPLAYED_HEADER] = "true"
            return DatasetPublic.model_validate(repo.get_dataset(session, team_id, first))
    name, signals = _form(parsed)
    kinds = {_KIND_OF_EXT.get(os.path.splitext(f.filename)[1].lower()) for f in parsed.files}
    records = [_validate(f, signals) for f in parsed.files]  # raises 422 before anything is stored
    if len(kinds) > 1:
        raise _fail("a dataset holds either OpenFAST outputs (.outb/.out) or tables (.csv/.parquet), not both; "
                    "upload them as two datasets")
    created: list[str] = []
    try:
        for staged, rec in zip(parsed.files, records):
            if store.put(staged.path, rec.artifact_path):
                created.append(rec.artifact_path)
        ds = repo.create_dataset(session, team_id, name, kinds.pop().value, records)
        if key and not idem.remember(session, team_id, "datasets", key, digest, ds.id):
            # a concurrent retry won: its dataset holds the same content-addressed files (kept)
            response.headers[idem.REPLAYED_HEADER] = "true"
            first = idem.lookup(session, team_id, "datasets", key, digest)
            return DatasetPublic.model_validate(repo.get_dataset(session, team_id, first))
        session.commit()
    except BaseException:
        session.rollback()
        for rel in created:
            store.remove(rel)
        raise
    return DatasetPublic.model_validate(ds)


@router.post(
    "",
    response_model=DatasetPublic,
    status_code=status.HTTP_201_CREATED,
    openapi_extra=_UPLOAD_BODY,
    responses={413: {"model": ErrorPublic}, 415: {"model": ErrorPublic}, 422: {"model": ErrorPublic}},
)
async def upload_dataset(request: Request, team: CurrentTeam, session: SessionDep, store: ArtifactsDep,
                         settings: SettingsDep, response: Response,
                         idempotency_key: idem.IdempotencyKeyHeader = None) -> DatasetPublic:
    """Upload one or more runs as a new dataset (see the module docstring for the form). With an
    ``Idempotency-Key``, a retry of the same upload returns the first dataset."""
    key = idem.check_key(idempotency_key)
    with store.staging() as folder:
        try:
            parsed = await parse_upload(request, folder, settings.max_upload_bytes)
        except UploadError as exc:
            raise _fail(exc.detail, exc.status_code) from None
        return await run_in_threadpool(_ingest, session, store, team.id, parsed, key, response)


@router.get("", response_model=DatasetsPublic)
def list_datasets(team: CurrentTeam, session: SessionDep, page: PaginationDep) -> DatasetsPublic:
    """The team's datasets, newest first: ``{data: [...], count: N}``."""
    rows, count = repo.list_datasets(session, team.id, offset=page.offset, limit=page.limit)
    return DatasetsPublic(data=[DatasetPublic.model_validate(r) for r in rows], count=count)


@router.get("/{dataset_id}", response_model=DatasetPublic, responses={404: {"model": ErrorPublic}})
def read_dataset(dataset_id: IdPath, team: CurrentTeam, session: SessionDep) -> DatasetPublic:
    """One of the team's datasets (404 `Dataset not found` for a missing or another team's id)."""
    return DatasetPublic.model_validate(repo.get_dataset(session, team.id, dataset_id))
