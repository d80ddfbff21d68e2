"""How the control loop sends work: the :class:`Dispatcher` protocol and its Celery implementation.

The control loop (:mod:`workers.runner`) never talks to a queue directly. It collects what a
step needs sent and hands it to a dispatcher *after* the database commit:

=======================================  =================================================
``advance(study_id, redispatch=False)``  one control step (queue ``control``)
``lofi(study_id, request_id)``           the LF work of a pending request (queue ``lofi``):
                                         a trust-region subproblem or a batch of LF points
``hifi_fanout(study_id, evaluation_ids)``  one HF task per evaluation row (queue ``hifi``),
                                         then ``advance(study_id)`` once all of them ended
``hifi(evaluation_id, study_id)``        one HF task alone (re-sent work); it advances the
                                         studies waiting on the row itself
``fit_model(model_id)``                  the fit of a DFSM model asked for over the API
                                         (queue ``lofi``; :mod:`workers.model_fits`); not
                                         part of the control loop, so not in the protocol
=======================================  =================================================

:class:`CeleryDispatcher` sends Celery messages (the fan-out is a chord whose callback is
``advance`` with an error callback that advances the study too, so a failed header task never
hangs it). :class:`workers.executor.InProcessExecutor` runs the same functions in-process
(the embedded default).
"""
from __future__ import annotations

import logging
from typing import Protocol, Sequence, runtime_checkable

from .config import CONTROL, HIFI, LOFI

__all__ = ["Dispatcher", "CeleryDispatcher", "RecordingDispatcher"]

logger = logging.getLogger(__name__)


@runtime_checkable
class Dispatcher(Protocol):
    """Sends the work of the control loop (see the module docstring)."""

    def advance(self, study_id: int, redispatch: bool = False) -> None: ...

    def lofi(self, study_id: int, request_id: int) -> None: ...

    def hifi_fanout(self, study_id: int, evaluation_ids: Sequence[int]) -> None: ...

    def hifi(self, evaluation_id: int, study_id: int) -> None: ...


class CeleryDispatcher:
    """Sends Celery messages (by task name) on the ``control``, ``lofi`` and ``hifi`` queues.

    Parameters
    ----------
    app : celery.Celery, optional
        The app whose broker receives the messages (default :data:`workers.celery_app.app`);
        the task functions need not be imported where messages are sent (the API).
    """

    def __init__(self, app=None):
        if app is None:
            from .celery_app import app as default_app

            app = default_app
        self.app = app

    def _sig(self, name: str, args: tuple, queue: str, immutable: bool = True):
        return self.app.signature(name, args=args, immutable=immutable, queue=queue)

    def advance(self, study_id: int, redispatch: bool = False) -> None:
        self.app.send_task("dfsm.advance", args=(int(study_id), bool(redispatch)), queue=CONTROL)

    def lofi(self, study_id: int, request_id: int) -> None:
        self.app.send_task("dfsm.lofi", args=(int(study_id), int(request_id)), queue=LOFI)

    def hifi_fanout(self, study_id: int, evaluation_ids: Sequence[int]) -> None:
        from celery import chord

        ids = [int(e) for e in evaluation_ids]
        if not ids:
            self.advance(study_id)
            return
        header = [self._sig("dfsm.hifi", (e, int(study_id), True), HIFI) for e in ids]
        body = self._sig("dfsm.advance", (int(study_id), False), CONTROL)
        body.link_error(self.app.signature("dfsm.hf_chord_error", args=(int(study_id),), queue=CONTROL))
        chord(header, body, app=self.app).apply_async()

    def hifi(self, evaluation_id: int, study_id: int) -> None:
        self.app.send_task("dfsm.hifi", args=(int(evaluation_id), int(study_id), False), queue=HIFI)

    def fit_model(self, model_id: int) -> None:
        """The fit job of a DFSM model (``POST /v1/models``; :mod:`workers.model_fits`)."""
        self.app.send_task("dfsm.fit_model", args=(int(model_id),), queue=LOFI)


class RecordingDispatcher:
    """Collects the calls instead of sending them (tests, and the runner's after-commit buffer)."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def advance(self, study_id: int, redispatch: bool = False) -> None:
        self.calls.append(("advance", int(study_id), bool(redispatch)))

    def lofi(self, study_id: int, request_id: int) -> None:
        self.calls.append(("lofi", int(study_id), int(request_id)))

    def hifi_fanout(self, study_id: int, evaluation_ids: Sequence[int]) -> None:
        self.calls.append(("hifi_fanout", int(study_id), tuple(int(e) for e in evaluation_ids)))

    def hifi(self, evaluation_id: int, study_id: int) -> None:
        self.calls.append(("hifi", int(evaluation_id), int(study_id)))

    def fit_model(self, model_id: int) -> None:
        self.calls.append(("fit_model", int(model_id)))

    def replay(self, target: Dispatcher) -> None:
        """Send every collected call to ``target`` in order, then forget them."""
        calls, self.calls = self.calls, []
        for name, *args in calls:
            getattr(target, name)(*args)
