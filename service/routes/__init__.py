"""One router per resource; :func:`service.app.create_app` mounts them under ``/v1``."""
from . import datasets, health, hf_requests, teams

__all__ = ["datasets", "health", "hf_requests", "teams"]
