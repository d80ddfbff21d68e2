"""The Celery application: Redis broker and result backend, queues ``control``, ``lofi``, ``hifi``.

Start workers with ``dfsm worker [--queues control,lofi,hifi]`` or directly::

    celery -A workers.celery_app worker -Q control,lofi,hifi -c 2

Reliability settings (Celery user guide, "Tasks" and "Using Redis"):

- ``task_acks_late=True``: a message is acknowledged after its task returned, so a worker that
  dies mid-task leaves it to be delivered again;
- ``task_reject_on_worker_lost=True``: a pool child killed (signal, OOM, hard time limit) makes
  the parent requeue the message instead of acknowledging it;
- ``worker_prefetch_multiplier=1``: a worker reserves one message per process, so a long HF
  simulation does not hold other messages hostage;
- the retry cap lives in the database (``evaluations.attempts``, ``studies.attempts``): a
  redelivered message is harmless (the claim is conditional) and work lost too often is failed
  with a reason by the sweeper, never retried forever;
- Redis ``visibility_timeout`` above every hard time limit (``DFSM_VISIBILITY_TIMEOUT_S``),
  or Redis would hand a still-running simulation to a second worker;
- hard/soft time limits per queue (``DFSM_HF_TIME_LIMIT_S``, ``DFSM_LF_TIME_LIMIT_S``; the
  prefork pool enforces them, ``--pool=solo`` does not);
- the sweeper (:func:`service.orchestration.runner.sweep`) runs in a timer thread of every worker that
  consumes ``control`` (every ``DFSM_SWEEP_INTERVAL_S``), and as the beat task ``dfsm.sweep``
  for deployments that run ``celery beat`` instead. Sweeping twice is harmless.

Clients never read Celery results: they poll the database (the API). Results are stored only
for the chord of an HF fan-out (the header tasks' results count the chord down).
"""
from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import threading

from celery import Celery
from celery.signals import celeryd_after_setup, worker_process_init, worker_ready, worker_shutdown
from kombu import Queue

from dfsm_core.hf.openfast_runner import _VERSION
from service.orchestration.model_fits import sweep_models
from service.orchestration.sweeper import sweep
from service.store.settings import get_settings
from service.store.worker_settings import CONTROL, HIFI, LOFI, QUEUES, get_worker_settings

from . import tasks

__all__ = ["app", "make_celery"]

logger = logging.getLogger(__name__)


def make_celery(redis_url: str | None = None) -> Celery:
    """A configured Celery app for ``redis_url`` (default: the settings' ``REDIS_URL``)."""
    settings = get_settings()
    w = get_worker_settings()
    url = redis_url or settings.redis_url or "memory://"
    backend = url if url.startswith(("redis://", "rediss://")) else "cache+memory://"
    celery = Celery("dfsm", broker=url, backend=backend, include=["workers.tasks"])
    transport: dict = {"visibility_timeout": int(w.visibility_timeout_s)}
    if w.redis_key_prefix:
        transport["global_keyprefix"] = w.redis_key_prefix
    celery.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_queues=tuple(Queue(q) for q in QUEUES),
        task_default_queue=CONTROL,
        task_routes={
            "dfsm.advance": {"queue": CONTROL},
            "dfsm.sweep": {"queue": CONTROL},
            "dfsm.hf_chord_error": {"queue": CONTROL},
            "dfsm.lofi": {"queue": LOFI},
            "dfsm.hifi": {"queue": HIFI},
            "dfsm.fit_model": {"queue": LOFI},
        },
        broker_transport_options=transport,
        result_backend_transport_options=transport,
        result_expires=max(86400, int(w.visibility_timeout_s) * 2),
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        task_ignore_result=True,
        broker_connection_retry_on_startup=True,
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        beat_schedule={
            "dfsm-sweep": {"task": "dfsm.sweep", "schedule": max(w.sweep_interval_s, 1.0)},
        },
    )
    return celery


app = make_celery()


# ----------------------------------------------------------------------------- sweeper timer
_timer: dict = {}


def _consumes_control(sender) -> bool:
    try:
        names = set(sender.app.amqp.queues.consume_from)
    except Exception:  # noqa: BLE001 - unknown shape: sweep anyway (it is harmless)
        return True
    return not names or CONTROL in names


@worker_ready.connect
def _start_sweeper(sender=None, **kwargs) -> None:
    interval = get_worker_settings().sweep_interval_s
    if interval <= 0 or not _consumes_control(sender):
        return
    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(interval):
            try:
                sweep(tasks.context())
                sweep_models(tasks.context())
            except Exception:  # noqa: BLE001 - the next round retries
                logger.exception("sweeper round failed")

    t = threading.Thread(target=loop, name="dfsm sweeper", daemon=True)
    _timer.update(stop=stop, thread=t)
    t.start()
    logger.info("dfsm sweeper started (every %g s)", interval)


@worker_shutdown.connect
def _stop_sweeper(**kwargs) -> None:
    stop = _timer.get("stop")
    if stop is not None:
        stop.set()


@worker_process_init.connect
def _fresh_connections(**kwargs) -> None:
    # a forked pool child must not share the parent's database connections
    tasks.reset_context()




# ----------------------------------------------------------------------------- OpenFAST check
def check_openfast(executable: str | None = None) -> str | None:
    """Check the OpenFAST a ``hifi`` worker would run; returns its version (None: none configured).

    ``executable`` (default ``$DFSM_OPENFAST``) is *configured*: it must exist and answer
    ``-v`` with a version banner, else :class:`RuntimeError` says what is wrong. Without a
    configured one, ``openfast`` on PATH is checked the same way when present; when absent the
    worker only logs that ``openfast``-backend studies will fail (it may serve ``reference``
    studies alone).
    """
    exe = executable or os.environ.get("DFSM_OPENFAST") or None
    configured = exe is not None
    if exe is None:
        exe = shutil.which("openfast")
        if exe is None:
            logger.warning("no OpenFAST: DFSM_OPENFAST is unset and 'openfast' is not on PATH; HF tasks of "
                           "studies with hf.backend 'openfast' will fail unless their spec names hf.executable")
            return None
    where = "DFSM_OPENFAST" if configured else "PATH"
    path = exe if os.sep in exe else shutil.which(exe)
    if path is None or not os.path.isfile(path) or not os.access(path, os.X_OK):
        raise RuntimeError(f"OpenFAST executable {exe!r} ({where}) not found or not executable: mount it into the "
                           "worker (or add it to the image) and point DFSM_OPENFAST at it")
    try:
        proc = subprocess.run([path, "-v"], capture_output=True, timeout=120, stdin=subprocess.DEVNULL)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise RuntimeError(f"OpenFAST executable {path} ({where}) cannot run '-v': {exc}") from None
    text = (proc.stdout + proc.stderr).decode("latin-1")
    m = _VERSION.search(text)
    if proc.returncode != 0 or m is None:
        tail = "\n".join(text.strip().splitlines()[-8:]) or "(no output)"
        raise RuntimeError(f"OpenFAST executable {path} ({where}) fails '-v' (exit status {proc.returncode}, "
                           f"no version banner); missing shared libraries? Its output:\n{tail}")
    logger.info("OpenFAST %s at %s", m.group(1), path)
    return m.group(1)


@celeryd_after_setup.connect
def _check_openfast_at_start(sender=None, instance=None, **kwargs) -> None:
    try:
        names = set(instance.app.amqp.queues.consume_from) if instance is not None else set()
    except Exception:  # noqa: BLE001
        names = set()
    if names and HIFI not in names:
        return
    try:
        check_openfast()
    except RuntimeError as exc:
        logger.critical("worker start refused: %s", exc)
        print(f"dfsm worker: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
