"""Evaluations (the team's HF cache): list, read one, and its stored time series.

An evaluation is one design point at one load case, keyed by content
(``UNIQUE(team_id, content_key)``): a study that asks for a point any study of the team already
evaluated gets the stored row. ``GET /v1/evaluations/{id}/timeseries`` returns the simulated
run when the HF backend stored one (the built-in reference backend does), else 404
``Time series not found``.
"""
from __future__ import annotations

from typing import Annotated, Optional

from fastapi import APIRouter, Query, Request
from sqlalchemy.orm import Session

from ..store import repository as repo
from ..deps import INT32_MAX, IdPath
from ..store.models import Team
from ..schemas.common import ErrorPublic
from ..schemas.studies import EvaluationPublic, EvaluationsPublic, TimeSeriesPublic, finite_or_none
from .studies import BearerCredentials, ReadPage, team_read
from service.store.series import load_series, series_payload

__all__ = ["router"]

router = APIRouter(prefix="/evaluations", tags=["evaluations"], responses={401: {"model": ErrorPublic}})

_NOT_FOUND = {404: {"model": ErrorPublic, "description": "Missing, or another team's: `Evaluation not found`."}}


@router.get("", response_model=EvaluationsPublic)
async def list_evaluations(request: Request, credentials: BearerCredentials, page: ReadPage,
                           state: Annotated[Optional[str], Query(description="pending, running, done or failed.")]
                           = None,
                           fidelity: Annotated[Optional[str], Query(description="low or high.")] = None,
                           after: Annotated[Optional[int], Query(ge=0, le=INT32_MAX, description="Only ids > after.")] = None,
                           ) -> EvaluationsPublic:
    """The team's evaluations by id (the shared HF cache)."""
    def read(session: Session, team: Team) -> EvaluationsPublic:
        rows, count = repo.list_evaluations(session, team.id, state=state, fidelity=fidelity, after_id=after,
                                            offset=page.offset, limit=page.limit)
        return EvaluationsPublic(data=[EvaluationPublic.of(r) for r in rows], count=count)

    return await team_read(request, credentials, read)


@router.get("/{evaluation_id}", response_model=EvaluationPublic, responses=_NOT_FOUND)
async def read_evaluation(evaluation_id: IdPath, request: Request, credentials: BearerCredentials) -> EvaluationPublic:
    """One of the team's evaluations."""
    def read(session: Session, team: Team) -> EvaluationPublic:
        return EvaluationPublic.of(repo.get_evaluation(session, evaluation_id, team_id=team.id))

    return await team_read(request, credentials, read)


@router.get("/{evaluation_id}/timeseries", response_model=TimeSeriesPublic,
            responses={404: {"model": ErrorPublic, "description": "`Evaluation not found` or `Time series not "
                                                                  "found`."}})
async def read_timeseries(evaluation_id: IdPath, request: Request, credentials: BearerCredentials,
                          signals: Annotated[Optional[str], Query(description="Comma-separated signal names "
                                                                              "(default: all).")] = None,
                          every: Annotated[int, Query(ge=1, le=10000, description="Every n-th sample.")] = 1,
                          ) -> TimeSeriesPublic:
    """The time series an HF evaluation stored (canonical signals, SI units)."""
    store = request.app.state.artifacts

    def read(session: Session, team: Team) -> TimeSeriesPublic:
        row = repo.get_evaluation(session, evaluation_id, team_id=team.id)
        rel = (row.artifacts or {}).get("timeseries")
        if not rel or not store.exists(rel):
            raise repo.NotFound("Time series not found")
        names = [s.strip() for s in signals.split(",") if s.strip()] if signals else None
        payload = series_payload(load_series(store, rel), names, every)
        return TimeSeriesPublic.model_validate({"evaluation_id": row.id, **finite_or_none(payload)})

    return await team_read(request, credentials, read)
