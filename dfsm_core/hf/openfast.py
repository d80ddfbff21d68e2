"""The ``openfast`` HF backend: OpenFAST on a case deck written per design point and load case
(the deck writing and the process live in :mod:`dfsm_core.hf.openfast_runner`)."""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from .._validation import DFSMError
from ..loadcases import LoadCase
from ..turbsim import current_store
from . import openfast_runner as ofr
from .base import CaseResult, _load_discon, _tuned, case_content_key, case_name, split_design

__all__ = ["OpenFASTBackend", "iea15_initial_conditions", "IEA15_OPERATING_POINTS"]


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
        :func:`~dfsm_core.hf.openfast_runner.write_case_deck`).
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
        See :func:`~dfsm_core.hf.openfast_runner.write_case_deck`.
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
