"""A study as the task layer sees it: problem, driver, LF batches and HF (point, load case) work.

:func:`build_plan` turns a stored study spec into a :class:`Plan` with
:func:`dfsm_core.studies.build_study` (problem, evaluator, initial point) and the spec's
optimizer settings. Plans are cached per process by the content of the spec
(:class:`PlanCache`): every task re-reads the study and gets the same plan without building
it again.

The unit of HF work is one evaluation row: one design point at one load case. A plan says
what the rows of a point are (:meth:`Plan.hf_rows`, with the content key that makes the
team's HF cache), runs one (:meth:`Plan.run_hf_case`) and combines the rows of a point into
the :class:`~dfsm_core.optimize.EvalResult` the optimizer sees (:meth:`Plan.aggregate`).

- :class:`ControllerPlan` (a :class:`~dfsm_core.optimize.evaluators.ControllerEvaluator`):
  one row per load case of the set; a row is run by the evaluator's
  :meth:`~dfsm_core.optimize.evaluators.ControllerEvaluator.evaluate_case` (reference plant
  or OpenFAST), or, for the ``external`` backend, published as an HF request
  (:meth:`ControllerPlan.write_hf_request`) and scored from the uploaded output
  (:meth:`ControllerPlan.score_upload`). The row's metrics are the per-case metrics
  (``del``, ``gen_speed_std``, ``overspeed_ratio``, ``power_mean``, ``ptfm_pitch_max``) and
  the aggregation is the evaluator's own
  :meth:`~dfsm_core.optimize.evaluators.ControllerEvaluator.aggregate` (Weibull-weighted
  ``del_t`` etc.): the library and the service share one formula. The key of a row does
  not include the case's weight, so two studies whose load-case sets share a case share its
  row.
- :class:`GenericPlan` (any :class:`~dfsm_core.optimize.Evaluator`): one row per point,
  holding the point's metrics.
"""
from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Sequence

from dfsm_core.optimize import (
    EvalResult,
    Problem,
    SingleFidelityOptions,
    TrustRegionOptions,
    cache_key,
    canonical_json,
)

from .drivers import Driver, make_driver

__all__ = ["HFRow", "CaseOutcome", "Plan", "GenericPlan", "ControllerPlan", "spec_digest", "PlanBuildError"]

logger = logging.getLogger(__name__)


class PlanBuildError(ValueError):
    """The stored spec does not make a runnable study (the message says why)."""


def spec_digest(spec: Mapping[str, Any]) -> str:
    """SHA-256 of the canonical JSON of a spec (the plan cache key)."""
    return hashlib.sha256(canonical_json(spec, digits=15).encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class HFRow:
    """What identifies one HF evaluation row (see :func:`service.store.repository.get_or_create_evaluation`)."""

    content_key: str
    design_point: dict
    load_case: Any
    backend: str
    backend_version: str


@dataclass
class CaseOutcome:
    """Result of one HF row: metrics, or a failure reason; optionally the run's time series
    and the files it left (``files``: role -> path, kept as artifacts by the caller)."""

    metrics: Optional[dict[str, float]]
    reason: Optional[str] = None
    series: Any = None  # dfsm_core.timeseries.TimeSeries
    detail: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)

    @property
    def failed(self) -> bool:
        return self.reason is not None

    @classmethod
    def fail(cls, reason: str, **detail: Any) -> "CaseOutcome":
        return cls(metrics=None, reason=reason, detail=dict(detail))


class Plan:
    """A built study (see the module docstring). Subclasses fill in the evaluation parts."""

    def __init__(self, *, fidelity: str, problem: Problem, x0: Mapping[str, float],
                 tr_options: TrustRegionOptions | None = None,
                 single_options: SingleFidelityOptions | None = None, method: str = "COBYQA",
                 solver: Optional[Callable[..., Any]] = None,
                 pareto: Optional[Mapping[str, Any]] = None, label: str = "") -> None:
        if fidelity not in ("low", "high", "multi"):
            raise PlanBuildError(f"fidelity must be 'low', 'high' or 'multi'; got {fidelity!r}")
        self.fidelity = fidelity
        self.problem = problem
        self.x0 = dict(x0)
        self.tr_options = tr_options
        self.single_options = single_options
        self.method = method
        if solver is None:
            from dfsm_core.optimize import solve_subproblem as solver
        #: ``solver(subproblem, evaluate_low) -> SubproblemResult`` of the LF work.
        self.solver = solver
        self.pareto = pareto
        self.label = label

    # ------------------------------------------------------------------ driver
    def new_driver(self) -> Driver:
        return make_driver(self.fidelity, self.problem, self.x0, tr_options=self.tr_options,
                           single_options=self.single_options, method=self.method)

    # ------------------------------------------------------------------ evaluation
    def evaluate_lf(self, points: list[dict]) -> list[EvalResult]:  # pragma: no cover - interface
        raise NotImplementedError

    def hf_rows(self, point: Mapping[str, float], load_cases: Any = None) -> list[HFRow]:  # pragma: no cover
        """The HF rows of ``point`` (of the study's load cases, or of ``load_cases``)."""
        raise NotImplementedError

    #: True when HF rows are answered by uploads (HF requests), not run by ``hifi`` tasks.
    hf_deferred: bool = False

    def run_hf_case(self, point: Mapping[str, float], load_case: Any,
                    workdir: Optional[str] = None) -> CaseOutcome:  # pragma: no cover
        raise NotImplementedError

    def aggregate(self, point: Mapping[str, float], rows: Sequence[CaseOutcome]) -> EvalResult:  # pragma: no cover
        raise NotImplementedError

    # convenience for the subproblem solver (Evaluator protocol at low fidelity)
    def evaluate(self, points: list[dict], fidelity: str) -> list[EvalResult]:
        if fidelity != "low":
            raise RuntimeError("the task layer evaluates HF points row by row, never through Plan.evaluate")
        return self.evaluate_lf(points)


# ----------------------------------------------------------------------------- generic
class GenericPlan(Plan):
    """Any :class:`~dfsm_core.optimize.Evaluator`; one HF row per point (the whole evaluation)."""

    def __init__(self, evaluator: Any, *, plant: Any = None, backend: str = "generic",
                 backend_version: str = "1", **kw: Any) -> None:
        super().__init__(**kw)
        self.evaluator = evaluator
        self.plant = plant if plant is not None else {"evaluator": type(evaluator).__qualname__}
        self.backend = backend
        self.backend_version = backend_version

    def evaluate_lf(self, points: list[dict]) -> list[EvalResult]:
        return list(self.evaluator.evaluate([dict(p) for p in points], "low"))

    def hf_rows(self, point: Mapping[str, float], load_cases: Any = None) -> list[HFRow]:
        p = {k: float(v) for k, v in point.items()}
        case = {"case": "all"}
        return [HFRow(cache_key(self.plant, p, case, self.backend, self.backend_version), p, case,
                      self.backend, self.backend_version)]

    def run_hf_case(self, point: Mapping[str, float], load_case: Any, workdir: Optional[str] = None) -> CaseOutcome:
        r = EvalResult.coerce(self.evaluator.evaluate([dict(point)], "high")[0])
        reason = r.failure_reason(self.problem.metric_names)
        return CaseOutcome(metrics=dict(r.metrics), reason=reason, detail={"cases": list(r.cases)})

    def aggregate(self, point: Mapping[str, float], rows: Sequence[CaseOutcome]) -> EvalResult:
        (row,) = rows
        if row.failed:
            return EvalResult(metrics={m: math.nan for m in self.problem.metric_names}, reason=row.reason)
        return EvalResult(metrics=dict(row.metrics or {}))


# ----------------------------------------------------------------------------- controller
def _case_metric_names() -> tuple[str, ...]:
    from dfsm_core.optimize.evaluators import CASE_METRIC_NAMES

    return CASE_METRIC_NAMES


class ControllerPlan(Plan):
    """A :class:`~dfsm_core.optimize.evaluators.ControllerEvaluator` study, one HF row per load case."""

    def __init__(self, evaluator: Any, **kw: Any) -> None:
        super().__init__(**kw)
        self.evaluator = evaluator
        self.hf_deferred = bool(getattr(evaluator, "hf_deferred", False))

    # ------------------------------------------------------------------ LF
    def evaluate_lf(self, points: list[dict]) -> list[EvalResult]:
        return list(self.evaluator.evaluate([dict(p) for p in points], "low"))

    # ------------------------------------------------------------------ rows
    def _controller(self, point: Mapping[str, float]) -> tuple[dict, dict]:
        ev = self.evaluator
        xc, plant = ev.split_point(point)
        controller = {k: float(v) for k, v in xc.items()}
        controller["ptfm_freq"] = max(controller["ptfm_freq"], float(ev.min_ptfm_freq))
        controller["template_sha256"] = hashlib.sha256(ev.template.text().encode("utf-8", "replace")).hexdigest()
        return controller, plant

    def _case_definition(self, case_dict: Mapping[str, Any]) -> dict:
        ev = self.evaluator
        return {"case": dict(case_dict), "controller_dt": float(ev.dt), "wohler_m": float(ev.wohler_m),
                "del_signal": "twr_bs_my", "case_metrics": list(_case_metric_names()), "metrics_version": 1}

    def hf_rows(self, point: Mapping[str, float], load_cases: Any = None) -> list[HFRow]:
        """The rows of ``point``: one per load case of the study (or of ``load_cases``)."""
        ev = self.evaluator
        controller, plant = self._controller(point)
        plant_def = ev.plant_definition(plant)
        p = {k: float(v) for k, v in point.items()}
        rows = []
        for case in (ev.load_cases if load_cases is None else load_cases):
            cd = case.to_dict()
            key = cache_key(plant_def, controller, self._case_definition(cd), ev.hf_backend, ev.backend_version)
            rows.append(HFRow(key, p, cd, ev.hf_backend, ev.backend_version))
        return rows

    @staticmethod
    def _outcome(ce: Any) -> CaseOutcome:
        why = ce.failure()
        if why is not None:
            return CaseOutcome(metrics=None, reason=why, series=ce.series, detail=dict(ce.detail),
                               files=dict(ce.files))
        return CaseOutcome(metrics={k: float(v) for k, v in ce.metrics.items()}, series=ce.series,
                           detail=dict(ce.detail), files=dict(ce.files))

    def run_hf_case(self, point: Mapping[str, float], load_case: Any, workdir: Optional[str] = None) -> CaseOutcome:
        """One row: the evaluator's ``evaluate_case`` (files of an OpenFAST run go below ``workdir``)."""
        from dfsm_core.loadcases import LoadCase

        if self.hf_deferred:
            raise RuntimeError("the external backend's rows are answered by uploads (HF requests), never run")
        lc = load_case if isinstance(load_case, LoadCase) else LoadCase.from_dict(load_case)
        return self._outcome(self.evaluator.evaluate_case(dict(point), lc, workdir=workdir))

    def score_upload(self, point: Mapping[str, float], load_case: Any, series: Any,
                     files: Optional[Mapping[str, str]] = None) -> CaseOutcome:
        """One row from a run made elsewhere (an uploaded OpenFAST output): the evaluator's ``score_run``."""
        from dfsm_core.loadcases import LoadCase

        lc = load_case if isinstance(load_case, LoadCase) else LoadCase.from_dict(load_case)
        return self._outcome(self.evaluator.score_run(series, lc, dict(point), files=files))

    def write_hf_request(self, point: Mapping[str, float], load_cases: Sequence[Any], content_keys: Sequence[str],
                         out_dir: str, request_id: str):
        """The request bundle (``.zip``) of the rows of ``point`` at ``load_cases`` (external backend)."""
        from dfsm_core.loadcases import LoadCase

        lcs = [c if isinstance(c, LoadCase) else LoadCase.from_dict(c) for c in load_cases]
        return self.evaluator.hf_request_bundle(dict(point), lcs, out_dir, content_keys=list(content_keys),
                                                request_id=request_id)

    # ------------------------------------------------------------------ aggregation
    def aggregate(self, point: Mapping[str, float], rows: Sequence[CaseOutcome]) -> EvalResult:
        """The evaluator's aggregates over the load-case set (``ControllerEvaluator.aggregate``)."""
        from dfsm_core.optimize.evaluators import CaseEvaluation

        cases = [CaseEvaluation(metrics=None if r.failed else dict(r.metrics or {}), reason=r.reason)
                 for r in rows]
        return self.evaluator.aggregate(cases)


# ----------------------------------------------------------------------------- building
