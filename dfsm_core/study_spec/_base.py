"""Errors, value types and the base model of every spec part (messages that name the field)."""
from __future__ import annotations

import math
import numpy as np
from typing import Annotated, Any, ClassVar, Mapping, Optional, Sequence, Union

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, ValidationInfo, model_validator

from .._validation import DFSMError
from .access import FileAccess, SpecLimits

#: Study kinds.
KINDS: tuple[str, ...] = ("controller", "ccd")
#: Study fidelities.
STUDY_FIDELITIES: tuple[str, ...] = ("low", "high", "multi")
#: The spec fields that name a file (all resolved by one :class:`~dfsm_core.study_spec.FileAccess`).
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


def _short(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 80 else r[:60] + f"... ({type(v).__name__} of {len(r)} characters)"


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
