"""The study specification: one pydantic model for the YAML of ``dfsm run``, the API and the workers.

:class:`StudySpec` is both the schema (``StudySpec.model_json_schema()``, in the OpenAPI
document and printed by ``dfsm spec schema``) and the validated, frozen object the rest of the
code reads (``spec.load_cases.duration``, ``spec.optimizer.trust_region_options()``...). Every error
is a :class:`StudySpecError` whose message starts with the path of the offending field
(``variables[1].lower: ...``, ``objectives[0]: unknown metric ...``) and names the allowed
values or the limit.

Validation takes a context (keyword arguments of :meth:`StudySpec.from_dict`):

- ``files`` (:class:`FileAccess`): how the file fields (``controller.template``,
  ``dfsm.model``, ``hf.deck``) resolve. The default reads any path its user can (the local
  ``dfsm run``); the service passes a restricted one: files the team owns by id
  (``dfsm.model_id``) or paths under the operator's allow-listed folders, and one answer for
  "not allowed" whether the file exists or not.
- ``limits`` (:class:`SpecLimits`): bounds on the work a spec asks for (load cases, seeds,
  duration, dt, budgets, variables), checked before anything costly; the service takes them
  from its settings (``DFSM_SPEC_MAX_*``).
- ``base_dir``: the folder relative paths are resolved against (the spec file's folder).

This module is pure (no web, database or queue import); how a spec becomes a problem and
evaluators is :mod:`dfsm_core.studies`.
"""
from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, Callable, ClassVar, Literal, Mapping, Optional, Sequence, Union

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PrivateAttr,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    WithJsonSchema,
    field_validator,
    model_validator,
)

from ._validation import DFSMError
from .identify import FitSpec
from .loadcases import LoadCaseSet, dlc16_set
from .optimize.drivers import SINGLE_METHODS, SingleFidelityOptions
from .optimize.evaluators import (
    CONTROLLER_VARIABLE_NAMES,
    HF_BACKENDS,
    METRIC_NAMES,
    PLANT_VARIABLE_NAMES,
)
from .optimize.subproblem import solve_subproblem_batched
from .optimize.problem import CONTROLLER_VARIABLES, Constraint, Objective, Problem, Variable
from .optimize.trust_region import TrustRegionOptions, solve_subproblem

__all__ = [
    "StudySpecError", "StudySpec", "VariableSpec", "ObjectiveSpec", "ConstraintSpec", "LoadCaseSpec", "WavesSpec",
    "WeibullSpec", "HFSpec", "ControllerSpec", "DFSMBuildSpec", "DFSMUpdateSpec", "DFSMSpec", "OptimizerSpec",
    "SubproblemSpec", "CCDSpec", "KINDS", "STUDY_FIDELITIES", "FileAccess", "SpecLimits", "load_study",
    "parse_fit_options", "study_json_schema", "spec_reference_markdown", "public_spec", "FILE_FIELDS",
    "DEFAULT_DESIGN_POINTS",
]

#: Study kinds.
KINDS: tuple[str, ...] = ("controller", "ccd")
#: Study fidelities.
STUDY_FIDELITIES: tuple[str, ...] = ("low", "high", "multi")
#: The spec fields that name a file (all resolved by one :class:`FileAccess`).
FILE_FIELDS: tuple[str, ...] = ("controller.template", "dfsm.model", "hf.deck", "hf.executable")


class StudySpecError(DFSMError):
    """A study specification is invalid; the message starts with the path of the field."""


class _At(ValueError):
    """A validator's error about a field below the one validated (``sub`` is the relative path)."""

    def __init__(self, sub: str, msg: str):
        super().__init__(msg)
        self.sub = sub
        self.msg = msg


def _join(path: str, sub: str) -> str:
    if not sub:
        return path
    if not path:
        return sub.lstrip(".")
    return path + sub if sub.startswith("[") else f"{path}.{sub}"


def _loc_path(loc: Sequence[Any]) -> str:
    out = ""
    for part in loc:
        out = _join(out, f"[{part}]" if isinstance(part, int) else str(part))
    return out


def _spec_error(exc: ValidationError) -> StudySpecError:
    """The first error of a pydantic validation as a :class:`StudySpecError` (path first)."""
    err = exc.errors(include_url=False)[0]
    path = _loc_path(err.get("loc", ()))
    cause = (err.get("ctx") or {}).get("error")
    if isinstance(cause, _At):
        path, msg = _join(path, cause.sub), cause.msg
    elif isinstance(cause, Exception):
        msg = str(cause)
    else:
        msg = str(err.get("msg", "invalid value"))
        if err.get("type") == "extra_forbidden":
            msg = "unknown field"
    return StudySpecError(f"{path}: {msg}" if path else msg)


# ----------------------------------------------------------------------------- context
@dataclass(frozen=True)
class SpecLimits:
    """Bounds on the work one study may ask for (``None``: no bound).

    The service takes them from its settings (``DFSM_SPEC_MAX_LOAD_CASES``...); a spec beyond
    one is refused at submit with the field and the limit in the message."""

    max_load_cases: Optional[int] = 100
    max_seeds: Optional[int] = 20
    max_duration: Optional[float] = 3600.0
    min_dt: Optional[float] = 1e-3
    max_case_steps: Optional[int] = 200_000
    max_hf: Optional[int] = 500
    max_evals: Optional[int] = 5000
    max_iter: Optional[int] = 500
    max_variables: Optional[int] = 16
    max_designs: Optional[int] = 12

    @classmethod
    def none(cls) -> "SpecLimits":
        """No bound at all."""
        return cls(**{f.name: None for f in fields(cls)})


#: ``lookup(kind, id, field) -> Path`` of a file the team owns (``kind`` e.g. ``"model"``).
Lookup = Callable[[str, int, str], Path]


@dataclass(frozen=True)
class FileAccess:
    """How the file fields of a spec resolve (one resolver for every file field).

    Parameters
    ----------
    unrestricted : bool
        Any path the process can read (the local ``dfsm run``); relative paths against the
        spec's folder. Otherwise only paths under ``roots`` (relative names are looked up in
        each root in turn), and a path outside them is refused whether it exists or not.
    roots : tuple of Path
        The operator's allow-listed folders (``DFSM_SPEC_FILE_ROOTS``).
    lookup : callable, optional
        ``lookup(kind, id, field)``: the file of something the team owns by id (``dfsm.model_id``);
        raises ``ValueError`` (a 422 naming the field) or the service's not-found error.
    """

    unrestricted: bool = True
    roots: tuple[Path, ...] = ()
    lookup: Optional[Lookup] = None

    @classmethod
    def restricted(cls, roots: Sequence[str | os.PathLike] = (), lookup: Optional[Lookup] = None) -> "FileAccess":
        return cls(False, tuple(Path(r).expanduser().resolve() for r in roots), lookup)

    def refusal(self, value: str) -> str:
        where = (" or a path under one of the folders this server allows (DFSM_SPEC_FILE_ROOTS)" if self.roots
                 else "; this server allows no server paths (DFSM_SPEC_FILE_ROOTS is empty)")
        return (f"{_short(value, 300)} is not a file this study may use: name a file the team owns by id "
                f"(dfsm.model_id){where}")

    def resolve(self, value: Any, base_dir: Optional[Path]) -> Path:
        """The file a field names (raises ``ValueError`` with the message of the field)."""
        if not isinstance(value, (str, os.PathLike)) or not str(value).strip():
            raise ValueError(f"must be a non-empty string; got {value!r}")
        text = str(value)
        if "\x00" in text:
            raise ValueError("must not contain NUL characters")
        if self.unrestricted:
            p = Path(text).expanduser()
            if not p.is_absolute() and base_dir is not None:
                p = base_dir / p
            if not _is_file(p):
                raise ValueError(f"file {_short(str(p), 300)} not found")
            return p
        p = Path(text)
        candidates = [p] if p.is_absolute() else [root / p for root in self.roots]
        for c in candidates:
            try:
                real = c.resolve()
            except (OSError, RuntimeError):
                continue
            if any(real == r or real.is_relative_to(r) for r in self.roots):
                if _is_file(real):
                    return real
                if p.is_absolute():
                    raise ValueError(f"file {_short(text, 300)} not found")
        if candidates and not p.is_absolute():
            inside = [c for c in candidates if _inside(c, self.roots)]
            if inside:
                raise ValueError(f"file {_short(text, 300)} not found in the allowed folders")
        raise ValueError(self.refusal(text))


def _is_file(p: Path) -> bool:
    try:
        return p.is_file()
    except (OSError, ValueError):  # e.g. a name too long
        return False


def _inside(p: Path, roots: Sequence[Path]) -> bool:
    try:
        real = p.resolve()
    except (OSError, RuntimeError):
        return False
    return any(real == r or real.is_relative_to(r) for r in roots)


_LOCAL = FileAccess()


def _ctx(info: ValidationInfo) -> dict:
    return info.context or {}


def _files(info: ValidationInfo) -> FileAccess:
    return _ctx(info).get("files") or _LOCAL


def _limits(info: ValidationInfo) -> SpecLimits:
    return _ctx(info).get("limits") or _NO_LIMITS


_NO_LIMITS = SpecLimits.none()


def _limit(value: float, limit: Optional[float], what: str, setting: str, unit: str = "") -> None:
    if limit is not None and value > limit:
        u = f" {unit}" if unit else ""
        raise ValueError(f"{_g(value)}{u} is above the limit of {_g(limit)}{u} {what} "
                         f"(server setting {setting})")


def _g(v: float) -> str:
    return str(v) if isinstance(v, int) else f"{v:g}"


# ----------------------------------------------------------------------------- value types
def _num(v: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(v, bool):
        raise ValueError(f"must be a number; got {v!r}")
    try:
        x = float(v)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"must be a number; got {_short(v)}") from None
    if not math.isfinite(x):
        raise ValueError(f"must be finite; got {v!r}")
    if positive and not x > 0:
        raise ValueError(f"must be > 0; got {x:g}")
    if nonneg and x < 0:
        raise ValueError(f"must be >= 0; got {x:g}")
    return x


def _short(v: Any, limit: int = 80) -> str:
    r = repr(v)
    return r if len(r) <= limit else r[:limit - 20] + f"... ({type(v).__name__} of {len(r)} characters)"


def _int(v: Any, minimum: int = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) and not (isinstance(v, float) and v.is_integer()):
        raise ValueError(f"must be an integer; got {_short(v)}")
    i = int(v)
    if i < minimum:
        raise ValueError(f"must be >= {minimum}; got {i}")
    return i


def _str(v: Any, choices: Sequence[str] | None = None) -> str:
    if not isinstance(v, str) or not v.strip():
        raise ValueError(f"must be a non-empty string; got {_short(v)}")
    if choices is not None and v not in choices:
        raise ValueError(f"must be one of {list(choices)}; got {_short(v)}")
    return v


def _list(v: Any, what: str = "numbers") -> list:
    if isinstance(v, (str, bytes, Mapping)) or not isinstance(v, (list, tuple)) or len(v) == 0:
        raise ValueError(f"must be a non-empty list of {what}; got {_short(v)}")
    return list(v)


def _nums(v: Any, **kw) -> tuple[float, ...]:
    out = []
    for i, x in enumerate(_list(v)):
        try:
            out.append(_num(x, **kw))
        except ValueError as exc:
            raise _At(f"[{i}]", str(exc)) from None
    return tuple(out)


def _number(positive: bool = False, nonneg: bool = False):
    return BeforeValidator(lambda v: _num(v, positive=positive, nonneg=nonneg))


def _choice(choices: Sequence[str]):
    return BeforeValidator(lambda v: _str(v, choices))


Num = Annotated[float, _number()]
PosNum = Annotated[float, _number(positive=True), Field(gt=0)]
NonNegNum = Annotated[float, _number(nonneg=True), Field(ge=0)]
Text = Annotated[str, BeforeValidator(lambda v: _str(v)), Field(min_length=1)]


OptPosNum = Optional[PosNum]
OptNonNegNum = Optional[NonNegNum]


def _seeds(v: Any) -> Union[int, tuple[int, ...]]:
    if isinstance(v, (list, tuple)):
        if not v:
            raise ValueError("must not be empty")
        out = []
        for i, x in enumerate(v):
            try:
                out.append(_int(x, 0))
            except ValueError as exc:
                raise _At(f"[{i}]", str(exc)) from None
        return tuple(out)
    return _int(v, 1)


Seeds = Annotated[Union[Annotated[int, Field(ge=1)], tuple[Annotated[int, Field(ge=0)], ...]],
                  BeforeValidator(_seeds)]


def _unit(unit: str, description: str, **kw) -> Any:
    return Field(description=f"{description} [{unit}]" if unit else description,
                 json_schema_extra={"unit": unit} if unit else None, **kw)


class _Spec(BaseModel):
    """Base of every spec part: frozen, unknown fields refused (with the allowed names)."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True,
                              protected_namespaces=())

    #: Extra input names accepted besides the fields (e.g. ``initial`` for ``x0``).
    _aliases: ClassVar[tuple[str, ...]] = ()

    @model_validator(mode="before")
    @classmethod
    def _document(cls, d: Any, info: ValidationInfo) -> Any:
        d = cls._pre(d, info)
        if d is None:
            return {}
        if isinstance(d, BaseModel):
            return d
        if not isinstance(d, Mapping):
            raise ValueError(f"must be a mapping; got {type(d).__name__}")
        allowed = list(cls.model_fields) + list(cls._aliases)
        for k in d:
            if k not in allowed:
                raise _At(str(k), f"unknown field; expected one of {sorted(allowed)}")
        return cls._post(dict(d), info)

    @classmethod
    def _pre(cls, d: Any, info: ValidationInfo) -> Any:
        """Hook: the raw input before the mapping check (e.g. a bare name)."""
        return d

    @classmethod
    def _post(cls, d: dict, info: ValidationInfo) -> dict:
        """Hook: the input mapping (known keys only) before the fields are validated."""
        return d

    def _set(self, **values: Any) -> None:
        """Fill in derived values during validation (the model is frozen afterwards)."""
        self.__dict__.update(values)


def _check_keys(d: Any, allowed: Sequence[str]) -> dict:
    if d is None:
        return {}
    if not isinstance(d, Mapping):
        raise ValueError(f"must be a mapping; got {type(d).__name__}")
    for k in d:
        if k not in allowed:
            raise _At(str(k), f"unknown field; expected one of {sorted(allowed)}")
    return dict(d)


# ----------------------------------------------------------------------------- spec pieces
class VariableSpec(_Spec):
    """A design variable: ``name`` (controller or plant variable), bounds and initial value."""

    _aliases: ClassVar[tuple[str, ...]] = ("initial",)

    name: Text = Field(description="Controller variable (" + ", ".join(CONTROLLER_VARIABLE_NAMES) + ") or a "
                                   "reference plant parameter (e.g. column_spacing; fidelity high only).")
    lower: Num = Field(description="Lower bound [the variable's units].")
    upper: Num = Field(description="Upper bound [the variable's units].")
    x0: Optional[Num] = Field(None, description="Initial value (alias: initial); default the middle of the bounds "
                                                "[the variable's units].")
    units: str = Field("", description="Units label, for display only.")

    @classmethod
    def _post(cls, d: dict, info: ValidationInfo) -> dict:
        for k in ("name", "lower", "upper"):
            if k not in d:
                raise _At(k, "missing")
        if "x0" in d and "initial" in d:
            raise _At("x0", "give x0 or initial, not both")
        if "initial" in d:
            d["x0"] = d.pop("initial")
        if d.get("x0") is None:
            d.pop("x0", None)
        d["units"] = str(d.get("units", ""))
        return d

    @field_validator("name")
    @classmethod
    def _known(cls, name: str) -> str:
        if name not in CONTROLLER_VARIABLE_NAMES and name not in PLANT_VARIABLE_NAMES:
            raise ValueError(f"unknown variable {name!r}; controller variables are {list(CONTROLLER_VARIABLE_NAMES)}, "
                             "plant variables e.g. 'column_spacing'")
        return name

    @model_validator(mode="after")
    def _bounds(self) -> "VariableSpec":
        lo, hi = self.lower, self.upper
        if not lo < hi:
            raise _At("lower", f"lower bound {lo:g} must be below upper bound {hi:g} (variable {self.name!r})")
        if self.x0 is None:
            self._set(x0=0.5 * (lo + hi))
        elif not lo <= self.x0 <= hi:
            raise _At("x0", f"{self.x0:g} is outside the bounds [{lo:g}, {hi:g}] (variable {self.name!r})")
        return self


def _metric(name: str) -> None:
    if name not in METRIC_NAMES:
        raise ValueError(f"unknown metric {name!r}; known metrics: {list(METRIC_NAMES)}")


class ObjectiveSpec(_Spec):
    """An objective: a metric of :data:`~dfsm_core.optimize.evaluators.METRIC_NAMES` (or just its name)."""

    name: Text = Field(description="Metric: " + ", ".join(METRIC_NAMES) + ".")
    sense: Annotated[Literal["min", "max"], _choice(("min", "max"))] = Field("min", description="min or max.")
    scale: OptPosNum = Field(None, description="Divisor of the objective (default: its value at x0) [the metric's "
                                               "units].")

    @classmethod
    def _pre(cls, d: Any, info: ValidationInfo) -> Any:
        return {"name": d} if isinstance(d, str) else d

    @classmethod
    def _post(cls, d: dict, info: ValidationInfo) -> dict:
        if "name" not in d:
            raise _At("name", "missing")
        return d

    @model_validator(mode="after")
    def _known(self) -> "ObjectiveSpec":
        _metric(self.name)
        return self


class ConstraintSpec(_Spec):
    """A bound on a metric: ``lower <= metric <= upper``."""

    name: Text = Field(description="Metric: " + ", ".join(METRIC_NAMES) + ".")
    upper: Optional[Num] = Field(None, description="Upper bound [the metric's units].")
    lower: Optional[Num] = Field(None, description="Lower bound [the metric's units].")
    scale: OptPosNum = Field(None, description="Divisor of the constraint [the metric's units].")

    @classmethod
    def _post(cls, d: dict, info: ValidationInfo) -> dict:
        if "name" not in d:
            raise _At("name", "missing")
        return d

    @model_validator(mode="after")
    def _bounds(self) -> "ConstraintSpec":
        _metric(self.name)
        if self.upper is None and self.lower is None:
            raise ValueError("give an upper or a lower bound (or both)")
        if self.upper is not None and self.lower is not None and self.lower > self.upper:
            raise _At("lower", f"lower bound {self.lower:g} is above upper bound {self.upper:g}")
        return self


class WavesSpec(_Spec):
    """JONSWAP sea state of every load case."""

    hs: PosNum = _unit("m", "Significant wave height", default=2.0)
    tp: PosNum = _unit("s", "Peak period", default=9.0)
    gamma: PosNum = _unit("-", "Peak enhancement factor", default=3.3)


class WeibullSpec(_Spec):
    """Wind speed distribution the load cases are weighted by."""

    k: PosNum = _unit("-", "Weibull shape", default=2.0)
    mean: PosNum = _unit("m/s", "Mean wind speed of the site", default=10.0)


def _check_case_count(n_winds: int, seeds: Any, lim: SpecLimits, field: str) -> None:
    per_wind = seeds if isinstance(seeds, int) else len(seeds)
    if lim.max_seeds is not None and per_wind > lim.max_seeds:
        raise _At(field, f"{per_wind} seeds per mean wind is above the limit of {lim.max_seeds} "
                         "(server setting DFSM_SPEC_MAX_SEEDS)")
    if lim.max_load_cases is not None and n_winds * per_wind > lim.max_load_cases:
        raise _At(field, f"{n_winds} mean wind(s) x {per_wind} seed(s) = {n_winds * per_wind} load cases is above "
                         f"the limit of {lim.max_load_cases} per case set (server setting DFSM_SPEC_MAX_LOAD_CASES)")


def _check_winds_length(v: Any, info: ValidationInfo) -> Any:
    lim = _limits(info).max_load_cases
    if lim is not None and isinstance(v, (list, tuple)) and len(v) > lim:
        raise ValueError(f"{len(v)} mean winds is above the limit of {lim} load cases per case set "
                         "(server setting DFSM_SPEC_MAX_LOAD_CASES)")
    return v


def _check_seed_list(v: Any, info: ValidationInfo) -> Any:
    lim = _limits(info).max_seeds
    if lim is not None and isinstance(v, (list, tuple)) and len(v) > lim:
        raise ValueError(f"{len(v)} seeds per mean wind is above the limit of {lim} "
                         "(server setting DFSM_SPEC_MAX_SEEDS)")
    return v


def _check_duration(v: Optional[float], info: ValidationInfo) -> Optional[float]:
    if v is not None:
        _limit(v, _limits(info).max_duration, "per load case", "DFSM_SPEC_MAX_DURATION", "s")
    return v


class WindSpec(_Spec):
    """The wind of every load case: uniform hub-height series, or a TurbSim full field."""

    field: Annotated[Literal["uniform", "turbsim"], _choice(("uniform", "turbsim"))] = Field(
        "uniform", description="uniform (hub-height Kaimal series over the whole rotor) | turbsim (TurbSim full "
                               "field, InflowWind WindType 3, made once per load case and TurbSim version).")
    turbulence_model: Annotated[Literal["NTM", "1ETM", "2ETM", "3ETM"], _choice(("NTM", "1ETM", "2ETM", "3ETM"))] = \
        Field("NTM", description="TurbSim IEC_WindType (turbsim only).")
    shear_exponent: float = _unit("-", "Power-law shear exponent of the field (turbsim only)", default=0.14)
    grid_points: int = Field(21, description="TurbSim grid points per side, odd, 3-101 (turbsim only).")

    @model_validator(mode="after")
    def _check(self) -> "WindSpec":
        from .loadcases import LoadCase

        defaults = {"turbulence_model": "NTM", "shear_exponent": 0.14, "grid_points": 21}
        given = {k for k in self.model_fields_set - {"field"} if getattr(self, k) != defaults[k]}
        if self.field != "turbsim" and given:
            raise ValueError(f"{sorted(given)} apply to field 'turbsim' only")
        for k in ("shear_exponent", "grid_points"):
            try:
                LoadCase(mean_wind=10.0, seed=1, **{k: getattr(self, k)})
            except DFSMError as exc:
                raise _At(k, str(exc)) from None
        return self

    def case_options(self) -> dict:
        """Keyword arguments of :class:`~dfsm_core.loadcases.LoadCase` (none for uniform wind)."""
        if self.field != "turbsim":
            return {}
        return {"wind_field": "turbsim", "turbulence_model": self.turbulence_model,
                "shear_exponent": float(self.shear_exponent), "grid_points": int(self.grid_points)}


class LoadCaseSpec(_Spec):
    """Power-production load cases (DLC 1.6-like): mean winds x seeds with Weibull weights."""

    mean_winds: tuple[float, ...] = _unit("m/s", "Mean wind speeds, distinct", default=(12.0, 14.0, 16.0))
    seeds: Seeds = Field(1, description="Seeds per mean wind (int), or a list of seeds used at every mean wind.")
    duration: PosNum = _unit("s", "Length of every load case, transient included", default=300.0)
    transient: NonNegNum = _unit("s", "Start-up time dropped before the metrics", default=100.0)
    dt: PosNum = _unit("s", "Input and controller step", default=0.05)
    turbulence_class: Annotated[Literal["A", "B", "C"], _choice(("A", "B", "C"))] = Field(
        "B", description="IEC turbulence class: A, B or C.")
    waves: WavesSpec = Field(default_factory=WavesSpec, description="Sea state.")
    weibull: WeibullSpec = Field(default_factory=WeibullSpec, description="Wind distribution.")
    seed_aggregate: Annotated[Literal["mean", "max"], _choice(("mean", "max"))] = Field(
        "mean", description="How a mean wind's seeds combine: mean or max.")
    wind: WindSpec = Field(default_factory=WindSpec, description="Uniform wind or a TurbSim full field.")

    @field_validator("mean_winds", mode="before")
    @classmethod
    def _winds(cls, v: Any, info: ValidationInfo) -> tuple[float, ...]:
        _check_winds_length(v, info)
        w = _nums(v, positive=True)
        if len(set(w)) != len(w):
            raise ValueError(f"must be distinct; got {list(w)}")
        return w

    @field_validator("seeds", mode="before")
    @classmethod
    def _seed_limit(cls, v: Any, info: ValidationInfo) -> Any:
        s = _check_seed_list(v, info)
        if isinstance(s, (list, tuple)):
            s = _seeds(s)
            if len(set(s)) != len(s):
                raise ValueError(f"must be distinct; got {list(s)}")
        return s

    @field_validator("duration")
    @classmethod
    def _duration_limit(cls, v: float, info: ValidationInfo) -> float:
        return _check_duration(v, info)

    @field_validator("dt")
    @classmethod
    def _dt_limit(cls, v: float, info: ValidationInfo) -> float:
        lim = _limits(info).min_dt
        if lim is not None and v < lim:
            raise ValueError(f"{v:g} s is below the limit of {lim:g} s (server setting DFSM_SPEC_MIN_DT)")
        return v

    @model_validator(mode="after")
    def _consistent(self, info: ValidationInfo) -> "LoadCaseSpec":
        if self.transient >= self.duration:
            raise _At("transient", f"{self.transient:g} s must be below duration {self.duration:g} s")
        lim = _limits(info)
        _check_case_count(len(self.mean_winds), self.seeds, lim, "seeds")
        if lim.max_case_steps is not None and self.duration / self.dt > lim.max_case_steps:
            raise _At("dt", f"duration {self.duration:g} s / dt {self.dt:g} s = {self.duration / self.dt:.0f} steps "
                            f"per load case is above the limit of {lim.max_case_steps} "
                            "(server setting DFSM_SPEC_MAX_CASE_STEPS)")
        try:
            self.to_set()
        except DFSMError as exc:
            raise ValueError(str(exc)) from None
        return self

    # the flat names the rest of the code reads
    @property
    def hs(self) -> float:
        return self.waves.hs

    @property
    def tp(self) -> float:
        return self.waves.tp

    @property
    def gamma(self) -> float:
        return self.waves.gamma

    @property
    def weibull_k(self) -> float:
        return self.weibull.k

    @property
    def weibull_mean(self) -> float:
        return self.weibull.mean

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
                         edges=None if len(winds) > 1 else [max(winds[0] - 1.0, 0.0), winds[0] + 1.0],
                         **self.wind.case_options())

    def seed_table(self) -> list[list[int]]:
        """Seeds of every mean wind (as :func:`dlc16_set` derives them)."""
        lcs = self.to_set()
        return [[c.seed for c in lcs if c.mean_wind == w] for w in self.mean_winds]


# ----------------------------------------------------------------------------- fit options
_FIT_POSITIVE = ("dt", "smooth_hz", "bin_width", "horizon", "refine_dt", "schedule_tau")
_FIT_NON_NEGATIVE = ("transient", "margin", "min_duration", "eq_weight")
_FIT_AT_LEAST_ONE = ("max_windows", "max_nfev")
_LOCATED = re.compile(r"^([a-z_]+)((?:\[[^\]]*\])*)(: | )(.*)$", re.S)


@lru_cache(maxsize=1)
def _fit_adapter() -> TypeAdapter:
    return TypeAdapter(FitSpec)


def _fit_error(prefix: str, field: Optional[str], message: str) -> ValueError:
    path = prefix if not field else _join(prefix, field)
    return ValueError(f"{path}: {message}" if path else message)


def _fit_located(prefix: str, msg: str, known: Sequence[str]) -> ValueError:
    msg = msg.removeprefix("fit spec: ")
    m = _LOCATED.match(msg)
    if m and m.group(1) in known:
        return _fit_error(prefix, m.group(1) + m.group(2), m.group(4))
    return _fit_error(prefix, None, msg)


def parse_fit_options(options: Optional[Mapping[str, Any]], prefix: str = "fit") -> FitSpec:
    """The :class:`~dfsm_core.identify.FitSpec` of a mapping of its fields, checked as ``POST /v1/models`` does.

    Types are checked by pydantic against the dataclass's annotations, ranges and signal names
    here; nothing data-dependent (that is the fit's job).

    Raises
    ------
    ValueError
        The message starts with ``prefix`` and the field: ``fit.margn: unknown field ...``,
        ``fit.margin: Input should be a valid number ...``, ``fit.inputs: unknown signal ...``.
    """
    if options is None:
        options = {}
    if not isinstance(options, Mapping):
        raise _fit_error(prefix, None, f"must be a mapping of FitSpec fields; got {type(options).__name__}")
    known = [f.name for f in fields(FitSpec)]
    for name in options:
        if name not in known:
            raise _fit_error(prefix, str(name), f"unknown field; FitSpec fields are {', '.join(known)}")
    try:
        spec = _fit_adapter().validate_python(dict(options))
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        loc = ".".join(str(p) for p in err.get("loc", ()))
        msg = str(err.get("msg", "invalid value"))
        if loc:
            raise _fit_error(prefix, loc, msg) from None
        raise _fit_located(prefix, msg.removeprefix("Value error, "), known) from None
    except ValueError as exc:  # FitSpec.__post_init__ outside pydantic
        raise _fit_located(prefix, str(exc), known) from None
    for name in _FIT_POSITIVE:
        v = getattr(spec, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise _fit_error(prefix, name, f"must be a positive number; got {v!r}")
    for name in _FIT_NON_NEGATIVE:
        v = getattr(spec, name)
        if not (math.isfinite(v) and v >= 0):
            raise _fit_error(prefix, name, f"must be a number >= 0; got {v!r}")
    for name in _FIT_AT_LEAST_ONE:
        v = getattr(spec, name)
        if v < 1:
            raise _fit_error(prefix, name, f"must be an integer >= 1; got {v!r}")
    if spec.start_wind is not None and not math.isfinite(spec.start_wind):
        raise _fit_error(prefix, "start_wind", f"must be a finite number; got {spec.start_wind!r}")
    try:
        spec.structure()  # signal names, first-order states, lags, row regressors
    except ValueError as exc:
        raise _fit_located(prefix, str(exc), known) from None
    return spec


def _schema_of(cls: type, title: str) -> dict:
    s = TypeAdapter(cls).json_schema()
    s.pop("title", None)
    s.pop("required", None)  # every field has a default
    s["additionalProperties"] = False
    s["description"] = title
    return s


def _fit_options(v: Any, info: ValidationInfo) -> dict:
    d = _check_keys(v, [f.name for f in fields(FitSpec)])
    try:
        parse_fit_options(d, prefix="")
    except ValueError as exc:
        msg = str(exc)
        head, sep, rest = msg.partition(": ")
        if sep and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\[[^\]]*\])*", head):
            raise _At(head, rest) from None
        raise ValueError(msg) from None
    lim = _limits(info).max_evals
    for k in _FIT_AT_LEAST_ONE:
        if k in d and lim is not None and isinstance(d[k], (int, float)) and d[k] > lim:
            raise _At(k, f"{_g(d[k])} is above the limit of {lim} (server setting DFSM_SPEC_MAX_EVALS)")
    return d


FitOptions = Annotated[dict, BeforeValidator(_fit_options),
                       WithJsonSchema(_schema_of(FitSpec, "dfsm_core.identify.FitSpec fields (the fit options of "
                                                          "POST /v1/models)"))]


# ----------------------------------------------------------------------------- DFSM
def _at(v: Any) -> Union[str, dict]:
    if isinstance(v, str):
        if v != "x0":
            raise ValueError(f"must be 'x0' or a point {{name: value}}; got {v!r}")
        return v
    if isinstance(v, Mapping):
        out = {}
        for k, x in v.items():
            try:
                out[_str(k)] = _num(x)
            except ValueError as exc:
                raise _At(str(k), str(exc)) from None
        return out
    raise ValueError(f"must be 'x0' or a point {{name: value}}; got {_short(v)}")


#: Controller points of a study's DFSM training design besides ``dfsm.build.at`` (the
#: spec's ``dfsm.build.design_points``), see :func:`dfsm_core.studies.training_design`.
#: Measured on the real OpenFAST runs of the seven ROSCO-toolbox design points (seed 1, 14
#: and 16 m/s; fit on the nominal runs plus those of k other design points, all seven
#: replayed with the real ROSCO): mean |tower-base DEL error| 50 % / 67 % with k = 0 (2 runs
#: diverged), 26 % / 44 % with k = 2, 27 % / 47 % with k = 4: two points buy the gain.
DEFAULT_DESIGN_POINTS = 2


class DFSMBuildSpec(_Spec):
    """Which high-fidelity runs a DFSM is fitted on (default: the load cases at x0)."""

    at: Annotated[Union[Literal["x0"], dict[str, float]], BeforeValidator(_at)] = Field(
        "x0", description="'x0', or a point {name: value} of study variables (inside their bounds) "
                          "[the variables' units].")
    mean_winds: Optional[tuple[float, ...]] = _unit("m/s", "Mean winds of the training runs; default the load "
                                                           "cases'", default=None)
    seeds: Optional[Seeds] = Field(None, description="Seeds (int: the first n of each mean wind's, or a list); "
                                                     "default the load cases'.")
    duration: OptPosNum = _unit("s", "Length of the training runs; default the load cases'", default=None)
    transient: OptNonNegNum = _unit("s", "Transient of the training runs; default the load cases'", default=None)
    fit: FitOptions = Field(default_factory=dict, description="FitSpec fields (validated like POST /v1/models).")
    design_points: Optional[int] = Field(
        None, ge=0, le=16, strict=True,
        description="Controller points of the training design besides `at`, spread over the variables' box "
                    "(HF runs at each); default 2 for a build (DEFAULT_DESIGN_POINTS), 0 for a ccd update.")

    refit_from_hf: bool = Field(
        False, strict=True,
        description="fidelity multi, library runs (dfsm_core.studies.run_study): after each HF batch add its runs to "
                    "the DFSM's training set and refit (ridge pull towards the current model); the trust region "
                    "recomputes its correction at the centre for the new model. Off by default (not measured "
                    "to help yet); the service and dfsm run refuse it.")

    def n_design_points(self, update: bool = False) -> int:
        """The training design's size besides ``at`` (``None``: the default of a build / an update)."""
        if self.design_points is not None:
            return int(self.design_points)
        return 0 if update else DEFAULT_DESIGN_POINTS

    @field_validator("mean_winds", mode="before")
    @classmethod
    def _winds(cls, v: Any, info: ValidationInfo) -> Any:
        return None if v is None else _nums(_check_winds_length(v, info), positive=True)

    @field_validator("seeds", mode="before")
    @classmethod
    def _seed_limit(cls, v: Any, info: ValidationInfo) -> Any:
        return None if v is None else _seeds(_check_seed_list(v, info))

    @field_validator("duration")
    @classmethod
    def _duration_limit(cls, v: Optional[float], info: ValidationInfo) -> Optional[float]:
        return _check_duration(v, info)

    @model_validator(mode="after")
    def _count(self, info: ValidationInfo) -> "DFSMBuildSpec":
        if self.seeds is not None:
            n = len(self.mean_winds) if self.mean_winds is not None else 1
            _check_case_count(n, self.seeds, _limits(info), "seeds")
        return self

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

    def to_dict(self) -> dict:
        return self.model_dump(mode="json")


class DFSMUpdateSpec(DFSMBuildSpec):
    """The runs a ccd design's DFSM is updated on (from the nominal design's model)."""

    prior_weight: NonNegNum = _unit("-", "Ridge pull towards the nominal model", default=1e-2)


#: Largest row id (the database's 32-bit integer keys).
_MAX_ID = 2**31 - 1


class DFSMSpec(_Spec):
    """The low-fidelity model: a stored model (by id), a model file, or a build on HF runs."""

    model_id: Optional[int] = Field(
        None, ge=1, le=_MAX_ID,
        description="A done model of the team (POST /v1/models, or one a study fitted); the service only.")
    model: Optional[Path] = Field(None, description="A .dfsm.npz file (the local dfsm run, or a path under the "
                                                    "server's allowed folders).")
    build: Optional[DFSMBuildSpec] = Field(None, description="Fit on high-fidelity runs (default when no model is "
                                                             "given).")

    @field_validator("model_id", mode="before")
    @classmethod
    def _id(cls, v: Any) -> Any:
        if v is None:
            return v
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"must be an integer (the id of one of the team's models); got {_short(v)}")
        if not 1 <= v <= _MAX_ID:
            raise ValueError(f"must be an id from 1 to {_MAX_ID} (the id of one of the team's models); got {v}")
        return v

    @field_validator("model", mode="before")
    @classmethod
    def _model(cls, v: Any, info: ValidationInfo) -> Any:
        return None if v is None else _files(info).resolve(v, _ctx(info).get("base_dir"))

    @classmethod
    def _post(cls, d: dict, info: ValidationInfo) -> dict:
        if d.get("model_id") is not None and d.get("build") is not None:
            raise _At("model_id", "give model_id alone, not with build")
        if d.get("model") is not None and d.get("build") is not None:
            raise ValueError("give model or build, not both")
        return d

    @model_validator(mode="after")
    def _resolve(self, info: ValidationInfo) -> "DFSMSpec":
        files = _files(info)
        if self.model_id is not None:
            if files.lookup is not None:
                try:
                    self._set(model=Path(files.lookup("model", self.model_id, "dfsm.model_id")))
                except ValueError as exc:
                    raise _At("model_id", str(exc)) from None
            elif self.model is None:
                raise _At("model_id", "a stored model is named by id only in a study submitted to the service; "
                                      "give dfsm.model: PATH here")
            elif not files.unrestricted:
                raise _At("model", files.refusal(str(self.model)))
        if self.model is None and self.build is None:
            self._set(build=DFSMBuildSpec())
        return self


# ----------------------------------------------------------------------------- HF, controller
_HF_OPTION_BACKENDS = {"deck": ("openfast", "external"), "executable": ("openfast",),
                       "time_limit_s": ("openfast",), "version": ("openfast", "external"),
                       "initial_conditions": ("openfast",)}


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
    initial_conditions: Optional[Annotated[Literal["iea15"], _choice(("iea15",))]] = Field(
        None, description="iea15: ElastoDyn initial states near the IEA-15 UMaineSemi operating point of each mean "
                          "wind (openfast only; shortens the start-up transient).")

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
        from .hf.openfast_runner import _scan_deck, deck_fingerprint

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
            from .control.discon import read_discon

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


# ----------------------------------------------------------------------------- optimizer
_BUDGETS = {"max_evals": ("max_evals", "DFSM_SPEC_MAX_EVALS"), "max_hf": ("max_hf", "DFSM_SPEC_MAX_HF"),
            "max_iter": ("max_iter", "DFSM_SPEC_MAX_ITER"), "maxiter": ("max_iter", "DFSM_SPEC_MAX_ITER"),
            "lf_maxiter": ("max_iter", "DFSM_SPEC_MAX_ITER")}


def _budgets(d: Mapping, lim: SpecLimits) -> None:
    for k, (attr, setting) in _BUDGETS.items():
        v = d.get(k)
        limit = getattr(lim, attr)
        if limit is not None and isinstance(v, (int, float)) and not isinstance(v, bool) and v > limit:
            raise _At(k, f"{_g(v)} is above the limit of {limit} (server setting {setting})")


def _options(cls: type, info: ValidationInfo):
    def check(v: Any) -> dict:
        d = _check_keys(v, [f.name for f in fields(cls)])
        _budgets(d, _limits(info))
        try:
            cls.from_dict(d)
        except (DFSMError, TypeError) as exc:
            msg = str(exc)
            if msg.startswith("options."):
                fld, _, rest = msg[len("options."):].partition(" ")
                raise _At(fld, rest) from None
            raise ValueError(msg) from None
        return d
    return check


SingleOptions = Annotated[dict, WithJsonSchema(_schema_of(SingleFidelityOptions, "SingleFidelityOptions fields"))]
TrustRegionFields = Annotated[dict, WithJsonSchema(_schema_of(TrustRegionOptions, "TrustRegionOptions fields"))]


class SubproblemSpec(_Spec):
    """How the corrected-LF subproblem of a trust-region step is solved."""

    solver: Annotated[Literal["batched", "slsqp"], _choice(("batched", "slsqp"))] = Field(
        "batched", description="batched (few large LF batches) or slsqp (the engine's solver).")
    rounds: Optional[int] = Field(None, ge=1, description="batched: rounds of LF batches.")
    shrink: Optional[float] = Field(None, gt=0, lt=1, description="batched: box shrink per round, in (0, 1).")
    line_points: Optional[int] = Field(None, ge=1, description="batched: points per line search.")

    @field_validator("rounds", "line_points", mode="before")
    @classmethod
    def _count(cls, v: Any, info: ValidationInfo) -> Any:
        if v is None:
            return v
        i = _int(v, 1)
        lim = _limits(info)
        limit, setting = (lim.max_iter, "DFSM_SPEC_MAX_ITER") if info.field_name == "rounds" else \
            (lim.max_evals, "DFSM_SPEC_MAX_EVALS")
        _limit(i, limit, "", setting)
        return i

    @field_validator("shrink", mode="before")
    @classmethod
    def _shrink(cls, v: Any) -> Any:
        if v is None:
            return v
        sh = _num(v, positive=True)
        if sh >= 1:
            raise ValueError(f"must be < 1; got {sh:g}")
        return sh

    def to_dict(self) -> dict:
        return {"solver": self.solver, **{k: getattr(self, k) for k in ("rounds", "shrink", "line_points")
                                          if getattr(self, k) is not None}}


class OptimizerSpec(_Spec):
    """Driver options.

    ``method`` and ``single`` (:class:`SingleFidelityOptions` fields) for fidelity
    ``low``/``high``; for ``multi`` ``trust_region`` (:class:`TrustRegionOptions` fields of
    the first-order consistent trust region), ``max_hf`` (budget of distinct HF points, the
    same as ``trust_region.max_hf``; reaching it is ``converged: false``) and ``subproblem``.
    The former ``stages`` (a staged workaround) are refused with a message.
    """

    method: Annotated[Literal[SINGLE_METHODS], _choice(SINGLE_METHODS)] = Field(  # type: ignore[valid-type]
        "COBYQA", description="Single-fidelity method (fidelity low / high): " + ", ".join(SINGLE_METHODS) + ".")
    single: SingleOptions = Field(default_factory=dict, description="SingleFidelityOptions fields (low / high).")
    trust_region: TrustRegionFields = Field(default_factory=dict, description="TrustRegionOptions fields (multi).")
    max_hf: Optional[int] = Field(None, ge=1, description="Budget of distinct HF points (multi: reaching it is "
                                                          "converged false).")
    subproblem: SubproblemSpec = Field(default_factory=SubproblemSpec, description="Subproblem solver (multi).")

    @field_validator("single", mode="before")
    @classmethod
    def _single(cls, v: Any, info: ValidationInfo) -> dict:
        return _options(SingleFidelityOptions, info)(v)

    @field_validator("trust_region", mode="before")
    @classmethod
    def _tr(cls, v: Any, info: ValidationInfo) -> dict:
        return _options(TrustRegionOptions, info)(v)

    @field_validator("max_hf", mode="before")
    @classmethod
    def _max_hf(cls, v: Any, info: ValidationInfo) -> Any:
        if v is None:
            return v
        i = _int(v, 1)
        _limit(i, _limits(info).max_hf, "high-fidelity points", "DFSM_SPEC_MAX_HF")
        return i

    @field_validator("subproblem", mode="before")
    @classmethod
    def _sub(cls, v: Any) -> Any:
        return {} if v is None else v

    @classmethod
    def _pre(cls, d: Any, info: ValidationInfo) -> Any:
        if isinstance(d, Mapping) and "stages" in d:
            raise _At("stages", "was removed: the multi-fidelity trust region is one first-order consistent "
                                "method now; give its options in optimizer.trust_region")
        return d

    @model_validator(mode="after")
    def _one_budget(self) -> "OptimizerSpec":
        tr = self.trust_region.get("max_hf")
        if self.max_hf is not None and tr is not None and tr != self.max_hf:
            raise _At("max_hf", f"differs from optimizer.trust_region.max_hf ({tr}); give one")
        return self

    def single_options(self) -> SingleFidelityOptions:
        """:class:`SingleFidelityOptions` of this spec."""
        return SingleFidelityOptions.from_dict(self.single)

    def trust_region_options(self) -> TrustRegionOptions:
        """:class:`TrustRegionOptions` of this spec (``max_hf`` included)."""
        tr = dict(self.trust_region)
        if self.max_hf is not None:
            tr["max_hf"] = self.max_hf
        return TrustRegionOptions.from_dict(tr)

    def solver(self) -> Callable[..., Any]:
        """The subproblem solver."""
        sub = self.subproblem.to_dict()
        if sub.pop("solver", "batched") == "slsqp":
            return solve_subproblem
        return lambda s, f: solve_subproblem_batched(s, f, **sub)


# ----------------------------------------------------------------------------- ccd
class CCDSpec(_Spec):
    """Nested control co-design: plant designs, weights, normalization, DFSM update."""

    plant_variable: Text = Field("column_spacing", description="Reference plant parameter swept (a name of "
                                                               "dfsm_core.optimize.evaluators.PLANT_VARIABLE_NAMES).")
    designs: tuple[float, ...] = _unit("m", "Values of the plant variable, distinct (column_spacing in m)",
                                       default=(45.0, 51.75, 58.0))
    nominal: OptPosNum = _unit("m", "Design of dfsm.model / dfsm.build; default the middle one", default=None)
    weights: tuple[tuple[float, ...], ...] = Field(
        ((1.0, 0.0), (0.5, 0.5), (0.0, 1.0)),
        description="Weight vectors of the weighted-sum sweep, one weight per objective; default the three of "
                    "two objectives, or the unit vectors.")
    normalization: Annotated[Literal["reference", "anchors"], _choice(("reference", "anchors"))] = Field(
        "reference", description="reference (HF values at x0 of the nominal design) or anchors.")
    update: DFSMUpdateSpec = Field(default_factory=lambda: DFSMUpdateSpec(seeds=1),
                                   description="HF runs the other designs' DFSMs are updated on.")

    @field_validator("plant_variable")
    @classmethod
    def _pv(cls, pv: str) -> str:
        if pv not in PLANT_VARIABLE_NAMES:
            raise ValueError(f"unknown plant variable {pv!r}, e.g. 'column_spacing'")
        return pv

    @field_validator("designs", mode="before")
    @classmethod
    def _designs(cls, v: Any, info: ValidationInfo) -> tuple:
        lim = _limits(info).max_designs
        if lim is not None and isinstance(v, (list, tuple)) and len(v) > lim:
            raise ValueError(f"{len(v)} designs is above the limit of {lim} (server setting DFSM_SPEC_MAX_DESIGNS)")
        des = _nums(v, positive=True)
        if len(set(des)) != len(des):
            raise ValueError(f"must be distinct; got {list(des)}")
        return des

    @field_validator("weights", mode="before")
    @classmethod
    def _weights(cls, ws: Any, info: ValidationInfo) -> tuple:
        if not isinstance(ws, (list, tuple)) or not ws:
            raise ValueError("must be a non-empty list of weight vectors")
        lim = _limits(info).max_designs
        if lim is not None and len(ws) > 4 * lim:
            raise ValueError(f"{len(ws)} weight vectors is above the limit of {4 * lim} (4 x server setting "
                             "DFSM_SPEC_MAX_DESIGNS)")
        out = []
        for i, w in enumerate(ws):
            try:
                wv = _nums(w, nonneg=True)
            except _At as exc:
                raise _At(f"[{i}]{exc.sub}", exc.msg) from None
            except ValueError as exc:
                raise _At(f"[{i}]", str(exc)) from None
            if sum(wv) <= 0:
                raise _At(f"[{i}]", "at least one weight must be positive")
            out.append(wv)
        return tuple(out)

    @field_validator("update", mode="before")
    @classmethod
    def _update(cls, v: Any) -> Any:
        return DFSMUpdateSpec(seeds=1) if v is None else v

    @model_validator(mode="after")
    def _nominal(self) -> "CCDSpec":
        if self.nominal is not None and self.nominal not in self.designs:
            raise _At("nominal", f"{self.nominal:g} is not one of the designs {list(self.designs)}")
        return self

    @property
    def nominal_design(self) -> float:
        """The design the nominal DFSM belongs to (default: the middle design)."""
        if self.nominal is not None:
            return self.nominal
        return sorted(self.designs)[len(self.designs) // 2]


# ----------------------------------------------------------------------------- the study
_DEFAULT_VARIABLES = tuple(
    {"name": v.name, "lower": v.lower, "upper": v.upper, "x0": v.x0, "units": v.units} for v in CONTROLLER_VARIABLES)


class StudySpec(_Spec):
    """A validated study specification.

    Build with :meth:`from_dict` or :func:`load_study`; :meth:`to_dict` gives the normalized
    JSON form (defaults filled in; re-parses to an equal spec).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True, protected_namespaces=(),
                              title="StudySpec", json_schema_extra={
                                  "description": "A study: one controller optimization (kind controller) or one "
                                                 "nested control co-design sweep (kind ccd) at one fidelity."})

    name: Text = Field("study", json_schema_extra={"maxLength": 200},
                       description="Study name, at most 200 characters (default: the file's name, or 'study').")

    @field_validator("name")
    @classmethod
    def _name_length(cls, v: str) -> str:
        if len(v) > 200:
            raise ValueError(f"must be at most 200 characters; got {len(v)}")
        return v
    kind: Annotated[Literal[KINDS], _choice(KINDS)] = Field(  # type: ignore[valid-type]
        "controller", description="controller (one objective) or ccd (weighted-sum sweep over plant designs).")
    fidelity: Annotated[Literal[STUDY_FIDELITIES], _choice(STUDY_FIDELITIES)] = Field(  # type: ignore[valid-type]
        "multi", description="low (DFSM only), high (HF simulator only) or multi (multi-fidelity trust region).")
    variables: tuple[VariableSpec, ...] = Field(
        default_factory=lambda: tuple(VariableSpec(**v) for v in _DEFAULT_VARIABLES),
        json_schema_extra={"default": [dict(v) for v in _DEFAULT_VARIABLES]},
        description="Design variables (a list, or a mapping name -> {lower, upper, x0}); default the four "
                    "controller variables omega_pc, zeta_pc, Fl_Kp, ptfm_freq.")
    objectives: tuple[ObjectiveSpec, ...] = Field(
        (), json_schema_extra={"default": ["del_t"]},
        description="Objectives (names or {name, sense, scale}); default [del_t] (controller) or "
                    "[del_t, gen_speed_std] (ccd).")
    constraints: tuple[ConstraintSpec, ...] = Field(
        default_factory=lambda: (ConstraintSpec(name="overspeed_ratio", upper=1.25),),
        json_schema_extra={"default": [{"name": "overspeed_ratio", "upper": 1.25}]},
        description="Bounds on metrics; default overspeed_ratio <= 1.25 (null or []: none).")
    load_cases: LoadCaseSpec = Field(default_factory=LoadCaseSpec, description="Load cases.")
    hf: HFSpec = Field(default_factory=HFSpec, description="High-fidelity backend.")
    controller: ControllerSpec = Field(default_factory=ControllerSpec, description="Controller.")
    dfsm: DFSMSpec = Field(default_factory=lambda: DFSMSpec(build=DFSMBuildSpec()),
                           description="The low-fidelity model (fidelity low / multi).")
    optimizer: OptimizerSpec = Field(default_factory=OptimizerSpec, description="Driver options.")
    ccd: Optional[CCDSpec] = Field(None, description="Control co-design sweep (kind ccd only).")

    _base_dir: Optional[Path] = PrivateAttr(None)

    # ------------------------------------------------------------------ validation
    @classmethod
    def _post(cls, d: dict, info: ValidationInfo) -> dict:
        kind = d.get("kind", "controller")
        raw_vars = d.get("variables")
        if raw_vars is not None:
            if isinstance(raw_vars, Mapping):
                raw_vars = [dict(v, name=k) if isinstance(v, Mapping) else v for k, v in raw_vars.items()]
            if not isinstance(raw_vars, (list, tuple)) or not raw_vars:
                raise _At("variables", "must be a non-empty list of {name, lower, upper, x0}")
            lim = _limits(info).max_variables
            if lim is not None and len(raw_vars) > lim:
                raise _At("variables", f"{len(raw_vars)} design variables is above the limit of {lim} "
                                       "(server setting DFSM_SPEC_MAX_VARIABLES)")
            d["variables"] = list(raw_vars)
        else:
            d.pop("variables", None)
        raw_obj = d.get("objectives", ["del_t"] if kind != "ccd" else ["del_t", "gen_speed_std"])
        if isinstance(raw_obj, (str, Mapping)):
            raw_obj = [raw_obj]
        if not isinstance(raw_obj, (list, tuple)) or not raw_obj:
            raise _At("objectives", "must be a non-empty list")
        d["objectives"] = list(raw_obj)
        if "constraints" in d:
            raw_con = d["constraints"]
            if raw_con is None:
                raw_con = []
            if not isinstance(raw_con, (list, tuple)):
                raise _At("constraints", "must be a list")
            d["constraints"] = list(raw_con)
        for k in ("load_cases", "hf", "controller", "optimizer"):
            if k in d and d[k] is None:
                d.pop(k)
        if d.get("dfsm") is None:
            d.pop("dfsm", None)
        return d

    @model_validator(mode="after")
    def _consistent(self, info: ValidationInfo) -> "StudySpec":
        kind, fidelity, backend = self.kind, self.fidelity, self.hf.backend
        seen: dict[str, VariableSpec] = {}
        for i, v in enumerate(self.variables):
            if v.name in seen:
                raise _At(f"variables[{i}].name", f"variable {v.name!r} appears more than once")
            seen[v.name] = v
            if v.name in PLANT_VARIABLE_NAMES:
                if kind == "ccd":
                    raise _At(f"variables[{i}].name", f"plant variable {v.name!r}: in a ccd study the plant "
                                                      "designs are listed in ccd.designs")
                if fidelity != "high":
                    raise _At(f"variables[{i}].name", f"plant variable {v.name!r} needs fidelity 'high' (a DFSM "
                                                      "describes one plant); use kind 'ccd' for plant designs")
        names = [o.name for o in self.objectives]
        if len(set(names)) != len(names):
            raise _At("objectives", f"objective names must be distinct; got {names}")
        if kind == "controller" and len(self.objectives) != 1:
            raise _At("objectives", f"a controller study needs exactly 1 objective; got {len(self.objectives)} "
                                    "(use kind 'ccd' for a weighted-sum sweep)")
        if kind == "ccd" and len(self.objectives) < 2:
            raise _At("objectives", f"a ccd study needs at least 2 objectives; got {len(self.objectives)}")
        if backend != "reference":
            if kind == "ccd":
                raise _At("hf.backend", f"a ccd study needs backend 'reference' (its plant designs are parameters "
                                        f"of the reference plant); got {backend!r}")
            for i, v in enumerate(self.variables):
                if v.name in PLANT_VARIABLE_NAMES:
                    raise _At(f"variables[{i}].name", f"plant variable {v.name!r} needs hf.backend 'reference' "
                                                      f"(the OpenFAST deck is the plant); got {backend!r}")
        build = self.dfsm.build
        if build is not None and isinstance(build.at, dict):
            for k, val in build.at.items():
                if k not in seen:
                    raise _At(f"dfsm.build.at.{k}", f"not a variable of the study; variables are {sorted(seen)}")
                v = seen[k]
                if not v.lower <= val <= v.upper:
                    raise _At(f"dfsm.build.at.{k}", f"{val:g} is outside the bounds [{v.lower:g}, {v.upper:g}] "
                                                    f"(variable {k!r})")
        if kind == "ccd":
            ccd = self.ccd if self.ccd is not None else CCDSpec()
            n = len(self.objectives)
            if "weights" in ccd.model_fields_set:
                for i, w in enumerate(ccd.weights):
                    if len(w) != n:
                        raise _At(f"ccd.weights[{i}]", f"needs {n} weights (one per objective); got {len(w)}")
            elif n != 2:
                ccd = ccd.model_copy(update={"weights": tuple(tuple(float(i == j) for j in range(n))
                                                              for i in range(n))})
            if ccd.plant_variable in self.hf.plant:
                raise _At("hf.plant", f"{ccd.plant_variable!r} is the ccd design variable; list it in ccd.designs")
            self._set(ccd=ccd)
        elif self.ccd is not None:
            raise _At("ccd", "only allowed with kind 'ccd'")
        base = _ctx(info).get("base_dir")
        self.__pydantic_private__["_base_dir"] = None if base is None else Path(base)
        return self

    @classmethod
    def from_dict(cls, d: Any, base_dir: str | Path | None = None, *, files: Optional[FileAccess] = None,
                  limits: Optional[SpecLimits] = None) -> "StudySpec":
        """Parse and validate a study dictionary (e.g. from YAML or JSON).

        Parameters
        ----------
        d : dict
        base_dir : path, optional
            Folder relative file paths are resolved against (local access only).
        files : FileAccess, optional
            How file fields resolve (default: any path this process can read).
        limits : SpecLimits, optional
            Bounds on the work (default: none).

        Raises
        ------
        StudySpecError
            The message starts with the path of the offending field.
        """
        if isinstance(d, StudySpec):
            d = d.to_dict()
        ctx = {"base_dir": None if base_dir is None else Path(base_dir), "files": files, "limits": limits}
        try:
            return cls.model_validate(d, context=ctx)
        except ValidationError as exc:
            raise _spec_error(exc) from None
        except RecursionError:
            raise StudySpecError("spec: nested too deeply") from None

    # ------------------------------------------------------------------ views
    def to_dict(self) -> dict:
        """JSON-ready normalized specification (re-parses to an equal spec)."""
        out = self.model_dump(mode="json", exclude={"ccd", "hf", "dfsm", "optimizer"})
        out["constraints"] = [{k: v for k, v in c.items() if v is not None} for c in out["constraints"]]
        out["hf"] = {"backend": self.hf.backend, "plant": dict(self.hf.plant), **self.hf.options}
        if self.dfsm.model is not None:
            out["dfsm"] = {"model": str(self.dfsm.model)}
            if self.dfsm.model_id is not None:
                out["dfsm"]["model_id"] = self.dfsm.model_id
        else:
            out["dfsm"] = {"build": self.dfsm.build.to_dict() if self.dfsm.build is not None else None}
        opt = self.optimizer
        out["optimizer"] = {"method": opt.method, "single": dict(opt.single), "trust_region": dict(opt.trust_region),
                            "max_hf": opt.max_hf, "subproblem": opt.subproblem.to_dict()}
        if self.ccd is not None:
            out["ccd"] = self.ccd.model_dump(mode="json")
        return json.loads(json.dumps(out))

    def replace(self, **changes: Any) -> "StudySpec":
        """A copy with some fields changed (``fidelity="high"``, ``dfsm=DFSMSpec(...)``); not re-validated."""
        return self.model_copy(update=changes)

    @property
    def base_dir(self) -> Optional[Path]:
        """Folder relative paths were resolved against."""
        return self._base_dir

    # the flat names the rest of the code reads
    @property
    def hf_backend(self) -> str:
        return self.hf.backend

    @property
    def plant(self) -> dict:
        return dict(self.hf.plant)

    @property
    def hf_options(self) -> dict:
        return self.hf.options

    @property
    def template(self) -> Optional[Path]:
        return self.controller.template

    @property
    def controller_dt(self) -> Optional[float]:
        return self.controller.dt

    @property
    def low_controller(self) -> str:
        return self.controller.low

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


def public_spec(stored: Mapping[str, Any]) -> dict:
    """A stored (normalized) spec as shown to its team: ids, not server paths.

    ``dfsm.model`` of a model named by id (``dfsm.model_id``) is the server's business and is
    left out."""
    out = dict(stored)
    d = out.get("dfsm")
    if isinstance(d, Mapping) and d.get("model_id") is not None:
        out["dfsm"] = {"model_id": d["model_id"]}
    return out


def load_study(path: str | Path, *, files: Optional[FileAccess] = None,
               limits: Optional[SpecLimits] = None) -> StudySpec:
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
        spec = StudySpec.from_dict(d, base_dir=p.parent, files=files, limits=limits)
    except StudySpecError as exc:
        raise StudySpecError(f"{p}: {exc}") from None
    if not isinstance(d, Mapping) or "name" not in d:
        spec = spec.replace(name=p.stem)
    return spec


# ----------------------------------------------------------------------------- schema and reference
def _inline(schema: Any, defs: Mapping[str, Any]) -> Any:
    if isinstance(schema, dict):
        if "$ref" in schema and len(schema) == 1:
            return _inline(defs[schema["$ref"].rsplit("/", 1)[-1]], defs)
        if "$ref" in schema:
            rest = {k: _inline(v, defs) for k, v in schema.items() if k != "$ref"}
            return {**_inline(defs[schema["$ref"].rsplit("/", 1)[-1]], defs), **rest}
        return {k: _inline(v, defs) for k, v in schema.items() if k != "$defs"}
    if isinstance(schema, list):
        return [_inline(v, defs) for v in schema]
    return schema


def study_json_schema(*, inline: bool = False) -> dict:
    """The JSON Schema of a study specification (``inline``: without ``$defs``/``$ref``)."""
    s = StudySpec.model_json_schema(mode="validation")
    return _inline(s, s.get("$defs", {})) if inline else s


def _type_name(prop: Mapping[str, Any]) -> str:
    if "enum" in prop:
        return " \\| ".join(json.dumps(v) for v in prop["enum"])
    if "const" in prop:
        return json.dumps(prop["const"])
    if "anyOf" in prop:
        names = [_type_name(p) for p in prop["anyOf"] if p.get("type") != "null"]
        return " \\| ".join(dict.fromkeys(names))
    t = prop.get("type")
    if t == "array":
        if "prefixItems" in prop:
            return "list"
        items = prop.get("items") or {}
        return f"list of {_type_name(items)}" if items else "list"
    if t == "object":
        return "mapping"
    return {"number": "number", "integer": "integer", "string": "string", "boolean": "boolean"}.get(t, str(t or "any"))


def _default_text(v: Any) -> str:
    if v is None:
        return "null"
    return json.dumps(v).replace("|", "\\|")


def spec_reference_markdown() -> str:
    """The README's study-spec reference: every field with its type, unit, default and meaning,
    generated from :class:`StudySpec` (``dfsm spec reference`` prints it)."""
    s = study_json_schema(inline=True)
    rows: list[tuple[str, str, str, str, str]] = []

    def walk(node: Mapping[str, Any], prefix: str) -> None:
        for name, prop in (node.get("properties") or {}).items():
            path = f"{prefix}{name}"
            target = prop
            if "anyOf" in prop:
                objs = [p for p in prop["anyOf"] if p.get("type") == "object" and p.get("properties")]
                target = objs[0] if objs else prop
            items = prop.get("items") if prop.get("type") == "array" else None
            unit = prop.get("unit") or (target.get("unit") if isinstance(target, dict) else None) or ""
            desc = (prop.get("description") or target.get("description") or "")
            if unit and desc.endswith(f" [{unit}]"):
                desc = desc[: -len(unit) - 3] + "."
            desc = desc.replace("|", "\\|")
            default = _default_text(prop["default"]) if "default" in prop else ("required" if name in (
                node.get("required") or ()) else "")
            if target.get("type") == "object" and target.get("properties") and not target.get("additionalProperties",
                                                                                               False) is True:
                sub_default = "" if "default" not in prop or isinstance(prop.get("default"), dict) else default
                rows.append((path, "mapping", unit, sub_default, desc))
                walk(target, path + ".")
            elif isinstance(items, dict) and items.get("type") == "object" and items.get("properties"):
                rows.append((path, "list of mappings", unit, default if len(default) < 60 else "see text", desc))
                walk(items, path + "[].")
            else:
                rows.append((path, _type_name(prop), unit, default, desc))

    walk(s, "")
    lines = ["| field | type | unit | default | meaning |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| `{p}` | {t} | {u} | {('`' + d + '`') if d and d != 'required' else d} | {m} |"
              for p, t, u, d, m in rows]
    return "\n".join(lines) + "\n"
