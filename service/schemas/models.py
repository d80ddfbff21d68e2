"""DFSM model schemas: the fit request and the model as the API shows it.

A model is a DFSM fitted by a ``lofi`` job on the runs of one or more of the team's datasets.
Non-finite numbers of a fit report (JSON has none) are sent as ``null``, as in the study
schemas.
"""
from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, field_validator

from .common import INT32_MAX, ORMModel
from .studies import finite_or_none
from ..orchestration.models import public_fields

__all__ = ["ModelCreate", "ModelPublic", "ModelDetailPublic", "ModelsPublic"]

ModelStatusName = Literal["queued", "running", "done", "failed"]


class ModelCreate(BaseModel):
    """Fit a DFSM on the runs of the team's datasets (one job; poll the model)."""

    model_config = ConfigDict(extra="forbid")

    name: Optional[str] = Field(None, max_length=200, description="Display name; default 'dfsm of datasets ...'.")
    dataset_ids: list[Annotated[int, Field(ge=1, le=INT32_MAX)]] = Field(..., min_length=1, max_length=100,
                                   description="Ids of the team's datasets whose files are the training runs "
                                               "(every file of each, in upload order).",
                                   json_schema_extra={"example": [1]})
    fit: Optional[dict[str, Any]] = Field(None, description="FitSpec fields (dfsm_core.identify.FitSpec: states, "
                                                            "inputs, outputs, transient, dt, margin, bin_width, "
                                                            "refine, ...); unset fields take the library's defaults.",
                                          json_schema_extra={"example": {"margin": 0.001}})


class ModelPublic(ORMModel):
    id: int
    name: str
    status: ModelStatusName = Field(description="queued -> running -> done | failed.")
    error: Optional[str] = Field(None, description="Why the fit failed (names the file and the channel when the "
                                                   "data was the problem).")
    attempts: int = Field(description="Times the fit was lost with its worker and retried.")
    dataset_ids: list[Annotated[int, Field(ge=1, le=INT32_MAX)]] = Field(description="The datasets the model is fitted on (empty for a model a study "
                                               "fitted on its own HF runs).")
    study_id: Optional[int] = Field(None, description="The study that fitted it (models fitted by a study).")
    spec: dict[str, Any] = Field(description="What was asked: dataset_ids, fit (the FitSpec fields given), the "
                                             "training files (dataset, name, SHA-256).")
    summary: Optional[dict[str, Any]] = Field(None, description="Once done: winds of the bins [m/s], n_bins, "
                                                                "max_real_eig_grid [1/s] (< 0: stable), its wind, "
                                                                "margin, construction_s, fingerprint.")
    fingerprint: Optional[str] = Field(None, description="SHA-256 of the model's matrices and structure.")
    created_at: datetime
    updated_at: datetime
    started_at: Optional[datetime] = None
    finished_at: Optional[datetime] = None

    @field_validator("spec", "summary", mode="before")
    @classmethod
    def _finite(cls, v: Any) -> Any:
        return finite_or_none(v)

    @classmethod
    def of(cls, row: Any, **extra: Any) -> "ModelPublic":
        return cls.model_validate({**public_fields(row), **extra})


class ModelDetailPublic(ModelPublic):
    fit_report: Optional[dict[str, Any]] = Field(
        None, description="Once done, the full fit report: per bin (wind, runs, least-squares stability, repair, "
                          "fit errors, simulation errors, modes with damping, solve time), max_real_eig_grid, "
                          "max_real_eig_at, margin, construction_s, the resolved fit spec and the training runs.")

    @field_validator("fit_report", mode="before")
    @classmethod
    def _finite_report(cls, v: Any) -> Any:
        return finite_or_none(v)

    @classmethod
    def of(cls, row: Any, **extra: Any) -> "ModelDetailPublic":
        return cls.model_validate({**public_fields(row), "fit_report": row.fit_report, **extra})


class ModelsPublic(BaseModel):
    data: list[ModelPublic]
    count: int = Field(description="Total number of the team's models (all pages).")
