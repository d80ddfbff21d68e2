"""Design variables, objectives and constraints."""
from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal, Optional

from pydantic import Field, ValidationInfo, field_validator, model_validator

from ..optimize.evaluators import CONTROLLER_VARIABLE_NAMES, METRIC_NAMES, PLANT_VARIABLE_NAMES
from ._base import Num, OptPosNum, Text, _At, _Spec, _choice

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
