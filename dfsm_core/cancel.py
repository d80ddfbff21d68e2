"""Cooperative cancellation of long computations (simulations, OpenFAST runs).

The caller that may want to stop a computation passes a *cancel check* down: a callable that
returns ``True`` once the work should stop. The library never knows who asks (a service, a
queue, a user pressing Ctrl-C in a notebook); it only calls the check at safe points:

- :func:`dfsm_core.simulate.simulate`: every few hundred steps of the generic loop, and at
  every chunk boundary of the compiled loops (the loop is then run in chunks of at most
  :data:`CHUNK_STEPS` steps);
- :func:`dfsm_core.hf.openfast_runner.run_openfast`: about every 0.5 s while OpenFAST
  runs; a cancelled run's process group is killed.

A check is installed for a block of code with :func:`cancel_scope` (it applies to every
simulation the block runs in this thread, however deep the call), or given explicitly as
``should_stop=`` where a function takes it. When a check says stop, :class:`Cancelled` is
raised. It derives from ``BaseException`` (like ``KeyboardInterrupt``), so the
``except Exception`` blocks that turn a failed simulation into a failed *result* do not
swallow it: cancelled work has no result.

Checks should be cheap (they are called often); :class:`PollingCheck` wraps an expensive one
(a database query) so that it runs at most once per ``period`` seconds.
"""
from __future__ import annotations

import contextlib
import contextvars
import threading
import time
from typing import Callable, Iterator, Optional

__all__ = ["Cancelled", "CancelCheck", "cancel_scope", "current_check", "checkpoint", "PollingCheck",
           "CHUNK_STEPS"]

#: A cancel check: no arguments, ``True`` = stop now.
CancelCheck = Callable[[], bool]

#: Steps of a compiled simulation loop between two cancel checks.
CHUNK_STEPS = 2000

_current: contextvars.ContextVar[Optional[CancelCheck]] = contextvars.ContextVar("dfsm_cancel_check", default=None)


class Cancelled(BaseException):
    """The work was cancelled by its caller's cancel check (no result)."""


@contextlib.contextmanager
def cancel_scope(check: Optional[CancelCheck]) -> Iterator[None]:
    """Install ``check`` for the simulations this block runs (in this thread or task); nested
    scopes stop when either check says so."""
    if check is None:
        yield
        return
    outer = _current.get()
    combined = check if outer is None else (lambda: outer() or check())
    token = _current.set(combined)
    try:
        yield
    finally:
        _current.reset(token)


def current_check(explicit: Optional[CancelCheck] = None) -> Optional[CancelCheck]:
    """The check that applies here: ``explicit`` combined with the scope's, or either, or None."""
    scoped = _current.get()
    if explicit is None:
        return scoped
    if scoped is None:
        return explicit
    return lambda: explicit() or scoped()


def checkpoint(check: Optional[CancelCheck] = None, what: str = "the computation") -> None:
    """Raise :class:`Cancelled` if ``check`` (default: the scope's) says stop."""
    c = check if check is not None else _current.get()
    if c is not None and c():
        raise Cancelled(f"{what} was cancelled")


class PollingCheck:
    """A cancel check that asks ``probe`` at most once per ``period`` seconds and remembers a
    ``True`` (thread-safe; a probe that raises counts as "go on")."""

    def __init__(self, probe: Callable[[], bool], period: float = 1.0) -> None:
        self.probe, self.period = probe, float(period)
        self._last = -float("inf")
        self._stop = False
        self._lock = threading.Lock()

    def __call__(self) -> bool:
        if self._stop:
            return True
        now = time.monotonic()
        if now - self._last < self.period:
            return False
        with self._lock:
            if now - self._last < self.period:
                return self._stop
            self._last = now
            try:
                self._stop = bool(self.probe())
            except Exception:  # noqa: BLE001 - a failed probe must not stop good work
                self._stop = False
        return self._stop

    def cancel(self) -> None:
        """Say stop from outside (e.g. a heartbeat thread that saw the cancellation)."""
        self._stop = True
