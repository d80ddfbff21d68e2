"""The ``reference`` HF backend: the built-in reference plant with the compiled ROSCO controller."""
from __future__ import annotations

import os
import time as _time
from dataclasses import fields
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from .. import __version__, channels
from .._validation import DFSMError
from ..control.rosco import RoscoController
from ..io import write_openfast_text
from ..loadcases import LoadCase
from ..plants.reference import ReferencePlant, ReferencePlantParams
from ..simulate import simulate
from .base import CaseResult, HFBackendError, _load_discon, _package_version, _tuned, case_content_key, case_name, split_design

__all__ = ["ReferenceBackend"]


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
