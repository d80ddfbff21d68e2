"""Submitting, cancelling and resuming studies: the logic shared by the API and the CLI.

Functions take a session and never commit; the caller commits, and only then sends the first
control step with :func:`kick` (a message must never name a row that is not committed).
Work is sent through the :class:`~service.orchestration.dispatch.Dispatcher` the caller
passes (:func:`service.wiring.make_dispatcher` picks it: Celery when ``REDIS_URL`` is set,
else the in-process executor, the embedded default).

Study lifecycle: ``queued`` -> ``running``/``awaiting_hf`` (alternating) -> ``done``, or
``failed`` (with ``error``), or ``cancelled``. Cancelling is cooperative: the status changes at
once; work in flight finishes its current step (an HF simulation that is running completes and
its result is kept for the team's cache) and no further work is sent. ``resume`` puts a
cancelled or failed study back to ``queued`` (attempts and error cleared; HF rows of its
pending request that were failed only because workers were lost are retried) and it continues
from its last saved optimizer state.
"""
from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any, Mapping, Optional

from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from dfsm_core.study_spec import FileAccess, SpecLimits

from ..store import repository as repo
from ..store.models import EvalState, Evaluation, HFRequest, Iteration, ParetoPoint, Study, StudyStatus
from .context import _studies_waiting_on
from .study_specs import SUPPORTED_KINDS, normalize_spec

__all__ = ["submit_study", "cancel_study", "purge_cancelled", "resume_study", "study_rows", "kick",
           "NoOptimum", "get_optimum", "public_status", "delete_study"]

logger = logging.getLogger(__name__)


def public_status(status: str, progress: Optional[Mapping[str, Any]]) -> str:
    """The status people see: ``awaiting_hf`` only while the study waits for HF requests to be
    answered (``hf: {backend: external}``); a study whose HF rows the service computes itself
    (the reference backend in-process, OpenFAST on the ``hifi`` workers) is ``running`` then
    (its ``progress.phase`` is ``hf`` and ``progress.waiting_on`` counts the rows). The stored
    status (the control loop's state machine) keeps ``awaiting_hf`` in both cases."""
    if status == StudyStatus.AWAITING_HF.value and not (progress or {}).get("hf_requests"):
        return StudyStatus.RUNNING.value
    return status


class NoOptimum(repo.NotFound):
    """The study has no optimum (yet); ``detail`` says why."""


def submit_study(session: Session, team_id: int, spec: Mapping[str, Any], *, name: Optional[str] = None,
                 base_dir: Optional[Path] = None, artifacts: Any = None, settings: Any = None,
                 files: Optional[FileAccess] = None) -> Study:
    """Validate ``spec`` and create the study (status ``queued``); the caller commits, then :func:`kick`.

    Files: ``dfsm: {model_id: N}`` uses the team's stored model ``N`` (``POST /v1/models``, or
    one a study fitted): it must be ``done``, and the study row links it. Any other file field
    (``controller.template``, ``dfsm.model``, ``hf.deck``) must be under one of the folders of
    ``settings.spec_file_roots`` (none by default); ``files`` replaces that policy (the local
    ``dfsm run`` passes :class:`~dfsm_core.study_spec.FileAccess` ``()``: what its user can read).
    Limits: ``settings.spec_limits()`` (the defaults of :class:`~dfsm_core.study_spec.SpecLimits`
    without settings).

    Raises
    ------
    ValueError
        The spec is invalid (``dfsm_core.studies.StudySpecError``; the message starts with the
        path of the field, e.g. ``variables[0].lower: ...``) or not a kind the service runs.
    NotFound
        ``dfsm.model_id`` is not one of the team's models.
    """
    if not isinstance(spec, Mapping):
        raise ValueError(f"spec: must be a mapping (a study specification); got {type(spec).__name__}")
    lookup = _team_files(session, team_id, artifacts)
    if files is None:
        files = FileAccess.restricted(settings.spec_roots() if settings is not None else (), lookup)
    else:
        files = dataclasses.replace(files, lookup=lookup)
    limits = settings.spec_limits() if settings is not None else SpecLimits()
    normalized = normalize_spec(spec, base_dir, files=files, limits=limits)
    if normalized["kind"] not in SUPPORTED_KINDS:  # pragma: no cover - every kind of the spec is supported
        raise ValueError(f"kind: {normalized['kind']!r} studies are not run by the service "
                         f"(supported: {', '.join(SUPPORTED_KINDS)})")
    study_name = (name or "").strip() or normalized.get("name") or "study"
    model_id = (normalized.get("dfsm") or {}).get("model_id")
    return repo.create_study(session, team_id, study_name, normalized["kind"], normalized["fidelity"], normalized,
                             model_id=model_id)


def _team_files(session: Session, team_id: int, artifacts: Any):
    """``lookup(kind, id, field)`` of the files the team owns by id (its done models)."""

    def lookup(kind: str, item_id: int, field: str) -> Path:
        if kind != "model":  # pragma: no cover - the spec names models only
            raise ValueError(f"no {kind} can be named by id")
        try:
            row = repo.get_model(session, item_id, team_id=team_id)
        except repo.NotFound as exc:
            raise repo.NotFound(f"{exc.detail} ({field}: {item_id})") from None
        if row.status != "done" or not row.artifact_path:
            why = f": {row.error}" if row.error else ""
            raise ValueError(f"model {item_id} is {row.status}{why}; a study can use it once it is done")
        if artifacts is None:  # pragma: no cover - every caller passes the store
            raise ValueError("this server has no artifact folder")
        return Path(artifacts.path(row.artifact_path))

    return lookup


def cancel_study(session: Session, team_id: int, study_id: int) -> Study:
    """Cancel one of the team's studies (a finished study keeps its status).

    Raises
    ------
    service.store.repository.NotFound
        Missing or another team's ("Study not found").
    """
    return repo.request_cancel(session, team_id, study_id)


def purge_cancelled(dispatcher: Any, session: Session, study_id: int) -> dict:
    """After a study's cancellation was committed: take its queued messages out of the broker
    (the dispatcher's optional ``purge_study``: :meth:`workers.dispatch.CeleryDispatcher.purge_study`;
    the in-process executor has nothing to purge) and mark its
    purged HF rows not queued (they no longer count against the team's queued-HF limit, and a
    later study that wants them sends them again). An HF message whose row another study waits
    on stays. The caller commits. Broker trouble is logged, never raised: the remaining
    messages are skipped when a worker takes them."""
    purge = getattr(dispatcher, "purge_study", None)
    if purge is None:
        return {"removed": [], "revoked": []}
    team_id = session.scalar(select(Study.team_id).where(Study.id == int(study_id)))

    def keep(task: str, args: tuple) -> bool:
        return task == "dfsm.hifi" and bool(_studies_waiting_on(session, int(args[0]), team_id))

    try:
        out = purge(int(study_id), keep=keep)
    except Exception:  # noqa: BLE001 - see the docstring
        logger.warning("study %s: could not purge its queued messages", study_id, exc_info=True)
        return {"removed": [], "revoked": []}
    rows = sorted({int(args[0]) for task, args in out["removed"] + out["revoked"] if task == "dfsm.hifi"})
    if rows:
        session.execute(update(Evaluation).where(Evaluation.id.in_(rows), Evaluation.state == "pending")
                        .values(queued_at=None).execution_options(synchronize_session=False))
    if out["removed"] or out["revoked"]:
        logger.info("study %s cancelled: %d queued message(s) removed, %d reserved one(s) revoked", study_id,
                    len(out["removed"]), len(out["revoked"]))
    return out


def held_studies(session: Any, team_id: int, limit: int = 1) -> list[int]:
    """The team's oldest queued studies that never started (held back by the team's limit of
    running studies, ``DFSM_TEAM_MAX_RUNNING``; their control step admits them when there is room)."""
    from sqlalchemy import select

    return list(session.scalars(select(Study.id).where(Study.team_id == team_id, Study.status == "queued",
                                                       Study.started_at.is_(None)).order_by(Study.id).limit(limit)))


def resume_study(session: Session, team_id: int, study_id: int) -> Study:
    """Put a cancelled or failed study back to ``queued``; the caller commits, then :func:`kick`.

    Raises
    ------
    service.store.repository.NotFound
        Missing or another team's ("Study not found").
    service.store.repository.Conflict
        The study is not cancelled or failed.
    """
    st = repo.get_study(session, study_id, team_id=team_id)
    resumable = (StudyStatus.CANCELLED.value, StudyStatus.FAILED.value)
    changed = session.execute(
        update(Study).where(Study.id == study_id, Study.status.in_(resumable))
        .values(status=StudyStatus.QUEUED.value, error=None, attempts=0, finished_at=None, claimed_by=None,
                heartbeat_at=None)
        .returning(Study.id).execution_options(synchronize_session=False)).first()
    if changed is None:
        session.refresh(st)
        raise repo.Conflict(f"study {study_id} is {st.status}; only a cancelled or failed study can be resumed")
    env = st.optimizer_state or {}
    pending = env.get("pending") or {}
    for group in pending.get("rows") or []:
        for eid in group:
            row = session.get(Evaluation, eid)
            if row is not None and row.state == EvalState.FAILED.value and (row.reason or "").startswith("worker lost"):
                repo.retry_evaluation(session, eid)
    session.flush()
    session.refresh(st)
    return st


def delete_study(session: Session, team_id: int, study_id: int) -> None:
    """Delete a finished (done, failed or cancelled) study with its iterations, Pareto points
    and HF requests. Its evaluations stay: they are the team's HF cache (``study_id`` cleared).

    Raises
    ------
    service.store.repository.NotFound
        Missing, or another team's ("Study not found").
    service.store.repository.Conflict
        The study is queued or running (cancel it first).
    """
    from sqlalchemy import delete

    study = repo.get_study(session, study_id, team_id=team_id, with_state=False)
    if study.status not in (StudyStatus.DONE.value, StudyStatus.FAILED.value, StudyStatus.CANCELLED.value):
        raise repo.Conflict(f"study {study_id} is {study.status}: cancel it first (POST /v1/studies/{study_id}/cancel)")
    session.execute(update(Evaluation).where(Evaluation.study_id == study_id).values(study_id=None))
    for model in (Iteration, ParetoPoint, HFRequest):
        session.execute(delete(model).where(model.study_id == study_id))
    session.delete(study)
    session.flush()


def study_rows(study: Study) -> list[int]:
    """Ids of every evaluation row the study used, in the order it first used them."""
    env = study.optimizer_state or {}
    ids = list(env.get("rows") or [])
    pending = env.get("pending") or {}
    for group in pending.get("rows") or []:
        ids.extend(group)
    return list(dict.fromkeys(int(i) for i in ids))


def get_optimum(study: Study) -> dict:
    """The optimum of a finished study (``progress.optimum``).

    Raises
    ------
    NoOptimum
        The study is not done; the detail names its status.
    """
    opt = (study.progress or {}).get("optimum")
    if study.status == StudyStatus.DONE.value and opt:
        return opt
    if study.status == StudyStatus.DONE.value:
        raise NoOptimum(f"Study is multi-objective: its result is the Pareto front (GET /v1/studies/{study.id}/pareto)")
    if study.status == StudyStatus.FAILED.value:
        raise NoOptimum(f"Study failed: it has no optimum ({study.error or 'no reason recorded'})")
    if study.status == StudyStatus.CANCELLED.value:
        raise NoOptimum("Study was cancelled before it finished: it has no optimum")
    raise NoOptimum(f"Study is {study.status}: the optimum is available once it is done")


def kick(dispatcher: Any, study_id: int, *, resumed: bool = False) -> None:
    """Send the first control step of a committed (or resumed) study.

    A resumed study's step also sends again the HF rows it waits on that nobody runs (the
    tasks of a cancelled study skip their rows)."""
    dispatcher.advance(int(study_id), redispatch=resumed)
