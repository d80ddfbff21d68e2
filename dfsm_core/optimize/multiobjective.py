"""Multi-objective optimization: weighted-sum sweeps, Pareto filtering, nested CCD.

- :func:`nondominated`: the non-dominated filter (minimization) of a set of objective
  vectors; a point is dominated when another is no worse in every objective and strictly
  better in one, so duplicates and ties are kept (``unique=True`` keeps one copy).
- :func:`weighted_sum_sweep`: the weighted-objective method of the paper. Each objective
  is normalized to ``[0, 1]`` between its utopia and nadir values (given, or from the
  "anchor" optima of each objective alone), and each weight vector is one single-objective
  problem solved by any driver (``solve(problem) -> OptimizeResult``).
- :func:`nested_ccd`: the paper's nested control co-design: an outer loop over plant
  designs given as a list, a user factory making the evaluator of each design, a sweep per
  design, and the combined front with the design that contributes each point.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .problem import Evaluator, Objective, OptimizeResult, Problem, ProblemError

__all__ = [
    "dominates",
    "nondominated",
    "simplex_weights",
    "weighted_problem",
    "ParetoPoint",
    "ParetoFront",
    "weighted_sum_sweep",
    "CCDResult",
    "nested_ccd",
]


def dominates(a: Sequence[float], b: Sequence[float]) -> bool:
    """True when ``a`` dominates ``b`` (minimization): ``a <= b`` everywhere, ``<`` somewhere."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return bool(np.all(a <= b) and np.any(a < b))


def nondominated(values: Sequence[Sequence[float]] | np.ndarray, *, unique: bool = False) -> np.ndarray:
    """Mask of the non-dominated rows of ``values`` (minimization).

    Parameters
    ----------
    values : array_like, shape (k, p)
        Objective vectors (to be minimized; negate maximized objectives).
    unique : bool
        Keep only the first (lowest index) of identical non-dominated rows.

    Returns
    -------
    ndarray of bool, shape (k,)
        True for non-dominated rows. Rows holding NaN are never on the front.

    Notes
    -----
    Rows are visited in lexicographic order; a row can only be dominated by a row before
    it, and by transitivity only the rows already kept need checking, so the cost is
    ``O(k log k + k f p)`` for a front of ``f`` points.
    """
    F = np.asarray(values, dtype=float)
    if F.ndim != 2:
        raise ProblemError(f"values must have 2 axes (points, objectives); got shape {F.shape}")
    k = F.shape[0]
    mask = np.zeros(k, dtype=bool)
    if k == 0:
        return mask
    finite = np.all(np.isfinite(F), axis=1)
    order = np.lexsort(F.T[::-1])
    kept: list[int] = []
    for i in order:
        if not finite[i]:
            continue
        if kept:
            front = F[kept]
            le = np.all(front <= F[i], axis=1)
            if np.any(le & np.any(front < F[i], axis=1)):
                continue
            if unique and np.any(np.all(front == F[i], axis=1)):
                continue
        kept.append(int(i))
    mask[kept] = True
    return mask


def simplex_weights(n_objectives: int, n_div: int) -> list[tuple[float, ...]]:
    """Weight vectors on a regular simplex lattice (each sums to 1, steps ``1 / n_div``).

    For two objectives and ``n_div = 4``: ``(1, 0), (0.75, 0.25), ..., (0, 1)``.
    """
    if isinstance(n_objectives, bool) or not isinstance(n_objectives, int) or n_objectives < 1:
        raise ProblemError(f"n_objectives must be a positive integer; got {n_objectives!r}")
    if isinstance(n_div, bool) or not isinstance(n_div, int) or n_div < 1:
        raise ProblemError(f"n_div must be a positive integer; got {n_div!r}")
    out = []
    for combo in itertools.product(range(n_div, -1, -1), repeat=n_objectives):
        if sum(combo) == n_div:
            out.append(tuple(c / n_div for c in combo))
    return out


def _weights_dict(problem: Problem, weights: Mapping[str, float] | Sequence[float], what: str) -> dict[str, float]:
    names = [o.name for o in problem.objectives]
    if isinstance(weights, Mapping):
        unknown = [k for k in weights if k not in names]
        if unknown:
            raise ProblemError(f"{what}: unknown objective {unknown[0]!r}; objectives are {names}")
        w = {n: float(weights.get(n, 0.0)) for n in names}
    else:
        w_list = list(weights)
        if len(w_list) != len(names):
            raise ProblemError(f"{what} has the wrong length; expected {len(names)} instead of {len(w_list)}")
        w = {n: float(v) for n, v in zip(names, w_list)}
    for n, v in w.items():
        if not math.isfinite(v) or v < 0:
            raise ProblemError(f"{what}[{n!r}] must be a finite number >= 0; got {v!r}")
    if sum(w.values()) <= 0:
        raise ProblemError(f"{what}: at least one weight must be positive")
    return w


def _signed(obj: Objective, value: float) -> float:
    return obj.sign * value


def weighted_problem(problem: Problem, weights: Mapping[str, float] | Sequence[float], *,
                     utopia: Mapping[str, float], nadir: Mapping[str, float]) -> Problem:
    """Single-objective problem ``sum_i w_i (v_i - U_i) / (N_i - U_i)``.

    ``v_i`` is objective ``i`` with its sense applied (``-value`` for ``"max"``), ``U_i``
    and ``N_i`` its utopia and nadir (given as objective values in user units). The result
    has one objective ``"weighted_sum"`` (scale 1) reading the same metrics, and the
    constraints of ``problem``.
    """
    w = _weights_dict(problem, weights, "weights")
    coef: dict[str, float] = {}
    offset = 0.0
    for o in problem.objectives:
        for d, what in ((utopia, "utopia"), (nadir, "nadir")):
            if o.name not in d or not math.isfinite(float(d[o.name])):
                raise ProblemError(f"{what}: missing or non-finite value for objective {o.name!r}")
        u = _signed(o, float(utopia[o.name]))
        n = _signed(o, float(nadir[o.name]))
        span = n - u
        if not span > 0:
            raise ProblemError(f"objective {o.name!r}: nadir {nadir[o.name]!r} is not worse than utopia "
                               f"{utopia[o.name]!r}")
        a = o.weights if o.weights is not None else {o.name: 1.0}
        for metric, aw in a.items():
            coef[metric] = coef.get(metric, 0.0) + w[o.name] * o.sign * aw / span
        offset += w[o.name] * (o.sign * o.offset - u) / span
    label = ",".join(f"{v:g}" for v in w.values())
    obj = Objective("weighted_sum", "min", 1.0, coef, offset)
    return Problem(problem.variables, (obj,), problem.constraints, name=f"{problem.name}[w={label}]")


@dataclass
class ParetoPoint:
    """One solved point of a sweep.

    Attributes
    ----------
    x : dict of str to float
        Design point (physical units).
    objectives : dict of str to float
        Objective values in user units.
    feasible : bool
        Whether the optimizer's point is feasible (infeasible points never enter a front).
    weights : dict of str to float, optional
        Weights of the sweep that produced it.
    design : object, optional
        Plant design (nested CCD).
    design_index : int, optional
        Index of ``design`` in the list of designs.
    result : OptimizeResult, optional
        The driver's result.
    converged : bool, optional
        Whether the driver converged on this point (``False``: stopped on a budget; see
        ``result.message``); ``None`` when unknown.
    """

    x: dict[str, float]
    objectives: dict[str, float]
    feasible: bool = True
    weights: dict[str, float] | None = None
    design: Any = None
    design_index: int | None = None
    result: OptimizeResult | None = field(default=None, repr=False)
    converged: bool | None = None

    def to_dict(self) -> dict:
        """JSON-ready form (without the full result)."""
        return {"x": dict(self.x), "objectives": {k: (v if math.isfinite(v) else None)
                                                  for k, v in self.objectives.items()},
                "feasible": self.feasible, "weights": None if self.weights is None else dict(self.weights),
                "design": self.design, "design_index": self.design_index, "converged": self.converged}


@dataclass
class ParetoFront:
    """Solved points and which of them are non-dominated.

    Attributes
    ----------
    objective_names : tuple of str
        Objectives, in order.
    senses : tuple of str
        ``"min"`` / ``"max"`` per objective.
    points : list of ParetoPoint
        Every point considered.
    front : list of int
        Indices into ``points`` of the non-dominated feasible points, by the first
        objective's ascending order of ``signed`` value.
    """

    objective_names: tuple[str, ...]
    senses: tuple[str, ...]
    points: list[ParetoPoint]
    front: list[int]

    @classmethod
    def from_points(cls, objectives: Sequence[Objective], points: Sequence[ParetoPoint], *,
                    unique: bool = True) -> "ParetoFront":
        """Filter ``points`` (identical objective vectors kept once by default)."""
        names = tuple(o.name for o in objectives)
        signed = np.array([[o.sign * p.objectives.get(o.name, np.nan) for o in objectives] for p in points],
                          dtype=float).reshape(len(points), len(objectives))
        for i, p in enumerate(points):
            if not p.feasible:
                signed[i] = np.nan
        mask = nondominated(signed, unique=unique)
        idx = [int(i) for i in np.flatnonzero(mask)]
        idx.sort(key=lambda i: (signed[i, 0], i))
        return cls(names, tuple(o.sense for o in objectives), list(points), idx)

    @property
    def front_points(self) -> list[ParetoPoint]:
        """The non-dominated points."""
        return [self.points[i] for i in self.front]

    def values(self, front_only: bool = True) -> np.ndarray:
        """Objective values (user units), shape ``(k, p)``."""
        pts = self.front_points if front_only else self.points
        return np.array([[p.objectives[n] for n in self.objective_names] for p in pts], dtype=float)

    def to_rows(self) -> list[dict]:
        """One flat row per point: variables, objectives, weights, design, ``on_front``."""
        on = set(self.front)
        rows = []
        for i, p in enumerate(self.points):
            row = dict(p.x)
            row.update(p.objectives)
            if p.weights is not None:
                row.update({f"w_{k}": v for k, v in p.weights.items()})
            row["design_index"] = p.design_index
            row["feasible"] = p.feasible
            row["on_front"] = i in on
            rows.append(row)
        return rows


def _point(problem: Problem, res: OptimizeResult, weights: dict[str, float] | None) -> ParetoPoint:
    vals = {}
    for o in problem.objectives:
        try:
            vals[o.name] = float(o.value(res.metrics))
        except KeyError:
            vals[o.name] = float("nan")
    return ParetoPoint(x=dict(res.x), objectives=vals, feasible=bool(res.feasible), weights=weights, result=res,
                       converged=bool(getattr(res, "converged", res.success)))


def weighted_sum_sweep(problem: Problem, solve: Callable[[Problem], OptimizeResult],
                       weights: Sequence[Mapping[str, float] | Sequence[float]] | None = None, *,
                       n_div: int = 4, utopia: Mapping[str, float] | None = None,
                       nadir: Mapping[str, float] | None = None,
                       reference: Mapping[str, float] | None = None) -> ParetoFront:
    """Weighted-sum sweep of a multi-objective problem.

    Parameters
    ----------
    problem : Problem
        Problem with two or more objectives.
    solve : callable
        ``solve(single_objective_problem) -> OptimizeResult`` with any driver, e.g.
        ``lambda p: run_multifidelity(p, evaluator)``. Results must carry the metrics of
        every objective.
    weights : sequence, optional
        Weight vectors (dicts by objective name, or sequences in objective order); default
        :func:`simplex_weights` with ``n_div``.
    n_div : int
        Lattice divisions of the default weights.
    utopia, nadir : dict, optional
        Objective values (user units) used for normalization. When not given, each
        objective is first optimized alone ("anchors", also part of the front); utopia is
        each objective's anchor value and nadir its worst value over the anchors.
    reference : dict, optional
        Instead of utopia/nadir: divide each objective by ``|reference|`` (e.g. its value
        at the initial design), i.e. utopia 0 and nadir ``reference``.

    Returns
    -------
    ParetoFront
    """
    if len(problem.objectives) < 2:
        raise ProblemError(f"objectives: a sweep needs at least 2 objectives; the problem has "
                           f"{len(problem.objectives)}")
    objs = problem.objectives
    names = [o.name for o in objs]
    points: list[ParetoPoint] = []
    anchors_done: set[tuple[float, ...]] = set()
    if reference is not None:
        if utopia is not None or nadir is not None:
            raise ProblemError("give reference, or utopia and nadir, not both")
        utopia, nadir = {}, {}
        for o in objs:
            ref = float(reference.get(o.name, float("nan"))) if isinstance(reference, Mapping) else float("nan")
            if not math.isfinite(ref) or ref == 0:
                raise ProblemError(f"reference: missing, zero or non-finite value for objective {o.name!r}")
            utopia[o.name] = 0.0
            nadir[o.name] = o.sign * abs(ref)
    if utopia is None or nadir is None:
        if (utopia is None) != (nadir is None):
            raise ProblemError("give both utopia and nadir, or neither (anchors are then computed)")
        anchor_vals = []
        for i, o in enumerate(objs):
            single = Problem(problem.variables, (o,), problem.constraints, name=f"{problem.name}[{o.name}]")
            res = solve(single)
            w = {n: float(j == i) for j, n in enumerate(names)}
            pt = _point(problem, res, w)
            points.append(pt)
            anchor_vals.append(pt.objectives)
            anchors_done.add(tuple(w.values()))
        utopia, nadir = {}, {}
        for i, o in enumerate(objs):
            signed = [o.sign * a[o.name] for a in anchor_vals]
            u = signed[i]
            nad = max(signed)
            if not (math.isfinite(u) and math.isfinite(nad)):
                raise ProblemError(f"objective {o.name!r}: anchor optimization gave no finite value")
            if nad - u <= 1e-12 * max(1.0, abs(u)):
                nad = u + max(abs(u), 1.0)  # objectives do not conflict here: unit span
            utopia[o.name] = o.sign * u
            nadir[o.name] = o.sign * nad
    wlist = simplex_weights(len(objs), n_div) if weights is None else list(weights)
    for wv in wlist:
        w = _weights_dict(problem, wv, "weights")
        if tuple(w.values()) in anchors_done:
            continue
        res = solve(weighted_problem(problem, w, utopia=utopia, nadir=nadir))
        points.append(_point(problem, res, w))
    return ParetoFront.from_points(objs, points)


@dataclass
class CCDResult:
    """Result of :func:`nested_ccd`.

    Attributes
    ----------
    designs : list
        Plant designs, in the order given.
    fronts : list of ParetoFront
        The sweep of each design (its points carry ``design`` and ``design_index``).
    combined : ParetoFront
        Non-dominated points over all designs.
    contributions : dict of int to int
        Number of combined-front points contributed by each design index.
    """

    designs: list
    fronts: list[ParetoFront]
    combined: ParetoFront
    contributions: dict[int, int]

    @property
    def best_design_index(self) -> int | None:
        """Design contributing the most combined-front points (lowest index on ties)."""
        if not self.contributions or max(self.contributions.values()) == 0:
            return None
        top = max(self.contributions.values())
        return min(i for i, c in self.contributions.items() if c == top)


def nested_ccd(designs: Sequence[Any], make_evaluator: Callable[[Any], Evaluator],
               problem: Problem | Callable[[Any], Problem],
               solve: Callable[[Problem, Evaluator], OptimizeResult], *,
               weights: Sequence[Mapping[str, float] | Sequence[float]] | None = None, n_div: int = 4,
               utopia: Mapping[str, float] | None = None, nadir: Mapping[str, float] | None = None,
               reference: Mapping[str, float] | None = None) -> CCDResult:
    """Nested control co-design: a controller sweep for every plant design in a list.

    Parameters
    ----------
    designs : sequence
        Plant designs (e.g. column spacings ``[42, 51, 57, 65]`` or dicts), JSON-like.
    make_evaluator : callable
        ``make_evaluator(design) -> Evaluator`` (e.g. builds or updates the DFSM of the
        design and pairs it with the HF backend).
    problem : Problem or callable
        The controller problem, or ``problem(design) -> Problem``.
    solve : callable
        ``solve(problem, evaluator) -> OptimizeResult``, e.g.
        ``lambda p, ev: run_multifidelity(p, ev)``.
    weights, n_div, utopia, nadir, reference
        As in :func:`weighted_sum_sweep` (anchors are computed per design when no
        normalization is given).

    Returns
    -------
    CCDResult
    """
    designs = list(designs)
    if not designs:
        raise ProblemError("designs: give at least one plant design")
    fronts: list[ParetoFront] = []
    all_points: list[ParetoPoint] = []
    objectives = None
    for idx, design in enumerate(designs):
        prob = problem(design) if callable(problem) and not isinstance(problem, Problem) else problem
        if not isinstance(prob, Problem):
            raise ProblemError(f"problem for design {idx} must be a Problem; got {type(prob).__name__}")
        names = tuple(o.name for o in prob.objectives)
        if objectives is None:
            objectives = prob.objectives
        elif names != tuple(o.name for o in objectives):
            raise ProblemError(f"design {idx}: objectives {names} differ from those of design 0")
        evaluator = make_evaluator(design)
        front = weighted_sum_sweep(prob, lambda p, ev=evaluator: solve(p, ev), weights, n_div=n_div,
                                   utopia=utopia, nadir=nadir, reference=reference)
        for p in front.points:
            p.design = design
            p.design_index = idx
        fronts.append(front)
        all_points.extend(front.points)
    combined = ParetoFront.from_points(objectives, all_points)
    contributions = {i: 0 for i in range(len(designs))}
    for p in combined.front_points:
        contributions[p.design_index] += 1
    return CCDResult(designs, fronts, combined, contributions)
