"""Driver options and the control co-design sweep."""
from __future__ import annotations

from dataclasses import fields
from typing import Annotated, Any, Callable, Literal, Mapping, Optional

from pydantic import Field, ValidationInfo, WithJsonSchema, field_validator, model_validator

from .._validation import DFSMError
from ..optimize.drivers import SINGLE_METHODS, SingleFidelityOptions
from ..optimize.evaluators import PLANT_VARIABLE_NAMES, solve_subproblem_batched
from ..optimize.trust_region import TrustRegionOptions, solve_subproblem
from ._base import OptPosNum, Text, _At, _Spec, _check_keys, _choice, _g, _int, _limit, _limits, _num, _nums, _unit
from .access import SpecLimits
from .cases import DFSMUpdateSpec
from .fit import _schema_of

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
    ``low``/``high``; for ``multi`` either ``trust_region`` (one :class:`TrustRegionOptions`
    dict) or ``stages`` (a list of them, run by
    :func:`~dfsm_core.studies.run_multifidelity_stages`), ``max_hf`` (budget of distinct HF
    points over the stages) and ``subproblem``.
    """

    method: Annotated[Literal[SINGLE_METHODS], _choice(SINGLE_METHODS)] = Field(  # type: ignore[valid-type]
        "COBYQA", description="Single-fidelity method (fidelity low / high): " + ", ".join(SINGLE_METHODS) + ".")
    single: SingleOptions = Field(default_factory=dict, description="SingleFidelityOptions fields (low / high).")
    trust_region: TrustRegionFields = Field(default_factory=dict, description="TrustRegionOptions fields (multi, "
                                                                              "one stage).")
    stages: tuple[TrustRegionFields, ...] = Field((), description="TrustRegionOptions of each stage (multi), each "
                                                                  "from the previous stage's best point.")
    max_hf: Optional[int] = Field(None, ge=1, description="Budget of distinct HF points over the stages.")
    subproblem: SubproblemSpec = Field(default_factory=SubproblemSpec, description="Subproblem solver (multi).")

    @field_validator("single", mode="before")
    @classmethod
    def _single(cls, v: Any, info: ValidationInfo) -> dict:
        return _options(SingleFidelityOptions, info)(v)

    @field_validator("trust_region", mode="before")
    @classmethod
    def _tr(cls, v: Any, info: ValidationInfo) -> dict:
        return _options(TrustRegionOptions, info)(v)

    @field_validator("stages", mode="before")
    @classmethod
    def _stages(cls, v: Any, info: ValidationInfo) -> tuple:
        if v is None:
            return ()
        if not isinstance(v, (list, tuple)):
            raise ValueError("must be a list of trust-region option mappings")
        lim = _limits(info).max_stages
        if lim is not None and len(v) > lim:
            raise ValueError(f"{len(v)} stages is above the limit of {lim} (server setting DFSM_SPEC_MAX_STAGES)")
        check = _options(TrustRegionOptions, info)
        out = []
        for i, st in enumerate(v):
            try:
                out.append(check(st))
            except _At as exc:
                raise _At(f"[{i}].{exc.sub}", exc.msg) from None
            except ValueError as exc:
                raise _At(f"[{i}]", str(exc)) from None
        return tuple(out)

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

    @model_validator(mode="after")
    def _one_of(self) -> "OptimizerSpec":
        if self.stages and self.trust_region:
            raise _At("stages", "give trust_region or stages, not both")
        return self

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
