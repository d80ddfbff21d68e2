"""The composition root of the service: which dispatcher sends the work.

The API and the CLI call the orchestration layer (:mod:`service.orchestration`) with a
:class:`~service.orchestration.dispatch.Dispatcher`; this module (with :mod:`service.app`'s
``create_app`` and the CLI entry points, :mod:`service.cli_admin`) is the only place of
:mod:`service` that knows the task adapters of :mod:`workers`.
"""
from __future__ import annotations

from typing import Any

from workers.dispatch import CeleryDispatcher
from workers.executor import InProcessExecutor

__all__ = ["make_dispatcher"]


def make_dispatcher(settings: Any, sessions: Any, artifacts: Any):
    """Celery (``settings.redis_url`` set) or a started in-process executor (embedded default)."""
    if settings.redis_url:
        # the Celery app (kombu, its Redis transport) is loaded only by a deployment with Redis
        from workers.celery_app import make_celery

        return CeleryDispatcher(make_celery(settings.redis_url))
    ex = InProcessExecutor(sessions, artifacts)
    ex.start()
    ex.recover()
    return ex
