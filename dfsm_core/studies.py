"""Study specifications: from a YAML/JSON description to a problem, evaluators and a result.

A *study* is one controller optimization (``kind: controller``) or one nested control
co-design sweep (``kind: ccd``) at one fidelity (``low``: DFSM only, ``high``: the
high-fidelity simulator only, ``multi``: the multi-fidelity trust region). This module is
the thin, pure layer (no web, database or queue) that the service and ``dfsm run`` call:

- :func:`load_study` / :meth:`StudySpec.from_dict`: parse and validate; every error is a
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
    hf: {backend: reference, plant: {column_spacing: 51.75}}
                                # reference (built-in stand-in plant) | openfast | external:
                                #   backend: openfast, deck: IEA15.fst   # required: template deck
                                #     executable: openfast, time_limit_s: 7200, version: null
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
      trust_region: {}          # TrustRegionOptions fields (multi, one stage), or
      stages: []                # a list of them, each stage from the previous best point
      max_hf: null              # budget of distinct HF points over the stages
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

import json
import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import numpy as np

from ._validation import DFSMError
from .dfsm import DFSM
from .identify import FitSpec, fit_dfsm, update_dfsm
from .loadcases import LoadCaseSet, dlc16_set
from .optimize.cache import EvaluationCache
from .optimize.drivers import SINGLE_METHODS, SingleFidelityOptions, run_high, run_low, run_multifidelity
from .optimize.evaluators import (
    CONTROLLER_VARIABLE_NAMES,
    HF_BACKENDS,
    METRIC_NAMES,
    PLANT_VARIABLE_NAMES,
    ControllerEvaluator,
    solve_subproblem_batched,
)
from .optimize.multiobjective import CCDResult, nested_ccd
from .optimize.problem import (
    CONTROLLER_VARIABLES,
    Constraint,
    EvalResult,
    Objective,
    OptimizeResult,
    Problem,
    ProblemError,
    Variable,
)
from .optimize.trust_region import TrustRegionOptions, solve_subproblem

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
    "BuiltStudy",
    "KINDS",
    "STUDY_FIDELITIES",
    "load_study",
    "build_study",
    "run_study",
    "fit_dfsm_at",
    "training_design",
    "DEFAULT_DESIGN_POINTS",
    "run_multifidelity_stages",
]

#: Study kinds.
KINDS: tuple[str, ...] = ("controller", "ccd")
#: Study fidelities.
STUDY_FIDELITIES: tuple[str, ...] = ("low", "high", "multi")

Progress = Callable[[str, dict], Any]


class StudySpecError(DFSMError):
    """A study specification is invalid; the message starts with the path of the field."""


class StudyError(DFSMError):
    """A study could not run (e.g. the DFSM could not be fitted); the message says which step."""


# ----------------------------------------------------------------------------- parsing helpers
def _err(path: str, msg: str) -> StudySpecError:
    return StudySpecError(f"{path}: {msg}" if path else msg)


def _mapping(d: Any, path: str, allowed: Sequence[str]) -> dict:
    if d is None:
        return {}
    if not isinstance(d, Mapping):
        raise _err(path, f"must be a mapping; got {type(d).__name__}")
    unknown = [k for k in d if k not in allowed]
    if unknown:
        raise _err(f"{path}.{unknown[0]}" if path else str(unknown[0]),
                   f"unknown field; expected one of {sorted(allowed)}")
    return dict(d)


def _num(v: Any, path: str, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(v, bool):
        raise _err(path, f"must be a number; got {v!r}")
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise _err(path, f"must be a number; got {v!r}") from None
    if not math.isfinite(x):
        raise _err(path, f"must be finite; got {v!r}")
    if positive and not x > 0:
        raise _err(path, f"must be > 0; got {x:g}")
    if nonneg and x < 0:
        raise _err(path, f"must be >= 0; got {x:g}")
    return x


def _opt_num(v: Any, path: str, **kw) -> float | None:
    return None if v is None else _num(v, path, **kw)


def _int(v: Any, path: str, minimum: int = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) and not (isinstance(v, float) and v.is_integer()):
        raise _err(path, f"must be an integer; got {v!r}")
    i = int(v)
    if i < minimum:
        raise _err(path, f"must be >= {minimum}; got {i}")
    return i


def _str(v: Any, path: str, choices: Sequence[str] | None = None) -> str:
    if not isinstance(v, str) or not v.strip():
        raise _err(path, f"must be a non-empty string; got {v!r}")
    if choices is not None and v not in choices:
        raise _err(path, f"must be one of {list(choices)}; got {v!r}")
    return v


def _num_list(v: Any, path: str, **kw) -> tuple[float, ...]:
    if isinstance(v, (str, bytes, Mapping)) or not isinstance(v, Sequence) or len(v) == 0:
        raise _err(path, f"must be a non-empty list of numbers; got {v!r}")
    return tuple(_num(x, f"{path}[{i}]", **kw) for i, x in enumerate(v))


def _path(v: Any, path: str, base_dir: Path | None) -> Path | None:
    if v is None:
        return None
    p = Path(_str(v, path)).expanduser()
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    return p


# ----------------------------------------------------------------------------- spec pieces
@dataclass(frozen=True)
class VariableSpec:
    """A design variable: ``name`` (controller or plant variable), bounds and initial value."""

    name: str
    lower: float
    upper: float
    x0: float
    units: str = ""

    @classmethod
    def parse(cls, d: Any, path: str) -> "VariableSpec":
        d = _mapping(d, path, ("name", "lower", "upper", "x0", "initial", "units"))
        for k in ("name", "lower", "upper"):
            if k not in d:
                raise _err(f"{path}.{k}", "missing")
        name = _str(d["name"], f"{path}.name")
        if name not in CONTROLLER_VARIABLE_NAMES and name not in PLANT_VARIABLE_NAMES:
            raise _err(f"{path}.name", f"unknown variable {name!r}; controller variables are "
                                       f"{list(CONTROLLER_VARIABLE_NAMES)}, plant variables e.g. 'column_spacing'")
        lo = _num(d["lower"], f"{path}.lower")
        hi = _num(d["upper"], f"{path}.upper")
        if not lo < hi:
            raise _err(f"{path}.lower", f"lower bound {lo:g} must be below upper bound {hi:g} (variable {name!r})")
        if "x0" in d and "initial" in d:
            raise _err(f"{path}.x0", "give x0 or initial, not both")
        x0v = d.get("x0", d.get("initial"))
        x0 = 0.5 * (lo + hi) if x0v is None else _num(x0v, f"{path}.x0")
        if not lo <= x0 <= hi:
            raise _err(f"{path}.x0", f"{x0:g} is outside the bounds [{lo:g}, {hi:g}] (variable {name!r})")
        units = d.get("units", "")
        return cls(name, lo, hi, x0, str(units))


@dataclass(frozen=True)
class ObjectiveSpec:
    """An objective: a metric of :data:`~dfsm_core.optimize.evaluators.METRIC_NAMES`."""

    name: str
    sense: str = "min"
    scale: float | None = None

    @classmethod
    def parse(cls, d: Any, path: str) -> "ObjectiveSpec":
        if isinstance(d, str):
            d = {"name": d}
        d = _mapping(d, path, ("name", "sense", "scale"))
        if "name" not in d:
            raise _err(f"{path}.name", "missing")
        name = _str(d["name"], f"{path}.name")
        if name not in METRIC_NAMES:
            raise _err(path, f"unknown metric {name!r}; known metrics: {list(METRIC_NAMES)}")
        sense = _str(d.get("sense", "min"), f"{path}.sense", ("min", "max"))
        scale = _opt_num(d.get("scale"), f"{path}.scale", positive=True)
        return cls(name, sense, scale)


@dataclass(frozen=True)
class ConstraintSpec:
    """A bound on a metric: ``lower <= metric <= upper``."""

    name: str
    upper: float | None = None
    lower: float | None = None
    scale: float | None = None

    @classmethod
    def parse(cls, d: Any, path: str) -> "ConstraintSpec":
        d = _mapping(d, path, ("name", "upper", "lower", "scale"))
        if "name" not in d:
            raise _err(f"{path}.name", "missing")
        name = _str(d["name"], f"{path}.name")
        if name not in METRIC_NAMES:
            raise _err(path, f"unknown metric {name!r}; known metrics: {list(METRIC_NAMES)}")
        up = _opt_num(d.get("upper"), f"{path}.upper")
        lo = _opt_num(d.get("lower"), f"{path}.lower")
        if up is None and lo is None:
            raise _err(path, "give an upper or a lower bound (or both)")
        if up is not None and lo is not None and lo > up:
            raise _err(f"{path}.lower", f"lower bound {lo:g} is above upper bound {up:g}")
        return cls(name, up, lo, _opt_num(d.get("scale"), f"{path}.scale", positive=True))


@dataclass(frozen=True)
class LoadCaseSpec:
    """Power-production load cases: mean winds x seeds with Weibull weights."""

    mean_winds: tuple[float, ...] = (12.0, 14.0, 16.0)
    seeds: int | tuple[int, ...] = 1
    duration: float = 300.0
    transient: float = 100.0
    dt: float = 0.05
    turbulence_class: str = "B"
    hs: float = 2.0
    tp: float = 9.0
    gamma: float = 3.3
    weibull_k: float = 2.0
    weibull_mean: float = 10.0
    seed_aggregate: str = "mean"

    @classmethod
    def parse(cls, d: Any, path: str) -> "LoadCaseSpec":
        d = _mapping(d, path, ("mean_winds", "seeds", "duration", "transient", "dt", "turbulence_class", "waves",
                               "weibull", "seed_aggregate"))
        kw: dict[str, Any] = {}
        if "mean_winds" in d:
            w = _num_list(d["mean_winds"], f"{path}.mean_winds", positive=True)
            if len(set(w)) != len(w):
                raise _err(f"{path}.mean_winds", f"must be distinct; got {list(w)}")
            kw["mean_winds"] = w
        if "seeds" in d:
            s = d["seeds"]
            if isinstance(s, (list, tuple)):
                if not s:
                    raise _err(f"{path}.seeds", "must not be empty")
                kw["seeds"] = tuple(_int(x, f"{path}.seeds[{i}]", 0) for i, x in enumerate(s))
                if len(set(kw["seeds"])) != len(kw["seeds"]):
                    raise _err(f"{path}.seeds", f"must be distinct; got {list(kw['seeds'])}")
            else:
                kw["seeds"] = _int(s, f"{path}.seeds", 1)
        for k in ("duration", "dt"):
            if k in d:
                kw[k] = _num(d[k], f"{path}.{k}", positive=True)
        if "transient" in d:
            kw["transient"] = _num(d["transient"], f"{path}.transient", nonneg=True)
        if "turbulence_class" in d:
            kw["turbulence_class"] = _str(d["turbulence_class"], f"{path}.turbulence_class", ("A", "B", "C"))
        waves = _mapping(d.get("waves"), f"{path}.waves", ("hs", "tp", "gamma"))
        for k in ("hs", "tp", "gamma"):
            if k in waves:
                kw[k] = _num(waves[k], f"{path}.waves.{k}", positive=True)
        wb = _mapping(d.get("weibull"), f"{path}.weibull", ("k", "mean"))
        if "k" in wb:
            kw["weibull_k"] = _num(wb["k"], f"{path}.weibull.k", positive=True)
        if "mean" in wb:
            kw["weibull_mean"] = _num(wb["mean"], f"{path}.weibull.mean", positive=True)
        if "seed_aggregate" in d:
            kw["seed_aggregate"] = _str(d["seed_aggregate"], f"{path}.seed_aggregate", ("mean", "max"))
        spec = cls(**kw)
        if spec.transient >= spec.duration:
            raise _err(f"{path}.transient", f"{spec.transient:g} s must be below duration {spec.duration:g} s")
        try:
            spec.to_set()
        except DFSMError as exc:
            raise _err(path, str(exc)) from None
        return spec

    def to_set(self, *, mean_winds: Sequence[float] | None = None, seeds: Any = None,
               duration: float | None = None, transient: float | None = None) -> LoadCaseSet:
        """The :class:`LoadCaseSet` (optionally with other winds, seeds, duration, transient)."""
        winds = list(self.mean_winds if mean_winds is None else mean_winds)
        s = self.seeds if seeds is None else seeds
        if not isinstance(s, int):
            s = list(s)
        return dlc16_set(winds, s, self.duration if duration is None else duration, self.dt,
                         self.weibull_k, self.weibull_mean,
                         transient=self.transient if transient is None else transient,
                         turbulence_class=self.turbulence_class, hs=self.hs, tp=self.tp, gamma=self.gamma,
                         edges=None if len(winds) > 1 else [max(winds[0] - 1.0, 0.0), winds[0] + 1.0])

    def seed_table(self) -> list[list[int]]:
        """Seeds of every mean wind (as :func:`dlc16_set` derives them)."""
        lcs = self.to_set()
        return [[c.seed for c in lcs if c.mean_wind == w] for w in self.mean_winds]


#: Controller points of a study's DFSM training design besides ``dfsm.build.at`` (the
#: spec's ``dfsm.build.design_points``), see :func:`training_design`. Measured on the real
#: OpenFAST runs of the seven ROSCO-toolbox design points (seed 1, 14 and 16 m/s; fit on the
#: nominal runs plus those of k other design points, all seven replayed with the real ROSCO):
#: mean |tower-base DEL error| 50 % / 67 % with k = 0 (2 runs diverged), 26 % / 44 % with
#: k = 2, 27 % / 47 % with k = 4: two points buy the gain, more buy nothing here.
DEFAULT_DESIGN_POINTS = 2


@dataclass(frozen=True)
class DFSMBuildSpec:
    """Which high-fidelity runs a DFSM is fitted (or updated) on."""

    at: str | dict = "x0"
    mean_winds: tuple[float, ...] | None = None
    seeds: int | tuple[int, ...] | None = None
    duration: float | None = None
    transient: float | None = None
    fit: dict = field(default_factory=dict)
    prior_weight: float = 1e-2
    #: controller points of the training design besides ``at`` (space-filling in the
    #: variables' box); ``None``: :data:`DEFAULT_DESIGN_POINTS` for a build, 0 for an update
    design_points: int | None = None

    def n_design_points(self, update: bool = False) -> int:
        if self.design_points is not None:
            return int(self.design_points)
        return 0 if update else DEFAULT_DESIGN_POINTS

    @classmethod
    def parse(cls, d: Any, path: str, *, update: bool = False) -> "DFSMBuildSpec":
        allowed = ["at", "mean_winds", "seeds", "duration", "transient", "fit", "design_points"] + (
            ["prior_weight"] if update else [])
        d = _mapping(d, path, allowed)
        kw: dict[str, Any] = {}
        at = d.get("at", "x0")
        if isinstance(at, str):
            if at != "x0":
                raise _err(f"{path}.at", f"must be 'x0' or a point {{name: value}}; got {at!r}")
        elif isinstance(at, Mapping):
            at = {_str(k, f"{path}.at"): _num(v, f"{path}.at.{k}") for k, v in at.items()}
        else:
            raise _err(f"{path}.at", f"must be 'x0' or a point {{name: value}}; got {at!r}")
        kw["at"] = at
        if d.get("mean_winds") is not None:
            kw["mean_winds"] = _num_list(d["mean_winds"], f"{path}.mean_winds", positive=True)
        if d.get("seeds") is not None:
            s = d["seeds"]
            if isinstance(s, (list, tuple)):
                kw["seeds"] = tuple(_int(x, f"{path}.seeds[{i}]", 0) for i, x in enumerate(s))
            else:
                kw["seeds"] = _int(s, f"{path}.seeds", 1)
        kw["duration"] = _opt_num(d.get("duration"), f"{path}.duration", positive=True)
        kw["transient"] = _opt_num(d.get("transient"), f"{path}.transient", nonneg=True)
        fit = _mapping(d.get("fit"), f"{path}.fit", [f.name for f in fields(FitSpec)])
        try:
            FitSpec.from_dict(dict(fit))
        except (DFSMError, TypeError) as exc:
            raise _err(f"{path}.fit", str(exc)) from None
        kw["fit"] = fit
        if update and "prior_weight" in d:
            kw["prior_weight"] = _num(d["prior_weight"], f"{path}.prior_weight", nonneg=True)
        if d.get("design_points") is not None:
            kw["design_points"] = _int(d["design_points"], f"{path}.design_points", 0)
        return cls(**kw)

    def load_cases(self, base: LoadCaseSpec) -> LoadCaseSet:
        """The runs' load cases: ``base`` with this spec's winds, seeds, duration, transient."""
        seeds = self.seeds
        if isinstance(seeds, int) and not isinstance(base.seeds, int):
            seeds = tuple(base.seeds[:seeds])
        elif isinstance(seeds, int) and self.mean_winds is None:
            table = base.seed_table()
            seeds = [row[:seeds] for row in table]
        return base.to_set(mean_winds=self.mean_winds, seeds=seeds, duration=self.duration,
                           transient=self.transient)


@dataclass(frozen=True)
class DFSMSpec:
    """The low-fidelity model: a saved model file, or a build on high-fidelity runs."""

    model: Path | None = None
    build: DFSMBuildSpec | None = None

    @classmethod
    def parse(cls, d: Any, path: str, base_dir: Path | None) -> "DFSMSpec":
        d = _mapping(d, path, ("model", "build"))
        model = _path(d.get("model"), f"{path}.model", base_dir)
        if model is not None and d.get("build") is not None:
            raise _err(path, "give model or build, not both")
        if model is not None and not model.is_file():
            raise _err(f"{path}.model", f"file {str(model)!r} not found")
        build = DFSMBuildSpec.parse(d.get("build"), f"{path}.build") if model is None else None
        return cls(model, build)


@dataclass(frozen=True)
class OptimizerSpec:
    """Driver options.

    ``method`` and ``single`` (:class:`SingleFidelityOptions` fields) for fidelity
    ``low``/``high``; for ``multi`` either ``trust_region`` (one
    :class:`TrustRegionOptions` dict) or ``stages`` (a list of them, run by
    :func:`run_multifidelity_stages`), ``max_hf`` (budget of distinct HF points over the
    stages) and ``subproblem`` (``solver: batched`` (default,
    :func:`~dfsm_core.optimize.evaluators.solve_subproblem_batched` with ``rounds``,
    ``shrink``, ``line_points``) or ``solver: slsqp`` (the engine's default solver)).
    """

    method: str = "COBYQA"
    single: dict = field(default_factory=dict)
    trust_region: dict = field(default_factory=dict)
    stages: tuple[dict, ...] = ()
    max_hf: int | None = None
    subproblem: dict = field(default_factory=lambda: {"solver": "batched"})

    @classmethod
    def parse(cls, d: Any, path: str) -> "OptimizerSpec":
        d = _mapping(d, path, ("method", "single", "trust_region", "stages", "max_hf", "subproblem"))
        method = _str(d.get("method", "COBYQA"), f"{path}.method", SINGLE_METHODS)
        single = _mapping(d.get("single"), f"{path}.single", [f.name for f in fields(SingleFidelityOptions)])
        tr_fields = [f.name for f in fields(TrustRegionOptions)]
        tr = _mapping(d.get("trust_region"), f"{path}.trust_region", tr_fields)
        raw_stages = d.get("stages") or []
        if not isinstance(raw_stages, (list, tuple)):
            raise _err(f"{path}.stages", "must be a list of trust-region option mappings")
        if raw_stages and tr:
            raise _err(f"{path}.stages", "give trust_region or stages, not both")
        stages = tuple(_mapping(st, f"{path}.stages[{i}]", tr_fields) for i, st in enumerate(raw_stages))
        checks = [("single", SingleFidelityOptions, single), ("trust_region", TrustRegionOptions, tr)]
        checks += [(f"stages[{i}]", TrustRegionOptions, st) for i, st in enumerate(stages)]
        for name, cls_, vals in checks:
            try:
                cls_.from_dict(vals)
            except (DFSMError, TypeError) as exc:
                msg = str(exc)
                if msg.startswith("options."):
                    fld, _, rest = msg[len("options."):].partition(" ")
                    raise _err(f"{path}.{name}.{fld}", rest) from None
                raise _err(f"{path}.{name}", msg) from None
        max_hf = None if d.get("max_hf") is None else _int(d["max_hf"], f"{path}.max_hf", 1)
        sub = _mapping(d.get("subproblem"), f"{path}.subproblem", ("solver", "rounds", "shrink", "line_points"))
        sub.setdefault("solver", "batched")
        _str(sub["solver"], f"{path}.subproblem.solver", ("batched", "slsqp"))
        if "rounds" in sub:
            sub["rounds"] = _int(sub["rounds"], f"{path}.subproblem.rounds", 1)
        if "line_points" in sub:
            sub["line_points"] = _int(sub["line_points"], f"{path}.subproblem.line_points", 1)
        if "shrink" in sub:
            sh = _num(sub["shrink"], f"{path}.subproblem.shrink", positive=True)
            if sh >= 1:
                raise _err(f"{path}.subproblem.shrink", f"must be < 1; got {sh:g}")
            sub["shrink"] = sh
        return cls(method, single, tr, stages, max_hf, sub)

    def single_options(self) -> SingleFidelityOptions:
        """:class:`SingleFidelityOptions` of this spec."""
        return SingleFidelityOptions.from_dict(self.single)

    def trust_region_options(self) -> TrustRegionOptions:
        """:class:`TrustRegionOptions` of this spec (single stage)."""
        return TrustRegionOptions.from_dict(self.trust_region)

    def stage_options(self) -> list[TrustRegionOptions]:
        """Options of every stage (the single ``trust_region`` stage when no stages are given)."""
        if self.stages:
            return [TrustRegionOptions.from_dict(dict(st)) for st in self.stages]
        return [self.trust_region_options()]

    def solver(self) -> Callable[..., Any]:
        """The subproblem solver."""
        sub = dict(self.subproblem)
        if sub.pop("solver", "batched") == "slsqp":
            return solve_subproblem
        return lambda s, f: solve_subproblem_batched(s, f, **sub)


@dataclass(frozen=True)
class CCDSpec:
    """Nested control co-design: plant designs, weights, normalization, DFSM update."""

    plant_variable: str = "column_spacing"
    designs: tuple[float, ...] = (45.0, 51.75, 58.0)
    nominal: float | None = None
    weights: tuple[tuple[float, ...], ...] = ((1.0, 0.0), (0.5, 0.5), (0.0, 1.0))
    normalization: str = "reference"
    update: DFSMBuildSpec = field(default_factory=lambda: DFSMBuildSpec(seeds=1))

    @classmethod
    def parse(cls, d: Any, path: str, n_objectives: int) -> "CCDSpec":
        d = _mapping(d, path, ("plant_variable", "designs", "nominal", "weights", "normalization", "update"))
        kw: dict[str, Any] = {}
        pv = _str(d.get("plant_variable", "column_spacing"), f"{path}.plant_variable")
        if pv not in PLANT_VARIABLE_NAMES:
            raise _err(f"{path}.plant_variable", f"unknown plant variable {pv!r}, e.g. 'column_spacing'")
        kw["plant_variable"] = pv
        if "designs" in d:
            des = _num_list(d["designs"], f"{path}.designs", positive=True)
            if len(set(des)) != len(des):
                raise _err(f"{path}.designs", f"must be distinct; got {list(des)}")
            kw["designs"] = des
        designs = kw.get("designs", cls.designs)
        if d.get("nominal") is not None:
            nom = _num(d["nominal"], f"{path}.nominal", positive=True)
            if nom not in designs:
                raise _err(f"{path}.nominal", f"{nom:g} is not one of the designs {list(designs)}")
            kw["nominal"] = nom
        if "weights" in d:
            ws = d["weights"]
            if not isinstance(ws, (list, tuple)) or not ws:
                raise _err(f"{path}.weights", "must be a non-empty list of weight vectors")
            out = []
            for i, w in enumerate(ws):
                wv = _num_list(w, f"{path}.weights[{i}]", nonneg=True)
                if len(wv) != n_objectives:
                    raise _err(f"{path}.weights[{i}]", f"needs {n_objectives} weights (one per objective); got {len(wv)}")
                if sum(wv) <= 0:
                    raise _err(f"{path}.weights[{i}]", "at least one weight must be positive")
                out.append(wv)
            kw["weights"] = tuple(out)
        elif n_objectives != 2:
            kw["weights"] = tuple(tuple(float(i == j) for j in range(n_objectives)) for i in range(n_objectives))
        kw["normalization"] = _str(d.get("normalization", "reference"), f"{path}.normalization",
                                   ("reference", "anchors"))
        if d.get("update") is not None:
            kw["update"] = DFSMBuildSpec.parse(d["update"], f"{path}.update", update=True)
        return cls(**kw)

    @property
    def nominal_design(self) -> float:
        """The design the nominal DFSM belongs to (default: the middle design)."""
        if self.nominal is not None:
            return self.nominal
        return sorted(self.designs)[len(self.designs) // 2]


_TOP = ("name", "kind", "fidelity", "variables", "objectives", "constraints", "load_cases", "hf", "controller",
        "dfsm", "optimizer", "ccd")


@dataclass(frozen=True)
class StudySpec:
    """A validated study specification (see the module docstring for the format).

    Build with :meth:`from_dict` or :func:`load_study`; :meth:`to_dict` gives the normalized
    JSON form (defaults filled in).
    """

    name: str
    kind: str
    fidelity: str
    variables: tuple[VariableSpec, ...]
    objectives: tuple[ObjectiveSpec, ...]
    constraints: tuple[ConstraintSpec, ...]
    load_cases: LoadCaseSpec
    hf_backend: str = "reference"
    plant: dict = field(default_factory=dict)
    hf_options: dict = field(default_factory=dict)
    template: Path | None = None
    controller_dt: float | None = None
    low_controller: str = "fast"
    dfsm: DFSMSpec = field(default_factory=DFSMSpec)
    optimizer: OptimizerSpec = field(default_factory=OptimizerSpec)
    ccd: CCDSpec | None = None
    base_dir: Path | None = None

    @classmethod
    def from_dict(cls, d: Any, base_dir: str | Path | None = None) -> "StudySpec":
        """Parse and validate a study dictionary (e.g. from YAML or JSON).

        Raises
        ------
        StudySpecError
            The message starts with the path of the offending field.
        """
        base = None if base_dir is None else Path(base_dir)
        d = _mapping(d, "", _TOP)
        name = _str(d.get("name", "study"), "name")
        kind = _str(d.get("kind", "controller"), "kind", KINDS)
        fidelity = _str(d.get("fidelity", "multi"), "fidelity", STUDY_FIDELITIES)
        # variables
        raw_vars = d.get("variables")
        if raw_vars is None:
            variables = tuple(VariableSpec(v.name, v.lower, v.upper, v.x0, v.units) for v in CONTROLLER_VARIABLES)
        else:
            if isinstance(raw_vars, Mapping):
                raw_vars = [dict(v, name=k) if isinstance(v, Mapping) else v for k, v in raw_vars.items()]
            if not isinstance(raw_vars, (list, tuple)) or not raw_vars:
                raise _err("variables", "must be a non-empty list of {name, lower, upper, x0}")
            variables = tuple(VariableSpec.parse(v, f"variables[{i}]") for i, v in enumerate(raw_vars))
        seen: set[str] = set()
        for i, v in enumerate(variables):
            if v.name in seen:
                raise _err(f"variables[{i}].name", f"variable {v.name!r} appears more than once")
            seen.add(v.name)
            if v.name in PLANT_VARIABLE_NAMES:
                if kind == "ccd":
                    raise _err(f"variables[{i}].name", f"plant variable {v.name!r}: in a ccd study the plant "
                                                       "designs are listed in ccd.designs")
                if fidelity != "high":
                    raise _err(f"variables[{i}].name", f"plant variable {v.name!r} needs fidelity 'high' (a DFSM "
                                                       "describes one plant); use kind 'ccd' for plant designs")
        # objectives and constraints
        raw_obj = d.get("objectives", ["del_t"] if kind == "controller" else ["del_t", "gen_speed_std"])
        if isinstance(raw_obj, (str, Mapping)):
            raw_obj = [raw_obj]
        if not isinstance(raw_obj, (list, tuple)) or not raw_obj:
            raise _err("objectives", "must be a non-empty list")
        objectives = tuple(ObjectiveSpec.parse(o, f"objectives[{i}]") for i, o in enumerate(raw_obj))
        names = [o.name for o in objectives]
        if len(set(names)) != len(names):
            raise _err("objectives", f"objective names must be distinct; got {names}")
        if kind == "controller" and len(objectives) != 1:
            raise _err("objectives", f"a controller study needs exactly 1 objective; got {len(objectives)} "
                                     "(use kind 'ccd' for a weighted-sum sweep)")
        if kind == "ccd" and len(objectives) < 2:
            raise _err("objectives", f"a ccd study needs at least 2 objectives; got {len(objectives)}")
        raw_con = d.get("constraints", [{"name": "overspeed_ratio", "upper": 1.25}])
        if raw_con is None:
            raw_con = []
        if not isinstance(raw_con, (list, tuple)):
            raise _err("constraints", "must be a list")
        constraints = tuple(ConstraintSpec.parse(c, f"constraints[{i}]") for i, c in enumerate(raw_con))
        load_cases = LoadCaseSpec.parse(d.get("load_cases"), "load_cases")
        # hf, controller
        hf = _mapping(d.get("hf"), "hf", ("backend", "plant", "deck", "executable", "time_limit_s", "version"))
        backend = _str(hf.get("backend", "reference"), "hf.backend", HF_BACKENDS)
        plant_raw = _mapping(hf.get("plant"), "hf.plant", PLANT_VARIABLE_NAMES)
        plant = {k: _num(v, f"hf.plant.{k}", positive=k == "column_spacing") for k, v in plant_raw.items()}
        hf_options = _hf_options(hf, backend, base)
        if backend != "reference":
            if plant:
                raise _err("hf.plant", f"plant parameters apply to the reference plant only; with backend "
                                       f"{backend!r} the OpenFAST deck is the plant")
            if kind == "ccd":
                raise _err("hf.backend", f"a ccd study needs backend 'reference' (its plant designs are parameters "
                                         f"of the reference plant); got {backend!r}")
            for i, v in enumerate(variables):
                if v.name in PLANT_VARIABLE_NAMES:
                    raise _err(f"variables[{i}].name", f"plant variable {v.name!r} needs hf.backend 'reference' "
                                                       f"(the OpenFAST deck is the plant); got {backend!r}")
        ctl = _mapping(d.get("controller"), "controller", ("template", "dt", "low"))
        template = _path(ctl.get("template"), "controller.template", base)
        if template is not None and not template.is_file():
            raise _err("controller.template", f"file {str(template)!r} not found")
        cdt = _opt_num(ctl.get("dt"), "controller.dt", positive=True)
        low = _str(ctl.get("low", "fast"), "controller.low", ("fast", "rosco"))
        dfsm = DFSMSpec.parse(d.get("dfsm"), "dfsm", base)
        if dfsm.model is None and dfsm.build is None:
            dfsm = DFSMSpec(None, DFSMBuildSpec())
        if isinstance(dfsm.build, DFSMBuildSpec) and isinstance(dfsm.build.at, dict):
            for k in dfsm.build.at:
                if k not in seen:
                    raise _err(f"dfsm.build.at.{k}", f"not a variable of the study; variables are {sorted(seen)}")
        optimizer = OptimizerSpec.parse(d.get("optimizer"), "optimizer")
        ccd = None
        if kind == "ccd":
            ccd = CCDSpec.parse(d.get("ccd"), "ccd", len(objectives))
            if ccd.plant_variable in plant:
                raise _err("hf.plant", f"{ccd.plant_variable!r} is the ccd design variable; list it in ccd.designs")
        elif d.get("ccd") is not None:
            raise _err("ccd", "only allowed with kind 'ccd'")
        return cls(name=name, kind=kind, fidelity=fidelity, variables=variables, objectives=objectives,
                   constraints=constraints, load_cases=load_cases, hf_backend=backend, plant=plant,
                   hf_options=hf_options,
                   template=template, controller_dt=cdt, low_controller=low, dfsm=dfsm, optimizer=optimizer,
                   ccd=ccd, base_dir=base)

    def to_dict(self) -> dict:
        """JSON-ready normalized specification (re-parses to an equal spec)."""
        lc = self.load_cases
        out: dict[str, Any] = {
            "name": self.name, "kind": self.kind, "fidelity": self.fidelity,
            "variables": [{"name": v.name, "lower": v.lower, "upper": v.upper, "x0": v.x0, "units": v.units}
                          for v in self.variables],
            "objectives": [{"name": o.name, "sense": o.sense, "scale": o.scale} for o in self.objectives],
            "constraints": [{k: v for k, v in asdict(c).items() if v is not None} for c in self.constraints],
            "load_cases": {"mean_winds": list(lc.mean_winds),
                           "seeds": lc.seeds if isinstance(lc.seeds, int) else list(lc.seeds),
                           "duration": lc.duration, "transient": lc.transient, "dt": lc.dt,
                           "turbulence_class": lc.turbulence_class,
                           "waves": {"hs": lc.hs, "tp": lc.tp, "gamma": lc.gamma},
                           "weibull": {"k": lc.weibull_k, "mean": lc.weibull_mean},
                           "seed_aggregate": lc.seed_aggregate},
            "hf": {"backend": self.hf_backend, "plant": dict(self.plant), **dict(self.hf_options)},
            "controller": {"template": None if self.template is None else str(self.template),
                           "dt": self.controller_dt, "low": self.low_controller},
            "dfsm": ({"model": str(self.dfsm.model)} if self.dfsm.model is not None
                     else {"build": _build_dict(self.dfsm.build)}),
            "optimizer": {"method": self.optimizer.method, "single": dict(self.optimizer.single),
                          "trust_region": dict(self.optimizer.trust_region),
                          "stages": [dict(st) for st in self.optimizer.stages], "max_hf": self.optimizer.max_hf,
                          "subproblem": dict(self.optimizer.subproblem)},
        }
        if self.ccd is not None:
            c = self.ccd
            out["ccd"] = {"plant_variable": c.plant_variable, "designs": list(c.designs), "nominal": c.nominal,
                          "weights": [list(w) for w in c.weights], "normalization": c.normalization,
                          "update": _build_dict(c.update, update=True)}
        return out

    def problem(self) -> Problem:
        """The optimization :class:`Problem` (controller variables; all objectives)."""
        return Problem(
            variables=tuple(Variable(v.name, v.lower, v.upper, v.x0, v.units) for v in self.variables),
            objectives=tuple(Objective(o.name, o.sense, o.scale) for o in self.objectives),
            constraints=tuple(Constraint(c.name, c.upper, c.lower, c.scale) for c in self.constraints),
            name=self.name)

    @property
    def x0(self) -> dict[str, float]:
        """Initial point."""
        return {v.name: v.x0 for v in self.variables}


_HF_OPTION_BACKENDS = {"deck": ("openfast", "external"), "executable": ("openfast",),
                       "time_limit_s": ("openfast",), "version": ("openfast", "external")}


def _hf_options(hf: Mapping, backend: str, base: Path | None) -> dict:
    """The validated options of the HF backend (``hf.deck``, ``hf.executable``...), JSON-ready."""
    out: dict[str, Any] = {}
    for k, backends in _HF_OPTION_BACKENDS.items():
        if hf.get(k) is not None and backend not in backends:
            raise _err(f"hf.{k}", f"only with backend {' or '.join(repr(b) for b in backends)}; "
                                  f"this study's backend is {backend!r}")
    deck = _path(hf.get("deck"), "hf.deck", base)
    if deck is None and backend == "openfast":
        raise _err("hf.deck", "required with backend 'openfast': the path of the OpenFAST template deck (.fst) "
                              "the case decks are written from")
    if deck is not None:
        if not deck.is_file():
            raise _err("hf.deck", f"file {str(deck)!r} not found")
        if deck.suffix.lower() != ".fst":
            raise _err("hf.deck", f"must be an OpenFAST input file (.fst); got {deck.name!r}")
        from .plants.openfast_runner import deck_fingerprint

        try:
            deck_fingerprint(deck)
        except DFSMError as exc:
            raise _err("hf.deck", str(exc)) from None
        out["deck"] = str(deck.resolve())
    if hf.get("executable") is not None:
        out["executable"] = _str(hf["executable"], "hf.executable")
    if hf.get("time_limit_s") is not None:
        out["time_limit_s"] = _num(hf["time_limit_s"], "hf.time_limit_s", positive=True)
    if hf.get("version") is not None:
        v = _str(hf["version"], "hf.version")
        if len(v) > 24 or not all(ch.isalnum() or ch in "._-" for ch in v):
            raise _err("hf.version", f"must be 1-24 letters, digits, '.', '_' or '-'; got {v!r}")
        out["version"] = v
    return out


def _build_dict(b: DFSMBuildSpec | None, update: bool = False) -> dict | None:
    if b is None:
        return None
    out = {"at": b.at, "mean_winds": None if b.mean_winds is None else list(b.mean_winds),
           "seeds": b.seeds if b.seeds is None or isinstance(b.seeds, int) else list(b.seeds),
           "duration": b.duration, "transient": b.transient, "fit": dict(b.fit)}
    if update:
        out["prior_weight"] = b.prior_weight
    return out


def load_study(path: str | Path) -> StudySpec:
    """Read a study specification from a YAML or JSON file (paths relative to its folder)."""
    p = Path(path).expanduser()
    if not p.is_file():
        raise StudySpecError(f"{p}: study file not found")
    text = p.read_text(encoding="utf-8")
    try:
        if p.suffix.lower() == ".json":
            d = json.loads(text)
        else:
            import yaml
            d = yaml.safe_load(text)
    except Exception as exc:  # noqa: BLE001 - any parse error is a spec error
        raise StudySpecError(f"{p}: cannot parse ({exc})") from None
    try:
        spec = StudySpec.from_dict(d, base_dir=p.parent)
    except StudySpecError as exc:
        raise StudySpecError(f"{p}: {exc}") from None
    if "name" not in (d or {}):
        spec = StudySpec(**{**{f.name: getattr(spec, f.name) for f in fields(spec)}, "name": p.stem})
    return spec


# ----------------------------------------------------------------------------- staged MF driver
def run_multifidelity_stages(problem: Problem, evaluator: Any, x0: Mapping[str, float] | None = None,
                             stages: Sequence[TrustRegionOptions | Mapping] = (), *,
                             max_hf: int | None = None, solver: Callable[..., Any] | None = None,
                             callback: Callable[[Any, int], Any] | None = None) -> OptimizeResult:
    """Multi-fidelity trust region in stages, each started from the previous stage's best point.

    A typical use is two stages: ``gradient="zeroth"`` with a radius covering the box (the
    additive constant correction moves straight to the corrected DFSM optimum for one or
    two HF calls), then ``gradient="regression"`` with a local radius (probes around that
    point give the first-order correction where it matters, instead of at ``x0``).

    Parameters
    ----------
    problem : Problem
        Single-objective problem.
    evaluator : Evaluator
        LF and HF evaluations; a stage's start point (the previous stage's best) is asked
        for again, so the evaluator should cache it (:class:`ControllerEvaluator` does).
    x0 : dict, optional
        Initial point; default ``problem.x0``.
    stages : sequence of TrustRegionOptions or dict
        Options of each stage (one default stage when empty).
    max_hf : int, optional
        Budget of distinct HF points over all stages (a stage's ``max_hf`` is capped by
        what is left).
    solver : callable, optional
        Subproblem solver (default :func:`~dfsm_core.optimize.trust_region.solve_subproblem`).
    callback : callable, optional
        ``callback(machine, stage_index)`` after every reply; ``True`` stops the stage.

    Returns
    -------
    OptimizeResult
        The best point of all stages (feasible first, then by objective) with the last
        stage's status, ``n_hf`` and ``n_lf`` the distinct points over all stages (each
        later stage's start counted once), ``nit`` and ``history`` concatenated, and one
        message per stage. A stage needs ``1 + n`` HF points for its centre and probes
        (``gradient="regression"``) before its first step: give it the budget for that.
    """
    import dataclasses as _dc

    opts = [s if isinstance(s, TrustRegionOptions) else TrustRegionOptions.from_dict(dict(s)) for s in stages] \
        or [TrustRegionOptions()]
    x = dict(problem.x0 if x0 is None else x0)
    n_hf = n_lf = nit = 0
    history = []
    messages = []
    res = None
    best = None
    sign = problem.objective.sign

    def rank(r: OptimizeResult) -> tuple:
        if not math.isfinite(r.objective):
            return (2, math.inf, math.inf)
        return (0, 0.0, sign * r.objective) if r.feasible else (1, r.max_violation, sign * r.objective)

    for k, o in enumerate(opts):
        reuse = 1 if k > 0 else 0
        if max_hf is not None:
            left = max_hf - n_hf + reuse
            if left < 1 + reuse:
                break
            o = _dc.replace(o, max_hf=min(o.max_hf or left, left))
        cb = None if callback is None else (lambda m, k=k: callback(m, k))
        import warnings as _w
        with _w.catch_warnings():
            _w.simplefilter("ignore")
            r = run_multifidelity(problem, evaluator, x, options=o, callback=cb,
                                  solver=solver or solve_subproblem)
        for h in r.history:
            history.append(_dc.replace(h, iteration=nit + h.iteration, n_lf=n_lf + h.n_lf - reuse,
                                       n_hf=n_hf + h.n_hf - reuse, note=f"stage {k}: {h.note}"))
        n_hf += r.n_hf - reuse
        n_lf += r.n_lf - reuse
        nit += r.nit
        messages.append(f"stage {k} ({o.gradient}): {r.message}")
        res = r
        if best is None or rank(r) < rank(best):
            best = r
        if r.status == -1 or rank(r)[0] == 2:
            break
        lo, hi = problem.lower, problem.upper
        x = {name: float(np.clip(best.x[name], a, b)) for name, a, b in zip(problem.variable_names, lo, hi)}
    assert res is not None and best is not None
    # the best point of all stages, with the last stage's status (a stage that could not
    # afford its first request leaves the previous stages' best)
    out = _dc.replace(best, n_hf=n_hf, n_lf=n_lf, nit=nit, history=history, message="; ".join(messages),
                      status=res.status, success=bool(res.success and best.feasible))
    if not out.success:
        import warnings as _w
        from .optimize.problem import OptimizeWarning
        _w.warn(out.message, OptimizeWarning, stacklevel=2)
    return out


# ----------------------------------------------------------------------------- building
class BuiltStudy(NamedTuple):
    """What :func:`build_study` returns: ``problem, evaluator, x0`` (unpacks as a 3-tuple)."""

    problem: Problem
    evaluator: ControllerEvaluator
    x0: dict[str, float]


def _emit(progress: Progress | None, event: str, **info: Any) -> None:
    if progress is not None:
        progress(event, info)


def training_design(spec: "StudySpec", build: "DFSMBuildSpec", *, update: bool = False) -> list[dict[str, float]]:
    """The controller points a study's DFSM is trained on: the build point (``x_init``) first,
    then ``build.design_points`` points spread over the variables' box (greedy maximin, away
    from ``x_init`` and each other; deterministic)."""
    from .optimize.doe import space_filling

    first = _build_point(spec, build)
    k = build.n_design_points(update)
    if k == 0:
        return [first]
    problem = spec.problem()
    u0 = problem.to_unit(first, "dfsm.build.at", check_bounds=False)
    unit = space_filling(problem, k, include=[np.clip(u0, 0.0, 1.0)], seed=0)
    return [first] + [{**first, **problem.from_unit(u)} for u in unit]


def _point_label(j: int) -> str:
    return "x_init" if j == 0 else f"design_{j}"


def fit_dfsm_at(evaluator: ControllerEvaluator, point: Mapping[str, float] | Sequence[Mapping[str, float]], *,
                load_cases: LoadCaseSet | None = None, fit: Mapping[str, Any] | None = None,
                update_from: DFSM | None = None, prior_weight: float = 1e-2,
                progress: Progress | None = None) -> tuple[DFSM, dict]:
    """Fit (or update) a DFSM on high-fidelity runs of ``evaluator``'s plant at ``point``.

    Parameters
    ----------
    evaluator : ControllerEvaluator
        Supplies the plant, the controller tuning and the cache.
    point : dict or list of dict
        Controller point the training runs are simulated at (e.g. ``x0``), or several (a
        training design, :func:`training_design`): the runs of all are fitted together, each
        labelled with its point (``meta["controller"]``: ``x_init``, ``design_1``, ...; the fit
        report's ``controllers`` split). A failed run of a design point other than the first
        drops that point (``info["dropped"]``); a failed first point fails the fit.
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
    points = [dict(point)] if isinstance(point, Mapping) else [dict(p) for p in point]
    if not points:
        raise StudyError("dfsm: no training point given")
    t0 = time.perf_counter()
    runs, dropped, res = [], [], None
    for j, p in enumerate(points):
        r, rs = ev.simulate_runs(p, "high")
        if j == 0:
            res = r
        if r.failed or not rs:
            if j == 0:
                raise StudyError(f"dfsm: the high-fidelity training runs at {p} failed: {r.reason}")
            dropped.append({"point": p, "reason": r.reason})
            continue
        for ts in rs:
            ts.meta["controller"] = _point_label(j)
            ts.meta["design_point"] = dict(p)
        runs.extend(rs)
    hf_s = time.perf_counter() - t0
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
            "points": points, "dropped": dropped,
            "max_real_eig_grid": float(model.report.get("max_real_eig_grid", float("nan"))),
            "winds": [float(w) for w in model.winds], "updated": update_from is not None,
            "cases": len(ev.load_cases) * len(points), "duration": float(max(c.duration for c in ev.load_cases))}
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
            model, _ = fit_dfsm_at(ev, training_design(spec, build), load_cases=None if same else lcs,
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

    seen: dict[int, int] = {}

    def cb(machine, stage):
        h = machine.history
        if h and seen.get(stage) != len(h):
            seen[stage] = len(h)
            last = h[-1]
            _emit(progress, "iteration", design=label, stage=stage, iteration=last.iteration, merit=last.merit,
                  accepted=last.accepted, radius=last.new_radius, n_lf=machine.n_lf, n_hf=machine.n_hf,
                  note=last.note)
        return None

    return run_multifidelity_stages(problem, rep, x0, opt.stage_options(), max_hf=opt.max_hf,
                                    solver=opt.solver(), callback=cb)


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
