"""A trust-region subproblem solver for a low fidelity whose batches are cheap: :func:`solve_subproblem_batched`."""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping

import numpy as np
from scipy.optimize import minimize

from .problem import EvalResult, Problem
from .trust_region import Request, Subproblem, SubproblemResult

__all__ = ["solve_subproblem_batched"]


def _quad_features(d: np.ndarray) -> np.ndarray:
    """``[1, d_i, d_i d_j (i <= j)]`` of rows ``d`` (shape (k, n))."""
    k, n = d.shape
    cols = [np.ones(k)] + [d[:, i] for i in range(n)]
    cols += [d[:, i] * d[:, j] for i in range(n) for j in range(i, n)]
    return np.stack(cols, axis=1)


def _design(center: np.ndarray, half: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    """Axis points ``c +- h e_i`` and the ``2^n`` corners (a fraction of them for n > 5), in the box."""
    n = center.size
    pts = []
    for i in range(n):
        for sg in (1.0, -1.0):
            p = center.copy()
            p[i] += sg * half[i]
            pts.append(p)
    if n <= 5:
        signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * n, indexing="ij")).reshape(n, -1).T
    else:  # a deterministic spread of 2 n^2 sign patterns
        rng = np.random.default_rng(12345)
        signs = rng.choice([-1.0, 1.0], size=(2 * n * n, n))
    pts += [center + s * half for s in signs]
    return [np.clip(p, lo, hi) for p in pts]


def solve_subproblem_batched(subproblem: Subproblem | Request | Mapping,
                             evaluate_low: Callable[[list[dict]], list[EvalResult]] | Any, *,
                             rounds: int = 3, shrink: float = 0.5, line_points: int = 3) -> SubproblemResult:
    """Solve a trust-region subproblem with few, large batches of low-fidelity evaluations.

    Drop-in replacement of :func:`~dfsm_core.optimize.trust_region.solve_subproblem` for
    :func:`~dfsm_core.optimize.drivers.run_multifidelity` (``solver=``) when a batch of LF
    points costs little more than one (as with :class:`ControllerEvaluator`: 25 points
    cost about 3x one point) and the LF metrics are slightly noisy (rainflow DEL).

    Each round evaluates, in one batch, a central-composite design (``c +- h e_i`` and the
    ``2^n`` corners) of half-width ``h`` around the current best point, fits a quadratic
    model of every scaled value (objective and constraints) by least squares on the points
    of the round's box, minimizes the corrected model merit ``q_f + e_f + penalty *
    sum(max(q_g + e_g, 0))`` over the box (elastic SLSQP from the best points), and
    evaluates, in a second batch, the model minimizer and ``line_points - 1`` points on the
    segment towards it. The next round is centred at the best evaluated point with ``h``
    shrunk by ``shrink``. ``h`` starts at the trust radius. The candidate is the evaluated
    point with the lowest corrected merit (the centre when nothing beats it), so the result
    obeys the contract of the default solver. Deterministic.

    Parameters
    ----------
    subproblem : Subproblem, Request or dict
        The ``"lf_subproblem"`` request (or its payload).
    evaluate_low : callable or Evaluator
        ``f(points) -> list[EvalResult]`` at low fidelity, or an Evaluator.
    rounds : int
        Design rounds (each costs two LF batches).
    shrink : float
        Half-width factor between rounds.
    line_points : int
        Points evaluated per round on the segment from the round's centre to the model
        minimizer (the minimizer included).

    Returns
    -------
    SubproblemResult
    """
    if isinstance(subproblem, Request):
        subproblem = subproblem.subproblem
    if isinstance(subproblem, Mapping):
        subproblem = Subproblem.from_dict(subproblem)
    sub = subproblem
    prob = Problem.from_dict(sub.problem)
    names = prob.metric_names
    n = prob.n_vars
    m = prob.n_constraints
    c = np.asarray(sub.center, dtype=float)
    lo = np.asarray(sub.lower, dtype=float)
    hi = np.asarray(sub.upper, dtype=float)
    lfc = np.asarray(sub.lf_center, dtype=float)
    mu = float(sub.penalty)

    def corr(u):
        return sub.correction(u)

    def merit(v):
        return float(v[0] + mu * np.sum(np.maximum(v[1:], 0.0)))

    def key(u):
        return tuple(np.round(u, 12).tolist())

    store: dict[tuple, list] = {key(c): [c.copy(), lfc.copy(), None]}
    n_calls = 0
    messages = []

    def batch(us: list[np.ndarray]) -> None:
        nonlocal n_calls
        missing: dict[tuple, np.ndarray] = {}
        for u in us:
            k = key(u)
            if k not in store and k not in missing:
                missing[k] = u
        if not missing:
            return
        pts = list(missing.values())
        call = evaluate_low.evaluate if hasattr(evaluate_low, "evaluate") else None
        raw = call([prob.from_unit(u) for u in pts], "low") if call else evaluate_low([prob.from_unit(u) for u in pts])
        res = prob.check_results(raw, len(pts), "low")
        n_calls += len(pts)
        for (k, u), r in zip(missing.items(), res):
            ok = r.failure_reason(names) is None
            store[k] = [u.copy(), prob.scaled(r.metrics) if ok else None,
                        {q: r.metrics[q] for q in names} if ok else None]

    def best_entry():
        best, best_m = None, math.inf
        for k, (u, v, _) in store.items():
            if v is None or np.any(u < lo - 1e-12) or np.any(u > hi + 1e-12):
                continue
            mv = merit(v + corr(u))
            if mv < best_m:
                best, best_m = k, mv
        return best, best_m

    center = c.copy()
    half = np.maximum(hi - lo, 0.0) / 2.0
    half = np.minimum(np.full(n, float(sub.radius)), np.maximum(half, 1e-12))
    for rnd in range(max(1, int(rounds))):
        blo = np.maximum(lo, center - half)
        bhi = np.minimum(hi, center + half)
        batch(_design(center, half, blo, bhi))
        inside = [(u, v) for u, v, _ in store.values()
                  if v is not None and np.all(u >= blo - 1e-12) and np.all(u <= bhi + 1e-12)]
        scale = np.where(half > 0, half, 1.0)
        if len(inside) >= (n + 1) * (n + 2) // 2 + 1:
            D = np.array([(u - center) / scale for u, _ in inside])
            V = np.array([v for _, v in inside])
            F = _quad_features(D)
            coef = np.linalg.lstsq(F, V, rcond=None)[0]

            def model(u, coef=coef):
                return _quad_features(((u - center) / scale)[None])[0] @ coef + corr(u)
        else:  # too few usable points (failures): a linear model
            D = np.array([(u - center) / scale for u, _ in inside])
            V = np.array([v for _, v in inside])
            F = np.hstack([np.ones((len(inside), 1)), D])
            coef = np.linalg.lstsq(F, V, rcond=None)[0]

            def model(u, coef=coef):
                return np.concatenate([[1.0], (u - center) / scale]) @ coef + corr(u)

        def fun(z):
            return float(model(z[:n])[0] + mu * np.sum(z[n:]))

        def con(z):
            return z[n:] - model(z[:n])[1:]

        bounds = [(float(a), float(b)) for a, b in zip(blo, bhi)] + [(0.0, None)] * m
        starts = [center]
        bk, _ = best_entry()
        if bk is not None and key(center) != bk:
            starts.append(store[bk][0])
        best_u, best_val = None, math.inf
        for s0 in starts:
            z0 = np.concatenate([np.clip(s0, blo, bhi), np.maximum(model(np.clip(s0, blo, bhi))[1:], 0.0)])
            try:
                res = minimize(fun, z0, method="SLSQP", bounds=bounds,
                               constraints=[{"type": "ineq", "fun": con}] if m else [],
                               options={"maxiter": 200, "ftol": 1e-10})
                zu = np.clip(res.x[:n], blo, bhi)
                val = merit(model(zu))
                messages.append(str(res.message))
            except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
                messages.append(f"SLSQP stopped: {exc}")
                continue
            if val < best_val:
                best_u, best_val = zu, val
        if best_u is not None:
            k = max(1, int(line_points))
            batch([center + (best_u - center) * (j / k) for j in range(1, k + 1)])
        bk, _ = best_entry()
        center = store[bk][0].copy() if bk is not None else center
        half = half * shrink
    bk, bm = best_entry()
    if bk is None or merit(lfc + corr(c)) <= bm:
        return SubproblemResult(candidate=tuple(float(v) for v in c), metrics=None, n_lf=n_calls,
                                message="batched: no point better than the centre; " + "; ".join(messages[-2:]))
    u, _, metrics = store[bk]
    return SubproblemResult(candidate=tuple(float(v) for v in u), metrics=metrics, n_lf=n_calls,
                            message=f"batched quadratic model, {rounds} round(s); " + "; ".join(messages[-1:]))
