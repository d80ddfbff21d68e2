"""DFSM models built from datasets: validating and queueing a fit, and what the API shows.

Functions take a session and never commit; the caller commits, and only then sends the fit
job with :func:`send_fit` (a message must never name a row that is not committed). The job
itself is :func:`service.orchestration.model_fits.run_model_fit` (a ``lofi`` Celery task, or the
in-process executor's equivalent).

Model lifecycle: ``queued`` -> ``running`` (claimed by one worker, heart-beating) -> ``done``
(fit report, ``.dfsm.npz`` artifact, fingerprint) or ``failed`` (``error``: the reason, e.g.
``U12_short.out: too short to fit: ...``; never a traceback). A fit whose worker died is put
back to ``queued`` by the sweeper (``attempts + 1``), failed past ``DFSM_MAX_ATTEMPTS``.

The stored ``spec``::

    {"dataset_ids": [3, 4],
     "fit": {"margin": 0.001},                      # the FitSpec fields given, validated
     "files": [{"dataset_id": 3, "file_id": 7, "filename": "U12_S12001.outb",
                "sha256": "...", "artifact_path": "datasets/..."}, ...]}

The files are a snapshot taken at submission (datasets are immutable), so the job reads
exactly what was validated and the model stays reproducible.
"""
from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

from sqlalchemy.orm import Session

from dfsm_core.study_spec import parse_fit_options

from ..store import repository as repo
from ..store.models import DFSMModel, ModelStatus

__all__ = ["parse_fit_spec", "normalize_fit", "submit_model", "send_fit", "public_fields", "summary_of",
           "model_file", "FIT_FIELD_PREFIX"]

#: Every error about the fit spec starts with this path.
FIT_FIELD_PREFIX = "fit"

def parse_fit_spec(fields: Optional[Mapping[str, Any]]):
    """The :class:`dfsm_core.identify.FitSpec` of a JSON mapping of its fields.

    The checks of :func:`dfsm_core.study_spec.parse_fit_options` (the same as a study spec's
    ``dfsm.build.fit``): types by pydantic against the dataclass's annotations, ranges and
    signal names; nothing data-dependent (that is the fit's job).

    Raises
    ------
    ValueError
        The message starts with the path of the field: ``fit.margn: unknown field ...``,
        ``fit.margin: Input should be a valid number ...``, ``fit.inputs: unknown signal 'foo' ...``.
    """
    return parse_fit_options(fields, prefix=FIT_FIELD_PREFIX)


def _json_form(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return [_json_form(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _json_form(x) for k, x in v.items()}
    return v


def normalize_fit(fields: Optional[Mapping[str, Any]]) -> dict:
    """The given FitSpec fields, validated (:func:`parse_fit_spec`) and in JSON form (what is stored)."""
    spec = parse_fit_spec(fields)
    as_json = spec.to_dict()
    return {k: _json_form(as_json[k]) for k in (fields or {})}


def submit_model(session: Session, team_id: int, dataset_ids: Sequence[int], *, name: Optional[str] = None,
                 fit: Optional[Mapping[str, Any]] = None) -> DFSMModel:
    """Validate the request and create the model (status ``queued``); the caller commits, then :func:`send_fit`.

    Raises
    ------
    ValueError
        No dataset, a dataset listed twice, a dataset without files, or a bad fit spec
        (the message starts with the field's path: ``dataset_ids[1]: ...``, ``fit.margin: ...``).
    service.store.repository.NotFound
        A dataset id that is missing or another team's: ``Dataset not found (dataset_ids[1]: 42)``.
    """
    ids = [int(i) for i in dataset_ids]
    if not ids:
        raise ValueError("dataset_ids: at least one dataset is needed")
    seen: dict[int, int] = {}
    for i, ds_id in enumerate(ids):
        if ds_id in seen:
            raise ValueError(f"dataset_ids[{i}]: dataset {ds_id} is already listed at dataset_ids[{seen[ds_id]}]")
        seen[ds_id] = i
    fit_fields = normalize_fit(fit)
    files: list[dict] = []
    names: list[str] = []
    for i, ds_id in enumerate(ids):
        try:
            ds = repo.get_dataset(session, team_id, ds_id)
        except repo.NotFound:
            raise repo.NotFound(f"Dataset not found (dataset_ids[{i}]: {ds_id})") from None
        if not ds.files:  # pragma: no cover - an upload always has files
            raise ValueError(f"dataset_ids[{i}]: dataset {ds_id} has no files")
        # one dataset = the runs of one controller: the fit report splits the fit by it
        label = ds.name if ds.name not in names else f"{ds.name} (dataset {ds.id})"
        names.append(ds.name)
        files.extend({"dataset_id": ds.id, "file_id": f.id, "filename": f.filename, "sha256": f.sha256,
                      "artifact_path": f.artifact_path, "controller": label} for f in ds.files)
    model_name = (name or "").strip() or f"dfsm of {', '.join(names)}"[:200]
    spec = {"dataset_ids": ids, "fit": fit_fields, "files": files}
    return repo.create_model(session, team_id, model_name, spec, dataset_id=ids[0])


def send_fit(dispatcher: Any, model_id: int) -> None:
    """Send the fit job of a committed model (Celery ``dfsm.fit_model`` on ``lofi``, or in-process)."""
    dispatcher.fit_model(int(model_id))


def summary_of(row: DFSMModel) -> Optional[dict]:
    """The compact result of a done model: bins, stability, timing (None before it is done)."""
    rep = row.fit_report
    if row.status != ModelStatus.DONE.value or not rep:
        return None
    bins = rep.get("bins")
    winds = rep.get("winds")
    if winds is None and bins:
        winds = [b.get("wind") for b in bins]
    out = {
        "winds": winds,
        "n_bins": len(winds) if winds is not None else None,
        "max_real_eig_grid": rep.get("max_real_eig_grid"),
        "max_real_eig_at": rep.get("max_real_eig_at"),
        "margin": rep.get("margin"),
        "construction_s": rep.get("construction_s", rep.get("fit_s")),
        "repaired_bins": None if bins is None else sum(1 for b in bins if b.get("repaired")),
        "n_runs": rep.get("n_runs"),
    }
    return out


def _public_spec(spec: Mapping[str, Any]) -> dict:
    out = dict(spec)
    if isinstance(out.get("files"), list):  # artifact paths are the server's business
        out["files"] = [{k: v for k, v in f.items() if k != "artifact_path"} for f in out["files"]
                        if isinstance(f, Mapping)]
    return out


def public_fields(row: DFSMModel) -> dict:
    """What :class:`service.schemas.models.ModelPublic` shows of a row."""
    spec = dict(row.spec or {})
    return {
        "id": row.id, "name": row.name, "status": row.status, "error": row.error, "attempts": row.attempts,
        "dataset_ids": [int(i) for i in spec.get("dataset_ids") or []],
        "study_id": spec.get("study_id"), "spec": _public_spec(spec), "summary": summary_of(row),
        "fingerprint": row.fingerprint, "created_at": row.created_at, "updated_at": row.updated_at,
        "started_at": row.started_at, "finished_at": row.finished_at,
    }


def model_file(session: Session, team_id: int, model_id: int) -> DFSMModel:
    """One of the team's models whose file can be downloaded.

    Raises
    ------
    service.store.repository.NotFound
        Missing, or another team's ("Model not found").
    service.store.repository.Conflict
        The model is not done (the message says its status, and for a failed one why).
    """
    row = repo.get_model(session, model_id, team_id=team_id)
    if row.status == ModelStatus.DONE.value and row.artifact_path:
        return row
    if row.status == ModelStatus.FAILED.value:
        raise repo.Conflict(f"model {model_id} failed, so it has no file: {row.error or 'no reason recorded'}")
    raise repo.Conflict(f"model {model_id} is {row.status}: its file can be downloaded once the fit is done "
                        f"(poll GET /v1/models/{model_id})")
