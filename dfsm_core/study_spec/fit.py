"""Fit options (``dfsm.build.fit``, ``ccd.update.fit``, ``fit`` of ``POST /v1/models``): one check."""
from __future__ import annotations

import math
import re
from dataclasses import fields
from functools import lru_cache
from typing import Annotated, Any, Mapping, Optional, Sequence

from pydantic import BeforeValidator, TypeAdapter, ValidationError, ValidationInfo, WithJsonSchema

from ..identify import FitSpec
from ._base import _At, _check_keys, _g, _join, _limits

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
