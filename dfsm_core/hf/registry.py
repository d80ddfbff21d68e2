"""The registry of HF backends: :func:`get_backend` builds one by name."""
from __future__ import annotations

import inspect
import re
from typing import Any, Callable

from .._validation import DFSMError
from .external import ExternalBackend
from .openfast import OpenFASTBackend
from .reference import ReferenceBackend

__all__ = ["get_backend", "register_backend", "available_backends"]

_REGISTRY: dict[str, Callable[..., Any]] = {
    "reference": ReferenceBackend,
    "openfast": OpenFASTBackend,
    "external": ExternalBackend,
}
_NAME = re.compile(r"^[a-z][a-z0-9_\-]*$")


def register_backend(name: str, factory: Callable[..., Any], *, replace: bool = False) -> None:
    """Make ``get_backend(name, **options)`` call ``factory(**options)``.

    Raises
    ------
    DFSMError
        Bad name, or a name already registered (unless ``replace``).
    """
    if not isinstance(name, str) or not _NAME.match(name):
        raise DFSMError(f"backend name must be lower-case letters, digits, '_' or '-'; got {name!r}")
    if name in _REGISTRY and not replace:
        raise DFSMError(f"backend {name!r} is already registered (pass replace=True)")
    _REGISTRY[name] = factory


def available_backends() -> tuple[str, ...]:
    """Names :func:`get_backend` knows."""
    return tuple(sorted(_REGISTRY))


def get_backend(name: str, **options: Any):
    """Build an HF backend by name: ``"reference"``, ``"openfast"`` or ``"external"``.

    Parameters
    ----------
    name : str
        Registered backend name.
    **options
        Keyword arguments of the backend class (:class:`ReferenceBackend`,
        :class:`OpenFASTBackend`, :class:`ExternalBackend`).

    Raises
    ------
    DFSMError
        Unknown name, or options the backend does not take (the message names them).
    """
    try:
        factory = _REGISTRY[name]
    except (KeyError, TypeError):
        raise DFSMError(f"unknown HF backend {name!r}; known: {', '.join(available_backends())}") from None
    try:
        inspect.signature(factory).bind(**options)
    except TypeError as exc:
        raise DFSMError(f"HF backend {name!r}: {exc}") from None
    except ValueError:  # a factory without an introspectable signature
        pass
    return factory(**options)
