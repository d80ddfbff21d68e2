"""Study, iteration, evaluation, optimum and Pareto schemas.

Non-finite numbers
------------------
JSON has no NaN or infinity. Every float in these responses that is NaN or +/-inf is sent as
``null``. A number is null for one of two reasons, told apart by the fields around it:

- an evaluation whose simulation failed or whose metrics are not finite has ``state:
  "failed"`` and a ``reason`` (``"failed at 93.05 s: generator speed ..."``),
  and ``metrics: null``;
- an optimizer quantity that is undefined (the trust-region ``ratio`` of a step whose HF
  evaluation failed, the ``radius`` of a single-fidelity study) is null by definition.
"""
from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, WithJsonSchema, field_validator, model_validator

from dfsm_core.study_spec import public_spec, study_json_schema
from dfsm_core.units import UNITS_DOC

from .common import ORMModel
from ..orchestration.studies import public_status

__all__ = [
    "StudyCreate", "StudyPublic", "StudiesPublic", "IterationPublic", "IterationsPublic", "EvaluationPublic",
    "EvaluationsPublic", "StudyEvaluationPublic", "StudyEvaluationsPublic", "OptimumPublic", "ParetoPointPublic",
    "ParetoPublic", "TimeSeriesPublic", "finite_or_none",
]

StudyStatusName = Literal["queued", "running", "awaiting_hf", "done", "failed", "cancelled"]


def finite_or_none(value: Any) -> Any:
    """``value`` with every non-finite float (anywhere inside) replaced by ``None``."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    return value


_EXAMPLE_SPEC = {
    "name": "controller_mf",
    "fidelity": "multi",
    "variables": [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18},
                  {"name": "zeta_pc", "lower": 0.6, "upper": 3.0, "x0": 2.2}],
    "objectives": ["del_t"],
    "constraints": [{"name": "overspeed_ratio", "upper": 1.25}],
    "load_cases": {"mean_winds": [14], "seeds": 1, "duration": 300, "transient": 100},
    "hf": {"backend": "reference"},
    "optimizer": {"trust_region": {"max_iter": 10}},
}


class StudyCreate(BaseModel):
    """A study to run: its specification (the same document as a ``dfsm run`` YAML file)."""

    model_config = ConfigDict(extra="forbid")

    # validated by dfsm_core.study_spec.StudySpec in the route (its messages name the field); the
    # schema documented is the model's
    spec: Annotated[dict[str, Any], WithJsonSchema({**study_json_schema(inline=True), "example": _EXAMPLE_SPEC})] = \
        Field(..., description="Study specification (dfsm_core.study_spec.StudySpec; README 'Study specification "
                               "reference'): name, kind, fidelity, variables, objectives, constraints, load_cases, "
                               "hf, controller, dfsm, optimizer, ccd.")
    name: Optional[str] = Field(None, max_length=200, description="Display name; default the spec's name.")


class StudyPublic(ORMModel):
    id: int
    name: str
    kind: Literal["controller", "ccd"]
    fidelity: Literal["low", "high", "multi"]
    status: StudyStatusName = Field(description="`awaiting_hf` only while HF requests wait for uploads (external "
                                                "backend); HF work the service runs itself is `running`.")
    error: Optional[str] = Field(None, description="Why the study failed.")
    attempts: int = Field(description="Times a control step was lost with its worker and retried.")
    model_id: Optional[int] = Field(None, description="The DFSM the low fidelity uses: the stored model the spec named "
                                    "(`dfsm: {model_id: N}`) or the one the study fitted.")
    progress: dict[str, Any] = Field(description="phase, iteration, n_lf, n_hf, radius, best point so far, HF rows "
                                                 "waited on; the optimum once done.")
    spec: dict[str, Any] = Field(description="The normalized specification (defaults filled in).")
    created_at: datetime
    updated_at: datetime
    started_at: Optional[datetime] = None
    finished_at: Optional[datetime] = None

    @field_validator("progress", mode="before")
    @classmethod
    def _finite(cls, v: Any) -> Any:
        return finite_or_none(v or {})

    @field_validator("spec", mode="before")
    @classmethod
    def _public(cls, v: Any) -> Any:
        return finite_or_none(public_spec(v or {}))  # ids, not server paths

    @model_validator(mode="after")
    def _shown_status(self) -> "StudyPublic":
        self.status = public_status(self.status, self.progress)
        return self


class StudiesPublic(BaseModel):
    data: list[StudyPublic]
    count: int = Field(description="Total number of the team's studies (all pages).")


class IterationPublic(ORMModel):
    index: int = Field(description="0-based iteration number.")
    seq: int = Field(0, description="1-based position (index + 1): the `after` cursor, as for evaluations.")
    center: dict[str, Optional[float]] = Field(description="Trust-region centre (or evaluated point), physical units.")
    radius: Optional[float] = Field(None, description="Trust radius (unit box); null for single-fidelity studies.")
    ratio: Optional[float] = Field(None, description="Actual / predicted merit reduction; null when undefined.")
    accepted: bool
    merit: Optional[float] = None
    payload: dict[str, Any] = Field(description="The optimizer's full record (candidate, step, predicted, actual, "
                                                "n_lf, n_hf, note).")
    created_at: datetime

    @field_validator("center", "payload", "radius", "ratio", "merit", mode="before")
    @classmethod
    def _finite(cls, v: Any) -> Any:
        return finite_or_none(v)

    @model_validator(mode="after")
    def _seq(self) -> "IterationPublic":
        self.seq = self.index + 1
        return self


class IterationsPublic(BaseModel):
    data: list[IterationPublic]
    count: int = Field(description="Number of iterations matching (all pages).")


class EvaluationPublic(ORMModel):
    id: int
    study_id: Optional[int] = Field(None, description="The study that first asked for it.")
    fidelity: Literal["low", "high"]
    design_point: dict[str, Any]
    load_case: Any
    backend: str
    backend_version: str
    content_key: str = Field(description="SHA-256 of what determines the result (the team's cache key).")
    state: Literal["pending", "running", "done", "failed"]
    attempts: int
    reason: Optional[str] = Field(None, description="Why it failed.")
    metrics: Optional[dict[str, Optional[float]]] = Field(None, description="Per-case metrics; null until done and "
                                                                            "when failed. " + UNITS_DOC)
    has_timeseries: bool = False
    created_at: datetime
    started_at: Optional[datetime] = None
    finished_at: Optional[datetime] = None

    @field_validator("metrics", "design_point", "load_case", mode="before")
    @classmethod
    def _finite(cls, v: Any) -> Any:
        return finite_or_none(v)

    @classmethod
    def of(cls, row: Any, **extra: Any) -> "EvaluationPublic":
        return cls.model_validate({**{k: getattr(row, k) for k in (
            "id", "study_id", "fidelity", "design_point", "load_case", "backend", "backend_version", "content_key",
            "state", "attempts", "reason", "metrics", "created_at", "started_at", "finished_at")},
            "has_timeseries": bool((row.artifacts or {}).get("timeseries")), **extra})


class EvaluationsPublic(BaseModel):
    data: list[EvaluationPublic]
    count: int


class StudyEvaluationPublic(EvaluationPublic):
    seq: int = Field(description="1-based position in the order the study used its evaluations (the `after` cursor).")
    cached: bool = Field(description="True when another study paid for it (the team's HF cache).")


class StudyEvaluationsPublic(BaseModel):
    data: list[StudyEvaluationPublic]
    count: int = Field(description="Number of evaluations matching (all pages).")


class BaselinePublic(BaseModel):
    x: dict[str, Optional[float]] = Field(description="The initial point x0 (physical units).")
    objective: Optional[float] = Field(None, description="Objective at x0 in its own units.")
    constraints: dict[str, Optional[float]] = Field(default_factory=dict, description="Constraint metrics at x0.")
    feasible: bool
    fidelity: str


class OptimumPublic(BaseModel):
    study_id: int
    x: dict[str, Optional[float]] = Field(description="Best feasible point (physical units); the least infeasible if none is.")
    x_unit: list[Optional[float]]
    fun: Optional[float] = Field(None, description="Scaled objective at x.")
    objective: Optional[float] = Field(None, description="Objective at x in its own units.")
    constraints: dict[str, Optional[float]] = Field(description="Constraint metrics at x, in the metrics' units.")
    metrics: dict[str, Optional[float]] = Field(description="Every metric at x (HF for high/multi, LF for low). "
                                                + UNITS_DOC)
    feasible: bool
    max_violation: Optional[float] = None
    success: bool = Field(description="Converged and feasible.")
    converged: bool = Field(False, description="The optimizer stopped on its convergence test; false after a "
                                               "budget (max_hf), iteration limit, failure or cancellation.")
    at_bounds: list[str] = Field(default_factory=list, description="Names of the variables of x at a bound.")
    status: int
    message: str = Field(description="Why it stopped (a budget stop starts with 'not converged:').")
    n_lf: int
    n_hf: int
    nit: int
    fidelity: str
    baseline: Optional[BaselinePublic] = Field(None, description="The initial point x0 at the fidelity that ranks "
                                               "points (null when x0 was not evaluated there).")
    improvement: Optional[float] = Field(None, description="Relative objective improvement of x over the baseline "
                                         "[-] (0.25 = 25 % better; negative = worse); null without a baseline.")


class ParetoPointPublic(ORMModel):
    label: str
    x: Any
    objectives: Any

    @field_validator("x", "objectives", mode="before")
    @classmethod
    def _finite(cls, v: Any) -> Any:
        return finite_or_none(v)


class ParetoPublic(BaseModel):
    data: list[ParetoPointPublic]
    count: int


class TimeSeriesPublic(BaseModel):
    evaluation_id: int
    source: str
    n_samples: int
    time: list[float] = Field(description="Time [s].")
    signals: dict[str, list[Optional[float]]] = Field(description="Canonical signal name -> values (SI units).")
    meta: dict[str, Any]
