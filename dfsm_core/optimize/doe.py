"""Design of experiments: full factorial and Latin hypercube samples, results tables, grids.

Samples are drawn in the unit box ``[0, 1]^n`` and mapped to the variable bounds of a
:class:`~dfsm_core.optimize.problem.Problem`. A results table is a list of rows (``dict``),
each holding the variables and the metrics of one evaluated point; :func:`pivot_grid`
turns two variables of such a table into a grid for a design-space map (the paper's DOE of
``DEL`` over ``omega_pc`` and ``zeta_pc``, 36 full-factorial samples).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

from .problem import EvalResult, Evaluator, FIDELITIES, Problem, ProblemError

__all__ = [
    "full_factorial",
    "latin_hypercube",
    "space_filling",
    "design_points",
    "results_table",
    "run_doe",
    "GridMap",
    "pivot_grid",
]


def _n_vars(problem_or_n: Problem | int) -> int:
    if isinstance(problem_or_n, Problem):
        return problem_or_n.n_vars
    if isinstance(problem_or_n, bool) or not isinstance(problem_or_n, (int, np.integer)) or problem_or_n < 1:
        raise ProblemError(f"n_vars must be a positive integer or a Problem; got {problem_or_n!r}")
    return int(problem_or_n)


def full_factorial(problem_or_n: Problem | int, levels: int | Sequence[int]) -> np.ndarray:
    """Full-factorial grid in the unit box.

    Parameters
    ----------
    problem_or_n : Problem or int
        The problem (its number of variables) or the number of variables ``n``.
    levels : int or sequence of int
        Levels per variable (one value for all, or one per variable). One level is the
        midpoint 0.5; ``k >= 2`` levels are ``linspace(0, 1, k)`` (bounds included).

    Returns
    -------
    ndarray, shape (prod(levels), n)
        Unit-box points; the last variable varies fastest.
    """
    n = _n_vars(problem_or_n)
    if isinstance(levels, (int, np.integer)) and not isinstance(levels, bool):
        levels = [int(levels)] * n
    levels = list(levels)
    if len(levels) != n:
        raise ProblemError(f"levels has the wrong length; expected {n} instead of {len(levels)}")
    for i, k in enumerate(levels):
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ProblemError(f"levels[{i}] must be a positive integer; got {k!r}")
    axes = [np.array([0.5]) if k == 1 else np.linspace(0.0, 1.0, int(k)) for k in levels]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=-1)


def latin_hypercube(problem_or_n: Problem | int, n_samples: int, *, seed: int = 0,
                    centered: bool = False) -> np.ndarray:
    """Latin hypercube sample in the unit box, reproducible from ``seed``.

    Each variable's range is cut into ``n_samples`` equal strata and each stratum holds
    exactly one sample.

    Parameters
    ----------
    problem_or_n : Problem or int
        The problem or the number of variables ``n``.
    n_samples : int
        Number of samples.
    seed : int
        Seed of :func:`numpy.random.default_rng`; the same seed gives the same sample.
    centered : bool
        Put each sample at the centre of its stratum instead of uniformly inside it.

    Returns
    -------
    ndarray, shape (n_samples, n)
    """
    n = _n_vars(problem_or_n)
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ProblemError(f"n_samples must be a positive integer; got {n_samples!r}")
    rng = np.random.default_rng(seed)
    out = np.empty((int(n_samples), n))
    for j in range(n):
        perm = rng.permutation(int(n_samples))
        jitter = 0.5 if centered else rng.random(int(n_samples))
        out[:, j] = (perm + jitter) / n_samples
    return out


def space_filling(problem_or_n: Problem | int, n_samples: int, *, include: Sequence[Sequence[float]] = (),
                  seed: int = 0, n_candidates: int = 256) -> np.ndarray:
    """``n_samples`` points of the unit box spread away from each other and from ``include``.

    Greedy maximin over a Latin hypercube of ``n_candidates`` candidates (reproducible from
    ``seed``): each new point is the candidate farthest from the points chosen so far and
    from ``include`` (e.g. the initial point, which a training design starts from).

    Returns
    -------
    ndarray, shape (n_samples, n)
    """
    n = _n_vars(problem_or_n)
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 0:
        raise ProblemError(f"n_samples must be a non-negative integer; got {n_samples!r}")
    if n_samples == 0:
        return np.empty((0, n))
    cand = latin_hypercube(n, max(int(n_candidates), int(n_samples)), seed=seed)
    chosen = [np.asarray(p, dtype=float) for p in include]
    out = []
    for _ in range(int(n_samples)):
        if chosen:
            d = np.min(np.linalg.norm(cand[:, None, :] - np.array(chosen)[None], axis=2), axis=1)
        else:  # nothing to keep away from: the candidate nearest the centre starts
            d = -np.linalg.norm(cand - 0.5, axis=1)
        k = int(np.argmax(d))
        out.append(cand[k])
        chosen.append(cand[k])
        cand = np.delete(cand, k, axis=0)
    return np.array(out)


def design_points(problem: Problem, unit: np.ndarray) -> list[dict[str, float]]:
    """Map unit-box samples (shape ``(k, n)``) to physical points of ``problem``."""
    unit = np.asarray(unit, dtype=float)
    if unit.ndim != 2 or unit.shape[1] != problem.n_vars:
        raise ProblemError(f"unit samples have the wrong shape; expected (k, {problem.n_vars}) instead of {unit.shape}")
    if np.any(unit < 0) or np.any(unit > 1) or not np.all(np.isfinite(unit)):
        raise ProblemError("unit samples must lie in [0, 1]")
    return [problem.from_unit(u) for u in unit]


def results_table(points: Sequence[Mapping[str, float]], results: Sequence[EvalResult | Mapping]) -> list[dict]:
    """Rows of variables and metrics, one per evaluated point.

    Each row holds the variables, the metrics, ``"failed"`` (bool) and ``"reason"``.
    """
    if len(points) != len(results):
        raise ProblemError(f"points and results differ in length ({len(points)} vs {len(results)})")
    rows = []
    for i, (p, r) in enumerate(zip(points, results)):
        r = EvalResult.coerce(r, i)
        clash = sorted(set(p) & set(r.metrics))
        if clash:
            raise ProblemError(f"row {i}: metric {clash[0]!r} has the name of a variable")
        row = {k: float(v) for k, v in p.items()}
        row.update(r.metrics)
        row["failed"] = r.failed
        row["reason"] = r.failure_reason()
        rows.append(row)
    return rows


def run_doe(problem: Problem, evaluator: Evaluator, points: Sequence[Mapping[str, float]],
            fidelity: str = "low") -> list[dict]:
    """Evaluate ``points`` in one batch at ``fidelity`` and return the results table."""
    if fidelity not in FIDELITIES:
        raise ProblemError(f"fidelity must be one of {FIDELITIES}; got {fidelity!r}")
    pts = [dict(p) for p in points]
    for i, p in enumerate(pts):
        problem.to_unit(p, f"points[{i}]")
    results = problem.check_results(evaluator.evaluate(pts, fidelity), len(pts), fidelity)
    return results_table(pts, results)


@dataclass
class GridMap:
    """Values of one metric on a grid of two variables.

    Attributes
    ----------
    x_name, y_name, value_name : str
        Variable on the x axis, on the y axis, and the metric.
    x, y : ndarray, shapes (n_x,) and (n_y,)
        Sorted distinct values of the two variables.
    values : ndarray, shape (n_y, n_x)
        Aggregated metric; NaN where no (successful) row falls.
    counts : ndarray of int, shape (n_y, n_x)
        Rows aggregated in each cell.
    """

    x_name: str
    y_name: str
    value_name: str
    x: np.ndarray
    y: np.ndarray
    values: np.ndarray
    counts: np.ndarray


def pivot_grid(rows: Iterable[Mapping], x: str, y: str, value: str, *, agg: str = "mean",
               where: Mapping[str, float] | None = None, decimals: int = 12) -> GridMap:
    """Pivot a results table into a ``(y, x)`` grid of ``value`` for a design-space map.

    Parameters
    ----------
    rows : iterable of dict
        Results table (see :func:`results_table`).
    x, y : str
        Variables on the axes.
    value : str
        Metric to map.
    agg : {"mean", "min", "max"}
        How rows falling in the same cell (other variables differing) are combined.
    where : dict, optional
        Keep only rows whose listed variables equal these values.
    decimals : int
        Axis values are rounded to this many decimals before grouping.

    Returns
    -------
    GridMap
        Failed rows and NaN values are left out.
    """
    if agg not in ("mean", "min", "max"):
        raise ProblemError(f"agg must be 'mean', 'min' or 'max'; got {agg!r}")
    if x == y:
        raise ProblemError(f"x and y must be different variables; both are {x!r}")
    rows = list(rows)
    for name, what in ((x, "x"), (y, "y"), (value, "value")):
        if rows and not any(name in r for r in rows):
            raise ProblemError(f"{what}: unknown column {name!r}; columns are {sorted(rows[0])}")
    where = dict(where or {})
    for k in where:
        if rows and not any(k in r for r in rows):
            raise ProblemError(f"where: unknown column {k!r}")
    kept = []
    for r in rows:
        if r.get("failed"):
            continue
        if any(not math.isclose(float(r.get(k, np.nan)), float(v), rel_tol=1e-12, abs_tol=1e-12)
               for k, v in where.items()):
            continue
        val = float(r.get(value, np.nan))
        if not math.isfinite(val):
            continue
        kept.append((round(float(r[x]), decimals), round(float(r[y]), decimals), val))
    xs = np.array(sorted({k[0] for k in kept}))
    ys = np.array(sorted({k[1] for k in kept}))
    ix = {v: i for i, v in enumerate(xs.tolist())}
    iy = {v: i for i, v in enumerate(ys.tolist())}
    cells: dict[tuple[int, int], list[float]] = {}
    for xv, yv, val in kept:
        cells.setdefault((iy[yv], ix[xv]), []).append(val)
    values = np.full((ys.size, xs.size), np.nan)
    counts = np.zeros((ys.size, xs.size), dtype=int)
    fun = {"mean": np.mean, "min": np.min, "max": np.max}[agg]
    for (i, j), vals in cells.items():
        values[i, j] = float(fun(vals))
        counts[i, j] = len(vals)
    return GridMap(x, y, value, xs, ys, values, counts)
