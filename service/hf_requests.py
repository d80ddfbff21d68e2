"""HF requests: what an ``external`` study asks an HPC user to run, and taking the answer in.

A study whose HF backend is ``external`` publishes one HF request per design point it needs
(the control loop does it: :mod:`service.orchestration.runner`, *HF requests*) and waits in ``awaiting_hf``.
A request has a bundle (``.zip``: ``manifest.json``, ``README.txt``, the tuned ``DISCON.IN``
of the design point and its rotor table, per case the wind and wave inputs or a case deck;
see :mod:`dfsm_core.hf.external`) and, once answered, the accepted files.

Answering (:func:`ingest_results`): the upload holds one OpenFAST output per case of the
request, each named ``<case_id>.outb`` (or ``.out``), as the manifest says. All files are
checked before anything is stored (:func:`dfsm_core.hf.external.accept_upload`: names,
every expected channel, complete and finite, covering the case, mean wind of the case) and
scored with the study's own per-case metrics
(:meth:`~dfsm_core.optimize.evaluators.ControllerEvaluator.score_run`). Then, in one
transaction: the request goes ``pending`` -> ``uploaded`` (a conditional update: a second
upload of an answered request is a :class:`~service.store.repository.Conflict`, 409, and stores
nothing), the files and their time series become artifacts, the evaluation rows are written
``done`` with their metrics. After the commit the caller advances the studies whose rows are
now all finished (:func:`service.orchestration.runner.studies_ready`).

What an uploaded result means: it is taken as the OpenFAST run of the request's design
point (the bundle's DISCON.IN) at that load case. The service checks what a file can show
(name, channels, duration, finite values, mean wind); it cannot see which controller or deck
produced it.
"""
from __future__ import annotations

import logging
from typing import Any, Iterable, Mapping, Optional

from sqlalchemy import select
from sqlalchemy.orm import Session

from .store.artifacts import ArtifactStore
from .store import repository as repo
from .store.models import EvalState, Evaluation, HFRequest, HFRequestStatus, Study
from .schemas.hf_requests import HFRequestCasePublic, HFRequestPublic, HFRequestUploadPublic
from .uploads import ParsedUpload, UploadError
from service.orchestration.plan_cache import PlanCache
from service.orchestration.hf_publish import studies_ready
from service.store.series import store_series
from .store.artifacts import ArtifactStore as _AS

__all__ = ["FILE_FIELD", "manifest_of", "to_public", "check_pending", "ingest_results", "plans"]

logger = logging.getLogger(__name__)

#: The multipart field of the uploaded files (as for datasets).
FILE_FIELD = "files"

_PLANS = None


def plans():
    """The plan cache of this process (the studies' evaluators, for scoring uploads)."""
    global _PLANS
    if _PLANS is None:
        _PLANS = PlanCache(size=4)
    return _PLANS


def manifest_of(req: HFRequest, store: Optional[ArtifactStore] = None) -> dict:
    """The request's manifest (stored with it; else read from its bundle).

    Raises
    ------
    service.store.repository.NotFound
        Neither is there ("HF request bundle not found").
    """
    if req.manifest:
        return dict(req.manifest)
    if store is not None and req.bundle_path and store.exists(req.bundle_path):
        from dfsm_core.hf.external import read_manifest

        return read_manifest(store.path(req.bundle_path))
    raise repo.NotFound("HF request bundle not found")


def to_public(session: Session, req: HFRequest, store: Optional[ArtifactStore] = None,
              study_status: Optional[str] = None) -> HFRequestPublic:
    """The public form of a request: its manifest's cases with the state of their rows."""
    try:
        m = manifest_of(req, store)
    except repo.NotFound:
        m = {"cases": [], "backend": {}, "design": {}, "signals": []}
    ids = [int(i) for i in req.evaluation_ids or []]
    rows = {r.content_key: r for r in session.scalars(select(Evaluation).where(Evaluation.id.in_(ids)))} if ids else {}
    cases = []
    for c in m.get("cases", []):
        lc = c.get("load_case") or {}
        row = rows.get(c.get("content_key"))
        cases.append(HFRequestCasePublic(
            case_id=c["case_id"], run_name=c.get("run_name"), evaluation_id=row.id if row is not None else None,
            content_key=c["content_key"], state=row.state if row is not None else None,
            mean_wind=float(lc.get("mean_wind", 0.0)), seed=int(lc.get("seed", 0)), wave_seed=lc.get("wave_seed"),
            duration=float(c.get("duration", lc.get("duration", 0.0))),
            transient=float(c.get("transient", lc.get("transient", 0.0))),
            expected_files=list(c.get("expected_files", [])), load_case=dict(lc)))
    if study_status is None:
        study_status = session.scalar(select(Study.status).where(Study.id == req.study_id))
    return HFRequestPublic(
        id=req.id, study_id=req.study_id, study_status=study_status, status=req.status, created_at=req.created_at,
        updated_at=req.updated_at, uploaded_at=req.uploaded_at, backend=dict(m.get("backend") or {}),
        design=dict(m.get("design") or {}), channels=[s["openfast"][0] for s in m.get("signals", []) if s.get("openfast")],
        cases=cases, bundle_url=f"/v1/hf-requests/{req.id}/bundle", results_url=f"/v1/hf-requests/{req.id}/results",
        uploads=[HFRequestUploadPublic(**u) for u in req.uploads] if req.uploads else None)


def check_pending(session: Session, team_id: int, request_id: int) -> HFRequest:
    """The team's request, if it still waits for its upload.

    Raises
    ------
    service.store.repository.NotFound
        Missing or another team's ("HF request not found").
    service.store.repository.Conflict
        Already answered (the message says so; nothing is changed).
    """
    req = repo.get_hf_request(session, request_id, team_id=team_id)
    if req.status != HFRequestStatus.PENDING.value:
        raise repo.Conflict(f"HF request {request_id} is already answered (status {req.status}): its results are "
                            "stored; nothing was changed")
    return req


def _study_spec(session: Session, study_id: int) -> dict:
    return dict(repo.get_study(session, study_id).spec)


def ingest_results(session: Session, store: ArtifactStore, team_id: int, request_id: int,
                   parsed: ParsedUpload, before_commit: Any = None) -> tuple[HFRequest, list[int]]:
    """Validate the uploaded outputs of a request and store them with the evaluation rows (all or nothing).

    Commits. Returns the answered request and the ids of the studies to advance now.

    Raises
    ------
    service.store.repository.NotFound
        Missing or another team's request ("HF request not found").
    service.store.repository.Conflict
        The request is already answered (nothing stored).
    UploadError
        The form, or any file: misnamed, a file per case missing, unreadable or truncated,
        a channel missing, NaN, too short, of another case (422; the message names every
        bad file and why; nothing stored).
    """
    from dfsm_core.hf.external import UploadError as BadFiles
    from dfsm_core.hf.external import accept_upload

    req = check_pending(session, team_id, request_id)
    files = parsed.check_parts(FILE_FIELD)
    seen: dict[str, int] = {}
    for f in files:
        seen[f.filename] = seen.get(f.filename, 0) + 1
    twice = [n for n, k in seen.items() if k > 1]
    if twice:
        raise UploadError(f"{twice[0]}: uploaded more than once in this request; send one file per case")
    manifest = manifest_of(req, store)
    try:
        results = accept_upload(manifest, {f.filename: f.path for f in files}, require_all=True)
    except BadFiles as exc:
        raise UploadError(parsed.redact(str(exc))) from None
    ids = [int(i) for i in req.evaluation_ids or []]
    rows = {r.content_key: r for r in session.scalars(select(Evaluation).where(Evaluation.id.in_(ids)))}
    plan = plans().get(_study_spec(session, req.study_id), None)
    by_name = {f.filename: f for f in files}
    scored: list[tuple[Any, Any, Any, Any]] = []
    problems = []
    for key, res in results.items():
        row = rows.get(key)
        name = res.meta["upload_name"]
        if row is None:  # pragma: no cover - the manifest is the request's own
            problems.append(f"{name}: its case has no evaluation row in this request")
            continue
        outcome = plan.score_upload(row.design_point, row.load_case, res.series)
        if outcome.failed:
            problems.append(f"{name} (case {res.meta['case_id']}): {outcome.reason}")
            continue
        scored.append((row, res, outcome, by_name[name]))
    if problems:
        raise UploadError(f"upload for HF request {request_id} rejected, nothing accepted:\n  " + "\n  ".join(problems))

    reused = _content_used_elsewhere(session, team_id, [(row, staged) for row, _, _, staged in scored])
    if reused:
        raise UploadError(f"upload for HF request {request_id} rejected, nothing accepted:\n  " + "\n  ".join(reused))
    uploads = []
    for row, res, _, staged in scored:
        ext = staged.filename[staged.filename.rfind("."):].lower()
        uploads.append({"file": staged.filename, "case_id": res.meta["case_id"], "evaluation_id": row.id,
                        "sha256": staged.sha256, "size_bytes": staged.size,
                        "artifact": ArtifactStore.content_name("hf_outputs", staged.sha256, ext)})
    created: list[str] = []
    try:
        repo.answer_hf_request(session, req.id, uploads)  # the claim: a concurrent upload gets Conflict
        for (row, res, outcome, staged), up in zip(scored, uploads):
            if store.put(staged.path, up["artifact"]):
                created.append(up["artifact"])
            res.series.source = f"hf-request-{req.id}:{staged.filename}"
            res.series.meta.update({"backend": "external", "backend_version": row.backend_version,
                                    "upload_name": staged.filename, "request_id": req.id})
            res.series.meta.pop("path", None)
            ts_rel = store_series(store, res.series)
            repo.put_evaluation_result(session, row.id, EvalState.DONE.value, metrics=outcome.metrics,
                                       artifacts={"output": up["artifact"], "timeseries": ts_rel})
        if before_commit is not None:
            before_commit(session, req.id)  # e.g. the Idempotency-Key, in the same transaction
        session.commit()
    except repo.Conflict:
        session.rollback()
        raise
    except BaseException:
        session.rollback()
        for rel in created:
            store.remove(rel)
        raise
    logger.info("HF request %s answered: %d file(s)", req.id, len(uploads))
    session.refresh(req)
    return req, studies_ready(session, team_id, ids)


def _content_used_elsewhere(session: Session, team_id: int, pairs) -> list[str]:
    """Files whose exact content already answers an HF evaluation of another design point (or
    of another case) of the team: one OpenFAST run cannot be the run of two design points."""
    names = {}
    for row, staged in pairs:
        ext = staged.filename[staged.filename.rfind("."):].lower()
        names[_AS.content_name("hf_outputs", staged.sha256, ext)] = (row, staged)
    if not names:
        return []
    problems = []
    q = select(Evaluation).where(Evaluation.team_id == team_id, Evaluation.backend == "external",
                                 Evaluation.state == EvalState.DONE.value)
    for other in session.scalars(q):
        art = (other.artifacts or {}).get("output")
        hit = names.get(art)
        if hit is None:
            continue
        row, staged = hit
        if other.id == row.id:
            continue
        if other.design_point != row.design_point:
            problems.append(f"{staged.filename}: the same file (sha256 {staged.sha256[:12]}...) already answers "
                            f"evaluation {other.id} at another design point ({other.design_point}); one OpenFAST run "
                            "cannot be the run of two design points")
        else:
            problems.append(f"{staged.filename}: the same file (sha256 {staged.sha256[:12]}...) already answers "
                            f"evaluation {other.id} (another load case)")
    # the same content twice in this upload (two cases of the request)
    by_sha: dict[str, str] = {}
    for row, staged in pairs:
        if staged.sha256 in by_sha:
            problems.append(f"{staged.filename}: the same file as {by_sha[staged.sha256]} (one run per case)")
        by_sha.setdefault(staged.sha256, staged.filename)
    return problems


def studies_of(session: Session, study_ids: Iterable[int]) -> Mapping[int, str]:
    """``study id -> status`` (for lists of requests)."""
    ids = list({int(i) for i in study_ids})
    if not ids:
        return {}
    return dict(session.execute(select(Study.id, Study.status).where(Study.id.in_(ids))).all())
