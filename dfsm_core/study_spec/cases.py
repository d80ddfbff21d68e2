"""Load cases and the DFSM (a stored model, a file, or the HF runs it is fitted on)."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal, Mapping, Optional, Sequence, Union

from pydantic import BeforeValidator, Field, ValidationInfo, field_validator, model_validator

from .._validation import DFSMError
from ..loadcases import LoadCaseSet, dlc16_set
from ._base import NonNegNum, OptNonNegNum, OptPosNum, PosNum, Seeds, _At, _Spec, _choice, _ctx, _files, _limit, _limits, _num, _nums, _seeds, _short, _str, _unit
from .access import SpecLimits
from .fit import FitOptions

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
                         edges=None if len(winds) > 1 else [max(winds[0] - 1.0, 0.0), winds[0] + 1.0])

    def seed_table(self) -> list[list[int]]:
        """Seeds of every mean wind (as :func:`dlc16_set` derives them)."""
        lcs = self.to_set()
        return [[c.seed for c in lcs if c.mean_wind == w] for w in self.mean_winds]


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


class DFSMSpec(_Spec):
    """The low-fidelity model: a stored model (by id), a model file, or a build on HF runs."""

    model_id: Optional[int] = Field(None, ge=1, description="A done model of the team (POST /v1/models, or one a "
                                                            "study fitted); the service only.")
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
        if v < 1:
            raise ValueError(f"must be >= 1 (the id of one of the team's models); got {v}")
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
