"""The repository of Pareto fronts (:mod:`service.store.repository`)."""
from __future__ import annotations

import logging
from typing import Any, Iterable, Mapping, Optional

from sqlalchemy import select
from sqlalchemy.orm import Session

from ..models import ParetoPoint

from .iterations import _check_study_team
from .studies import get_study

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- Pareto front
def replace_pareto_points(session: Session, study_id: int, points: Iterable[Mapping[str, Any]]) -> list[ParetoPoint]:
    """Replace a study's Pareto front with ``points`` (each ``label``, ``x``, ``objectives``).

    Raises
    ------
    NotFound
        No such study ("Study not found").
    ValueError
        A point without a label, or two points with the same label.
    """
    get_study(session, study_id)
    pts = [dict(p) for p in points]
    labels = [str(p.get("label") or "") for p in pts]
    if any(not lab for lab in labels):
        raise ValueError("every Pareto point needs a label")
    if len(set(labels)) != len(labels):
        raise ValueError("Pareto point labels must be unique within a study")
    session.execute(ParetoPoint.__table__.delete().where(ParetoPoint.study_id == study_id))
    rows = [ParetoPoint(study_id=study_id, label=lab, x=p["x"], objectives=p["objectives"]) for lab, p in zip(labels, pts)]
    session.add_all(rows)
    session.flush()
    return rows


def list_pareto_points(session: Session, study_id: int, team_id: Optional[int] = None) -> list[ParetoPoint]:
    """A study's Pareto points by id.

    Raises
    ------
    NotFound
        With ``team_id``: the study is missing or another team's ("Study not found").
    """
    _check_study_team(session, study_id, team_id)
    return list(session.scalars(select(ParetoPoint).where(ParetoPoint.study_id == study_id).order_by(ParetoPoint.id)))
