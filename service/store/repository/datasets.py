"""The repository of datasets (:mod:`service.store.repository`)."""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Optional, Sequence

from sqlalchemy import select
from sqlalchemy.orm import Session

from ..models import Dataset, DatasetFile, DatasetKind
from ._base import NotFound, _check_id, _one_of, _page
from .teams import get_team

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- datasets
@dataclass(frozen=True)
class NewDatasetFile:
    """What :func:`create_dataset` stores for one validated, already stored file."""

    filename: str
    format: str
    artifact_path: str
    sha256: str
    size_bytes: int
    channels: dict[str, Any]
    n_samples: int
    dt: float
    duration: float
    mean_wind: Optional[float]


def create_dataset(session: Session, team_id: int, name: str, kind: str, files: Sequence[NewDatasetFile]) -> Dataset:
    """Insert a dataset and its file rows (positions in the order given).

    Raises
    ------
    ValueError
        Empty ``name`` or ``files``, or an unknown ``kind``.
    NotFound
        No such team ("Team not found").
    """
    kind = _one_of(kind, DatasetKind, "dataset kind")
    name = (name or "").strip()
    if not 1 <= len(name) <= 200:
        raise ValueError(f"dataset name must have 1 to 200 characters; got {len(name)}")
    if not files:
        raise ValueError("a dataset needs at least one file")
    get_team(session, team_id)
    ds = Dataset(team_id=team_id, name=name, kind=kind)
    ds.files = [
        DatasetFile(position=i, filename=f.filename, format=f.format, artifact_path=f.artifact_path, sha256=f.sha256,
                    size_bytes=f.size_bytes, channels=dict(f.channels), n_samples=f.n_samples, dt=f.dt,
                    duration=f.duration, mean_wind=f.mean_wind)
        for i, f in enumerate(files)
    ]
    session.add(ds)
    session.flush()
    return ds


def get_dataset(session: Session, team_id: int, dataset_id: int) -> Dataset:
    """One of the team's datasets, with its files.

    Raises
    ------
    NotFound
        Missing, or another team's ("Dataset not found").
    """
    _check_id(dataset_id, "Dataset not found")
    ds = session.scalar(select(Dataset).where(Dataset.id == dataset_id, Dataset.team_id == team_id))
    if ds is None:
        raise NotFound("Dataset not found")
    return ds


def list_datasets(session: Session, team_id: int, offset: int = 0, limit: int = 100) -> tuple[list[Dataset], int]:
    """The team's datasets, newest first, and their total count.

    Raises
    ------
    ValueError
        ``offset`` < 0 or ``limit`` outside 1..1000.
    """
    return _page(session, Dataset, [Dataset.team_id == team_id], [Dataset.id.desc()], offset, limit)
