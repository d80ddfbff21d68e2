"""Optimization problem definition: variables, objectives, constraints, evaluator protocol.

Everything the optimizers of :mod:`dfsm_core.optimize` share lives here:

- :class:`Variable`, :class:`Objective`, :class:`Constraint` and :class:`Problem`, with
  JSON round trip (``to_dict`` / ``from_dict``) and scaling of the variables to the unit
  box ``[0, 1]^n`` (the optimizers only ever see scaled variables);
- the evaluator protocol (:class:`Evaluator`, :class:`EvalResult`): an evaluator takes a
  batch of points (``dict`` name -> value, physical units) and a fidelity (``"low"`` or
  ``"high"``) and returns one :class:`EvalResult` per point with named metrics;
- the result types :class:`OptimizeResult` and :class:`IterationRecord` returned by every
  driver, shaped like :class:`scipy.optimize.OptimizeResult`;
- :func:`controller_problem`, the blade-pitch / floating-feedback controller problem of the
  paper (Sundarrajan & Herber, "Controller Optimization Study").

Scaled quantities
-----------------
Variable ``x_i`` in ``[lower_i, upper_i]`` maps to ``u_i = (x_i - lower_i) / (upper_i -
lower_i)`` in ``[0, 1]``. The scaled objective is ``f = sign * value / scale`` with ``sign =
+1`` for ``"min"`` and ``-1`` for ``"max"`` (optimizers always minimize). A constraint with
an upper bound ``b`` gives the scaled component ``g = (value - b) / scale <= 0``; a lower
bound ``a`` gives ``g = (a - value) / scale <= 0``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from .._validation import DFSMError

__all__ = [
    "ProblemError",
    "EvaluationError",
    "OptimizeWarning",
    "FIDELITIES",
    "Variable",
    "Objective",
    "Constraint",
    "Problem",
    "EvalResult",
    "Evaluator",
    "FunctionEvaluator",
    "IterationRecord",
    "OptimizeResult",
    "DEFAULT_CONSTRAINTS",
    "CONTROLLER_VARIABLES",
    "controller_problem",
]

#: Fidelity names understood by every evaluator.
FIDELITIES: tuple[str, ...] = ("low", "high")


class ProblemError(DFSMError):
    """An optimization problem, option or point is invalid; the message names the field."""


class EvaluationError(DFSMError):
    """An evaluator returned something unusable (wrong count, missing metric)."""


class OptimizeWarning(UserWarning):
    """An optimizer stopped without converging or without a feasible point."""


# ----------------------------------------------------------------------------- helpers
def _finite(value: Any, field_name: str) -> float:
    """Return ``value`` as a finite float or raise :class:`ProblemError` naming the field."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ProblemError(f"{field_name} must be a number; got {value!r}") from None
    if not math.isfinite(out):
        raise ProblemError(f"{field_name} must be finite; got {value!r}")
    return out


def _check_name(name: Any, field_name: str) -> str:
    if not isinstance(name, str) or not name.strip():
        raise ProblemError(f"{field_name} must be a non-empty string; got {name!r}")
    return name


def _check_keys(d: Mapping, allowed: Iterable[str], what: str) -> None:
    if not isinstance(d, Mapping):
        raise ProblemError(f"{what} must be a mapping; got {type(d).__name__}")
    unknown = sorted(set(d) - set(allowed))
    if unknown:
        raise ProblemError(
            f"{what}: unknown field{'s' if len(unknown) > 1 else ''} "
            + ", ".join(repr(u) for u in unknown)
            + f"; expected some of {sorted(allowed)}"
        )


def _encode_float(v: float) -> float | None:
    """JSON-safe float: non-finite values become ``None``."""
    v = float(v)
    return v if math.isfinite(v) else None


def _decode_float(v: Any) -> float:
    return float("nan") if v is None else float(v)


# ----------------------------------------------------------------------------- variables
@dataclass(frozen=True)
class Variable:
    """One design variable with finite bounds.

    Parameters
    ----------
    name : str
        Name used in points (``dict`` name -> value) and in results.
    lower, upper : float
        Bounds in physical units, ``lower < upper``.
    initial : float, optional
        Initial value (physical units) inside the bounds; default the midpoint.
    units : str
        Unit label, informative only.
    """

    name: str
    lower: float
    upper: float
    initial: float | None = None
    units: str = ""

    def __post_init__(self) -> None:
        _check_name(self.name, "variable name")
        where = f"variable {self.name!r}"
        lo = _finite(self.lower, f"{where}: lower")
        hi = _finite(self.upper, f"{where}: upper")
        if not lo < hi:
            raise ProblemError(f"{where}: lower bound {lo:g} must be below upper bound {hi:g}")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        if self.initial is not None:
            x0 = _finite(self.initial, f"{where}: initial")
            if not lo <= x0 <= hi:
                raise ProblemError(f"{where}: initial {x0:g} is outside the bounds [{lo:g}, {hi:g}]")
            object.__setattr__(self, "initial", x0)

    @property
    def x0(self) -> float:
        """Initial value (the midpoint when ``initial`` is not given)."""
        return self.initial if self.initial is not None else 0.5 * (self.lower + self.upper)

    @property
    def span(self) -> float:
        """``upper - lower``."""
        return self.upper - self.lower

    def to_dict(self) -> dict:
        """JSON-ready description."""
        return {"name": self.name, "lower": self.lower, "upper": self.upper,
                "initial": self.initial, "units": self.units}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Variable":
        """Inverse of :meth:`to_dict`; unknown fields raise :class:`ProblemError`."""
        _check_keys(d, ("name", "lower", "upper", "initial", "units"), "variable")
        for key in ("name", "lower", "upper"):
            if key not in d:
                raise ProblemError(f"variable: missing field {key!r}")
        return cls(**dict(d))


# ----------------------------------------------------------------------------- objectives
@dataclass(frozen=True)
class Objective:
    """An objective: one named metric, or a weighted sum of named metrics.

    Parameters
    ----------
    name : str
        Name of the objective; the metric read when ``weights`` is not given.
    sense : {"min", "max"}
        Minimize or maximize.
    scale : float or None
        Positive scale of the objective; the optimizers see ``sign * value / scale``.
        ``None`` means automatic: the magnitude of the objective at the initial point
        (resolved by the drivers through :meth:`Problem.with_scales`).
    weights : dict of str to float, optional
        ``value = sum(weights[m] * metrics[m]) + offset`` instead of ``metrics[name]``.
    offset : float
        Constant added to the value.
    """

    name: str
    sense: str = "min"
    scale: float | None = None
    weights: Mapping[str, float] | None = None
    offset: float = 0.0

    def __post_init__(self) -> None:
        _check_name(self.name, "objective name")
        where = f"objective {self.name!r}"
        if self.sense not in ("min", "max"):
            raise ProblemError(f"{where}: sense must be 'min' or 'max'; got {self.sense!r}")
        if self.scale is not None:
            s = _finite(self.scale, f"{where}: scale")
            if s <= 0:
                raise ProblemError(f"{where}: scale must be positive; got {s:g}")
            object.__setattr__(self, "scale", s)
        if self.weights is not None:
            if not isinstance(self.weights, Mapping) or not self.weights:
                raise ProblemError(f"{where}: weights must be a non-empty mapping metric -> weight")
            w = {_check_name(k, f"{where}: weight key"): _finite(v, f"{where}: weights[{k!r}]")
                 for k, v in self.weights.items()}
            object.__setattr__(self, "weights", w)
        object.__setattr__(self, "offset", _finite(self.offset, f"{where}: offset"))

    @property
    def sign(self) -> float:
        """``+1`` for minimization, ``-1`` for maximization."""
        return 1.0 if self.sense == "min" else -1.0

    @property
    def metric_names(self) -> tuple[str, ...]:
        """Metrics this objective reads."""
        return tuple(self.weights) if self.weights is not None else (self.name,)

    def value(self, metrics: Mapping[str, float]) -> float:
        """Objective value in user units (before sign and scale); NaN if a metric is NaN."""
        if self.weights is None:
            return float(metrics[self.name]) + self.offset
        return float(sum(w * float(metrics[m]) for m, w in self.weights.items())) + self.offset

    def to_dict(self) -> dict:
        """JSON-ready description."""
        return {"name": self.name, "sense": self.sense, "scale": self.scale,
                "weights": dict(self.weights) if self.weights is not None else None,
                "offset": self.offset}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Objective":
        """Inverse of :meth:`to_dict`; unknown fields raise :class:`ProblemError`."""
        _check_keys(d, ("name", "sense", "scale", "weights", "offset"), "objective")
        if "name" not in d:
            raise ProblemError("objective: missing field 'name'")
        return cls(**dict(d))


@dataclass(frozen=True)
class Constraint:
    """A bound on a named metric: ``lower <= metrics[name] <= upper``.

    Parameters
    ----------
    name : str
        Metric name.
    upper, lower : float, optional
        Bounds; at least one is required, ``lower <= upper`` when both are given.
    scale : float, optional
        Positive scale of the violation; default ``|bound|`` (1 when the bound is 0).
    """

    name: str
    upper: float | None = None
    lower: float | None = None
    scale: float | None = None

    def __post_init__(self) -> None:
        _check_name(self.name, "constraint name")
        where = f"constraint {self.name!r}"
        if self.upper is None and self.lower is None:
            raise ProblemError(f"{where}: give an upper or a lower bound (or both)")
        if self.upper is not None:
            object.__setattr__(self, "upper", _finite(self.upper, f"{where}: upper"))
        if self.lower is not None:
            object.__setattr__(self, "lower", _finite(self.lower, f"{where}: lower"))
        if self.upper is not None and self.lower is not None and self.lower > self.upper:
            raise ProblemError(f"{where}: lower bound {self.lower:g} is above upper bound {self.upper:g}")
        if self.scale is None:
            ref = self.upper if self.upper is not None else self.lower
            object.__setattr__(self, "scale", abs(ref) if ref != 0 else 1.0)
        else:
            s = _finite(self.scale, f"{where}: scale")
            if s <= 0:
                raise ProblemError(f"{where}: scale must be positive; got {s:g}")
            object.__setattr__(self, "scale", s)

    @property
    def labels(self) -> tuple[str, ...]:
        """One label per scaled component (``"name<=b"``, ``"name>=a"``)."""
        out = []
        if self.upper is not None:
            out.append(f"{self.name}<={self.upper:g}")
        if self.lower is not None:
            out.append(f"{self.name}>={self.lower:g}")
        return tuple(out)

    def scaled(self, value: float) -> list[float]:
        """Scaled components (``<= 0`` is feasible) for the metric ``value``."""
        out = []
        if self.upper is not None:
            out.append((value - self.upper) / self.scale)
        if self.lower is not None:
            out.append((self.lower - value) / self.scale)
        return out

    def to_dict(self) -> dict:
        """JSON-ready description."""
        return {"name": self.name, "upper": self.upper, "lower": self.lower, "scale": self.scale}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Constraint":
        """Inverse of :meth:`to_dict`; unknown fields raise :class:`ProblemError`."""
        _check_keys(d, ("name", "upper", "lower", "scale"), "constraint")
        if "name" not in d:
            raise ProblemError("constraint: missing field 'name'")
        return cls(**dict(d))


#: The paper's rotor-overspeed constraint ``omega_g <= 1.25 omega_g,rated``.
DEFAULT_CONSTRAINTS: tuple[Constraint, ...] = (Constraint("overspeed_ratio", upper=1.25),)


# ----------------------------------------------------------------------------- evaluation
@dataclass
class EvalResult:
    """Outcome of evaluating one point at one fidelity.

    Parameters
    ----------
    metrics : dict of str to float
        Named scalar metrics (objective and constraint inputs, and any extra ones). A NaN
        metric marks the evaluation as failed.
    cases : list of dict
        Per-load-case detail (free-form, JSON-ready), e.g. ``{"case": "w12_s3", "DEL": ...}``.
    reason : str, optional
        Why the evaluation failed (unstable simulation, crash...). Setting it marks the
        evaluation as failed even when the metrics are finite.
    """

    metrics: dict[str, float]
    cases: list[dict] = field(default_factory=list)
    reason: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.metrics, Mapping):
            raise EvaluationError(f"EvalResult.metrics must be a mapping; got {type(self.metrics).__name__}")
        self.metrics = {str(k): float(v) if v is not None else float("nan") for k, v in self.metrics.items()}

    @property
    def failed(self) -> bool:
        """True when a reason is set or any metric is NaN/inf."""
        return self.reason is not None or any(not math.isfinite(v) for v in self.metrics.values())

    def failure_reason(self, names: Iterable[str] | None = None) -> str | None:
        """Reason of failure considering only ``names`` (all metrics when ``None``)."""
        if self.reason is not None:
            return self.reason
        keys = self.metrics if names is None else names
        for k in keys:
            v = self.metrics.get(k, float("nan"))
            if not math.isfinite(v):
                return f"metric {k!r} is not finite ({v!r})"
        return None

    def to_dict(self) -> dict:
        """JSON-ready form (non-finite metrics become ``None``)."""
        return {"metrics": {k: _encode_float(v) for k, v in self.metrics.items()},
                "cases": list(self.cases), "reason": self.reason}

    @classmethod
    def from_dict(cls, d: Mapping) -> "EvalResult":
        """Inverse of :meth:`to_dict`."""
        _check_keys(d, ("metrics", "cases", "reason"), "evaluation result")
        return cls(metrics={k: _decode_float(v) for k, v in d.get("metrics", {}).items()},
                   cases=list(d.get("cases", [])), reason=d.get("reason"))

    @classmethod
    def coerce(cls, value: Any, index: int = 0) -> "EvalResult":
        """Accept an :class:`EvalResult`, a dict with ``"metrics"`` or a plain metrics dict."""
        if isinstance(value, EvalResult):
            return value
        if isinstance(value, Mapping):
            if "metrics" in value and isinstance(value["metrics"], Mapping):
                return cls.from_dict(value)
            return cls(metrics=dict(value))
        raise EvaluationError(
            f"evaluation result {index} must be an EvalResult or a mapping; got {type(value).__name__}"
        )


@runtime_checkable
class Evaluator(Protocol):
    """Evaluates batches of design points at a fidelity.

    ``evaluate(points, fidelity)`` receives ``points``, a list of ``dict`` variable name ->
    value (physical units), and ``fidelity`` in ``{"low", "high"}``, and returns a list of
    :class:`EvalResult` of the same length and order. A failed simulation is a result with
    NaN metrics and a ``reason``, not an exception.
    """

    def evaluate(self, points: list[dict[str, float]], fidelity: str) -> list[EvalResult]:
        """Evaluate every point at ``fidelity``."""


class FunctionEvaluator:
    """Evaluator built from plain Python functions ``point -> metrics``.

    Parameters
    ----------
    low, high : callable, optional
        ``f(point: dict) -> dict`` of metrics for the low and the high fidelity. A function
        may also return an :class:`EvalResult`.

    Attributes
    ----------
    calls : dict of str to list of dict
        Every point evaluated, per fidelity, in order (for counting and tests).
    """

    def __init__(self, low: Callable[[dict], Any] | None = None,
                 high: Callable[[dict], Any] | None = None) -> None:
        self._fun = {"low": low, "high": high}
        self.calls: dict[str, list[dict]] = {"low": [], "high": []}

    def evaluate(self, points: list[dict[str, float]], fidelity: str) -> list[EvalResult]:
        """Evaluate ``points`` at ``fidelity`` by calling the matching function."""
        if fidelity not in FIDELITIES:
            raise ProblemError(f"fidelity must be one of {FIDELITIES}; got {fidelity!r}")
        fun = self._fun[fidelity]
        if fun is None:
            raise ProblemError(f"this FunctionEvaluator has no {fidelity!r} fidelity function")
        out = []
        for i, p in enumerate(points):
            self.calls[fidelity].append(dict(p))
            out.append(EvalResult.coerce(fun(dict(p)), i))
        return out

    @property
    def n_low(self) -> int:
        """Number of low-fidelity evaluations performed."""
        return len(self.calls["low"])

    @property
    def n_high(self) -> int:
        """Number of high-fidelity evaluations performed."""
        return len(self.calls["high"])


# ----------------------------------------------------------------------------- problem
@dataclass(frozen=True)
class Problem:
    """Variables, objectives and constraints of an optimization problem.

    Parameters
    ----------
    variables : sequence of Variable
        Design variables; names unique.
    objectives : sequence of Objective
        One objective for the single-objective drivers; several for
        :mod:`dfsm_core.optimize.multiobjective`. Names unique.
    constraints : sequence of Constraint
        Bounds on metrics (none by default; :data:`DEFAULT_CONSTRAINTS` holds the paper's
        rotor-overspeed constraint used by :func:`controller_problem`).
    name : str
        Label of the problem.
    """

    variables: tuple[Variable, ...]
    objectives: tuple[Objective, ...]
    constraints: tuple[Constraint, ...] = ()
    name: str = "problem"

    def __post_init__(self) -> None:
        def coerce(items, cls, what):
            if isinstance(items, (str, bytes)) or not isinstance(items, Iterable):
                raise ProblemError(f"{what} must be a sequence of {cls.__name__}; got {type(items).__name__}")
            out = []
            for i, it in enumerate(items):
                if isinstance(it, Mapping):
                    it = cls.from_dict(it)
                if not isinstance(it, cls):
                    raise ProblemError(f"{what}[{i}] must be a {cls.__name__}; got {type(it).__name__}")
                out.append(it)
            return tuple(out)

        v = coerce(self.variables, Variable, "variables")
        o = coerce(self.objectives, Objective, "objectives")
        c = coerce(self.constraints, Constraint, "constraints")
        if not v:
            raise ProblemError("variables: the problem needs at least one variable")
        if not o:
            raise ProblemError("objectives: the problem needs at least one objective")
        for items, what in ((v, "variable"), (o, "objective"), (c, "constraint")):
            seen: set[str] = set()
            for it in items:
                if it.name in seen:
                    raise ProblemError(f"{what} name {it.name!r} appears more than once")
                seen.add(it.name)
        object.__setattr__(self, "variables", v)
        object.__setattr__(self, "objectives", o)
        object.__setattr__(self, "constraints", c)
        _check_name(self.name, "problem name")

    # ------------------------------------------------------------------ shape
    @property
    def n_vars(self) -> int:
        """Number of variables ``n``."""
        return len(self.variables)

    @property
    def variable_names(self) -> tuple[str, ...]:
        """Variable names in order."""
        return tuple(v.name for v in self.variables)

    @property
    def lower(self) -> np.ndarray:
        """Lower bounds, shape ``(n,)``."""
        return np.array([v.lower for v in self.variables])

    @property
    def upper(self) -> np.ndarray:
        """Upper bounds, shape ``(n,)``."""
        return np.array([v.upper for v in self.variables])

    @property
    def x0(self) -> dict[str, float]:
        """Initial point (physical units)."""
        return {v.name: v.x0 for v in self.variables}

    @property
    def constraint_labels(self) -> tuple[str, ...]:
        """One label per scaled constraint component."""
        return tuple(lab for c in self.constraints for lab in c.labels)

    @property
    def n_constraints(self) -> int:
        """Number of scaled constraint components ``m``."""
        return len(self.constraint_labels)

    @property
    def objective(self) -> Objective:
        """The single objective; :class:`ProblemError` when there are several."""
        if len(self.objectives) != 1:
            raise ProblemError(
                f"objectives: this driver needs exactly 1 objective; the problem has "
                f"{len(self.objectives)} (use multiobjective.weighted_sum_sweep)"
            )
        return self.objectives[0]

    @property
    def metric_names(self) -> tuple[str, ...]:
        """Every metric the objectives and constraints read, in first-use order."""
        names: list[str] = []
        for o in self.objectives:
            names.extend(o.metric_names)
        names.extend(c.name for c in self.constraints)
        return tuple(dict.fromkeys(names))

    # ------------------------------------------------------------------ scaling
    def as_array(self, x: Mapping[str, float] | Sequence[float] | np.ndarray, what: str = "x") -> np.ndarray:
        """Physical point as an array in variable order; validates names and finiteness.

        Parameters
        ----------
        x : dict or array_like, shape (n,)
            Point; a dict must name every variable and nothing else.
        what : str
            Name of the argument for error messages.
        """
        names = self.variable_names
        if isinstance(x, Mapping):
            unknown = [k for k in x if k not in names]
            if unknown:
                raise ProblemError(f"{what}: unknown variable {unknown[0]!r}; variables are {list(names)}")
            missing = [k for k in names if k not in x]
            if missing:
                raise ProblemError(f"{what}: missing variable {missing[0]!r}")
            arr = np.array([_finite(x[k], f"{what}[{k!r}]") for k in names])
        else:
            try:
                arr = np.asarray(x, dtype=float)
            except (TypeError, ValueError):
                raise ProblemError(f"{what} must be numeric; got {x!r}") from None
            if arr.shape != (self.n_vars,):
                raise ProblemError(f"{what} has the wrong shape; expected ({self.n_vars},) instead of {arr.shape}")
            for k, val in zip(names, arr):
                _finite(val, f"{what}[{k!r}]")
        return arr

    def to_unit(self, x: Mapping[str, float] | Sequence[float] | np.ndarray, what: str = "x",
                check_bounds: bool = True) -> np.ndarray:
        """Map a physical point to the unit box; shape ``(n,)``.

        Raises :class:`ProblemError` naming the variable when ``check_bounds`` and the
        point is outside the bounds.
        """
        arr = self.as_array(x, what)
        if check_bounds:
            for v, val in zip(self.variables, arr):
                if not v.lower <= val <= v.upper:
                    raise ProblemError(
                        f"{what}[{v.name!r}] = {val:g} is outside the bounds [{v.lower:g}, {v.upper:g}]"
                    )
        return (arr - self.lower) / (self.upper - self.lower)

    def from_unit(self, u: Sequence[float] | np.ndarray) -> dict[str, float]:
        """Map a unit-box point (shape ``(n,)``) to a physical point ``dict``."""
        u = np.asarray(u, dtype=float)
        if u.shape != (self.n_vars,):
            raise ProblemError(f"unit point has the wrong shape; expected ({self.n_vars},) instead of {u.shape}")
        x = self.lower + u * (self.upper - self.lower)
        return {k: float(val) for k, val in zip(self.variable_names, x)}

    # ------------------------------------------------------------------ values
    def check_results(self, results: Sequence[Any], n_expected: int, fidelity: str) -> list[EvalResult]:
        """Coerce evaluator output to :class:`EvalResult` and check count and metric names."""
        if isinstance(results, (str, bytes, Mapping)) or not isinstance(results, Sequence):
            raise EvaluationError(f"{fidelity}-fidelity evaluator must return a list of results; got "
                                  f"{type(results).__name__}")
        if len(results) != n_expected:
            raise EvaluationError(
                f"{fidelity}-fidelity evaluator returned {len(results)} result(s) for {n_expected} point(s)"
            )
        out = []
        for i, r in enumerate(results):
            r = EvalResult.coerce(r, i)
            if r.reason is None:
                missing = [m for m in self.metric_names if m not in r.metrics]
                if missing:
                    raise EvaluationError(
                        f"{fidelity}-fidelity result {i} lacks metric {missing[0]!r} "
                        f"(has {sorted(r.metrics)}); set reason=... for a failed evaluation"
                    )
            out.append(r)
        return out

    def with_scales(self, metrics: Mapping[str, float]) -> "Problem":
        """Copy with every automatic objective scale (``None``) set from ``metrics``.

        The scale becomes ``|value|`` of the objective at these metrics, or 1 when that is
        zero or not finite.
        """
        objs = []
        for o in self.objectives:
            if o.scale is None:
                try:
                    val = abs(o.value(metrics))
                except KeyError:
                    val = float("nan")
                s = val if math.isfinite(val) and val > 0 else 1.0
                o = Objective(o.name, o.sense, s, o.weights, o.offset)
            objs.append(o)
        return Problem(self.variables, tuple(objs), self.constraints, self.name)

    @property
    def scales_resolved(self) -> bool:
        """True when no objective has an automatic (``None``) scale."""
        return all(o.scale is not None for o in self.objectives)

    def scaled(self, metrics: Mapping[str, float]) -> np.ndarray:
        """Scaled values ``[f, g_1, ..., g_m]`` (shape ``(1 + m,)``) of the single objective.

        NaN where a metric is missing or not finite.
        """
        obj = self.objective
        if obj.scale is None:
            raise ProblemError(
                f"objective {obj.name!r} has scale=None (automatic); call Problem.with_scales(metrics) first"
            )
        out = np.empty(1 + self.n_constraints)
        try:
            out[0] = obj.sign * obj.value(metrics) / obj.scale
        except KeyError:
            out[0] = np.nan
        k = 1
        for c in self.constraints:
            vals = c.scaled(float(metrics.get(c.name, np.nan)))
            out[k:k + len(vals)] = vals
            k += len(vals)
        return out

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict:
        """JSON-ready description (inverse of :meth:`from_dict`)."""
        return {"name": self.name,
                "variables": [v.to_dict() for v in self.variables],
                "objectives": [o.to_dict() for o in self.objectives],
                "constraints": [c.to_dict() for c in self.constraints]}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Problem":
        """Build from :meth:`to_dict` output; unknown fields raise :class:`ProblemError`."""
        _check_keys(d, ("name", "variables", "objectives", "constraints"), "problem")
        for key in ("variables", "objectives"):
            if key not in d:
                raise ProblemError(f"problem: missing field {key!r}")
        return cls(variables=tuple(Variable.from_dict(v) for v in d["variables"]),
                   objectives=tuple(Objective.from_dict(o) for o in d["objectives"]),
                   constraints=tuple(Constraint.from_dict(c) for c in d.get("constraints", [])),
                   name=d.get("name", "problem"))


# ----------------------------------------------------------------------------- results
@dataclass
class IterationRecord:
    """One iteration of an optimizer (trust-region step, or new evaluation for DFO drivers).

    Attributes
    ----------
    iteration : int
        Iteration number, from 0.
    center : list of float
        Centre (or evaluated point) in the unit box at the start of the iteration.
    radius : float or None
        Trust radius (infinity norm, unit box) used for the step.
    merit : float
        Merit of the centre after the iteration (scaled objective + penalty * violation).
    accepted : bool
        Whether the step was accepted (the centre moved) / the point is a new best.
    ratio : float or None
        Actual over predicted merit reduction; ``None`` when not computed (no progress,
        failed evaluation).
    candidate : list of float or None
        Candidate point (unit box).
    step_norm, predicted, actual, new_radius : float or None
        Infinity norm of the step, predicted and actual merit reduction, radius after.
    n_lf, n_hf : int
        Cumulative evaluation counts after the iteration.
    note : str
        What happened.
    """

    iteration: int
    center: list[float]
    radius: float | None
    merit: float
    accepted: bool
    ratio: float | None = None
    candidate: list[float] | None = None
    step_norm: float | None = None
    predicted: float | None = None
    actual: float | None = None
    new_radius: float | None = None
    n_lf: int = 0
    n_hf: int = 0
    note: str = ""

    def to_dict(self) -> dict:
        """JSON-ready form (non-finite floats become ``None``)."""
        def enc(v):
            return None if v is None else _encode_float(v)
        return {"iteration": self.iteration, "center": [float(c) for c in self.center],
                "radius": enc(self.radius), "merit": enc(self.merit), "accepted": bool(self.accepted),
                "ratio": enc(self.ratio),
                "candidate": None if self.candidate is None else [float(c) for c in self.candidate],
                "step_norm": enc(self.step_norm), "predicted": enc(self.predicted),
                "actual": enc(self.actual), "new_radius": enc(self.new_radius),
                "n_lf": int(self.n_lf), "n_hf": int(self.n_hf), "note": self.note}

    @classmethod
    def from_dict(cls, d: Mapping) -> "IterationRecord":
        """Inverse of :meth:`to_dict`."""
        d = dict(d)
        if d.get("merit") is None:
            d["merit"] = float("nan")
        return cls(**d)


@dataclass
class OptimizeResult:
    """Result of a driver, shaped like :class:`scipy.optimize.OptimizeResult`.

    Attributes
    ----------
    x : dict of str to float
        Best feasible point found (physical units); the least infeasible one when no
        evaluated point is feasible.
    x_unit : list of float
        The same point in the unit box.
    fun : float
        Scaled objective at ``x``.
    objective : float
        Objective value at ``x`` in user units (before sign and scale).
    constraints : dict of str to float
        Metric value of every constraint at ``x``.
    metrics : dict of str to float
        All metrics the evaluator returned at ``x`` (at the fidelity that ranks points:
        high for ``run_high`` and ``run_multifidelity``, low for ``run_low``).
    feasible : bool
        Whether every scaled constraint at ``x`` is ``<= feas_tol``.
    max_violation : float
        Largest positive scaled constraint value at ``x`` (0 when feasible).
    success : bool
        Converged and feasible.
    status : int
        Driver-specific code (see the driver's documentation).
    message : str
        Why it stopped (a budget stop says "not converged: ... budget ...").
    n_lf, n_hf : int
        Distinct low- and high-fidelity evaluations.
    nit : int
        Iterations.
    history : list of IterationRecord
        Per-iteration record.
    fidelity : str
        ``"low"``, ``"high"`` or ``"multi"``.
    converged : bool
        The optimizer stopped on its convergence test (not on a budget, an iteration
        limit, a failure or the caller); feasibility is separate (``success`` is both).
    at_bounds : list of str
        Names of the variables of ``x`` at a bound (within ``1e-6`` of the range).
    """

    x: dict[str, float]
    x_unit: list[float]
    fun: float
    objective: float
    constraints: dict[str, float]
    metrics: dict[str, float]
    feasible: bool
    max_violation: float
    success: bool
    status: int
    message: str
    n_lf: int
    n_hf: int
    nit: int
    history: list[IterationRecord] = field(default_factory=list)
    fidelity: str = "multi"
    converged: bool = False
    at_bounds: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON-ready form (non-finite floats become ``None``)."""
        return {"x": dict(self.x), "x_unit": list(self.x_unit), "fun": _encode_float(self.fun),
                "objective": _encode_float(self.objective),
                "constraints": {k: _encode_float(v) for k, v in self.constraints.items()},
                "metrics": {k: _encode_float(v) for k, v in self.metrics.items()},
                "feasible": self.feasible, "max_violation": _encode_float(self.max_violation),
                "success": self.success, "status": self.status, "message": self.message,
                "n_lf": self.n_lf, "n_hf": self.n_hf, "nit": self.nit,
                "history": [h.to_dict() for h in self.history], "fidelity": self.fidelity,
                "converged": bool(self.converged), "at_bounds": list(self.at_bounds)}


#: A variable is at a bound when its unit-box value is within this of 0 or 1.
AT_BOUND_TOL = 1e-6


def make_result(problem: Problem, u: np.ndarray, metrics: Mapping[str, float], *, feas_tol: float,
                success: bool, status: int, message: str, n_lf: int, n_hf: int, nit: int,
                history: list[IterationRecord], fidelity: str, converged: bool | None = None) -> OptimizeResult:
    """Assemble an :class:`OptimizeResult` for the point ``u`` (unit box) with ``metrics``.

    ``converged`` defaults to ``success`` (the driver's convergence flag, before
    feasibility); ``at_bounds`` lists the variables within ``AT_BOUND_TOL`` of a bound."""
    vals = problem.scaled(metrics)
    g = vals[1:]
    viol = float(np.max(g, initial=0.0)) if np.all(np.isfinite(g)) else float("inf")
    feasible = viol <= feas_tol
    msg = message
    if not feasible:
        msg = f"{message}; no feasible point found (max scaled violation {viol:.3g})"
    return OptimizeResult(
        x=problem.from_unit(u), x_unit=[float(v) for v in u], fun=float(vals[0]),
        objective=float(problem.objective.value(metrics)) if np.isfinite(vals[0]) else float("nan"),
        constraints={c.name: float(metrics.get(c.name, np.nan)) for c in problem.constraints},
        metrics={k: float(v) for k, v in metrics.items()}, feasible=bool(feasible),
        max_violation=max(viol, 0.0), success=bool(success and feasible), status=int(status),
        message=msg, n_lf=int(n_lf), n_hf=int(n_hf), nit=int(nit), history=list(history),
        fidelity=fidelity, converged=bool(success if converged is None else converged),
        at_bounds=[v.name for v, ui in zip(problem.variables, np.asarray(u, dtype=float))
                   if ui <= AT_BOUND_TOL or ui >= 1.0 - AT_BOUND_TOL])


def merit_value(values: np.ndarray, penalty: float) -> float:
    """ℓ1 merit ``f + penalty * sum(max(g, 0))`` of scaled values ``[f, g...]``; inf if NaN."""
    values = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(values)):
        return float("inf")
    return float(values[0] + penalty * np.sum(np.maximum(values[1:], 0.0)))


# ----------------------------------------------------------------------------- paper problem
#: The paper's controller variables ``x_c = [omega_pc, zeta_pc, Fl_Kp, ptfm_freq]`` with
#: bounds ``[0.1, 0.6, -40, 0]`` to ``[0.3, 3.0, 0, 0.4]`` and ``x_init = [0.18, 2.2, -4.9, 0.2]``.
CONTROLLER_VARIABLES: tuple[Variable, ...] = (
    Variable("omega_pc", 0.1, 0.3, 0.18, "rad/s"),
    Variable("zeta_pc", 0.6, 3.0, 2.2, "-"),
    Variable("Fl_Kp", -40.0, 0.0, -4.9, "s"),
    Variable("ptfm_freq", 0.0, 0.4, 0.2, "rad/s"),
)


def controller_problem(objective: str = "del_t", *, overspeed_limit: float = 1.25,
                       scale: float | None = None, name: str = "controller") -> Problem:
    """The paper's controller optimization problem (Prob. "multifid-formulation").

    minimize ``DEL_t`` over ``x_c = [omega_pc, zeta_pc, Fl_Kp, ptfm_freq]`` subject to
    ``overspeed_ratio = max(omega_g) / omega_g,rated <= 1.25`` and the bounds of
    :data:`CONTROLLER_VARIABLES`, starting from ``x_init = [0.18, 2.2, -4.9, 0.2]``.

    Parameters
    ----------
    objective : str
        Metric name of the objective (the evaluators' Weibull-weighted tower-base DEL).
    overspeed_limit : float
        Upper bound of ``overspeed_ratio`` [-].
    scale : float, optional
        Objective scale; default automatic (value at the initial point).
    name : str
        Problem label.
    """
    return Problem(variables=CONTROLLER_VARIABLES,
                   objectives=(Objective(objective, "min", scale),),
                   constraints=(Constraint("overspeed_ratio", upper=overspeed_limit),),
                   name=name)
