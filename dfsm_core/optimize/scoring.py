"""Per-case scoring and aggregation of controller evaluations: the one place of the metrics.

Per load case (:func:`case_metrics`, after ``LoadCase.transient``): ``del`` tower-base
fore-aft DEL of ``twr_bs_my`` (rainflow, Wöhler exponent ``m``, 1 Hz equivalent frequency)
[N m]; ``gen_speed_std`` [rad/s]; ``overspeed_ratio`` ``max(omega_g) / omega_g,rated``;
``power_mean`` [W]; ``ptfm_pitch_max`` [deg]. Over the cases of a set
(:func:`aggregate_cases`): the Weibull-weighted aggregates of :data:`METRIC_NAMES` (their
definitions are in :mod:`dfsm_core.optimize.evaluators`, *Metrics*).

Every fidelity and every source of a run (the batched simulation, one HF case, an uploaded
OpenFAST output) is scored by these two functions.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Sequence

import numpy as np

from .._validation import DFSMError
from ..loadcases import LoadCase, LoadCaseSet
from ..metrics import aep as _aep
from ..metrics import damage_equivalent_load
from ..timeseries import TimeSeries
from .problem import EvalResult

__all__ = ["EvaluatorError", "METRIC_NAMES", "CASE_METRIC_NAMES", "CaseEvaluation", "case_metrics", "case_label",
           "aggregate_cases", "failed_result", "jsonable"]

#: Aggregated metrics of every :class:`EvalResult` (see :mod:`dfsm_core.optimize.evaluators`, *Metrics*).
METRIC_NAMES: tuple[str, ...] = ("del_t", "gen_speed_std", "overspeed_ratio", "power_mean", "aep",
                                 "ptfm_pitch_max")
#: Metrics of every entry of ``EvalResult.cases``.
CASE_METRIC_NAMES: tuple[str, ...] = ("del", "gen_speed_std", "overspeed_ratio", "power_mean", "ptfm_pitch_max")


class EvaluatorError(DFSMError):
    """An evaluator is misconfigured or got a malformed point; the message names the field."""


@dataclasses.dataclass
class CaseEvaluation:
    """One design point at one load case (high fidelity): its per-case metrics, or why it failed.

    Attributes
    ----------
    metrics : dict of str to float or None
        :data:`CASE_METRIC_NAMES` (``del`` [N m], ``gen_speed_std`` [rad/s],
        ``overspeed_ratio`` [-], ``power_mean`` [W], ``ptfm_pitch_max`` [deg]); None when
        the run failed before metrics could be computed.
    reason : str or None
        Why the case failed (None: it did not).
    series : TimeSeries or None
        The whole run (canonical SI signals), when kept.
    detail : dict
        JSON-ready facts added to the case's entry of ``EvalResult.cases`` (e.g.
        ``failed_at`` [s]).
    files : dict of str to str
        Files the run left, by role (``"output"``: the OpenFAST output, ``"log"``), for the
        caller to keep before the run's folder goes.
    """

    metrics: dict[str, float] | None
    reason: str | None = None
    series: TimeSeries | None = None
    detail: dict = dataclasses.field(default_factory=dict)
    files: dict[str, str] = dataclasses.field(default_factory=dict)

    def failure(self) -> str | None:
        """The reason of failure: ``reason``, else a missing or non-finite metric, else None."""
        if self.reason is not None:
            return self.reason
        if self.metrics is None:
            return "no metrics"
        for k in CASE_METRIC_NAMES:
            v = self.metrics.get(k)
            if v is None or not math.isfinite(float(v)):
                return f"metric {k!r} is not finite"
        return None

    @property
    def failed(self) -> bool:
        return self.failure() is not None


def jsonable(v: Any) -> Any:
    """``v`` as a JSON value: NumPy scalars as Python ones, a non-finite float as None."""
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return v if math.isfinite(v) else None
    return v


def failed_result(reason: str) -> EvalResult:
    """NaN aggregates with ``reason``."""
    return EvalResult(metrics={m: float("nan") for m in METRIC_NAMES}, cases=[], reason=reason)


def case_label(c: LoadCase) -> str:
    """``w<mean wind>_s<seed>``: a load case in ``EvalResult.cases`` and in failure reasons."""
    return f"w{c.mean_wind:g}_s{c.seed}"


def case_metrics(time_s: np.ndarray, mz: np.ndarray, gs: np.ndarray, power: np.ndarray, pitch: np.ndarray,
                 transient: float, dt: float, rated: float, *, wohler_m: float) -> CaseEvaluation:
    """Per-case metrics of one run after its transient (the one formula of every fidelity).

    ``mz`` tower-base fore-aft moment [N m], ``gs`` generator speed [rad/s], ``power`` [W],
    ``pitch`` platform pitch [rad] on ``time_s`` [s] with step ``dt``; ``rated`` the rated
    generator speed [rad/s]; ``wohler_m`` the Wöhler exponent of the DEL.
    """
    keep = time_s >= time_s[0] + transient - 1e-9
    gk = gs[keep]
    vals = {"del": float(damage_equivalent_load(mz[keep], dt, m=wohler_m)),
            "gen_speed_std": float(np.std(gk)),
            "overspeed_ratio": float(np.max(gk) / rated),
            "power_mean": float(np.mean(power[keep])),
            "ptfm_pitch_max": float(np.degrees(np.max(pitch[keep])))}
    bad = [k for k, v in vals.items() if not math.isfinite(v)]
    return CaseEvaluation(vals, reason=f"metric {bad[0]!r} is not finite" if bad else None)


def aggregate_cases(load_cases: LoadCaseSet, cases: Sequence[CaseEvaluation | Mapping[str, Any] | None], *,
                    seed_aggregate: str = "mean", normalize_weights: bool = True) -> EvalResult:
    """The point's :class:`EvalResult` from one :class:`CaseEvaluation` per load case of ``load_cases``.

    Parameters
    ----------
    load_cases : LoadCaseSet
        The cases and their weights.
    cases : sequence of CaseEvaluation
        In the order of ``load_cases``. A plain mapping is taken as the metrics of a
        successful case; None as a failed one.
    seed_aggregate : {"mean", "max"}
        How the seeds of one mean wind combine (DEL, generator speed std).
    normalize_weights : bool
        Divide the Weibull-weighted sums by the weight covered.

    Returns
    -------
    EvalResult
        The aggregates of the module docstring (*Metrics*), ``cases`` the per-case
        detail; when any case failed, NaN aggregates and the reason of the first failed
        case (``"load case w14_s14001: ..."``, with the count when several failed).

    Raises
    ------
    EvaluatorError
        Not one entry per load case.
    """
    lcs = list(load_cases)
    if len(cases) != len(lcs):
        raise EvaluatorError(f"aggregate: {len(cases)} case result(s) for {len(lcs)} load case(s)")
    items = []
    for r in cases:
        if r is None:
            r = CaseEvaluation(None, "no result")
        elif not isinstance(r, CaseEvaluation):
            r = CaseEvaluation({k: float(v) if v is not None else math.nan for k, v in dict(r).items()})
        items.append(r)
    details = []
    first_fail, n_fail = None, 0
    for c, r, w in zip(lcs, items, load_cases.weights):
        label = case_label(c)
        d = {"case": label, "mean_wind": c.mean_wind, "seed": c.seed, "weight": float(w)}
        why = r.failure()
        if why is not None:
            n_fail += 1
            first_fail = first_fail or f"load case {label}: {why}"
            d.update({"failed": True, **r.detail, "reason": why})
        else:
            d["failed"] = False
        for k in CASE_METRIC_NAMES:
            if r.metrics is not None and k in r.metrics:
                d[k] = jsonable(r.metrics[k])
        details.append(d)
    if first_fail is not None:
        more = f" ({n_fail} of {len(lcs)} cases failed)" if n_fail > 1 else ""
        return EvalResult(metrics={m: float("nan") for m in METRIC_NAMES}, cases=details,
                          reason=first_fail + more)
    per = {m: np.array([float(r.metrics[m]) for r in items]) for m in CASE_METRIC_NAMES}
    winds = np.array([c.mean_wind for c in lcs])
    weights = np.asarray(load_cases.weights, dtype=float)
    uw = np.unique(winds)
    p = np.array([weights[winds == w].sum() for w in uw])
    agg = np.mean if seed_aggregate == "mean" else np.max
    by_w = {k: np.array([agg(per[k][winds == w]) for w in uw]) for k in ("del", "gen_speed_std")}
    power_w = np.array([np.mean(per["power_mean"][winds == w]) for w in uw])
    norm = p.sum() if normalize_weights and p.sum() > 0 else 1.0
    metrics = {
        "del_t": float(by_w["del"] @ p / norm),
        "gen_speed_std": float(by_w["gen_speed_std"] @ p / norm),
        "overspeed_ratio": float(np.max(per["overspeed_ratio"])),
        "power_mean": float(power_w @ p / norm),
        "aep": float(_aep(power_w, p, unit="MWh")) if p.sum() <= 1 + 1e-9 else float("nan"),
        "ptfm_pitch_max": float(np.max(per["ptfm_pitch_max"])),
    }
    return EvalResult(metrics=metrics, cases=details)
