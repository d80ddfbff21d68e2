"""Evaluators of controller (and plant) design points on a set of load cases.

:class:`ControllerEvaluator` implements the :class:`~dfsm_core.optimize.problem.Evaluator`
protocol for the paper's controller problems: a design point names controller variables
``x_c = [omega_pc, zeta_pc, Fl_Kp, ptfm_freq]`` (:data:`CONTROLLER_VARIABLE_NAMES`) and,
optionally, plant variables (any float field of
:class:`~dfsm_core.plants.reference.ReferencePlantParams`, e.g. ``column_spacing``). For
every point the evaluator

1. tunes the ROSCO parameter file: :func:`~dfsm_core.control.tuning.tuned_discon` of the
   template at ``x_c`` (full float precision);
2. simulates every load case of the set in closed loop, all cases of all points of a batch
   in one lock-step simulation (:func:`~dfsm_core.simulate.simulate`);
3. computes per-case metrics after the transient and aggregates them (see *Metrics*).

Fidelities
----------
``"high"``
    The HF backend ``hf_backend`` (:data:`HF_BACKENDS`):

    - ``"reference"`` (default): :class:`~dfsm_core.plants.reference.ReferencePlant` (the
      nonlinear OpenFAST stand-in) with the real compiled ROSCO
      (:class:`~dfsm_core.control.rosco.RoscoController`, one batch of ``n_cases`` library
      copies per point, stacked);
    - ``"openfast"``: the ``openfast`` executable on a case deck written from the template
      deck ``hf_options["deck"]`` per point and load case
      (:class:`~dfsm_core.hf.openfast.OpenFASTBackend`), one run per case;
    - ``"external"``: nothing runs here. The cases of a point are published as a request
      bundle (:meth:`ControllerEvaluator.hf_request_bundle`) and the uploaded OpenFAST
      outputs are scored with :meth:`ControllerEvaluator.score_run`; :meth:`evaluate` at
      high fidelity refuses (the service runs such studies, waiting for the uploads).

    Results are cached by content (:func:`cache_key` of the plant definition, the controller
    parameters and template, the load-case set with the metric definition, and the backend
    name and version) in an injectable :class:`~dfsm_core.optimize.cache.EvaluationCache`,
    so a repeated point costs nothing.
``"low"``
    :class:`~dfsm_core.simulate.DFSMPlant` of a fitted DFSM with the vectorized
    :class:`~dfsm_core.control.fast.FastRosco` (one controller object for all points and
    cases of a batch, see *Batching*); ``low_controller="rosco"`` uses the compiled ROSCO
    instead.

Both fidelities are driven by the *same* generated inputs per load case
(:meth:`~dfsm_core.loadcases.LoadCase.generate`: hub-height wind and wave elevation); a
DFSM whose wind input is ``wind_rotor_free`` additionally gets
:func:`~dfsm_core.loadcases.rotor_averaged_wind` of the same hub wind (the reference plant's
own rotor-averaging filter).

Metrics
-------
Per load case (after ``LoadCase.transient``): ``del`` tower-base fore-aft DEL of
``twr_bs_my`` (rainflow, Wöhler exponent ``m = 4``, 1 Hz equivalent frequency) [N m];
``gen_speed_std`` [rad/s]; ``overspeed_ratio`` ``max(omega_g) / omega_g,rated``;
``power_mean`` [W]; ``ptfm_pitch_max`` [deg].

Aggregates (``EvalResult.metrics``), with ``p(w)`` the Weibull probability of the mean-wind
bin ``w`` (sum of the case weights of that mean wind, :func:`~dfsm_core.loadcases.dlc16_set`):

- ``del_t`` = ``sum_w DEL(w) p(w)`` (the paper's ``DEL_t``), ``DEL(w)`` the **mean** over the
  seeds of ``w`` (``seed_aggregate="max"``: the largest); with ``normalize_weights=True``
  (default) divided by ``sum_w p(w)``, i.e. the Weibull-weighted mean DEL over the covered
  bins, of the magnitude of one case's DEL [N m];
- ``gen_speed_std``: the same weighting of the per-case standard deviations [rad/s];
- ``power_mean``: the same weighting of the mean powers [W];
- ``aep``: ``8760 h * sum_w P(w) p(w)``, energy of the covered bins (never normalized) [MWh];
- ``overspeed_ratio``: the largest over all cases [-];
- ``ptfm_pitch_max``: the largest platform pitch over all cases [deg].

A failed simulation (``SimResult.failed``), a tuning error or a simulator exception makes
the point's aggregates NaN with a ``reason``; the batch never raises for it.

Per load case and aggregation are public and are the only place of these formulas:
:meth:`ControllerEvaluator.evaluate_case` (one point at one load case, high fidelity, any
immediate backend) and :meth:`ControllerEvaluator.score_run` (the metrics of a run made
elsewhere, e.g. an uploaded OpenFAST output) give a :class:`CaseEvaluation`;
:meth:`ControllerEvaluator.aggregate` turns one per load case of the set into the
:class:`~dfsm_core.optimize.problem.EvalResult` of the point. The batched :meth:`evaluate`
uses the same two (the service evaluates HF points case by case and aggregates stored rows).

Batching
--------
Points are grouped by plant definition; each group is one simulation of ``n_points *
n_cases`` members. At low fidelity the controller parameters that ``x_c`` sets
(``PC_GS_KP``, ``PC_GS_KI``, ``Fl_Kp``, ``F_FlCornerFreq``) become per-member arrays of one
:class:`~dfsm_core.control.fast.FastRosco` (one compiled kernel call per step for the whole
batch instead of one per point). This relies on FastRosco internals, so it is checked once per
evaluator against separate controllers on a short synthetic run and replaced by a stack of
separate controllers (correct, slower) if they disagree.

Timing of every batch is kept in :attr:`ControllerEvaluator.timings`;
:meth:`ControllerEvaluator.stats` summarizes it per fidelity. Measured on this project's
shared two-core machine for 10 load cases of 300 s at 0.05 s: one HF point 2.1 s, one LF
point 2.3 s alone, 0.27 s per point in batches of 9-25 (the per-step overhead of the
closed loop dominates, so batching is what makes the low fidelity cheap here).

:func:`~dfsm_core.optimize.subproblem.solve_subproblem_batched` is a trust-region subproblem solver built for that cost
model (few large LF batches, quadratic models robust to the rainflow noise), for
``run_multifidelity(..., solver=...)``.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import logging
import math
import tempfile
import threading
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .. import __version__ as _LIB_VERSION
from .._validation import DFSMError
from ..control.discon import DisconFile, read_discon
from ..control.tuning import CONTROLLER_VARIABLES as _XC_NAMES
from ..control.tuning import tuned_discon
from ..dfsm import DFSM
from ..hf.external import ExternalBackend, make_request_bundle
from ..hf.openfast import OpenFASTBackend, iea15_initial_conditions
from ..hf.openfast_runner import deck_fingerprint
from ..loadcases import LoadCase, LoadCaseSet, rotor_averaged_wind
from ..plants.reference import ReferencePlant, ReferencePlantParams, default_rotor_performance
from ..simulate import DFSMPlant, SimResult, simulate
from ..timeseries import TimeSeries
from ..turbine import RotorPerformance, read_rotor_performance
from .cache import EvaluationCache, InMemoryCache, cache_key
from .problem import FIDELITIES, EvalResult
from ._batched_control import _check_member_fast_rosco, _fast_rosco, _member_fast_rosco, _quiet_stdout, _StackedController
from .scoring import (
    CASE_METRIC_NAMES,
    METRIC_NAMES,
    CaseEvaluation,
    EvaluatorError,
    aggregate_cases,
    case_label,
    case_metrics,
    failed_result,
)
from .scoring import jsonable as _jsonable

__all__ = [
    "EvaluatorError",
    "ControllerEvaluator",
    "CONTROLLER_VARIABLE_NAMES",
    "PLANT_VARIABLE_NAMES",
    "METRIC_NAMES",
    "CASE_METRIC_NAMES",
    "HF_BACKENDS",
    "HF_OPTIONS",
    "CaseEvaluation",
    "DEFAULT_CONTROLLER_POINT",
    "default_discon_path",
]

log = logging.getLogger(__name__)

#: Controller design variables a point may hold (order of ``x_c``).
CONTROLLER_VARIABLE_NAMES: tuple[str, ...] = tuple(_XC_NAMES)
#: Plant variables a point may hold: the float fields of ReferencePlantParams.
PLANT_VARIABLE_NAMES: tuple[str, ...] = tuple(
    f.name for f in dataclasses.fields(ReferencePlantParams)
    if f.type in ("float", float) and f.name != "column_spacing_nominal"
)
#: High-fidelity backends available.
HF_BACKENDS: tuple[str, ...] = ("reference", "openfast", "external")
#: Options (``hf_options``) each HF backend takes: ``deck`` the OpenFAST template deck
#: (``.fst``; required by ``openfast``, optional for ``external``: the request bundles then
#: hold case decks), ``executable`` and ``time_limit_s`` of the OpenFAST runs, ``version``
#: a label of the results (part of the content keys; default for ``openfast``: the version
#: the executable reports, for ``external``: ``"recorded"``).
HF_OPTIONS: dict[str, tuple[str, ...]] = {
    "reference": (),
    "openfast": ("deck", "executable", "time_limit_s", "version", "initial_conditions"),
    "external": ("deck", "version"),
}
#: Controller values used for controller variables a point does not hold (the paper's x_init).
DEFAULT_CONTROLLER_POINT: dict[str, float] = {"omega_pc": 0.18, "zeta_pc": 2.2, "Fl_Kp": -4.9, "ptfm_freq": 0.2}

_RECORD = ("twr_bs_my", "gen_speed", "gen_power", "ptfm_pitch")
_LF_MEMO_SIZE = 4096


def default_discon_path() -> Path:
    """The ROSCO template of the default turbine shipped with the package
    (``dfsm_core/data/DISCON.IN``; see :func:`dfsm_core.turbine.default_discon_path`)."""
    from ..turbine import default_discon_path as _default

    return _default()


def _rosco_version() -> str:
    try:
        from importlib.metadata import version
        return version("rosco")
    except Exception:  # noqa: BLE001 - informative only
        return "unknown"


# ----------------------------------------------------------------------------- evaluator
class ControllerEvaluator:
    """Evaluate controller (and plant) design points on a load-case set, at low and high fidelity.

    Parameters
    ----------
    load_cases : LoadCaseSet
        Cases simulated for every point (with their Weibull weights), e.g.
        :func:`~dfsm_core.loadcases.dlc16_set`. All cases must share one ``dt``.
    template : str, Path or DisconFile, optional
        ROSCO parameter file tuned at every point; default :func:`default_discon_path`.
    model : DFSM or callable, optional
        Low-fidelity model: a fitted :class:`~dfsm_core.dfsm.DFSM`, or ``f(plant) -> DFSM``
        for points that hold plant variables (``plant`` is the dict of plant overrides).
        Required for ``fidelity="low"`` only.
    plant : dict or ReferencePlantParams, optional
        Plant definition: overrides of :class:`ReferencePlantParams` fields (e.g.
        ``{"column_spacing": 45.0}``); plant variables of a point override these.
    rotor : RotorPerformance, optional
        Rotor table of the plant, the tuning and the controllers; default the template's
        ``PerfFileName`` (else :func:`default_rotor_performance`).
    dt : float, optional
        Controller (and simulation) step [s]; default the load cases' ``dt``. Inputs are
        linearly interpolated when they differ. 0.05 s is adequate for these metrics (see
        ``benchmarks/multifidelity.py``); the reference plant sub-steps internally.
    cache : EvaluationCache, optional
        Store of high-fidelity results (default a fresh :class:`InMemoryCache`); the
        service puts SQL behind it.
    cache_failures : bool
        Also cache failed high-fidelity evaluations (default no: a failure is retried).
    seed_aggregate : {"mean", "max"}
        How the seeds of one mean wind combine into ``DEL(w)`` (and the other weighted metrics).
    normalize_weights : bool
        Divide the weighted metrics by the covered Weibull mass (see the module docstring).
    low_controller : {"fast", "rosco"}
        Controller of the low fidelity: vectorized FastRosco (default) or the compiled ROSCO.
    hf_backend : {"reference", "openfast", "external"}
        High-fidelity simulator (see *Fidelities* in the module docstring).
    hf_options : dict, optional
        Options of the HF backend (:data:`HF_OPTIONS`): ``deck`` (OpenFAST template deck,
        required by ``openfast``), ``executable`` (default ``$DFSM_OPENFAST`` or ``openfast``
        on PATH), ``time_limit_s`` (per run, default 7200 s), ``version`` (label of the
        results, part of the content keys).
    min_ptfm_freq : float
        Floor of ``ptfm_freq`` [rad/s] applied at both fidelities: the floating-feedback
        low-pass needs a positive corner frequency (FastRosco refuses 0); at 1e-3 rad/s the
        feedback is practically off, which is what a 0 corner frequency means.
    wohler_m : float
        Wöhler exponent of the DEL.
    quiet : bool
        Silence ROSCO's banner (file descriptor 1 is redirected during high-fidelity runs).
    workdir : str or Path, optional
        Folder for the temporary DISCON files and ROSCO run directories.

    Attributes
    ----------
    n_simulated : dict of str to int
        Distinct points actually simulated per fidelity (cache hits and repeats excluded):
        the high-fidelity count is the number of distinct (point, load-case set)
        evaluations paid for.
    n_requested : dict of str to int
        Points asked for per fidelity.
    timings : list of dict
        One entry per simulated batch: ``fidelity``, ``points``, ``cases``, ``wall_s``,
        ``per_point_s``.
    training : list of dict
        High-fidelity runs simulated on *other* load cases for fitting DFSMs (filled by
        :func:`dfsm_core.studies.fit_dfsm_at`), kept apart from :attr:`n_simulated`.
    """

    def __init__(self, load_cases: LoadCaseSet, *, template: str | Path | DisconFile | None = None,
                 model: DFSM | Callable[[dict], DFSM] | None = None,
                 plant: Mapping[str, float] | ReferencePlantParams | None = None,
                 rotor: RotorPerformance | None = None, dt: float | None = None,
                 cache: EvaluationCache | None = None, cache_failures: bool = False,
                 seed_aggregate: str = "mean", normalize_weights: bool = True,
                 low_controller: str = "fast", hf_backend: str = "reference",
                 hf_options: Mapping[str, Any] | None = None,
                 min_ptfm_freq: float = 1e-3, wohler_m: float = 4.0, quiet: bool = True,
                 workdir: str | Path | None = None) -> None:
        if not isinstance(load_cases, LoadCaseSet):
            raise EvaluatorError(f"load_cases must be a LoadCaseSet; got {type(load_cases).__name__}")
        self.load_cases = load_cases
        dts = {c.dt for c in load_cases}
        if len(dts) != 1:
            raise EvaluatorError(f"load_cases: every case must have the same dt; got {sorted(dts)}")
        self.case_dt = dts.pop()
        self.dt = self.case_dt if dt is None else float(dt)
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise EvaluatorError(f"dt must be a positive number of seconds; got {dt!r}")
        if template is None:
            template = default_discon_path()
        if isinstance(template, DisconFile):
            self.template = template
        else:
            p = Path(template).expanduser()
            if not p.is_file():
                raise EvaluatorError(f"template: ROSCO parameter file {str(p)!r} not found")
            self.template = read_discon(p)
        self._template_sha = hashlib.sha256(self.template.text().encode("utf-8", "replace")).hexdigest()
        if rotor is None:
            try:
                perf = self.template.perf_file_path
                rotor = read_rotor_performance(perf) if perf.is_file() else default_rotor_performance()
            except (KeyError, DFSMError):
                rotor = default_rotor_performance()
        if not isinstance(rotor, RotorPerformance):
            raise EvaluatorError(f"rotor must be a RotorPerformance; got {type(rotor).__name__}")
        self.rotor = rotor
        if isinstance(plant, ReferencePlantParams):
            base = {f.name: getattr(plant, f.name) for f in dataclasses.fields(plant)
                    if getattr(plant, f.name) != getattr(ReferencePlantParams(), f.name)}
            plant = base
        self.plant = self._check_plant(dict(plant or {}), "plant")
        if model is not None and not (isinstance(model, DFSM) or callable(model)):
            raise EvaluatorError(f"model must be a DFSM or a callable plant -> DFSM; got {type(model).__name__}")
        self.model = model
        if cache is None:
            cache = InMemoryCache()
        for meth in ("get", "put", "contains"):
            if not callable(getattr(cache, meth, None)):
                raise EvaluatorError(f"cache must implement get/put/contains; {type(cache).__name__} lacks {meth!r}")
        self.cache = cache
        self.cache_failures = bool(cache_failures)
        if seed_aggregate not in ("mean", "max"):
            raise EvaluatorError(f"seed_aggregate must be 'mean' or 'max'; got {seed_aggregate!r}")
        self.seed_aggregate = seed_aggregate
        self.normalize_weights = bool(normalize_weights)
        if low_controller not in ("fast", "rosco"):
            raise EvaluatorError(f"low_controller must be 'fast' or 'rosco'; got {low_controller!r}")
        if low_controller == "fast":
            try:
                from ..control import fast as _fast  # noqa: F401
            except Exception as exc:  # noqa: BLE001 - fall back to the compiled ROSCO
                warnings.warn(f"FastRosco is not importable ({exc}); the low fidelity uses the compiled ROSCO",
                              RuntimeWarning, stacklevel=2)
                low_controller = "rosco"
        self.low_controller = low_controller
        if hf_backend not in HF_BACKENDS:
            raise EvaluatorError(f"hf_backend must be one of {HF_BACKENDS}; got {hf_backend!r}")
        self.hf_backend = hf_backend
        self.hf_options = self._check_hf_options(hf_backend, dict(hf_options or {}))
        if hf_backend != "reference" and self.plant:
            raise EvaluatorError(f"plant: plant parameters {sorted(self.plant)} apply to the reference plant only; "
                                 f"with hf_backend {hf_backend!r} the OpenFAST deck is the plant")
        self._backend_obj: Any = None
        self._backend_version: str | None = None
        self._single: dict[str, ControllerEvaluator] = {}
        self._single_lock = threading.Lock()
        self.min_ptfm_freq = float(min_ptfm_freq)
        self.wohler_m = float(wohler_m)
        self.quiet = bool(quiet)
        self.workdir = None if workdir is None else Path(workdir)
        self.n_simulated = {f: 0 for f in FIDELITIES}
        self.n_requested = {f: 0 for f in FIDELITIES}
        self.timings: list[dict] = []
        self.training: list[dict] = []
        self._inputs: dict | None = None
        self._plants: dict[str, ReferencePlant] = {}
        self._lf_plants: dict[str, tuple[DFSM, DFSMPlant]] = {}
        self._lf_memo: dict[str, EvalResult] = {}
        self._fps: dict[int, tuple[DFSM, str]] = {}
        self._member_ok: bool | None = None
        self.member_fast_rosco_note: str | None = None

    # ------------------------------------------------------------------ copies
    def replace(self, *, keep_counts: bool = False, **changes: Any) -> "ControllerEvaluator":
        """A new evaluator with some constructor arguments changed.

        The cache, the rotor table and (when the load cases are unchanged) the generated
        inputs are shared, so e.g. ``ev.replace(plant={"column_spacing": 45}, model=m45)``
        makes the evaluator of another plant design cheaply. ``keep_counts=True`` carries
        :attr:`n_simulated`, :attr:`n_requested`, :attr:`timings` and :attr:`training`
        over (e.g. when only the DFSM is added to an evaluator that already ran HF).
        """
        args = dict(load_cases=self.load_cases, template=self.template, model=self.model, plant=self.plant,
                    rotor=self.rotor, dt=self.dt, cache=self.cache, cache_failures=self.cache_failures,
                    seed_aggregate=self.seed_aggregate, normalize_weights=self.normalize_weights,
                    low_controller=self.low_controller, hf_backend=self.hf_backend,
                    hf_options=self.hf_options, min_ptfm_freq=self.min_ptfm_freq, wohler_m=self.wohler_m,
                    quiet=self.quiet, workdir=self.workdir)
        unknown = set(changes) - set(args)
        if unknown:
            raise EvaluatorError(f"replace: unknown argument {sorted(unknown)[0]!r}")
        args.update(changes)
        new = ControllerEvaluator(**args)
        if args["load_cases"] is self.load_cases and new.dt == self.dt:
            new._inputs = self._inputs
        new._member_ok = self._member_ok
        if args["hf_backend"] == self.hf_backend and args["hf_options"] == self.hf_options:
            new._backend_obj, new._backend_version = self._backend_obj, self._backend_version
        if keep_counts:
            new.n_simulated = dict(self.n_simulated)
            new.n_requested = dict(self.n_requested)
            new.timings = list(self.timings)
            new.training = list(self.training)
        return new

    # ------------------------------------------------------------------ points
    @staticmethod
    def _check_plant(d: Mapping[str, Any], what: str) -> dict[str, float]:
        out = {}
        for k, v in d.items():
            if k not in PLANT_VARIABLE_NAMES:
                raise EvaluatorError(f"{what}: unknown plant variable {k!r}; plant variables are the float "
                                     f"fields of ReferencePlantParams, e.g. 'column_spacing'")
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise EvaluatorError(f"{what}[{k!r}] must be a number; got {v!r}") from None
            if not math.isfinite(fv):
                raise EvaluatorError(f"{what}[{k!r}] must be finite; got {v!r}")
            out[k] = fv
        return out

    def split_point(self, point: Mapping[str, float]) -> tuple[dict[str, float], dict[str, float]]:
        """``(x_c, plant)`` of a point: controller values (defaults filled in) and plant overrides.

        Raises
        ------
        EvaluatorError
            A name is neither a controller nor a plant variable, or a value is not finite.
        """
        if not isinstance(point, Mapping):
            raise EvaluatorError(f"point must be a mapping name -> value; got {type(point).__name__}")
        xc = dict(DEFAULT_CONTROLLER_POINT)
        plant_over = {}
        for k, v in point.items():
            if k in CONTROLLER_VARIABLE_NAMES:
                try:
                    fv = float(v)
                except (TypeError, ValueError):
                    raise EvaluatorError(f"point[{k!r}] must be a number; got {v!r}") from None
                if not math.isfinite(fv):
                    raise EvaluatorError(f"point[{k!r}] must be finite; got {v!r}")
                xc[k] = fv
            elif k in PLANT_VARIABLE_NAMES:
                plant_over[k] = v
            else:
                raise EvaluatorError(f"point: unknown variable {k!r}; controller variables are "
                                     f"{list(CONTROLLER_VARIABLE_NAMES)}, plant variables e.g. 'column_spacing'")
        plant = dict(self.plant)
        plant.update(self._check_plant(plant_over, "point"))
        return xc, plant

    def _effective_xc(self, xc: Mapping[str, float]) -> dict[str, float]:
        out = dict(xc)
        out["ptfm_freq"] = max(out["ptfm_freq"], self.min_ptfm_freq)
        return out

    def plant_definition(self, plant: Mapping[str, float]) -> dict:
        """JSON-ready plant definition (every ReferencePlantParams field) used in cache keys."""
        params = ReferencePlantParams(**plant)
        return {"kind": self.hf_backend, "params": dataclasses.asdict(params)}

    @property
    def backend_version(self) -> str:
        """Version string of the high-fidelity backend (part of every HF content key).

        ``reference``: library, ROSCO and controller step; ``openfast``: the executable's
        version (or ``hf_options["version"]``), the deck fingerprint and ROSCO; ``external``:
        ``hf_options["version"]`` (default ``"recorded"``) and the deck fingerprint, if any.
        """
        if self.hf_backend == "reference":
            return f"dfsm_core-{_LIB_VERSION}+rosco-{_rosco_version()}+dt-{self.dt:g}"
        if self._backend_version is None:
            if self.hf_backend == "openfast":
                self._backend_version = f"{self._hf_backend().version}+rosco-{_rosco_version()}"
            else:
                self._backend_version = self._hf_backend().version
        return self._backend_version

    # ------------------------------------------------------------------ HF backends
    @staticmethod
    def _check_hf_options(backend: str, opts: dict) -> dict:
        allowed = HF_OPTIONS[backend]
        for k in opts:
            if k not in allowed:
                raise EvaluatorError(f"hf_options: unknown option {k!r} for hf_backend {backend!r}; "
                                     f"expected one of {list(allowed)}")
        out: dict[str, Any] = {}
        if "deck" in opts and opts["deck"] is not None:
            deck = Path(opts["deck"]).expanduser()
            if not deck.is_file():
                raise EvaluatorError(f"hf_options['deck']: OpenFAST deck {str(deck)!r} not found")
            out["deck"] = str(deck)
        elif backend == "openfast":
            raise EvaluatorError("hf_options['deck']: hf_backend 'openfast' needs the OpenFAST template deck (.fst)")
        if opts.get("executable") is not None:
            out["executable"] = str(opts["executable"])
        if opts.get("time_limit_s") is not None:
            t = float(opts["time_limit_s"])
            if not (math.isfinite(t) and t > 0):
                raise EvaluatorError(f"hf_options['time_limit_s'] must be a positive number of seconds; got {t!r}")
            out["time_limit_s"] = t
        if opts.get("initial_conditions") is not None:
            ic = opts["initial_conditions"]
            if ic != "iea15":
                raise EvaluatorError(f"hf_options['initial_conditions'] must be 'iea15' (ElastoDyn initial states "
                                     f"near the IEA-15 UMaineSemi operating point of each mean wind) or null; got {ic!r}")
            out["initial_conditions"] = ic
        if opts.get("version") is not None:
            v = str(opts["version"])
            if not v or len(v) > 24 or not all(ch.isalnum() or ch in "._-" for ch in v):
                raise EvaluatorError(f"hf_options['version'] must be 1-24 letters, digits, '.', '_' or '-'; got {v!r}")
            out["version"] = v
        return out

    def _hf_backend(self):
        """The HF backend object (:mod:`dfsm_core.hf`) of an ``openfast``/``external`` evaluator."""
        if self._backend_obj is None:
            o = self.hf_options
            if self.hf_backend == "openfast":
                version = o.get("version")
                if version is not None:
                    version = f"{version}+deck-{deck_fingerprint(o['deck'])[:12]}"
                deck_options = {}
                if o.get("initial_conditions") == "iea15":
                    deck_options["initial_conditions"] = iea15_initial_conditions
                self._backend_obj = OpenFASTBackend(
                    o["deck"], executable=o.get("executable"), time_limit_s=o.get("time_limit_s", 7200.0),
                    discon_template=self.template, version=version, signals=None, deck_options=deck_options)
            elif self.hf_backend == "external":
                self._backend_obj = ExternalBackend(o.get("deck"), version=o.get("version", "recorded"),
                                                   discon_template=self.template)
            else:  # pragma: no cover - the reference plant runs in this module
                raise EvaluatorError("the reference backend runs in the evaluator itself")
        return self._backend_obj

    @property
    def hf_deferred(self) -> bool:
        """True when HF results arrive later as uploads (``external``), not from a simulation here."""
        return self.hf_backend == "external"

    def hf_design(self, point: Mapping[str, float]) -> dict[str, float]:
        """The controller design the HF backends are given for ``point``: every controller
        variable (defaults filled in, the ``ptfm_freq`` floor applied), as in the simulations."""
        xc, _ = self.split_point(point)
        xe = self._effective_xc(xc)
        return {k: float(xe[k]) for k in CONTROLLER_VARIABLE_NAMES}

    def _metric_definition(self) -> dict:
        return {"cases": self.load_cases.to_dict(), "controller_dt": self.dt, "seed_aggregate": self.seed_aggregate,
                "normalize_weights": self.normalize_weights, "wohler_m": self.wohler_m,
                "del_signal": "twr_bs_my", "metrics_version": 1}

    def key(self, point: Mapping[str, float], fidelity: str = "high") -> str:
        """Cache key of ``point`` (plant, controller, load cases, backend name and version)."""
        xc, plant = self.split_point(point)
        controller = dict(self._effective_xc(xc))
        controller["template_sha256"] = self._template_sha
        if fidelity == "high":
            return cache_key(self.plant_definition(plant), controller, self._metric_definition(),
                             self.hf_backend, self.backend_version)
        model = self._model_for(plant)
        return cache_key({"dfsm": self._fingerprint(model)}, controller, self._metric_definition(),
                         "dfsm", f"dfsm_core-{_LIB_VERSION}+{self.low_controller}")

    # ------------------------------------------------------------------ inputs
    def _load_inputs(self) -> dict:
        if self._inputs is None:
            t_all, w_all, e_all, r_all = [], [], [], []
            for c in self.load_cases:
                t, w, e = c.generate()
                r = c.rotor_wind() if getattr(c, "wind_field", "uniform") == "turbsim" else None
                if abs(self.dt - c.dt) > 1e-12:
                    tt = np.arange(0.0, c.duration + 1e-9 * self.dt, self.dt)
                    if r is not None:
                        r = np.interp(tt, t, r)
                    w, e, t = np.interp(tt, t, w), np.interp(tt, t, e), tt
                t_all.append(t)
                w_all.append(w)
                e_all.append(e)
                r_all.append(r)
            n_t = min(len(t) for t in t_all)
            rotor = None
            if any(r is not None for r in r_all):  # TurbSim cases: the field's own rotor average
                rotor = np.array([(r if r is not None else rotor_averaged_wind(w, self.dt))[:n_t]
                                  for r, w in zip(r_all, w_all)])
            self._inputs = {"time": t_all[0][:n_t], "wind": np.array([w[:n_t] for w in w_all]),
                            "wave": np.array([e[:n_t] for e in e_all]), "wind_rotor_free": rotor}
        return self._inputs

    def _env(self, n_points: int, wind_input: str | None) -> dict[str, np.ndarray]:
        inp = self._load_inputs()
        env = {"wind": np.tile(inp["wind"], (n_points, 1)), "wave": np.tile(inp["wave"], (n_points, 1))}
        if wind_input is not None and wind_input not in ("wind",):
            if wind_input in ("wind_rotor_free", "wind_rotor"):
                if inp["wind_rotor_free"] is None:
                    inp["wind_rotor_free"] = rotor_averaged_wind(inp["wind"], self.dt)
                env[wind_input] = np.tile(inp["wind_rotor_free"], (n_points, 1))
            else:
                raise EvaluatorError(f"model: unsupported wind input {wind_input!r}")
        return env

    # ------------------------------------------------------------------ plants and models
    def _reference_plant(self, plant: Mapping[str, float]) -> ReferencePlant:
        k = repr(sorted(plant.items()))
        if k not in self._plants:
            self._plants[k] = ReferencePlant(ReferencePlantParams(**plant), self.rotor)
        return self._plants[k]

    def _model_for(self, plant: Mapping[str, float]) -> DFSM:
        if self.model is None:
            raise EvaluatorError("model: the low fidelity needs a DFSM (give model=...)")
        m = self.model if isinstance(self.model, DFSM) else self.model(dict(plant))
        if not isinstance(m, DFSM):
            raise EvaluatorError(f"model({plant!r}) returned {type(m).__name__}, not a DFSM")
        return m

    def _fingerprint(self, model: DFSM) -> str:
        """Content hash of ``model`` (memoized per object: models are not modified in place)."""
        hit = self._fps.get(id(model))
        if hit is None or hit[0] is not model:
            if len(self._fps) >= 16:
                self._fps.pop(next(iter(self._fps)))
            hit = (model, model.fingerprint())
            self._fps[id(model)] = hit
        return hit[1]

    def _dfsm_plant(self, model: DFSM) -> DFSMPlant:
        k = self._fingerprint(model)
        if k not in self._lf_plants:
            if len(self._lf_plants) >= 8:
                self._lf_plants.pop(next(iter(self._lf_plants)))
            self._lf_plants[k] = (model, DFSMPlant(model))
        return self._lf_plants[k][1]

    @property
    def rated_gen_speed(self) -> float:
        """Rated generator speed [rad/s] the overspeed ratio refers to."""
        return float(ReferencePlantParams(**self.plant).turbine.rated_gen_speed)

    # ------------------------------------------------------------------ public API
    def evaluate(self, points: list[dict[str, float]], fidelity: str) -> list[EvalResult]:
        """Evaluate ``points`` at ``fidelity`` (``"low"`` or ``"high"``); one result per point.

        Repeated points (within the batch, and in the cache for ``"high"``) are simulated
        once. Failures give NaN metrics with a ``reason``.
        """
        if fidelity not in FIDELITIES:
            raise EvaluatorError(f"fidelity must be one of {FIDELITIES}; got {fidelity!r}")
        points = [dict(p) for p in points]
        self.n_requested[fidelity] += len(points)
        keys = [self.key(p, fidelity) for p in points]
        out: list[EvalResult | None] = [None] * len(points)
        todo: dict[str, dict] = {}
        for i, (k, p) in enumerate(zip(keys, points)):
            hit = self.cache.get(k) if fidelity == "high" else self._lf_memo.get(k)
            if hit is not None:
                out[i] = copy.deepcopy(hit)
            elif k not in todo:
                todo[k] = p
        if todo:
            results, _ = self._run(list(todo.values()), fidelity, keep_series=False)
            fresh = dict(zip(todo, results))
            for k, r in fresh.items():
                if fidelity == "high":
                    if self.cache_failures or not r.failed:
                        self.cache.put(k, r)
                elif not r.failed:
                    if len(self._lf_memo) >= _LF_MEMO_SIZE:
                        self._lf_memo.pop(next(iter(self._lf_memo)))
                    self._lf_memo[k] = copy.deepcopy(r)
            for i, k in enumerate(keys):
                if out[i] is None:
                    out[i] = copy.deepcopy(fresh[k])
        return out  # type: ignore[return-value]

    def simulate_runs(self, point: Mapping[str, float], fidelity: str = "high", *,
                      store: bool = True) -> tuple[EvalResult, list[TimeSeries]]:
        """Simulate every load case at ``point`` and return the result and the time series.

        The series (every plant output, SI, meta ``nominal_wind``, ``seed``, ``load_case``)
        are what :func:`~dfsm_core.identify.fit_dfsm` trains on. At high fidelity the result
        is stored in the cache (``store=True``), so that a later :meth:`evaluate` of the same
        point is free; the simulation counts as one high-fidelity evaluation.
        """
        if fidelity not in FIDELITIES:
            raise EvaluatorError(f"fidelity must be one of {FIDELITIES}; got {fidelity!r}")
        self.n_requested[fidelity] += 1
        results, series = self._run([dict(point)], fidelity, keep_series=True)
        r = results[0]
        if store and fidelity == "high" and not r.failed:
            self.cache.put(self.key(point, "high"), r)
        return r, series[0]

    def stats(self) -> dict:
        """Counts and timing per fidelity: requested and simulated points, batches, wall
        time, mean wall time per simulated point [s]."""
        out = {}
        for f in FIDELITIES:
            rows = [t for t in self.timings if t["fidelity"] == f]
            wall = float(sum(t["wall_s"] for t in rows))
            pts = int(sum(t["points"] for t in rows))
            out[f] = {"requested": self.n_requested[f], "simulated": self.n_simulated[f], "batches": len(rows),
                      "wall_s": wall, "per_point_s": wall / pts if pts else float("nan"),
                      "cases_per_point": len(self.load_cases)}
        out["training"] = {"hf_points": len(self.training),
                           "hf_cases": int(sum(t.get("cases", 0) for t in self.training)),
                           "hf_s": float(sum(t.get("hf_s", 0.0) for t in self.training))}
        return out

    # ------------------------------------------------------------------ work
    def _run(self, points: list[dict], fidelity: str, keep_series: bool
             ) -> tuple[list[EvalResult], list[list[TimeSeries]]]:
        """Simulate ``points`` (distinct) at ``fidelity``; group by plant definition."""
        if fidelity == "high" and self.hf_backend != "reference":
            return self._run_backend(points, keep_series)
        results: list[EvalResult | None] = [None] * len(points)
        series: list[list[TimeSeries]] = [[] for _ in points]
        groups: dict[str, list[int]] = {}
        parsed = []
        for i, p in enumerate(points):
            xc, plant = self.split_point(p)
            parsed.append((xc, plant))
            groups.setdefault(repr(sorted(plant.items())), []).append(i)
        for idx in groups.values():
            t0 = time.perf_counter()
            plant = parsed[idx[0]][1]
            # tune
            discons: list[DisconFile | None] = []
            for i in idx:
                try:
                    xe = self._effective_xc(parsed[i][0])
                    discons.append(tuned_discon(self.template, [xe[k] for k in CONTROLLER_VARIABLE_NAMES],
                                                self.rotor, precision="full"))
                except Exception as exc:  # noqa: BLE001 - a bad point fails alone
                    discons.append(None)
                    results[i] = self._failed(f"controller tuning failed: {exc}")
            live = [(i, d) for i, d in zip(idx, discons) if d is not None]
            if not live:
                continue
            try:
                sim = self._simulate_group(plant, [d for _, d in live], fidelity, keep_series)
            except Exception as exc:  # noqa: BLE001 - the batch never raises for a simulator failure
                log.warning("%s-fidelity simulation of %d point(s) failed", fidelity, len(live), exc_info=True)
                for i, _ in live:
                    results[i] = self._failed(f"{fidelity}-fidelity simulation error: {exc}")
                continue
            nc = len(self.load_cases)
            for j, (i, _) in enumerate(live):
                rows = slice(j * nc, (j + 1) * nc)
                results[i] = self._metrics(sim, rows, plant)
                if keep_series:
                    series[i] = self._series(sim, rows, fidelity, points[i])
            wall = time.perf_counter() - t0
            self.n_simulated[fidelity] += len(live)
            self.timings.append({"fidelity": fidelity, "points": len(live), "cases": nc, "wall_s": wall,
                                 "per_point_s": wall / len(live)})
            log.info("%s fidelity: %d point(s) x %d case(s) in %.2f s", fidelity, len(live), nc, wall)
        return results, series  # type: ignore[return-value]

    def _run_backend(self, points: list[dict], keep_series: bool) -> tuple[list[EvalResult], list[list[TimeSeries]]]:
        """High fidelity through an OpenFAST backend: every point x case one run, then aggregated."""
        if self.hf_backend == "external":
            raise EvaluatorError("hf_backend 'external': high-fidelity results arrive as uploaded OpenFAST outputs; "
                                 "run the study with the service (dfsm serve, POST /v1/studies), which publishes "
                                 "HF requests and waits for their uploads")
        results, series = [], []
        for p in points:
            t0 = time.perf_counter()
            cases = [self.evaluate_case(p, c) for c in self.load_cases]
            results.append(self.aggregate(cases))
            series.append([c.series for c in cases if c.series is not None and not c.failed] if keep_series else [])
            wall = time.perf_counter() - t0
            self.n_simulated["high"] += 1
            self.timings.append({"fidelity": "high", "points": 1, "cases": len(cases), "wall_s": wall,
                                 "per_point_s": wall})
        return results, series

    def _simulate_group(self, plant: dict, discons: list[DisconFile], fidelity: str,
                        keep_series: bool) -> SimResult:
        nc = len(self.load_cases)
        n_pts = len(discons)
        record = None if keep_series else _RECORD
        if fidelity == "high":
            sim_plant = self._reference_plant(plant)
            env = self._env(n_pts, None)
            with tempfile.TemporaryDirectory(prefix="dfsm_eval_", dir=self.workdir) as tmp, \
                    _quiet_stdout(self.quiet):
                paths = [d.write(Path(tmp) / f"DISCON_{j}.IN", absolute_perf_file=True)
                         for j, d in enumerate(discons)]
                ctrl = self._rosco(paths, nc, tmp)
                try:
                    return simulate(sim_plant, ctrl, env, self.dt, record=record)
                finally:
                    ctrl.close()
        model = self._model_for(plant)
        sim_plant = self._dfsm_plant(model)
        env = self._env(n_pts, sim_plant.wind_input)
        if self.low_controller == "rosco":
            with tempfile.TemporaryDirectory(prefix="dfsm_eval_", dir=self.workdir) as tmp, \
                    _quiet_stdout(self.quiet):
                paths = [d.write(Path(tmp) / f"DISCON_{j}.IN", absolute_perf_file=True)
                         for j, d in enumerate(discons)]
                ctrl = self._rosco(paths, nc, tmp)
                try:
                    return simulate(sim_plant, ctrl, env, self.dt, record=record)
                finally:
                    ctrl.close()
        ctrl = self._fast(discons, nc)
        try:
            return simulate(sim_plant, ctrl, env, self.dt, record=record)
        finally:
            ctrl.close()

    def _rosco(self, paths: list[Path], nc: int, tmp: str):
        from ..control.rosco import RoscoController
        members = []
        try:
            for p in paths:
                members.append(RoscoController(p, self.dt, nc, workdir=tmp))
        except BaseException:
            for m in members:
                m.close()
            raise
        return members[0] if len(members) == 1 else _StackedController(members)

    def _fast(self, discons: list[DisconFile], nc: int):
        if len(discons) == 1:
            return _fast_rosco(discons[0], self.dt, nc, self.rotor)
        if self._member_ok is None:
            note = _check_member_fast_rosco(discons[:2], self.dt, self.rotor)
            self._member_ok = note is None
            self.member_fast_rosco_note = note
            if note is not None:
                warnings.warn(f"{note}; the low fidelity stacks separate FastRosco controllers (slower)",
                              RuntimeWarning, stacklevel=4)
        if self._member_ok:
            ctrl = _member_fast_rosco(discons, self.dt, nc, self.rotor)
            if ctrl is not None:
                return ctrl
        return _StackedController([_fast_rosco(d, self.dt, nc, self.rotor) for d in discons])

    # ------------------------------------------------------------------ metrics
    @staticmethod
    def _failed(reason: str) -> EvalResult:
        return failed_result(reason)

    def _case_label(self, c: LoadCase) -> str:
        return case_label(c)

    def _case_values(self, time_s: np.ndarray, mz: np.ndarray, gs: np.ndarray, power: np.ndarray,
                     pitch: np.ndarray, transient: float, dt: float, rated: float) -> CaseEvaluation:
        """Per-case metrics of one run after its transient (:func:`~dfsm_core.optimize.scoring.case_metrics`)."""
        return case_metrics(time_s, mz, gs, power, pitch, transient, dt, rated, wohler_m=self.wohler_m)

    def _rated(self, plant: Mapping[str, float]) -> float:
        return float(ReferencePlantParams(**plant).turbine.rated_gen_speed)

    def _metrics(self, sim: SimResult, rows: slice, plant: Mapping[str, float]) -> EvalResult:
        rated = self._rated(plant)
        out = []
        for i, c in zip(np.arange(sim.n)[rows], self.load_cases):
            if sim.failed[i]:
                reason = sim.reasons[i] or "simulation failed"
                out.append(CaseEvaluation(None, f"failed at {sim.failed_at[i]:.2f} s: {reason}",
                                          detail={"failed_at": _jsonable(sim.failed_at[i])}))
                continue
            out.append(self._case_values(sim.time, sim.outputs["twr_bs_my"][i], sim.outputs["gen_speed"][i],
                                         sim.outputs["gen_power"][i], sim.outputs["ptfm_pitch"][i], c.transient,
                                         self.dt, rated))
        return self.aggregate(out)

    def aggregate(self, cases: Sequence[CaseEvaluation | Mapping[str, Any] | None]) -> EvalResult:
        """The point's :class:`EvalResult` from one :class:`CaseEvaluation` per load case of the set
        (:func:`~dfsm_core.optimize.scoring.aggregate_cases` with this evaluator's
        ``seed_aggregate`` and ``normalize_weights``).

        Raises
        ------
        EvaluatorError
            Not one entry per load case.
        """
        return aggregate_cases(self.load_cases, cases, seed_aggregate=self.seed_aggregate,
                               normalize_weights=self.normalize_weights)

    # ------------------------------------------------------------------ per load case
    def score_run(self, series: TimeSeries, load_case: LoadCase, point: Mapping[str, float] | None = None, *,
                  files: Mapping[str, str] | None = None) -> CaseEvaluation:
        """Per-case metrics of a run made elsewhere (an OpenFAST output) for ``load_case``.

        Parameters
        ----------
        series : TimeSeries
            The whole run with ``twr_bs_my``, ``gen_speed``, ``gen_power`` and
            ``ptfm_pitch`` (canonical SI signals, e.g. from :func:`dfsm_core.io.read_run`);
            the metrics use its own time step and the case's transient.
        load_case : LoadCase
            The case the run answers.
        point : dict, optional
            The design point (its plant variables set the rated speed of the overspeed ratio).
        files : dict, optional
            Files of the run, passed through to :attr:`CaseEvaluation.files`.

        Returns
        -------
        CaseEvaluation
            Failed (with the reason) when a signal is missing or the run does not cover the
            analysis part of the case.
        """
        if not isinstance(load_case, LoadCase):
            raise EvaluatorError(f"load_case must be a LoadCase; got {type(load_case).__name__}")
        plant = self.split_point(point)[1] if point is not None else dict(self.plant)
        files = dict(files or {})
        missing = [k for k in _RECORD if k not in series.data]
        if missing:
            return CaseEvaluation(None, f"the run has no signal {missing[0]!r}", series=series, files=files)
        t = np.asarray(series.time, dtype=float)
        if t.size < 2 or t[-1] < load_case.transient + series.dt:
            return CaseEvaluation(None, f"the run ends at t = {t[-1]:g} s, before the case's transient of "
                                        f"{load_case.transient:g} s is over", series=series, files=files)
        ev = self._case_values(t, series["twr_bs_my"], series["gen_speed"], series["gen_power"],
                               series["ptfm_pitch"], load_case.transient, float(series.dt), self._rated(plant))
        ev.series, ev.files = series, files
        series.meta.setdefault("nominal_wind", load_case.mean_wind)
        series.meta.setdefault("seed", load_case.seed)
        series.meta.setdefault("load_case", load_case.to_dict())
        if point is not None:
            series.meta.setdefault("point", dict(point))
        series.meta.setdefault("fidelity", "high")
        return ev

    def _single_case(self, load_case: LoadCase) -> "ControllerEvaluator":
        """A copy of this evaluator on ``load_case`` alone (weight 1), memoized."""
        k = load_case.key()
        with self._single_lock:
            ev = self._single.get(k)
            if ev is None:
                ev = self.replace(load_cases=LoadCaseSet((load_case,), (1.0,)), cache=InMemoryCache())
                if len(self._single) >= 64:
                    self._single.pop(next(iter(self._single)))
                self._single[k] = ev
            return ev

    def evaluate_case(self, point: Mapping[str, float], load_case: LoadCase, *,
                      workdir: str | Path | None = None) -> CaseEvaluation:
        """Simulate one design point at one load case at high fidelity; never raises for a failed run.

        Parameters
        ----------
        point : dict
            Design point (controller and, for the reference plant, plant variables).
        load_case : LoadCase
            Any load case (need not be one of :attr:`load_cases`).
        workdir : str or Path, optional
            Folder for the run's files (``openfast``: the case deck and the outputs, named
            in :attr:`CaseEvaluation.files`); default a temporary folder, removed (the
            files with it).

        Returns
        -------
        CaseEvaluation
            Metrics and the whole run's time series, or the reason of the failure
            (controller tuning, unstable simulation, OpenFAST error or time limit).

        Raises
        ------
        EvaluatorError
            A malformed point, or ``hf_backend`` ``external`` (nothing runs here: see
            :meth:`hf_request_bundle` and :meth:`score_run`).
        """
        if not isinstance(load_case, LoadCase):
            raise EvaluatorError(f"load_case must be a LoadCase; got {type(load_case).__name__}")
        xc, plant = self.split_point(point)
        if self.hf_backend == "external":
            raise EvaluatorError("hf_backend 'external': results arrive as uploaded OpenFAST outputs of a request "
                                 "bundle (hf_request_bundle, score_run); nothing is simulated here")
        if self.hf_backend == "reference":
            ev = self._single_case(load_case)
            results, series = ev._run([dict(point)], "high", keep_series=True)
            r = results[0]
            if r.failed:
                if r.cases:
                    case = r.cases[0]
                    return CaseEvaluation(None, case.get("reason") or r.reason,
                                          detail={k: case[k] for k in ("failed_at",) if k in case})
                return CaseEvaluation(None, r.reason or "simulation failed")
            case = r.cases[0]
            return CaseEvaluation({m: float(case[m]) for m in CASE_METRIC_NAMES},
                                  series=series[0][0] if series[0] else None)
        # openfast
        try:
            tuned_discon(self.template, [self._effective_xc(xc)[k] for k in CONTROLLER_VARIABLE_NAMES], self.rotor,
                         precision="full")
        except Exception as exc:  # noqa: BLE001 - a bad point fails alone
            return CaseEvaluation(None, f"controller tuning failed: {exc}")
        with contextlib.ExitStack() as stack:
            if workdir is None:
                workdir = stack.enter_context(tempfile.TemporaryDirectory(prefix="dfsm_openfast_", dir=self.workdir))
            try:
                res = self._hf_backend().run_case(self.hf_design(point), load_case, workdir)
            except Exception as exc:  # noqa: BLE001 - OpenFAST failed, timed out, wrote nothing readable
                log.warning("openfast run of case %s failed", self._case_label(load_case), exc_info=True)
                return CaseEvaluation(None, f"OpenFAST run failed: {exc}")
            files = {k: v for k, v in res.artifacts.items() if k in ("output", "log")}
            res.series.meta.update({"backend": "openfast", "backend_version": self.backend_version})
            return self.score_run(res.series, load_case, point, files=files)

    def hf_request_bundle(self, point: Mapping[str, float], load_cases: Sequence[LoadCase], out_dir: str | Path, *,
                          content_keys: Sequence[str] | None = None, request_id: str | None = None) -> Path:
        """Write the request bundle (``.zip``) of ``point`` at ``load_cases`` for HF results run elsewhere.

        The bundle (:func:`dfsm_core.hf.external.make_request_bundle`) holds the tuned
        DISCON.IN of the point, per case the wind and wave inputs (and, with
        ``hf_options["deck"]``, a case deck) and ``manifest.json`` naming the output file
        expected per case and the channels it must hold; ``content_keys`` (one per case)
        tie the uploads to the evaluations they answer.
        """
        if self.hf_backend != "external":
            raise EvaluatorError(f"hf_request_bundle: only for hf_backend 'external' (this one is {self.hf_backend!r})")
        _, plant = self.split_point(point)
        if plant:
            raise EvaluatorError(f"point: plant variables {sorted(plant)} cannot be requested from OpenFAST runs")
        return make_request_bundle(
            self.hf_design(point), list(load_cases), self.hf_options.get("deck"), out_dir=out_dir,
            discon_template=self.template, backend_version=self.hf_options.get("version", "recorded"),
            content_keys=content_keys, request_id=request_id)

    def _series(self, sim: SimResult, rows: slice, fidelity: str, point: Mapping[str, float]) -> list[TimeSeries]:
        out = []
        for i, c in zip(np.arange(sim.n)[rows], self.load_cases):
            if sim.failed[i]:
                continue
            data = {k: v[i] for k, v in sim.outputs.items()}
            out.append(TimeSeries(sim.time.copy(), data, f"{fidelity}:{self._case_label(c)}",
                                  {"nominal_wind": c.mean_wind, "seed": c.seed, "load_case": c.to_dict(),
                                   "point": dict(point), "fidelity": fidelity}))
        return out

    def __repr__(self) -> str:
        return (f"ControllerEvaluator({len(self.load_cases)} cases, dt={self.dt:g}, plant={self.plant}, "
                f"hf={self.hf_backend!r}, lf={'DFSM' if self.model is not None else None}+{self.low_controller})")


