"""Drivers: LF-only, HF-only and multi-fidelity optimization with an evaluator.

- :func:`run_low` / :func:`run_high`: single-fidelity optimization in the unit box with a
  derivative-free method (COBYQA by default, COBYLA) or SLSQP with batched finite
  differences of a non-tiny step, both suited to noisy metrics; repeated points are not
  re-evaluated and not counted.
- :func:`run_multifidelity`: loops :meth:`TrustRegion.ask` / :meth:`TrustRegion.tell`,
  solving subproblems in process with :func:`solve_subproblem`.

Every driver returns an :class:`~dfsm_core.optimize.problem.OptimizeResult` holding the
best feasible point evaluated (at the ranking fidelity), and warns with
:class:`~dfsm_core.optimize.problem.OptimizeWarning` instead of raising when it does not
converge.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass, fields
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from scipy.optimize import NonlinearConstraint, minimize

from .problem import (
    FIDELITIES,
    EvalResult,
    Evaluator,
    IterationRecord,
    OptimizeResult,
    OptimizeWarning,
    Problem,
    ProblemError,
    make_result,
    merit_value,
)
from .trust_region import TrustRegion, TrustRegionOptions, solve_subproblem

__all__ = [
    "SingleFidelityOptions",
    "run_low",
    "run_high",
    "run_single",
    "run_multifidelity",
    "SINGLE_METHODS",
]

#: Methods of :func:`run_single`.
SINGLE_METHODS: tuple[str, ...] = ("COBYQA", "COBYLA", "SLSQP")
_FAIL_PENALTY = 1.0e6


@dataclass(frozen=True)
class SingleFidelityOptions:
    """Options of :func:`run_single` (unit box, scaled values).

    Parameters
    ----------
    max_evals : int
        Budget of distinct evaluations.
    initial_radius : float
        Initial trust radius (COBYQA) / simplex size (COBYLA).
    radius_tol : float
        Final trust radius (COBYQA) / ``rho_end`` (COBYLA); 1 % of the range by default
        so that noise does not drive the method into tiny steps.
    fd_step : float
        Finite-difference step of SLSQP.
    maxiter : int
        SLSQP iterations.
    ftol : float
        SLSQP tolerance.
    feas_tol : float
        Feasibility tolerance of the scaled constraints when ranking points.
    penalty : float
        ℓ1 penalty weight of the merit recorded in the history.
    """

    max_evals: int = 200
    initial_radius: float = 0.2
    radius_tol: float = 1e-2
    fd_step: float = 1e-2
    maxiter: int = 100
    ftol: float = 1e-8
    feas_tol: float = 1e-6
    penalty: float = 10.0

    def __post_init__(self) -> None:
        for name in ("initial_radius", "radius_tol", "fd_step", "ftol", "penalty"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ProblemError(f"options.{name} must be a positive finite number; got {v!r}")
        for name in ("max_evals", "maxiter"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ProblemError(f"options.{name} must be a positive integer; got {v!r}")
        if self.fd_step > 0.5:
            raise ProblemError(f"options.fd_step must be <= 0.5; got {self.fd_step!r}")

    def to_dict(self) -> dict:
        """JSON-ready options."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> "SingleFidelityOptions":
        """Inverse of :meth:`to_dict`."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ProblemError(f"options: unknown field {unknown[0]!r}; expected some of {sorted(known)}")
        return cls(**dict(d))


class _BudgetExhausted(Exception):
    pass


class _SingleStore:
    """Distinct evaluations of one fidelity, cached by unit point."""

    def __init__(self, problem: Problem, evaluator: Evaluator, fidelity: str, max_evals: int,
                 penalty: float) -> None:
        self.problem = problem
        self.evaluator = evaluator
        self.fidelity = fidelity
        self.max_evals = max_evals
        self.penalty = penalty
        self.entries: dict[tuple, dict] = {}
        self.order: list[tuple] = []
        self.history: list[IterationRecord] = []
        self.best_merit = math.inf

    @staticmethod
    def key(u: np.ndarray) -> tuple:
        return tuple(np.round(np.asarray(u, dtype=float), 12).tolist())

    def evaluate(self, us: Sequence[np.ndarray]) -> list[dict]:
        keys = [self.key(u) for u in us]
        missing: dict[tuple, np.ndarray] = {}
        for k, u in zip(keys, us):
            if k not in self.entries and k not in missing:
                missing[k] = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        if missing:
            if len(self.order) + len(missing) > self.max_evals:
                raise _BudgetExhausted
            pts = list(missing.values())
            raw = self.evaluator.evaluate([self.problem.from_unit(u) for u in pts], self.fidelity)
            results = self.problem.check_results(raw, len(pts), self.fidelity)
            for (k, u), r in zip(missing.items(), results):
                reason = r.failure_reason(self.problem.metric_names)
                entry = {"u": u, "metrics": dict(r.metrics), "reason": reason, "values": None}
                self.entries[k] = entry
                self.order.append(k)
                if reason is None and self.problem.scales_resolved:
                    self._score(entry)
        return [self.entries[k] for k in keys]

    def _score(self, entry: dict) -> None:
        entry["values"] = self.problem.scaled(entry["metrics"])
        mer = merit_value(entry["values"], self.penalty)
        accepted = mer < self.best_merit
        self.best_merit = min(self.best_merit, mer)
        self.history.append(IterationRecord(
            iteration=len(self.history), center=[float(v) for v in entry["u"]], radius=None, merit=mer,
            accepted=accepted, n_lf=len(self.order) if self.fidelity == "low" else 0,
            n_hf=len(self.order) if self.fidelity == "high" else 0,
            note="new best" if accepted else ""))

    def resolve(self) -> None:
        for k in self.order:
            e = self.entries[k]
            if e["reason"] is None and e["values"] is None:
                self._score(e)

    def values(self, u: np.ndarray, fail: np.ndarray) -> np.ndarray:
        e = self.evaluate([u])[0]
        return e["values"] if e["values"] is not None else fail

    def best(self, feas_tol: float) -> dict | None:
        best, best_key = None, None
        for k in self.order:
            e = self.entries[k]
            if e["values"] is None:
                continue
            v = e["values"]
            viol = float(np.max(v[1:], initial=0.0))
            key = (0.0, float(v[0])) if viol <= feas_tol else (1.0, float(np.sum(np.maximum(v[1:], 0))), float(v[0]))
            if best_key is None or key < best_key:
                best, best_key = e, key
        return best


def run_single(problem: Problem, evaluator: Evaluator, fidelity: str,
               x0: Mapping[str, float] | Sequence[float] | None = None, *, method: str = "COBYQA",
               options: SingleFidelityOptions | None = None) -> OptimizeResult:
    """Optimize ``problem`` at one fidelity, in the unit box, counting distinct evaluations.

    Parameters
    ----------
    problem : Problem
        Single-objective problem.
    evaluator : Evaluator
        Called with ``fidelity``.
    fidelity : {"low", "high"}
        Fidelity to optimize.
    x0 : dict or array_like, optional
        Initial point (physical units); default ``problem.x0``.
    method : {"COBYQA", "COBYLA", "SLSQP"}
        COBYQA and COBYLA are derivative-free; SLSQP uses batched finite differences of
        step ``options.fd_step`` (one evaluator call per gradient).
    options : SingleFidelityOptions, optional

    Returns
    -------
    OptimizeResult
        Best feasible point evaluated. ``status``: 0 converged, 1 the method stopped
        without success, 2 budget ``max_evals`` reached, -1 evaluation failed at ``x0``.
    """
    if fidelity not in FIDELITIES:
        raise ProblemError(f"fidelity must be one of {FIDELITIES}; got {fidelity!r}")
    if method not in SINGLE_METHODS:
        raise ProblemError(f"method must be one of {SINGLE_METHODS}; got {method!r}")
    options = SingleFidelityOptions() if options is None else options
    problem.objective
    u0 = problem.to_unit(problem.x0 if x0 is None else x0, "x0")
    store = _SingleStore(problem, evaluator, fidelity, options.max_evals, options.penalty)
    first = store.evaluate([u0])[0]
    if first["reason"] is not None:
        return _finish_single(store, problem, options, -1,
                              f"{fidelity}-fidelity evaluation failed at x0: {first['reason']}", False, 0)
    if not problem.scales_resolved:
        problem = problem.with_scales(first["metrics"])
        store.problem = problem
    store.resolve()
    m = problem.n_constraints
    n = problem.n_vars
    f0 = first["values"]
    fail = np.concatenate([[abs(f0[0]) + _FAIL_PENALTY], np.full(m, _FAIL_PENALTY)])

    def f(u):
        return float(store.values(u, fail)[0])

    def g(u):
        return store.values(u, fail)[1:]

    def fd_jac(u):
        u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        steps = []
        for i in range(n):
            p = u.copy()
            p[i] = u[i] + options.fd_step if u[i] + options.fd_step <= 1.0 else u[i] - options.fd_step
            steps.append(p)
        ents = store.evaluate([u] + steps)
        v0 = ents[0]["values"] if ents[0]["values"] is not None else fail
        jac = np.empty((1 + m, n))
        for i, (p, e) in enumerate(zip(steps, ents[1:])):
            v = e["values"] if e["values"] is not None else fail
            jac[:, i] = (v - v0) / (p[i] - u[i])
        return jac

    bounds = [(0.0, 1.0)] * n
    status, message, success = 0, "", False
    try:
        if method == "COBYQA":
            cons = [NonlinearConstraint(g, -np.inf, 0.0)] if m else []
            res = minimize(f, u0, method="COBYQA", bounds=bounds, constraints=cons,
                           options={"maxfev": options.max_evals, "initial_tr_radius": options.initial_radius,
                                    "final_tr_radius": options.radius_tol, "disp": False})
        elif method == "COBYLA":
            cons = [{"type": "ineq", "fun": lambda u: -g(u)}] if m else []
            res = minimize(f, u0, method="COBYLA", bounds=bounds, constraints=cons,
                           options={"maxiter": options.max_evals, "rhobeg": options.initial_radius,
                                    "tol": options.radius_tol})
        else:
            cons = [{"type": "ineq", "fun": lambda u: -g(u), "jac": lambda u: -fd_jac(u)[1:]}] if m else []
            res = minimize(f, u0, method="SLSQP", jac=lambda u: fd_jac(u)[0], bounds=bounds, constraints=cons,
                           options={"maxiter": options.maxiter, "ftol": options.ftol})
        success = bool(res.success)
        status = 0 if success else 1
        message = f"{method}: {res.message}"
    except _BudgetExhausted:
        status, message = 2, f"not converged: {fidelity}-fidelity budget of max_evals={options.max_evals} reached"
    nit = len(store.history)
    return _finish_single(store, problem, options, status, message, success, nit)


def _finish_single(store: _SingleStore, problem: Problem, options: SingleFidelityOptions, status: int,
                   message: str, success: bool, nit: int) -> OptimizeResult:
    n_eval = len(store.order)
    n_lf = n_eval if store.fidelity == "low" else 0
    n_hf = n_eval if store.fidelity == "high" else 0
    best = store.best(options.feas_tol)
    if best is None:
        prob = problem if problem.scales_resolved else problem.with_scales({})
        first = store.entries[store.order[0]]
        nan = {k: float("nan") for k in prob.metric_names}
        res = make_result(prob, first["u"], nan, feas_tol=options.feas_tol, success=False, status=status,
                          message=message, n_lf=n_lf, n_hf=n_hf, nit=nit, history=store.history,
                          fidelity=store.fidelity)
    else:
        res = make_result(problem, best["u"], best["metrics"], feas_tol=options.feas_tol, success=success,
                          status=status, message=message, n_lf=n_lf, n_hf=n_hf, nit=nit,
                          history=store.history, fidelity=store.fidelity)
    if not res.success:
        warnings.warn(res.message, OptimizeWarning, stacklevel=3)
    return res


def run_low(problem: Problem, evaluator: Evaluator, x0: Mapping[str, float] | Sequence[float] | None = None,
            *, method: str = "COBYQA", options: SingleFidelityOptions | None = None) -> OptimizeResult:
    """Optimize on the low-fidelity model only (see :func:`run_single`)."""
    return run_single(problem, evaluator, "low", x0, method=method, options=options)


def run_high(problem: Problem, evaluator: Evaluator, x0: Mapping[str, float] | Sequence[float] | None = None,
             *, method: str = "COBYQA", options: SingleFidelityOptions | None = None) -> OptimizeResult:
    """Optimize on the high-fidelity model only (see :func:`run_single`)."""
    return run_single(problem, evaluator, "high", x0, method=method, options=options)


def run_multifidelity(problem: Problem | None, evaluator: Evaluator,
                      x0: Mapping[str, float] | Sequence[float] | None = None, *,
                      options: TrustRegionOptions | None = None, state: Mapping | None = None,
                      callback: Callable[[TrustRegion], Any] | None = None,
                      solver: Callable[..., Any] = solve_subproblem) -> OptimizeResult:
    """Run the multi-fidelity trust region to the end with ``evaluator``.

    Parameters
    ----------
    problem : Problem
        Single-objective problem (ignored when ``state`` is given).
    evaluator : Evaluator
        Evaluates LF (``"low"``) and HF (``"high"``) batches.
    x0 : dict or array_like, optional
        Initial point; default ``problem.x0``.
    options : TrustRegionOptions, optional
    state : dict, optional
        A :meth:`TrustRegion.state_dict` to resume from.
    callback : callable, optional
        ``callback(machine)`` after every reply (e.g. to persist ``machine.state_dict()``);
        returning ``True`` stops the run (status 6).
    solver : callable
        ``solver(subproblem, evaluate_low) -> SubproblemResult``.

    Returns
    -------
    OptimizeResult
        Best feasible HF point; ``n_lf``/``n_hf`` count distinct evaluations.
    """
    if state is not None:
        machine = TrustRegion.from_state(state)
    else:
        if problem is None:
            raise ProblemError("problem is required when no state is given")
        machine = TrustRegion(problem, x0, options)

    def evaluate_low(points: list[dict]) -> list[EvalResult]:
        return evaluator.evaluate(points, "low")

    while True:
        req = machine.ask()
        if req.kind == "done":
            break
        if req.kind == "lf_subproblem":
            machine.tell(solver(req.subproblem, evaluate_low), req.id)
        else:
            machine.tell(evaluator.evaluate([dict(p) for p in req.points], req.fidelity), req.id)
        if callback is not None and callback(machine) is True:
            machine.stop("stopped by the callback")
    res = machine.result()
    if not res.success:
        warnings.warn(res.message, OptimizeWarning, stacklevel=2)
    return res
