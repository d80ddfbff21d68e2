"""What every high-fidelity (HF) backend shares: results, request bundles, the protocols, designs.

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
                  point and load case (:mod:`dfsm_core.hf.openfast`,
                  :mod:`dfsm_core.hf.openfast_runner`)
``external``      nothing locally: publishes a request bundle (what to simulate, the   deferred
                  case decks) and accepts uploaded OpenFAST output files later
                  (:mod:`dfsm_core.hf.external`)
================  ==================================================================  =========

Immediate backends implement :class:`HFBackend` (``run_case``); the deferred one implements
:class:`AsyncHFBackend` (``request_case`` / ``accept_upload``).
:func:`dfsm_core.hf.registry.get_backend` builds any of them by name.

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
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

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
    "wind_letter",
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
    """A published request for external HF results (see :mod:`dfsm_core.hf.external`).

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
