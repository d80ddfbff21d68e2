"""The embedded default: the tasks of :mod:`service.orchestration.runner` run in-process, without Redis.

:class:`InProcessExecutor` is a :class:`~service.orchestration.dispatch.Dispatcher` backed by one FIFO
queue and one thread (or the caller's thread): ``dfsm run`` drains it in the foreground,
``dfsm serve`` (and the API tests) in a background thread. Work is done one task at a time
in the order it was sent, so a study run this way is deterministic, and it is the very code
the Celery workers run (same functions, same database writes): only the transport differs.

- ``hifi_fanout`` queues the HF tasks, then the ``advance`` that the chord callback would
  send; a task that raises is logged and the callback still runs (the chord error callback
  of the Celery path does the same).
- The sweeper runs at start (:meth:`recover`: lost work of an earlier process whose claims
  went stale is put back, studies left waiting are advanced) and every
  ``DFSM_SWEEP_INTERVAL_S`` while the background thread lives.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any, Callable, Optional, Sequence

from sqlalchemy import select
from sqlalchemy.orm import sessionmaker

from service.store.models import Study, StudyStatus
from service.store.session import session_scope

from service.store.worker_settings import WorkerSettings, get_worker_settings
from service.orchestration.plan_cache import PlanCache
from service.orchestration.context import Context
from service.orchestration.model_fits import queued_models, run_model_fit, sweep_models
from service.orchestration.hifi import run_hifi
from service.orchestration.lofi import run_lofi
from service.orchestration.runner import advance
from service.orchestration.sweeper import sweep

__all__ = ["InProcessExecutor"]

logger = logging.getLogger(__name__)


class InProcessExecutor:
    """Runs the study tasks in this process (see the module docstring).

    Parameters
    ----------
    sessions : sessionmaker
        Sessions on the service database.
    artifacts : service.store.artifacts.ArtifactStore
        Where HF time series and fitted models go.
    config : WorkerSettings, optional
        Heartbeat, stale and sweep settings (default: from the environment).
    plans : PlanCache, optional
        Plan cache (default: a new one).
    """

    def __init__(self, sessions: sessionmaker, artifacts: Any, config: Optional[WorkerSettings] = None,
                 plans: Optional[PlanCache] = None) -> None:
        self.config = config or get_worker_settings()
        self.ctx = Context(sessions=sessions, dispatcher=self, config=self.config, plans=plans or PlanCache(),
                           artifacts=artifacts)
        self._queue: deque[tuple[str, Callable[[], Any]]] = deque()
        self._cv = threading.Condition()
        self._thread: Optional[threading.Thread] = None
        self._stop = False
        self._busy = False
        self.executed = 0
        self.errors: list[str] = []

    # ------------------------------------------------------------------ Dispatcher
    def _put(self, label: str, fn: Callable[[], Any]) -> None:
        with self._cv:
            self._queue.append((label, fn))
            self._cv.notify_all()

    def advance(self, study_id: int, redispatch: bool = False) -> None:
        self._put(f"advance({study_id})", lambda: advance(self.ctx, study_id, redispatch))

    def lofi(self, study_id: int, request_id: int) -> None:
        self._put(f"lofi({study_id}, {request_id})", lambda: run_lofi(self.ctx, study_id, request_id))

    def hifi_fanout(self, study_id: int, evaluation_ids: Sequence[int]) -> None:
        for e in evaluation_ids:
            self._put(f"hifi({e})", lambda e=e: run_hifi(self.ctx, e, study_id, True))
        self.advance(study_id)  # the chord callback

    def hifi(self, evaluation_id: int, study_id: int) -> None:
        self._put(f"hifi({evaluation_id})", lambda: run_hifi(self.ctx, evaluation_id, study_id, False))

    def fit_model(self, model_id: int) -> None:
        """The fit job of a DFSM model (``POST /v1/models``; :mod:`service.orchestration.model_fits`)."""
        self._put(f"fit_model({model_id})", lambda: run_model_fit(self.ctx, model_id))

    def send_once(self, name: str, *args: Any) -> bool:
        """``name(*args)`` unless the same task is still in the queue (the sweeper's re-sends)."""
        label = f"{name}({args[0]})" if args else name
        with self._cv:
            if any(queued == label for queued, _ in self._queue):
                return False
        getattr(self, name)(*args)
        return True

    # ------------------------------------------------------------------ running
    def _run_one(self, label: str, fn: Callable[[], Any]) -> None:
        try:
            outcome = fn()
            logger.debug("%s: %s", label, outcome)
        except Exception as exc:  # noqa: BLE001 - one failed task never stops the executor
            logger.exception("in-process task %s failed", label)
            self.errors.append(f"{label}: {type(exc).__name__}: {exc}")
        finally:
            self.executed += 1

    def run_pending(self, max_tasks: Optional[int] = None, until: Optional[Callable[[], bool]] = None,
                    on_task: Optional[Callable[[str], Any]] = None) -> int:
        """Run queued tasks in the calling thread until the queue is empty (or ``until()``)."""
        n = 0
        while max_tasks is None or n < max_tasks:
            if until is not None and until():
                break
            with self._cv:
                if not self._queue:
                    break
                label, fn = self._queue.popleft()
                self._busy = True
            try:
                self._run_one(label, fn)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()
            n += 1
            if on_task is not None:
                on_task(label)
        return n

    @property
    def idle(self) -> bool:
        with self._cv:
            return not self._queue and not self._busy

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until the queue is empty and no task runs (background mode); False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._queue or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def recover(self) -> None:
        """Sweep once and advance every study left queued or waiting (start-up of a process)."""
        try:
            sweep(self.ctx)
            with session_scope(self.ctx.sessions) as s:
                ids = list(s.scalars(select(Study.id).where(
                    Study.status.in_([StudyStatus.QUEUED.value, StudyStatus.AWAITING_HF.value]))))
            for sid in ids:
                self.advance(sid, redispatch=True)
        except Exception:  # noqa: BLE001 - recovery is best effort; the sweeper retries
            logger.exception("in-process executor: recovery sweep failed")
        self._recover_models()

    def _recover_models(self) -> None:
        """Sweep the model fits once and send every fit left queued (start-up of a process)."""
        try:
            swept = sweep_models(self.ctx)  # sends what it requeues or kicks
            sent = set(swept["models_requeued"]) | set(swept["models_kicked"])
            for mid in queued_models(self.ctx.sessions):
                if mid not in sent:
                    self.fit_model(mid)
        except Exception:  # noqa: BLE001 - best effort, as above
            logger.exception("in-process executor: model recovery failed")

    def start(self) -> "InProcessExecutor":
        """Run the queue in a background thread (for ``dfsm serve`` and the API)."""
        if self._thread is not None:
            return self
        self._stop = False
        self._thread = threading.Thread(target=self._loop, name="dfsm in-process executor", daemon=True)
        self._thread.start()
        return self

    def _loop(self) -> None:
        interval = self.config.sweep_interval_s
        next_sweep = time.monotonic() + interval if interval > 0 else float("inf")
        while True:
            with self._cv:
                while not self._queue and not self._stop:
                    wait = next_sweep - time.monotonic()
                    if wait <= 0:
                        break
                    self._cv.wait(min(wait, 3600.0))
                if self._stop:
                    return
                item = self._queue.popleft() if self._queue else None
                self._busy = item is not None
            if item is not None:
                try:
                    self._run_one(*item)
                finally:
                    with self._cv:
                        self._busy = False
                        self._cv.notify_all()
            if time.monotonic() >= next_sweep:
                self._run_one("sweep", lambda: sweep(self.ctx))
                self._run_one("sweep models", lambda: _sweep_models(self.ctx))
                next_sweep = time.monotonic() + interval

    def stop(self, timeout: float = 30.0) -> None:
        """Stop the background thread after the task it runs (queued tasks are dropped; the
        database keeps the studies, which the next process recovers)."""
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None


def _sweep_models(ctx: Context) -> dict:
    return sweep_models(ctx)
