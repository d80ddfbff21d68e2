"""Study specifications: from a YAML/JSON description to a problem, evaluators and a result.

A *study* is one controller optimization (``kind: controller``) or one nested control
co-design sweep (``kind: ccd``) at one fidelity (``low``: DFSM only, ``high``: the
high-fidelity simulator only, ``multi``: the multi-fidelity trust region). This module is
the thin, pure layer (no web, database or queue) that the service and ``dfsm run`` call:

- :func:`load_study` / :meth:`StudySpec.from_dict` (the pydantic model of
  :mod:`dfsm_core.study_spec`; README "Study specification reference"): parse and validate; every error is a
  :class:`StudySpecError` (a ``ValueError``) whose message starts with the path of the
  offending field, e.g. ``variables[1].lower: ...`` or ``objectives[0]: unknown metric``;
- :func:`build_study`: ``spec -> (Problem, ControllerEvaluator, x0)``; builds (or loads)
  the DFSM the low fidelity needs;
- :func:`run_study`: runs the whole study in process with the drivers of
  :mod:`dfsm_core.optimize` and returns an
  :class:`~dfsm_core.optimize.problem.OptimizeResult` (``kind: controller``) or a
  :class:`~dfsm_core.optimize.multiobjective.CCDResult` (``kind: ccd``).

Specification (YAML; every section but ``variables`` optional, defaults shown)::

    name: controller_mf
    kind: controller            # controller | ccd
    fidelity: multi             # low | high | multi
    variables:                  # default: the paper's four controller variables
      - {name: omega_pc, lower: 0.1, upper: 0.3, x0: 0.18}
    objectives: [del_t]         # names, or {name, sense: min|max, scale}
    constraints:                # default: overspeed_ratio <= 1.25
      - {name: overspeed_ratio, upper: 1.25}
    load_cases:
      mean_winds: [12, 14, 16]  # [m/s]
      seeds: 1                  # seeds per mean wind, or a list of seeds
      duration: 300             # [s], transient included
      transient: 100            # [s] dropped before the metrics
      dt: 0.05                  # [s] input and controller step
      turbulence_class: B
      waves: {hs: 2.0, tp: 9.0, gamma: 3.3}
      weibull: {k: 2.0, mean: 10.0}
      seed_aggregate: mean      # mean | max over the seeds of a mean wind
      wind: {field: uniform}    # uniform (hub-height series) | turbsim (full field, made once per case):
                                #   {field: turbsim, turbulence_model: NTM, shear_exponent: 0.14, grid_points: 21}
    hf: {backend: reference, plant: {column_spacing: 51.75}}
                                # reference (built-in stand-in plant) | openfast | external:
                                #   backend: openfast, deck: IEA15.fst   # required: template deck
                                #     executable: openfast, time_limit_s: 7200, version: null,
                                #     initial_conditions: null   # or iea15 (ElastoDyn states near the operating point)
                                #   backend: external, deck: null, version: recorded
                                # (openfast/external: no plant parameters, no plant variables,
                                # no kind ccd: the deck is the plant)
    controller: {template: null, low: fast}   # DISCON.IN path (default: shared data)
    dfsm:                       # for fidelity low / multi
      model: null               # path of a .dfsm.npz, or
      build:                    # fit on high-fidelity runs (default when no model is given)
        at: x0                  # x0, or a point {name: value}
        mean_winds: null        # default: the load cases'
        seeds: null             # default: the load cases' (int: the first n of each wind)
        duration: null          # default: the load cases'
        fit: {}                 # FitSpec fields
    optimizer:
      method: COBYQA            # single-fidelity method (low / high)
      single: {}                # SingleFidelityOptions fields
      trust_region: {}          # TrustRegionOptions fields (multi): gradient fd, fd_step, gtol, ...
      max_hf: null              # budget of distinct HF points (reaching it: converged false)
      subproblem: {solver: batched}   # batched (rounds, shrink, line_points) | slsqp
    ccd:                        # kind: ccd only
      plant_variable: column_spacing
      designs: [45, 51.75, 58]
      nominal: null             # design of dfsm.model/build (default: the middle one)
      weights: [[1, 0], [0.5, 0.5], [0, 1]]
      normalization: reference  # reference (HF values at x0 of the nominal design) | anchors
      update: {seeds: 1, duration: 200, prior_weight: 0.01}

Relative paths are resolved against the folder of the spec file (``base_dir``).
"""
from __future__ import annotations

import time
from typing import Any, Callable, Mapping, NamedTuple

from ._validation import DFSMError
from .dfsm import DFSM
from .identify import FitSpec, fit_dfsm, update_dfsm
from .loadcases import LoadCaseSet
from .optimize.cache import EvaluationCache
from .optimize.drivers import run_high, run_low, run_multifidelity
from .optimize.evaluators import ControllerEvaluator
from .optimize.multiobjective import CCDResult, nested_ccd
from .optimize.problem import IterationRecord, OptimizeResult, Problem
from .study_spec import (  # the spec model (re-exported: ``dfsm_core.studies`` import paths keep working)
    KINDS,
    STUDY_FIDELITIES,
    CCDSpec,
    ConstraintSpec,
    ControllerSpec,
    DFSMBuildSpec,
    DFSMSpec,
    DFSMUpdateSpec,
    FileAccess,
    HFSpec,
    LoadCaseSpec,
    ObjectiveSpec,
    OptimizerSpec,
    SpecLimits,
    StudySpec,
    StudySpecError,
    VariableSpec,
    load_study,
)

__all__ = [
    "StudySpecError",
    "StudyError",
    "StudySpec",
    "VariableSpec",
    "ObjectiveSpec",
    "ConstraintSpec",
    "LoadCaseSpec",
    "DFSMBuildSpec",
    "DFSMSpec",
    "OptimizerSpec",
    "CCDSpec",
    "HFSpec",
    "ControllerSpec",
    "DFSMUpdateSpec",
    "FileAccess",
    "SpecLimits",
    "BuiltStudy",
    "KINDS",
    "STUDY_FIDELITIES",
    "load_study",
    "build_study",
    "run_study",
    "fit_dfsm_at",
]

Progress = Callable[[str, dict], Any]


class StudyError(DFSMError):
    """A study could not run (e.g. the DFSM could not be fitted); the message says which step."""


# ----------------------------------------------------------------------------- staged MF driver
# ----------------------------------------------------------------------------- building
class BuiltStudy(NamedTuple):
    """What :func:`build_study` returns: ``problem, evaluator, x0`` (unpacks as a 3-tuple)."""

    problem: Problem
    evaluator: ControllerEvaluator
    x0: dict[str, float]


def _emit(progress: Progress | None, event: str, **info: Any) -> None:
    if progress is not None:
        progress(event, info)


def fit_dfsm_at(evaluator: ControllerEvaluator, point: Mapping[str, float], *,
                load_cases: LoadCaseSet | None = None, fit: Mapping[str, Any] | None = None,
                update_from: DFSM | None = None, prior_weight: float = 1e-2,
                progress: Progress | None = None) -> tuple[DFSM, dict]:
    """Fit (or update) a DFSM on high-fidelity runs of ``evaluator``'s plant at ``point``.

    Parameters
    ----------
    evaluator : ControllerEvaluator
        Supplies the plant, the controller tuning and the cache.
    point : dict
        Controller point the training runs are simulated at (e.g. ``x0``).
    load_cases : LoadCaseSet, optional
        Training cases; default the evaluator's own (the runs are then also the cached
        high-fidelity evaluation of ``point`` and count in ``evaluator.n_simulated``).
        Other cases are simulated by a copy of the evaluator and recorded in
        ``evaluator.training``.
    fit : dict, optional
        :class:`~dfsm_core.identify.FitSpec` fields; ``transient`` defaults to the
        shortest transient of the training cases.
    update_from : DFSM, optional
        Re-identify from this model with :func:`~dfsm_core.identify.update_dfsm` (ridge
        pull of weight ``prior_weight``) instead of fitting from scratch.

    Returns
    -------
    model : DFSM
    info : dict
        ``hf_runs`` (cases simulated), ``hf_s`` and ``fit_s`` (wall times), ``result``
        (the high-fidelity :class:`EvalResult` of the training runs), ``margin`` and the
        fit report's ``max_real_eig_grid``.

    Raises
    ------
    StudyError
        The training runs failed, or the fit refused them (too short, missing signals).
    """
    ev = evaluator if load_cases is None else evaluator.replace(load_cases=load_cases)
    t0 = time.perf_counter()
    res, runs = ev.simulate_runs(point, "high")
    hf_s = time.perf_counter() - t0
    if res.failed or not runs:
        raise StudyError(f"dfsm: the high-fidelity training runs at {dict(point)} failed: {res.reason}")
    fit = dict(fit or {})
    fit.setdefault("transient", min(c.transient for c in ev.load_cases))
    spec = FitSpec.from_dict(dict(fit))
    margin = spec.margin
    t1 = time.perf_counter()
    try:  # the fit guarantees the stability margin; what remains is bad data or a bad spec
        model = (update_dfsm(update_from, runs, spec, prior_weight=prior_weight) if update_from is not None
                 else fit_dfsm(runs, spec))
    except DFSMError as exc:
        raise StudyError(f"dfsm: fitting on {len(runs)} high-fidelity run(s) failed: {exc}") from None
    fit_s = time.perf_counter() - t1
    info = {"hf_runs": len(runs), "hf_s": hf_s, "fit_s": fit_s, "result": res, "margin": margin,
            "max_real_eig_grid": float(model.report.get("max_real_eig_grid", float("nan"))),
            "winds": [float(w) for w in model.winds], "updated": update_from is not None,
            "cases": len(ev.load_cases), "duration": float(max(c.duration for c in ev.load_cases))}
    if ev is not evaluator:
        evaluator.training.append({k: v for k, v in info.items() if k != "result"})
    _emit(progress, "dfsm_built", **{k: v for k, v in info.items() if k != "result"})
    return model, info


def _evaluator(spec: StudySpec, plant: Mapping[str, float], cache: EvaluationCache | None) -> ControllerEvaluator:
    return ControllerEvaluator(spec.load_cases.to_set(), template=spec.template, plant=dict(plant),
                               dt=spec.controller_dt, cache=cache, seed_aggregate=spec.load_cases.seed_aggregate,
                               low_controller=spec.low_controller, hf_backend=spec.hf_backend,
                               hf_options=spec.hf_options)


def _nominal_plant(spec: StudySpec) -> dict[str, float]:
    plant = dict(spec.plant)
    if spec.ccd is not None:
        plant[spec.ccd.plant_variable] = spec.ccd.nominal_design
    return plant


def _build_point(spec: StudySpec, build: DFSMBuildSpec) -> dict[str, float]:
    return dict(spec.x0) if build.at == "x0" else {**spec.x0, **build.at}


def build_study(spec: StudySpec, progress: Progress | None = None, *,
                cache: EvaluationCache | None = None) -> BuiltStudy:
    """``spec -> (Problem, evaluator, x0)``.

    For fidelity ``low`` and ``multi`` the evaluator carries the DFSM: loaded from
    ``dfsm.model`` or fitted on high-fidelity runs at ``dfsm.build.at`` (those runs are
    cached: with the default build cases they are the high-fidelity evaluation of ``x0``).
    For ``kind: ccd`` the evaluator is the nominal design's.

    Parameters
    ----------
    spec : StudySpec
    progress : callable, optional
        ``progress(event, info)``; here ``"dfsm_built"``.
    cache : EvaluationCache, optional
        High-fidelity result store (default in memory).
    """
    if not isinstance(spec, StudySpec):
        spec = StudySpec.from_dict(spec)
    problem = spec.problem()
    ev = _evaluator(spec, _nominal_plant(spec), cache)
    if spec.fidelity in ("low", "multi"):
        if spec.dfsm.model is not None:
            try:
                model = DFSM.load(spec.dfsm.model)
            except Exception as exc:  # noqa: BLE001
                raise StudyError(f"dfsm.model: cannot load {str(spec.dfsm.model)!r}: {exc}") from None
            _emit(progress, "dfsm_loaded", path=str(spec.dfsm.model))
        else:
            build = spec.dfsm.build or DFSMBuildSpec()
            lcs = build.load_cases(spec.load_cases)
            same = lcs.key() == ev.load_cases.key()
            model, _ = fit_dfsm_at(ev, _build_point(spec, build), load_cases=None if same else lcs,
                                   fit=build.fit, progress=progress)
        ev = ev.replace(model=model, keep_counts=True)
    return BuiltStudy(problem, ev, dict(spec.x0))


class _Reporting:
    """Evaluator wrapper calling ``progress("evaluation", ...)`` after every batch."""

    def __init__(self, inner: ControllerEvaluator, progress: Progress | None, label: str = "") -> None:
        self.inner = inner
        self.progress = progress
        self.label = label

    def evaluate(self, points, fidelity):
        t0 = time.perf_counter()
        out = self.inner.evaluate(points, fidelity)
        _emit(self.progress, "evaluation", fidelity=fidelity, points=len(points), wall_s=time.perf_counter() - t0,
              design=self.label, simulated=dict(self.inner.n_simulated))
        return out


def _solve(spec: StudySpec, problem: Problem, ev: Any, x0: Mapping[str, float], progress: Progress | None,
           label: str = "") -> OptimizeResult:
    rep = _Reporting(ev if not isinstance(ev, _Reporting) else ev.inner, progress, label)
    opt = spec.optimizer
    if spec.fidelity == "low":
        return run_low(problem, rep, x0, method=opt.method, options=opt.single_options())
    if spec.fidelity == "high":
        return run_high(problem, rep, x0, method=opt.method, options=opt.single_options())

    seen = {"n": 0}

    def cb(machine):
        h = machine._s["history"]
        if h and seen["n"] != len(h):
            seen["n"] = len(h)
            last = IterationRecord.from_dict(h[-1])
            _emit(progress, "iteration", design=label, iteration=last.iteration, merit=last.merit,
                  accepted=last.accepted, radius=last.new_radius, n_lf=machine.n_lf, n_hf=machine.n_hf,
                  note=last.note)
        return None

    return run_multifidelity(problem, rep, x0, options=opt.trust_region_options(), callback=cb,
                             solver=opt.solver())


def run_study(spec: StudySpec | Mapping, progress: Progress | None = None, *,
              cache: EvaluationCache | None = None) -> OptimizeResult | CCDResult:
    """Run a whole study in process.

    Parameters
    ----------
    spec : StudySpec or dict
        The study (a dict is parsed with :meth:`StudySpec.from_dict`).
    progress : callable, optional
        ``progress(event, info)`` with events ``"dfsm_built"``/``"dfsm_loaded"``,
        ``"evaluation"`` (after every evaluator batch), ``"iteration"`` (trust region),
        ``"design"`` (ccd: start of a plant design) and ``"done"`` (with the evaluator
        counts and timings in ``info["stats"]``).
    cache : EvaluationCache, optional
        High-fidelity result store shared by every evaluator of the study.

    Returns
    -------
    OptimizeResult or CCDResult
        ``kind: controller``: the driver's result (HF metrics for ``high``/``multi``, LF
        for ``low``). ``kind: ccd``: the fronts per design and combined.
    """
    if not isinstance(spec, StudySpec):
        spec = StudySpec.from_dict(spec)
    t0 = time.perf_counter()
    problem, ev, x0 = build_study(spec, progress, cache=cache)
    if spec.kind == "controller":
        res = _solve(spec, problem, ev, x0, progress)
        _emit(progress, "done", wall_s=time.perf_counter() - t0, stats=ev.stats())
        return res
    return _run_ccd(spec, problem, ev, x0, progress, t0)


def _run_ccd(spec: StudySpec, problem: Problem, nominal_ev: ControllerEvaluator, x0: dict,
             progress: Progress | None, t0: float) -> CCDResult:
    ccd = spec.ccd
    assert ccd is not None
    pv = ccd.plant_variable
    nominal = ccd.nominal_design
    evaluators: dict[float, ControllerEvaluator] = {}

    def make_evaluator(design: float) -> ControllerEvaluator:
        _emit(progress, "design", design=design, plant_variable=pv)
        plant = {**spec.plant, pv: float(design)}
        if float(design) == float(nominal):
            ev = nominal_ev
        else:
            ev = nominal_ev.replace(plant=plant)
            if spec.fidelity in ("low", "multi"):
                upd = ccd.update
                lcs = upd.load_cases(spec.load_cases)
                model, _ = fit_dfsm_at(ev, _build_point(spec, upd), load_cases=lcs, fit=upd.fit,
                                       update_from=nominal_ev.model if isinstance(nominal_ev.model, DFSM) else None,
                                       prior_weight=upd.prior_weight, progress=progress)
                ev = ev.replace(model=model, keep_counts=True)
        evaluators[float(design)] = ev
        return ev

    reference = None
    if ccd.normalization == "reference":
        fid = "low" if spec.fidelity == "low" else "high"
        r0 = nominal_ev.evaluate([dict(x0)], fid)[0]
        if r0.failed:
            raise StudyError(f"ccd.normalization: the {fid}-fidelity evaluation at x0 failed: {r0.reason}")
        reference = {o.name: o.value(r0.metrics) for o in problem.objectives}
    weights = [dict(zip([o.name for o in problem.objectives], w)) for w in ccd.weights]
    res = nested_ccd(list(ccd.designs), make_evaluator, problem,
                     lambda p, ev: _solve(spec, p, ev, x0, progress, label=f"{pv}={ev.plant.get(pv)}"),
                     weights=weights, reference=reference)
    stats = {f"{pv}={d:g}": e.stats() for d, e in evaluators.items()}
    _emit(progress, "done", wall_s=time.perf_counter() - t0, stats=stats)
    return res
