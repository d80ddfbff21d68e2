"""One interface over the high-fidelity (HF) backends: ``reference``, ``openfast``, ``external``.

An HF backend turns a *design* (controller design point ``x_c`` and plant parameters) and
one :class:`~dfsm_core.loadcases.LoadCase` into a :class:`CaseResult`: the run as a
:class:`~dfsm_core.timeseries.TimeSeries` of canonical SI signals plus the paths of the
files it left (output file, log, controller file).

================  ==================================================================  =========
backend           what it runs                                                        mode
================  ==================================================================  =========
``reference``     the built-in reduced-order FOWT model (:class:`ReferencePlant`)      immediate
                  with the real compiled ROSCO controller (a *stand-in* for OpenFAST,
                  labelled so in every result's ``meta``)
``openfast``      the ``openfast`` executable on a case deck written for the design    immediate
                  point and load case (:mod:`dfsm_core.plants.openfast_runner`)
``external``      nothing locally: publishes a request bundle (what to simulate, the   deferred
                  case decks) and accepts uploaded OpenFAST output files later
                  (:mod:`dfsm_core.plants.external`)
================  ==================================================================  =========

Immediate backends implement :class:`HFBackend` (``run_case``); the deferred one implements
:class:`AsyncHFBackend` (``request_case`` / ``accept_upload``). :func:`get_backend` builds any
of them by name.

A design is a mapping, either flat (keys of
:data:`~dfsm_core.control.tuning.CONTROLLER_VARIABLES` are the controller, every other key a
plant parameter) or nested ``{"controller": {...}, "plant": {...}}``; see
:func:`split_design`. An empty controller means "the template DISCON as it is".

Every result carries the content key of the evaluation (:func:`case_content_key`,
the recipe of :func:`dfsm_core.optimize.cache.cache_key` per load case), so results can be
cached and shared across studies.
"""
from __future__ import annotations

import importlib.metadata
import inspect
import logging
import os
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Protocol, runtime_checkable

import numpy as np

from .. import __version__
from .._validation import DFSMError
from ..loadcases import LoadCase
from ..timeseries import TimeSeries

__all__ = [
    "HFBackendError",
    "CaseResult",
    "HFRequestBundle",
    "HFBackend",
    "AsyncHFBackend",
    "split_design",
    "case_content_key",
    "case_name",
    "ReferenceBackend",
    "OpenFASTBackend",
    "ExternalBackend",
    "get_backend",
    "register_backend",
    "available_backends",
]

log = logging.getLogger(__name__)


class HFBackendError(RuntimeError):
    """An HF evaluation could not be produced (simulation failed, wrong backend mode)."""


# --------------------------------------------------------------------------- results
@dataclass
class CaseResult:
    """One HF simulation of one load case at one design point.

    Attributes
    ----------
    series : TimeSeries
        The whole run (transient included), canonical signals in SI units.
    backend : str
        Backend name (``"reference"``, ``"openfast"``, ``"external"``).
    version : str
        Backend version (part of the content key).
    load_case : LoadCase or None
        The load case simulated (None when unknown, e.g. a bare :func:`run_openfast`).
    content_key : str or None
        Content key of the evaluation (:func:`case_content_key`), when known.
    artifacts : dict of str to str
        Files left behind: ``"output"`` (OpenFAST output file), ``"log"``, ``"discon"``,
        ``"case_dir"``... (only those that exist).
    meta : dict
        Free-form facts (wall time, executable, ``stand_in`` for the reference plant...).
    """

    series: TimeSeries
    backend: str
    version: str
    load_case: LoadCase | None = None
    content_key: str | None = None
    artifacts: dict[str, str] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    @property
    def load_case_key(self) -> str | None:
        """:meth:`LoadCase.key` of the load case, or None."""
        return self.load_case.key() if self.load_case is not None else None

    def analysis_series(self) -> TimeSeries:
        """The run without the load case's initial transient (the part metrics use)."""
        if self.load_case is None or self.load_case.transient <= 0:
            return self.series
        return self.series.trim(self.load_case.transient)  # the load case's time starts at 0

    def summary(self) -> dict:
        """JSON-safe description without the data (for logs, manifests and the database)."""
        ts = self.series
        return {
            "backend": self.backend,
            "version": self.version,
            "content_key": self.content_key,
            "load_case_key": self.load_case_key,
            "load_case": self.load_case.to_dict() if self.load_case is not None else None,
            "signals": sorted(ts.data),
            "n_t": ts.n_t,
            "t_start": float(ts.time[0]),
            "t_end": float(ts.time[-1]),
            "artifacts": dict(self.artifacts),
            "meta": _json_safe(self.meta),
        }


@dataclass(frozen=True)
class HFRequestBundle:
    """A published request for external HF results (see :mod:`dfsm_core.plants.external`).

    Attributes
    ----------
    path : Path
        The ``.zip`` bundle to hand to whoever runs OpenFAST.
    manifest : dict
        Its ``manifest.json`` (what to simulate, expected file names per case).
    """

    path: Path
    manifest: dict

    @property
    def request_id(self) -> str:
        """Identifier of the request (stable for the same content)."""
        return str(self.manifest["request_id"])

    @property
    def content_keys(self) -> list[str]:
        """Content keys of the requested cases, in manifest order."""
        return [c["content_key"] for c in self.manifest["cases"]]

    @property
    def case_ids(self) -> list[str]:
        """Case names (file stems of the expected uploads), in manifest order."""
        return [c["case_id"] for c in self.manifest["cases"]]


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    return repr(obj)


# --------------------------------------------------------------------------- protocols
@runtime_checkable
class HFBackend(Protocol):
    """A backend that simulates a case when asked (``reference``, ``openfast``)."""

    #: Backend name, part of every content key.
    name: str
    #: Backend version, part of every content key.
    version: str
    #: False for immediate backends.
    asynchronous: bool

    def run_case(self, design: Mapping[str, Any], load_case: LoadCase, workdir: str | os.PathLike) -> CaseResult:
        """Simulate ``load_case`` at ``design``; files go below ``workdir``."""


@runtime_checkable
class AsyncHFBackend(Protocol):
    """A backend whose results arrive later (``external``)."""

    name: str
    version: str
    asynchronous: bool

    def request_case(self, design: Mapping[str, Any], load_case: LoadCase,
                     workdir: str | os.PathLike) -> HFRequestBundle:
        """Publish what to simulate; returns the bundle to hand out."""

    def accept_upload(self, request: HFRequestBundle | Mapping | str | os.PathLike,
                      files: Mapping[str, str | os.PathLike]) -> CaseResult:
        """Validate the uploaded output file of the request's case and return its result."""


# --------------------------------------------------------------------------- designs
def split_design(design: Mapping[str, Any] | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split a design into its controller design point and its plant parameters.

    Parameters
    ----------
    design : mapping or None
        Flat (``{"omega_pc": 0.2, ..., "column_spacing": 52.0}``) or nested
        (``{"controller": {...}, "plant": {...}}``). ``None`` is the empty design.

    Returns
    -------
    controller : dict
        Keys among :data:`~dfsm_core.control.tuning.CONTROLLER_VARIABLES` (empty: keep the
        template controller).
    plant : dict
        Plant parameters (empty: the nominal plant).

    Raises
    ------
    DFSMError
        Not a mapping, a nested design with other keys, or unknown controller keys.
    """
    from ..control.tuning import CONTROLLER_VARIABLES

    if design is None:
        return {}, {}
    if not isinstance(design, Mapping):
        raise DFSMError(f"design must be a mapping (controller and plant parameters); got {type(design).__name__}")
    if "controller" in design or "plant" in design:
        extra = sorted(set(design) - {"controller", "plant"})
        if extra:
            raise DFSMError(f"design: a nested design holds only 'controller' and 'plant'; got also {extra}")
        ctrl = dict(design.get("controller") or {})
        plant = dict(design.get("plant") or {})
        unknown = [k for k in ctrl if k not in CONTROLLER_VARIABLES]
        if unknown:
            raise DFSMError(f"design.controller: unknown variable(s) {unknown}; expected {list(CONTROLLER_VARIABLES)}")
        return ctrl, plant
    ctrl = {k: v for k, v in design.items() if k in CONTROLLER_VARIABLES}
    plant = {k: v for k, v in design.items() if k not in CONTROLLER_VARIABLES}
    return ctrl, plant


def case_content_key(design: Mapping[str, Any] | None, load_case: LoadCase, backend: str, version: str) -> str:
    """Content key of one HF evaluation: design, load case, backend name and version.

    ``cache_key(plant, controller, load_case.to_dict(), backend, version)`` of
    :func:`dfsm_core.optimize.cache.cache_key`, with the design split by
    :func:`split_design`.
    """
    from ..optimize.cache import cache_key

    if not isinstance(load_case, LoadCase):
        raise DFSMError(f"load_case must be a LoadCase; got {type(load_case).__name__}")
    ctrl, plant = split_design(design)
    return cache_key(plant, ctrl, load_case.to_dict(), backend, version)


def case_name(load_case: LoadCase, key: str | None = None) -> str:
    """A short, file-name-safe name of a case: ``U14_W14001_<10 hex of key>`` (:func:`wind_letter`).

    Parameters
    ----------
    load_case : LoadCase
    key : str, optional
        Hex key to take the suffix from (default: :meth:`LoadCase.key`).
    """
    key = key or load_case.key()
    wind = f"{load_case.mean_wind:g}".replace(".", "p").replace("-", "m")
    return f"U{wind}_{wind_letter(load_case)}{load_case.seed}_{key[:10]}"


def wind_letter(load_case: LoadCase) -> str:
    """``"W"`` for a uniform-wind case (this library's Kaimal hub-height series), ``"F"`` for a
    TurbSim full field made by :mod:`dfsm_core.turbsim`: never ``"S"``, the letter of the
    reference OpenFAST runs (``U14_S14001``: TurbSim seed 14001 of another input file), so that
    a case is never mistaken for one of them."""
    return "F" if getattr(load_case, "wind_field", "uniform") == "turbsim" else "W"


def _package_version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _load_discon(template):
    from ..control.discon import DisconFile, read_discon

    if template is None:
        return None
    if isinstance(template, DisconFile):
        return template
    return read_discon(template)


def _tuned(template, controller: Mapping[str, Any]):
    """``template`` with the controller design point applied (unchanged if empty)."""
    from ..control.tuning import tuned_discon

    if not controller:
        return template
    return tuned_discon(template, controller)


# --------------------------------------------------------------------------- reference
class ReferenceBackend:
    """The built-in reference plant with the real ROSCO controller, one load case per call.

    .. important::
       A stand-in for OpenFAST (a reduced-order model, see
       :mod:`dfsm_core.plants.reference`); every result has ``meta["stand_in"] = True``.

    Parameters
    ----------
    discon_template : str, Path or DisconFile, optional
        Controller parameter file the design point is applied to (default: the reference
        package's default turbine, ``dfsm_core/data/DISCON.IN``).
    rosco_lib : str or Path, optional
        Compiled ROSCO library (default: the ``rosco`` wheel's).
    dt : float, optional
        Controller and recording step [s] (default: the load case's ``dt``).
    signals : iterable of str, optional
        Canonical signals to keep (default: every plant output).
    write_output : bool
        Also write the run as an OpenFAST text file ``<case>.out`` (artifact ``"output"``).
    """

    name = "reference"
    asynchronous = False

    def __init__(self, discon_template=None, rosco_lib=None, dt: float | None = None,
                 signals: Iterable[str] | None = None, write_output: bool = True) -> None:
        if discon_template is None:
            from ..turbine import default_discon_path

            discon_template = default_discon_path()
        self.discon_template = _load_discon(discon_template)
        self.rosco_lib = rosco_lib
        self.dt = None if dt is None else float(dt)
        self.signals = tuple(signals) if signals is not None else None
        self.write_output = bool(write_output)
        self.version = f"reference-plant-{__version__}+rosco-{_package_version('rosco')}"

    def run_case(self, design: Mapping[str, Any] | None, load_case: LoadCase,
                 workdir: str | os.PathLike) -> CaseResult:
        """Simulate one load case in closed loop (reference plant + compiled ROSCO).

        Files (``<case>_DISCON.IN`` and, with ``write_output``, ``<case>.out``) go into
        ``workdir/<case>/``.

        Raises
        ------
        DFSMError
            Bad design (unknown plant parameter, controller out of bounds).
        HFBackendError
            The simulation diverged.
        """
        import time as _time

        from .. import channels
        from ..control.rosco import RoscoController
        from ..io import write_openfast_text
        from ..simulate import simulate
        from .reference import ReferencePlant, ReferencePlantParams

        ctrl, plant_params = split_design(design)
        known = {f.name for f in fields(ReferencePlantParams)}
        unknown = sorted(set(plant_params) - known)
        if unknown:
            raise DFSMError(f"reference backend: unknown plant parameter(s) {unknown}; "
                            f"ReferencePlantParams has {sorted(known)}")
        key = case_content_key(design, load_case, self.name, self.version)
        cid = case_name(load_case, key)
        case_dir = Path(workdir) / cid
        case_dir.mkdir(parents=True, exist_ok=True)
        discon = _tuned(self.discon_template, ctrl)
        discon_path = discon.write(case_dir / f"{cid}_DISCON.IN", absolute_perf_file=True)

        t, wind, wave = load_case.generate()
        dt = self.dt or load_case.dt
        if abs(dt - load_case.dt) > 1e-12:
            t_new = np.arange(0.0, t[-1] + 0.5 * dt, dt)
            wind, wave, t = np.interp(t_new, t, wind), np.interp(t_new, t, wave), t_new
        plant = ReferencePlant(ReferencePlantParams(**plant_params))
        t0 = _time.perf_counter()
        with RoscoController(discon_path, dt, lib_path=self.rosco_lib, workdir=case_dir) as rosco:
            res = simulate(plant, rosco, {"wind": wind, "wave": wave}, dt, record=self.signals)
        wall = _time.perf_counter() - t0
        if res.failed[0]:
            raise HFBackendError(
                f"reference backend: the simulation of case {cid} failed at t = {res.failed_at[0]:.2f} s: "
                f"{res.reasons[0] or 'unstable'} (controller file {discon_path})"
            )
        series = res.series(0)
        series.source = f"reference-plant:{cid}"
        series.meta.update({"stand_in": True, "mean_wind": float(np.mean(series["wind"])) if "wind" in series else None})
        artifacts = {"discon": str(discon_path), "case_dir": str(case_dir)}
        if self.write_output:
            chans, units = {}, {}
            for name, v in series.data.items():
                sig = channels.SIGNALS.get(name)
                if sig is None or not sig.openfast:
                    continue
                chans[sig.openfast[0]] = channels.from_si(v, sig.openfast_unit)
                units[sig.openfast[0]] = sig.openfast_unit
            out = write_openfast_text(case_dir / f"{cid}.out", series.time, chans, units,
                                      description=f"dfsm_core reference plant (stand-in for OpenFAST), case {cid}")
            artifacts["output"] = out
        return CaseResult(series, self.name, self.version, load_case, key, artifacts, {
            "stand_in": True,
            "note": "built-in reduced-order reference plant with the compiled ROSCO; not OpenFAST",
            "wall_s": wall,
            "case_id": cid,
        })


# --------------------------------------------------------------------------- openfast
#: Operating points of the IEA-15 on the VolturnUS-S in turbulent wind (the reference runs'
#: initial states, the reference data set's ``openfast/manifest.json``, and the rated point): mean
#: wind [m/s] -> (blade pitch [deg], rotor speed [rpm], surge [m], heave [m], pitch [deg]).
IEA15_OPERATING_POINTS = {
    10.75: (0.0, 7.56, 20.0, -0.14, 4.0),
    12.0: (5.8, 7.56, 17.8, -0.12, 3.4),
    14.0: (9.8, 7.56, 15.4, -0.08, 2.5),
    16.0: (12.8, 7.56, 14.0, -0.07, 2.0),
    18.0: (15.4, 7.56, 12.9, -0.06, 1.7),
}


def iea15_initial_conditions(load_case: LoadCase) -> dict[str, float]:
    """ElastoDyn initial conditions near the IEA-15 UMaineSemi operating point at the load
    case's mean wind (linear interpolation of :data:`IEA15_OPERATING_POINTS`, held outside
    10.75-18 m/s): shortens the start-up transient of a run (surge period about 140 s)."""
    winds = np.array(sorted(IEA15_OPERATING_POINTS))
    table = np.array([IEA15_OPERATING_POINTS[w] for w in winds])
    pitch, rpm, surge, heave, ptfm = (float(np.interp(load_case.mean_wind, winds, table[:, j])) for j in range(5))
    return {"BlPitch(1)": pitch, "BlPitch(2)": pitch, "BlPitch(3)": pitch, "RotSpeed": rpm,
            "PtfmSurge": surge, "PtfmHeave": heave, "PtfmPitch": ptfm}


class OpenFASTBackend:
    """OpenFAST on a case deck written from a template deck for every design and load case.

    Parameters
    ----------
    template_fst : str or Path
        The user's OpenFAST deck (``.fst``); never modified (see
        :func:`~dfsm_core.plants.openfast_runner.write_case_deck`).
    executable : str, optional
        OpenFAST executable (name on PATH or path); default ``$DFSM_OPENFAST`` or
        ``openfast`` on PATH.
    time_limit_s : float
        Wall-clock limit per run [s]; the process is killed beyond it.
    discon_template : str, Path or DisconFile, optional
        Controller file the design point is applied to (default: the deck's own
        ``DLL_InFile``).
    rosco_lib : str or Path, optional
        ROSCO library written into ``DLL_FileName`` (default: the ``rosco`` wheel's).
    wind_mode, wave_mode : str
        See :func:`~dfsm_core.plants.openfast_runner.write_case_deck`.
    signals : iterable of str, optional
        Canonical signals to read from the output (default: every known one).
    version : str, optional
        Backend version for the content keys (default:
        ``openfast-<version reported by the executable>+deck-<deck fingerprint>``).
    cleanup : bool
        Remove a successful case's folder except its outputs and log.
    template_for_plant : callable, optional
        ``plant params -> .fst path`` for plant (co-design) variables; without it a design
        with plant parameters is refused (a deck cannot be changed generically).
    deck_options : mapping, optional
        Further keyword arguments of ``write_case_deck`` (``initial_conditions``,
        ``out_file_fmt``, ``dt_out``, ``vertical_shear``); ``initial_conditions`` may be a
        callable ``load_case -> mapping`` (initial states depend on the mean wind), e.g.
        :func:`iea15_initial_conditions`.

    Load cases with ``wind_field="turbsim"`` are run on their TurbSim field (InflowWind
    ``WindType 3``), taken from (or made once into) the current field store
    (:func:`dfsm_core.turbsim.current_store`); uniform-wind cases as ``wind_mode`` says.
    """

    name = "openfast"
    asynchronous = False

    def __init__(self, template_fst, executable: str | None = None, time_limit_s: float = 7200.0,
                 discon_template=None, rosco_lib=None, wind_mode: str = "uniform",
                 wave_mode: str = "elevation", signals: Iterable[str] | None = None,
                 version: str | None = None, cleanup: bool = True,
                 template_for_plant: Callable[[Mapping[str, Any]], str | os.PathLike] | None = None,
                 deck_options: Mapping[str, Any] | None = None) -> None:
        from . import openfast_runner as ofr

        self.template_fst = Path(template_fst)
        if not self.template_fst.is_file():
            raise DFSMError(f"openfast backend: template deck {self.template_fst} not found")
        self.executable = executable
        self.time_limit_s = float(time_limit_s)
        self._discon_template = _load_discon(discon_template)
        self.rosco_lib = rosco_lib
        self.wind_mode = wind_mode
        self.wave_mode = wave_mode
        self.signals = tuple(signals) if signals is not None else None
        self.cleanup = bool(cleanup)
        self.template_for_plant = template_for_plant
        self.deck_options = dict(deck_options or {})
        self._version = version
        self._fingerprint = ofr.deck_fingerprint(self.template_fst)

    @property
    def version(self) -> str:
        """``openfast-<executable version>+deck-<12 hex of the deck fingerprint>`` (or as given)."""
        if self._version is None:
            from . import openfast_runner as ofr

            try:
                exe_version = ofr.openfast_version(self.executable)
            except ofr.OpenFASTError:
                exe_version = "unknown"
            self._version = f"openfast-{exe_version}+deck-{self._fingerprint[:12]}"
        return self._version

    def _template_for(self, plant: Mapping[str, Any]) -> Path:
        if not plant:
            return self.template_fst
        if self.template_for_plant is None:
            raise DFSMError(
                f"openfast backend: plant parameter(s) {sorted(plant)} cannot be applied to the template deck; "
                "pass template_for_plant (plant params -> .fst path) for co-design studies"
            )
        return Path(self.template_for_plant(dict(plant)))

    def run_case(self, design: Mapping[str, Any] | None, load_case: LoadCase,
                 workdir: str | os.PathLike) -> CaseResult:
        """Write the case deck into ``workdir/<case>/``, run OpenFAST, read its output.

        Raises
        ------
        DFSMError
            Bad design, or a template deck that cannot be rewritten.
        OpenFASTError
            OpenFAST missing, failed, timed out or wrote no readable output (the case
            folder is kept for debugging; the message gives the log tail).
        """
        import shutil

        from . import openfast_runner as ofr

        ctrl, plant = split_design(design)
        template = self._template_for(plant)
        key = case_content_key(design, load_case, self.name, self.version)
        cid = case_name(load_case, key)
        case_dir = Path(workdir) / cid
        if case_dir.exists():  # an earlier attempt of the same case: start afresh
            if (case_dir / ofr.CASE_MARKER).is_file():
                shutil.rmtree(case_dir)
            else:
                raise DFSMError(f"openfast backend: {case_dir} exists and is not a case folder; not touching it")
        base = self._discon_template if self._discon_template is not None else ofr.template_discon(template)
        discon = _tuned(base, ctrl)
        options = dict(self.deck_options)
        if callable(options.get("initial_conditions")):
            options["initial_conditions"] = options["initial_conditions"](load_case)
        wind_mode = self.wind_mode
        if getattr(load_case, "wind_field", "uniform") == "turbsim" and wind_mode != "keep":
            from ..turbsim import current_store

            options.setdefault("turbsim_file", current_store().ensure(load_case))  # made once, then shared
            options.setdefault("vertical_shear", load_case.shear_exponent)
            wind_mode = "turbsim"
        elif wind_mode == "turbsim" and "turbsim_file" not in options:
            raise DFSMError(f"openfast backend: wind_mode 'turbsim' needs a load case with wind_field 'turbsim' "
                            f"(this one has {getattr(load_case, 'wind_field', 'uniform')!r})")
        deck = ofr.write_case_deck(template, case_dir, discon, load_case, self.rosco_lib, wind_mode,
                                   wave_mode=self.wave_mode, root_name=cid, content_key=key, **options)
        res = ofr.run_openfast(deck.fst, self.executable, self.time_limit_s, signals=self.signals,
                               cleanup=self.cleanup, version=self.version)
        res.load_case = load_case
        res.content_key = key
        res.meta["case_id"] = cid
        return res


# --------------------------------------------------------------------------- external
class ExternalBackend:
    """Recorded data: publish request bundles, accept uploaded OpenFAST outputs later.

    Parameters
    ----------
    template_fst : str or Path, optional
        OpenFAST deck to write case decks from into every bundle (without it the bundle
        holds the controller file and the wind/wave inputs only).
    version : str
        Version label of the results the team will upload (e.g. ``"openfast-5.0.0"``);
        part of the content keys (with the deck fingerprint appended when a deck is given).
    discon_template : str, Path or DisconFile, optional
        Controller file the design point is applied to (default: the deck's own).
    signals : iterable of str, optional
        Canonical signals every upload must hold (default
        :data:`~dfsm_core.plants.external.DEFAULT_SIGNALS`).
    bundle_options : mapping, optional
        Further keyword arguments of :func:`~dfsm_core.plants.external.make_request_bundle`.
    """

    name = "external"
    asynchronous = True

    def __init__(self, template_fst=None, version: str = "recorded", discon_template=None,
                 signals: Iterable[str] | None = None, bundle_options: Mapping[str, Any] | None = None) -> None:
        from . import external

        self.template_fst = Path(template_fst) if template_fst is not None else None
        self._discon_template = _load_discon(discon_template)
        self.signals = tuple(signals) if signals is not None else None
        self.bundle_options = dict(bundle_options or {})
        self.version = external.effective_version(version, self.template_fst)

    def run_case(self, design, load_case, workdir) -> CaseResult:
        """Not available: the external backend is asynchronous.

        Raises
        ------
        HFBackendError
            Always; use :meth:`request_case` and :meth:`accept_upload`.
        """
        raise HFBackendError(
            "the external backend is asynchronous: call request_case(...) to publish a bundle, "
            "then accept_upload(request, files) when the OpenFAST outputs arrive"
        )

    def request_cases(self, design: Mapping[str, Any] | None, load_cases: Iterable[LoadCase],
                      workdir: str | os.PathLike) -> HFRequestBundle:
        """Write one bundle for several load cases of one design into ``workdir``."""
        from . import external

        path = external.make_request_bundle(
            design, load_cases, self.template_fst, out_dir=workdir, signals=self.signals,
            discon_template=self._discon_template, backend_version=self.version, **self.bundle_options)
        return HFRequestBundle(Path(path), external.read_manifest(path))

    def request_case(self, design: Mapping[str, Any] | None, load_case: LoadCase,
                     workdir: str | os.PathLike) -> HFRequestBundle:
        """Write a bundle for one load case into ``workdir``."""
        return self.request_cases(design, [load_case], workdir)

    def accept_uploads(self, request, files: Mapping[str, str | os.PathLike], *,
                       require_all: bool = False, provenance: bool = True) -> dict[str, CaseResult]:
        """Validate uploaded files of a request: content key -> result (all or nothing)."""
        from . import external

        manifest = request.manifest if isinstance(request, HFRequestBundle) else request
        return external.accept_upload(manifest, files, require_all=require_all, provenance=provenance)

    def accept_upload(self, request, files: Mapping[str, str | os.PathLike], *,
                      provenance: bool = True) -> CaseResult:
        """Validate the uploaded output of a one-case request and return its result.

        Raises
        ------
        ValueError
            The file is missing, misnamed or invalid (see
            :func:`~dfsm_core.plants.external.accept_upload`).
        """
        out = self.accept_uploads(request, files, require_all=True, provenance=provenance)
        if len(out) != 1:
            raise DFSMError(f"accept_upload: the request holds {len(out)} cases; use accept_uploads()")
        return next(iter(out.values()))


# --------------------------------------------------------------------------- registry
_REGISTRY: dict[str, Callable[..., Any]] = {
    "reference": ReferenceBackend,
    "openfast": OpenFASTBackend,
    "external": ExternalBackend,
}
_NAME = re.compile(r"^[a-z][a-z0-9_\-]*$")


def register_backend(name: str, factory: Callable[..., Any], *, replace: bool = False) -> None:
    """Make ``get_backend(name, **options)`` call ``factory(**options)``.

    Raises
    ------
    DFSMError
        Bad name, or a name already registered (unless ``replace``).
    """
    if not isinstance(name, str) or not _NAME.match(name):
        raise DFSMError(f"backend name must be lower-case letters, digits, '_' or '-'; got {name!r}")
    if name in _REGISTRY and not replace:
        raise DFSMError(f"backend {name!r} is already registered (pass replace=True)")
    _REGISTRY[name] = factory


def available_backends() -> tuple[str, ...]:
    """Names :func:`get_backend` knows."""
    return tuple(sorted(_REGISTRY))


def get_backend(name: str, **options: Any):
    """Build an HF backend by name: ``"reference"``, ``"openfast"`` or ``"external"``.

    Parameters
    ----------
    name : str
        Registered backend name.
    **options
        Keyword arguments of the backend class (:class:`ReferenceBackend`,
        :class:`OpenFASTBackend`, :class:`ExternalBackend`).

    Raises
    ------
    DFSMError
        Unknown name, or options the backend does not take (the message names them).
    """
    try:
        factory = _REGISTRY[name]
    except (KeyError, TypeError):
        raise DFSMError(f"unknown HF backend {name!r}; known: {', '.join(available_backends())}") from None
    try:
        inspect.signature(factory).bind(**options)
    except TypeError as exc:
        raise DFSMError(f"HF backend {name!r}: {exc}") from None
    except ValueError:  # a factory without an introspectable signature
        pass
    return factory(**options)
