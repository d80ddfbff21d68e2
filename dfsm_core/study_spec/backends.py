"""The high-fidelity backend and the controller."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal, Optional

from pydantic import Field, ValidationInfo, field_validator, model_validator

from .._validation import DFSMError
from ..control.discon import read_discon
from ..optimize.evaluators import HF_BACKENDS, PLANT_VARIABLE_NAMES
from ..plants.openfast_runner import _scan_deck, deck_fingerprint
from ._base import OptPosNum, Text, _At, _Spec, _check_keys, _choice, _ctx, _files, _limits, _num, _short, _str, _unit
from .access import _inside

# ----------------------------------------------------------------------------- HF, controller
_HF_OPTION_BACKENDS = {"deck": ("openfast", "external"), "executable": ("openfast",),
                       "time_limit_s": ("openfast",), "version": ("openfast", "external")}


class HFSpec(_Spec):
    """The high-fidelity backend: ``reference`` (built-in stand-in plant), ``openfast`` or ``external``."""

    backend: Annotated[Literal[HF_BACKENDS], _choice(HF_BACKENDS)] = Field(  # type: ignore[valid-type]
        "reference", description="reference (built-in stand-in plant) | openfast | external (results uploaded).")
    plant: dict[str, float] = Field(default_factory=dict, description="Reference plant parameters, e.g. "
                                                                      "column_spacing [m] (reference only).")
    executable: Optional[Text] = Field(None, description="OpenFAST executable (openfast only; over HTTP a file under "
                                                         "the allowed folders); default the server's.")
    deck: Optional[Path] = Field(None, description="OpenFAST template deck (.fst); required with openfast.")
    time_limit_s: OptPosNum = _unit("s", "Wall time limit of one OpenFAST run (openfast only)", default=None)
    version: Optional[str] = Field(None, description="Label of the HF results, 1-24 letters, digits, '.', '_', '-' "
                                                     "(part of every content key).")

    @field_validator("plant", mode="before")
    @classmethod
    def _plant(cls, v: Any) -> dict:
        d = _check_keys(v, PLANT_VARIABLE_NAMES)
        out = {}
        for k, x in d.items():
            try:
                out[k] = _num(x, positive=k == "column_spacing")
            except ValueError as exc:
                raise _At(k, str(exc)) from None
        return out

    @field_validator("executable", mode="before")
    @classmethod
    def _executable(cls, v: Any, info: ValidationInfo) -> Any:
        files = _files(info)
        if v is None or files.unrestricted:
            return v
        return str(files.resolve(v, None))  # a program the server runs: only from the allowed folders

    @field_validator("version", mode="before")
    @classmethod
    def _version(cls, v: Any) -> Any:
        if v is None:
            return v
        v = _str(v)
        if len(v) > 24 or not all(ch.isalnum() or ch in "._-" for ch in v):
            raise ValueError(f"must be 1-24 letters, digits, '.', '_' or '-'; got {_short(v)}")
        return v

    @classmethod
    def _post(cls, d: dict, info: ValidationInfo) -> dict:
        backend = d.get("backend", "reference")
        if not isinstance(backend, str) or backend not in HF_BACKENDS:
            return d  # the field's own message
        for k, backends in _HF_OPTION_BACKENDS.items():
            if d.get(k) is not None and backend not in backends:
                raise _At(k, f"only with backend {' or '.join(repr(b) for b in backends)}; "
                             f"this study's backend is {backend!r}")
        if d.get("deck") is None and backend == "openfast":
            raise _At("deck", "required with backend 'openfast': the path of the OpenFAST template deck (.fst) "
                              "the case decks are written from")
        return d

    @field_validator("deck", mode="before")
    @classmethod
    def _deck(cls, v: Any, info: ValidationInfo) -> Any:
        if v is None:
            return None
        files = _files(info)
        deck = files.resolve(v, _ctx(info).get("base_dir"))
        if deck.suffix.lower() != ".fst":
            raise ValueError(f"must be an OpenFAST input file (.fst); got {deck.name!r}")
        try:
            if not files.unrestricted:  # what the deck references must be allowed too
                outside = [r for r in _scan_deck(deck).refs if not _inside(r, files.roots)]
                if outside:
                    raise ValueError(f"{str(v)!r} references {len(outside)} file(s) outside the folders this server "
                                     "allows (DFSM_SPEC_FILE_ROOTS)")
            deck_fingerprint(deck)
        except DFSMError as exc:
            if files.unrestricted:
                raise ValueError(str(exc)) from None
            raise ValueError(f"{str(v)!r} is not an OpenFAST deck this service can read (its input files and "
                             "their references are checked)") from None
        return deck.resolve()

    @model_validator(mode="after")
    def _plant_backend(self) -> "HFSpec":
        if self.backend != "reference" and self.plant:
            raise _At("plant", f"plant parameters apply to the reference plant only; with backend "
                               f"{self.backend!r} the OpenFAST deck is the plant")
        return self

    @property
    def options(self) -> dict:
        """The backend options given (``deck``, ``executable``, ``time_limit_s``, ``version``), JSON-ready."""
        out: dict[str, Any] = {}
        for k in _HF_OPTION_BACKENDS:
            v = getattr(self, k)
            if v is not None:
                out[k] = str(v) if isinstance(v, Path) else v
        return out


class ControllerSpec(_Spec):
    """The ROSCO controller: parameter file and low-fidelity implementation."""

    template: Optional[Path] = Field(None, description="ROSCO parameter file (DISCON.IN); default the packaged "
                                                       "IEA-15-240-RWT one.")
    dt: OptPosNum = _unit("s", "Controller step; default the load cases' dt", default=None)
    low: Annotated[Literal["fast", "rosco"], _choice(("fast", "rosco"))] = Field(
        "fast", description="Controller at low fidelity: fast (vectorized FastRosco) or rosco (compiled library).")

    @field_validator("dt")
    @classmethod
    def _dt_limit(cls, v: Optional[float], info: ValidationInfo) -> Optional[float]:
        lim = _limits(info).min_dt
        if v is not None and lim is not None and v < lim:
            raise ValueError(f"{v:g} s is below the limit of {lim:g} s (server setting DFSM_SPEC_MIN_DT)")
        return v

    @field_validator("template", mode="before")
    @classmethod
    def _template(cls, v: Any, info: ValidationInfo) -> Any:
        if v is None:
            return None
        files = _files(info)
        p = files.resolve(v, _ctx(info).get("base_dir"))
        if not files.unrestricted:
            try:
                discon = read_discon(p)
                if not len(discon):
                    raise ValueError("no parameter")
                perf = discon.perf_file_path if "PerfFileName" in discon else None
            except Exception:  # noqa: BLE001 - whatever the file holds, its content is not quoted
                raise ValueError(f"{str(v)!r} is not a ROSCO parameter file (DISCON.IN) this service can "
                                 "read") from None
            if perf is not None and not _inside(Path(perf), files.roots):
                raise ValueError(f"{str(v)!r} names a rotor performance file (PerfFileName) outside the folders "
                                 "this server allows (DFSM_SPEC_FILE_ROOTS)")
        return p
