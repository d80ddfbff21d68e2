"""How the control loop asks for work to be sent: the :class:`Dispatcher` interface.

The control loop (:mod:`service.orchestration.runner`) and the API never talk to a queue. A
step collects what it needs sent in a :class:`RecordingDispatcher` and replays it into the
process's dispatcher *after* the database commit (a message must never name a row that is
not committed). The dispatchers themselves are the task adapters' (:mod:`workers.dispatch`:
Celery messages by task name; :mod:`workers.executor`: in-process), built by the
composition roots (:mod:`service.wiring`) and handed down.

=======================================  =================================================
``advance(study_id, redispatch=False)``  one control step (queue ``control``)
``lofi(study_id, request_id)``           the LF work of a pending request (queue ``lofi``)
``hifi_fanout(study_id, evaluation_ids)``  one HF task per evaluation row, then ``advance``
``hifi(evaluation_id, study_id)``        one HF task alone (re-sent work)
``fit_model(model_id)``                  the fit of a DFSM model asked for over the API
``send_once(name, *args)`` (optional)    send unless a copy is still queued (the sweeper)
``purge_study(study_id, keep)`` (opt.)   take a cancelled study's queued messages back
                                         (:func:`~service.orchestration.studies.purge_cancelled`)
=======================================  =================================================
"""
from __future__ import annotations

from typing import Protocol, Sequence, runtime_checkable

__all__ = ["Dispatcher", "RecordingDispatcher", "send_once"]


@runtime_checkable
class Dispatcher(Protocol):
    """Sends the work of the control loop (see the module docstring)."""

    def advance(self, study_id: int, redispatch: bool = False) -> None: ...

    def lofi(self, study_id: int, request_id: int) -> None: ...

    def hifi_fanout(self, study_id: int, evaluation_ids: Sequence[int]) -> None: ...

    def hifi(self, evaluation_id: int, study_id: int) -> None: ...


def send_once(dispatcher, name: str, *args) -> None:
    """``dispatcher.send_once`` where it has one, else the plain call."""
    fn = getattr(dispatcher, "send_once", None)
    if fn is not None:
        fn(name, *args)
    else:
        getattr(dispatcher, name)(*args)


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
