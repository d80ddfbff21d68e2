"""Plans by spec content, built once per process: :class:`PlanCache` (and its builder, :func:`build_plan`)."""
from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any, Callable, Mapping, Optional

from .plans import Plan, spec_digest
from .study_specs import plan_from_spec

__all__ = ["PlanCache", "build_plan", "Builder"]


Builder = Callable[[Mapping[str, Any], Optional[str]], Plan]


def build_plan(spec: Mapping[str, Any], model_path: Optional[str] = None) -> Plan:
    """The plan of a stored study spec, through :mod:`dfsm_core.studies`.

    ``model_path`` is the study's fitted DFSM (see :func:`service.orchestration.study_specs.plan_from_spec`).

    Raises
    ------
    PlanBuildError
        The spec does not make a study (its message names the field).
    """
    return plan_from_spec(spec, model_path)


class PlanCache:
    """Plans by spec content, built once per process (LRU of ``size`` plans, thread-safe)."""

    def __init__(self, builder: Builder | None = None, size: int = 8) -> None:
        self.builder = builder or build_plan
        self.size = size
        self._plans: "OrderedDict[str, Plan]" = OrderedDict()
        self._lock = threading.Lock()
        self._building: dict[str, threading.Lock] = {}

    def get(self, spec: Mapping[str, Any], model_path: Optional[str] = None) -> Plan:
        key = spec_digest(spec) + "|" + (str(model_path) if model_path else "")
        with self._lock:
            plan = self._plans.get(key)
            if plan is not None:
                self._plans.move_to_end(key)
                return plan
            lock = self._building.setdefault(key, threading.Lock())
        with lock:  # one build per spec even when threads ask at once
            with self._lock:
                plan = self._plans.get(key)
            if plan is None:
                plan = self.builder(spec, model_path)
                with self._lock:
                    self._plans[key] = plan
                    while len(self._plans) > self.size:
                        self._plans.popitem(last=False)
            with self._lock:
                self._building.pop(key, None)
        return plan

    def clear(self) -> None:
        with self._lock:
            self._plans.clear()
