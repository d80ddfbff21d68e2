"""The Celery :class:`~service.orchestration.dispatch.Dispatcher`: messages by task name.

The control loop (:mod:`service.orchestration.runner`) never talks to a queue directly. It collects what a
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
                                         (queue ``lofi``; :mod:`service.orchestration.model_fits`); not
                                         part of the control loop, so not in the protocol
=======================================  =================================================

Re-sent work (the sweeper's) goes through ``send_once(name, *args)``: :class:`CeleryDispatcher`
sends the message only when no copy of it is still queued. It sets a Redis marker
``<prefix>dfsm:queued:<name>:<args>`` (``SET NX`` with the visibility timeout as expiry) and
sends only if the marker was not there; the task deletes the marker when a worker takes the
message (:func:`taken`). So a study that waits in a busy queue is not sent again every sweep.

A cancelled study's messages are taken back (:meth:`CeleryDispatcher.purge_study`, through
:func:`service.orchestration.studies.purge_cancelled`, which the API calls after the cancel's
commit): removed from the Redis queues, or revoked by task id when a worker already reserved
them.

:class:`CeleryDispatcher` sends Celery messages (the fan-out is a chord whose callback is
``advance`` with an error callback that advances the study too, so a failed header task never
hangs it). :class:`workers.executor.InProcessExecutor` runs the same functions in-process
(the embedded default).
"""
from __future__ import annotations

import base64
import json
import logging
from typing import Callable, Optional, Sequence

from service.store.worker_settings import CONTROL, HIFI, LOFI, QUEUES, get_worker_settings

__all__ = ["CeleryDispatcher", "taken", "marker_key"]

logger = logging.getLogger(__name__)


class CeleryDispatcher:
    """Sends Celery messages (by task name) on the ``control``, ``lofi`` and ``hifi`` queues.

    Parameters
    ----------
    app : celery.Celery
        The app whose broker receives the messages (:func:`workers.celery_app.make_celery`);
        the task functions need not be imported where messages are sent (the API).
    """

    def __init__(self, app):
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
        """The fit job of a DFSM model (``POST /v1/models``; :mod:`service.orchestration.model_fits`)."""
        self.app.send_task("dfsm.fit_model", args=(int(model_id),), queue=LOFI)

    def _redis(self):
        r = getattr(self, "_redis_client", None)
        if r is None:
            url = str(self.app.conf.broker_url or "")
            if not url.startswith(("redis://", "rediss://")):
                return None
            import redis

            r = self._redis_client = redis.Redis.from_url(url, socket_timeout=5, socket_connect_timeout=5)
        return r

    def purge_study(self, study_id: int, keep: Optional[Callable[[str, tuple], bool]] = None) -> dict:
        """Take the queued messages of study ``study_id`` out of the broker (a cancelled study).

        Every ``dfsm.advance``, ``dfsm.lofi`` and ``dfsm.hifi`` message of the study still waiting
        in a queue (a Redis list, every priority step) is removed (``LREM`` of that exact message,
        so one a worker takes at the same moment is either removed or taken, never both), its
        ``send_once`` marker with it; those a worker already holds (reserved, in the transport's
        ``unacked`` hash) are revoked by task id (``control.revoke``: the worker drops them
        instead of running them). ``keep(task, args)`` True leaves a message alone (an HF row
        that another study waits on). Without a Redis broker nothing is done. Returns
        ``{"removed": [(task, args), ...], "revoked": [(task, args), ...]}``.
        """
        out: dict = {"removed": [], "revoked": []}
        r = self._redis()
        if r is None:
            return out
        sid = int(study_id)
        prefix = str((self.app.conf.broker_transport_options or {}).get("global_keyprefix") or "")

        def mine(raw) -> Optional[tuple[str, tuple, str]]:
            try:
                message = json.loads(raw)
                task, args = _task_and_args(message)
            except Exception:  # noqa: BLE001 - not a Celery message of ours
                return None
            where = _STUDY_ARG.get(task)
            if where is None or len(args) <= where or args[where] != sid:
                return None
            if keep is not None and keep(task, args):
                return None
            return task, args, str((message.get("headers") or {}).get("id") or "")

        for queue in QUEUES:
            for key in [prefix + queue] + [f"{prefix}{queue}\x06\x16{p}" for p in (3, 6, 9)]:
                for raw in r.lrange(key, 0, -1):
                    hit = mine(raw)
                    if hit is not None and r.lrem(key, 1, raw):
                        out["removed"].append(hit[:2])
                        task, args = hit[:2]
                        r.delete(marker_key(task.split(".", 1)[1], *args[:2]))
        revoke = []
        for raw in r.hvals(prefix + "unacked"):
            try:
                payload = json.loads(raw)[0]
            except Exception:  # noqa: BLE001
                continue
            hit = mine(json.dumps(payload))
            if hit is not None and hit[2]:
                revoke.append(hit[2])
                out["revoked"].append(hit[:2])
        if revoke:
            self.app.control.revoke(revoke)
        return out

    def send_once(self, name: str, *args) -> bool:
        """Send ``name(*args)`` unless a copy sent this way is still queued; True if sent."""
        r = self._redis()
        if r is not None:
            ttl = max(60, int(get_worker_settings().visibility_timeout_s or 3600))
            try:
                if not r.set(marker_key(name, *args), b"1", nx=True, ex=ttl):
                    logger.debug("%s%s: a copy is still queued; not sent again", name, args)
                    return False
            except Exception:  # noqa: BLE001 - Redis trouble: sending twice is harmless, never sending is not
                logger.warning("could not check the queued marker of %s%s", name, args, exc_info=True)
        getattr(self, name)(*args)
        return True


#: Which argument of a task is the study id (the tasks purged when a study is cancelled).
_STUDY_ARG = {"dfsm.advance": 0, "dfsm.lofi": 0, "dfsm.hifi": 1}


def _task_and_args(message: dict) -> tuple[str, tuple]:
    """The task name and positional arguments of a Celery message (protocol 2, JSON, as the
    Redis transport stores it: the body base64-encoded)."""
    name = str((message.get("headers") or {}).get("task") or "")
    body = message.get("body") or ""
    if (message.get("properties") or {}).get("body_encoding") == "base64":
        body = base64.b64decode(body)
    decoded = json.loads(body)
    args = decoded[0] if isinstance(decoded, list) else decoded.get("args", ())
    return name, tuple(args)


def marker_key(name: str, *args) -> str:
    """The Redis key that says "``name(*args)`` sent by ``send_once`` is still queued"."""
    prefix = get_worker_settings().redis_key_prefix or ""
    return f"{prefix}dfsm:queued:{name}:" + ":".join(str(int(a)) if isinstance(a, (bool, int)) else str(a)
                                                    for a in args)


def taken(app, name: str, *args) -> None:
    """A worker took the message ``name(*args)``: forget its queued marker (best effort)."""
    url = str(app.conf.broker_url or "")
    if not url.startswith(("redis://", "rediss://")):
        return
    try:
        client = _MARKER_CLIENTS.get(url)
        if client is None:
            import redis

            client = _MARKER_CLIENTS[url] = redis.Redis.from_url(url, socket_timeout=5, socket_connect_timeout=5)
        client.delete(marker_key(name, *args))
    except Exception:  # noqa: BLE001 - the marker expires anyway
        logger.warning("could not clear the queued marker of %s%s", name, args, exc_info=True)


_MARKER_CLIENTS: dict = {}
