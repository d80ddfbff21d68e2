"""Resumable ask/tell drivers of the three study fidelities, with JSON state.

The control loop (:mod:`service.orchestration.runner`) drives every study the same way: rebuild the driver
from its persisted state, ``tell`` it the reply to the pending request, ``ask`` the next
request, persist the state. A request is a :class:`~dfsm_core.optimize.trust_region.Request`
of kind ``"lf"`` / ``"hf"`` (evaluate points), ``"lf_subproblem"`` (solve a trust-region
subproblem on the DFSM) or ``"done"``.

- ``multi``: :class:`TrustRegionDriver`, the :class:`~dfsm_core.optimize.TrustRegion`
  state machine that ``dfsm_core.studies`` runs too (one first-order consistent method; a
  refitted LF is announced with ``driver.machine.set_lf_version(v)`` between a ``tell`` and
  the next ``ask``).
- ``low`` / ``high``: :class:`SingleFidelityDriver` wraps the scipy-based
  :func:`~dfsm_core.optimize.drivers.run_single` (COBYQA, COBYLA, SLSQP), which is not an
  ask/tell machine, by *deterministic replay*: the state is the archive of evaluated points
  and their results; ``ask`` runs the driver from the start with an evaluator that answers
  from the archive and stops at the first point it does not know (that batch is the
  request). The methods are deterministic, so the replayed trajectory is the original one and
  a run resumed from any saved state ends exactly where an uninterrupted run ends. Replay
  costs the optimizer's own bookkeeping again at every step (milliseconds per evaluation),
  nothing of the evaluations.

Every driver answers ``result()`` (an :class:`~dfsm_core.optimize.OptimizeResult`) and
``history()`` (:class:`~dfsm_core.optimize.IterationRecord` list, for the iteration rows).
"""
from __future__ import annotations

import copy
import json
import math
import warnings
from typing import Any, Mapping, Sequence

import numpy as np

from dfsm_core.optimize import (
    EvalResult,
    IterationRecord,
    OptimizeResult,
    OptimizeWarning,
    Problem,
    Request,
    SingleFidelityOptions,
    TrustRegion,
    TrustRegionOptions,
)
from dfsm_core.optimize.drivers import run_single
from dfsm_core.optimize.problem import merit_value

__all__ = ["Driver", "TrustRegionDriver", "SingleFidelityDriver", "make_driver",
           "driver_from_state"]


class Driver:
    """Common interface (see the module docstring)."""

    kind: str

    def ask(self) -> Request:  # pragma: no cover - interface
        raise NotImplementedError

    def tell(self, reply: Any, request_id: int) -> bool:  # pragma: no cover - interface
        raise NotImplementedError

    def state_dict(self) -> dict:  # pragma: no cover - interface
        raise NotImplementedError

    def result(self) -> OptimizeResult:  # pragma: no cover - interface
        raise NotImplementedError

    def history(self) -> list[IterationRecord]:  # pragma: no cover - interface
        raise NotImplementedError

    def summary(self) -> dict:
        """Small progress figures for ``studies.progress``."""
        return {}


class TrustRegionDriver(Driver):
    """The multi-fidelity trust region (a pure state machine already)."""

    kind = "trust_region"

    def __init__(self, machine: TrustRegion):
        self.machine = machine

    @classmethod
    def new(cls, problem: Problem, x0: Any, options: TrustRegionOptions | None) -> "TrustRegionDriver":
        return cls(TrustRegion(problem, x0, options))

    @classmethod
    def from_state(cls, state: Mapping) -> "TrustRegionDriver":
        return cls(TrustRegion.from_state(state["machine"]))

    def ask(self) -> Request:
        return self.machine.ask()

    def tell(self, reply: Any, request_id: int) -> bool:
        return self.machine.tell(reply, request_id)

    def state_dict(self) -> dict:
        return {"kind": self.kind, "machine": self.machine.state_dict()}

    def result(self) -> OptimizeResult:
        return self.machine.result()

    def history(self) -> list[IterationRecord]:
        return self.machine.history

    def summary(self) -> dict:
        m = self.machine
        return {"iteration": m.iteration, "n_lf": m.n_lf, "n_hf": m.n_hf, "radius": m.radius,
                "center": m.center, "lf_version": m.lf_version}


class _NeedPoints(Exception):
    def __init__(self, points: list[dict]):
        super().__init__(f"{len(points)} point(s) not evaluated yet")
        self.points = points


def _point_key(point: Mapping[str, float]) -> str:
    # repr of floats round-trips exactly: a replayed point has the very same key
    return json.dumps({k: float(v) for k, v in point.items()}, sort_keys=True)


class _ReplayEvaluator:
    def __init__(self, archive: Mapping[str, dict], fidelity: str):
        self.archive = archive
        self.fidelity = fidelity

    def evaluate(self, points: list[dict], fidelity: str) -> list[EvalResult]:
        if fidelity != self.fidelity:
            raise RuntimeError(f"replay of a {self.fidelity}-fidelity study asked for fidelity {fidelity!r}")
        missing: dict[str, dict] = {}
        for p in points:
            k = _point_key(p)
            if k not in self.archive and k not in missing:
                missing[k] = {name: float(v) for name, v in p.items()}
        if missing:
            raise _NeedPoints(list(missing.values()))
        return [EvalResult.from_dict(copy.deepcopy(self.archive[_point_key(p)])) for p in points]


class SingleFidelityDriver(Driver):
    """``run_single`` (LF-only or HF-only study) as an ask/tell machine by replay."""

    kind = "single"

    def __init__(self, problem: Problem, fidelity: str, x0: Any = None, method: str = "COBYQA",
                 options: SingleFidelityOptions | None = None, *, _state: Mapping | None = None):
        if fidelity not in ("low", "high"):
            raise ValueError(f"a single-fidelity study runs at 'low' or 'high'; got {fidelity!r}")
        options = options or SingleFidelityOptions()
        if _state is None:
            u0 = problem.to_unit(problem.x0 if x0 is None else x0, "x0")
            x0d = problem.from_unit(u0)
            self._s: dict[str, Any] = {
                "kind": self.kind, "problem": problem.to_dict(), "fidelity": fidelity, "method": method,
                "options": options.to_dict(), "x0": x0d, "archive": {}, "order": [], "next_id": 0,
                "pending": None, "done": False,
            }
        else:
            self._s = copy.deepcopy(dict(_state))
        self.problem = Problem.from_dict(self._s["problem"])
        self.options = SingleFidelityOptions.from_dict(self._s["options"])
        self._result: OptimizeResult | None = None

    @classmethod
    def from_state(cls, state: Mapping) -> "SingleFidelityDriver":
        return cls(Problem.from_dict(state["problem"]), state["fidelity"], _state=state)

    @property
    def fidelity(self) -> str:
        return self._s["fidelity"]

    def _replay(self) -> OptimizeResult:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OptimizeWarning)
            return run_single(self.problem, _ReplayEvaluator(self._s["archive"], self.fidelity), self.fidelity,
                              self._s["x0"], method=self._s["method"], options=self.options)

    def ask(self) -> Request:
        s = self._s
        if s["pending"] is not None:
            return Request.from_dict(s["pending"])
        if s["done"]:
            return Request(kind="done", id=s["next_id"])
        try:
            self._result = self._replay()
        except _NeedPoints as need:
            kind = "lf" if self.fidelity == "low" else "hf"
            unit = [tuple(float(v) for v in self.problem.to_unit(p, "point", check_bounds=False))
                    for p in need.points]
            req = Request(kind=kind, id=s["next_id"], points=tuple(need.points), unit_points=tuple(unit))
            s["next_id"] += 1
            s["pending"] = req.to_dict()
            return req
        s["done"] = True
        return Request(kind="done", id=s["next_id"], status=self._result.status, message=self._result.message)

    def tell(self, reply: Any, request_id: int) -> bool:
        s = self._s
        pend = s["pending"]
        if pend is None or int(request_id) != int(pend["id"]):
            if pend is None or int(request_id) < int(pend["id"]):
                return False  # an answered request: a second tell is a no-op
            raise ValueError(f"request_id {request_id} does not match the pending request {pend['id']}")
        results = self.problem.check_results(list(reply), len(pend["points"]), self.fidelity)
        for p, r in zip(pend["points"], results):
            k = _point_key(p)
            if k not in s["archive"]:
                s["archive"][k] = r.to_dict()
                s["order"].append(k)
        s["pending"] = None
        return True

    def state_dict(self) -> dict:
        return copy.deepcopy(self._s)

    def result(self) -> OptimizeResult:
        if self._result is None:
            try:
                self._result = self._replay()
            except _NeedPoints:
                raise RuntimeError("the study has not finished: no result yet") from None
        return self._result

    def history(self) -> list[IterationRecord]:
        """One record per distinct evaluation, in evaluation order (as ``run_single`` records)."""
        s = self._s
        problem = self.problem
        recs: list[IterationRecord] = []
        best = math.inf
        n = 0
        for k in s["order"]:
            n += 1
            r = EvalResult.from_dict(s["archive"][k])
            point = json.loads(k)
            if not problem.scales_resolved:
                if r.failure_reason(problem.metric_names) is not None:
                    continue
                problem = problem.with_scales(r.metrics)
            if r.failure_reason(problem.metric_names) is not None:
                continue
            mer = merit_value(problem.scaled(r.metrics), self.options.penalty)
            accepted = mer < best
            best = min(best, mer)
            u = problem.to_unit(point, "point", check_bounds=False)
            recs.append(IterationRecord(
                iteration=len(recs), center=[float(v) for v in u], radius=None, merit=mer, accepted=accepted,
                n_lf=n if self.fidelity == "low" else 0, n_hf=n if self.fidelity == "high" else 0,
                note="new best" if accepted else ""))
        return recs

    def summary(self) -> dict:
        n = len(self._s["order"])
        return {"iteration": n, "n_lf": n if self.fidelity == "low" else 0, "n_hf": n if self.fidelity == "high" else 0}


def make_driver(fidelity: str, problem: Problem, x0: Any, *, tr_options: TrustRegionOptions | None = None,
                single_options: SingleFidelityOptions | None = None, method: str = "COBYQA") -> Driver:
    """A fresh driver for a study of ``fidelity`` (``"multi"``, ``"low"`` or ``"high"``);
    ``tr_options`` carries the HF budget ``max_hf`` of a ``multi`` study."""
    if fidelity == "multi":
        return TrustRegionDriver.new(problem, x0, tr_options)
    return SingleFidelityDriver(problem, fidelity, x0, method, single_options)


def driver_from_state(state: Mapping) -> Driver:
    """Rebuild a driver from :meth:`Driver.state_dict` output."""
    kind = state.get("kind")
    if kind == TrustRegionDriver.kind:
        return TrustRegionDriver.from_state(state)
    if kind == SingleFidelityDriver.kind:
        return SingleFidelityDriver.from_state(state)
    if kind == "staged_trust_region":
        raise ValueError("driver state kind 'staged_trust_region' (the staged trust region, removed) cannot be "
                         "resumed: start the study again")
    raise ValueError(f"unknown driver state kind {kind!r}")


def unit_to_point(problem: Problem, u: Sequence[float]) -> dict[str, float]:
    """Physical point of a unit-box vector (helper for iteration rows)."""
    return problem.from_unit(np.asarray(u, dtype=float))
