"""Persistence, shared by the API and the workers: SQL models, engines/sessions, schema checks,
the repository (:mod:`service.store.repository`, per aggregate), the artifact folder
(:mod:`.artifacts`, :mod:`.series`) and the settings (:mod:`.settings`, :mod:`.worker_settings`).

It imports :mod:`dfsm_core` and nothing else of the project (``tests/unit/test_architecture.py``).
Public names of the SQL store are re-exported here; the storage contract is
:mod:`service.store.repository`.
"""
from . import repository
from .models import (
    ApiKey,
    Base,
    Dataset,
    DatasetFile,
    DatasetKind,
    DFSMModel,
    EvalFidelity,
    EvalState,
    Evaluation,
    HFRequest,
    HFRequestStatus,
    Iteration,
    ModelStatus,
    ParetoPoint,
    Study,
    StudyFidelity,
    StudyKind,
    StudyStatus,
    Team,
)
from .schema import UPGRADE_COMMAND, SchemaError, SchemaStatus, check_schema, schema_status
from .session import make_engine, make_session_factory, redact_url, session_scope
from .types import JSONValue, Real, UTCDateTime, utcnow

__all__ = [
    "repository",
    "Base",
    "Team",
    "ApiKey",
    "Dataset",
    "DatasetFile",
    "DatasetKind",
    "DFSMModel",
    "ModelStatus",
    "Study",
    "StudyKind",
    "StudyFidelity",
    "StudyStatus",
    "Iteration",
    "Evaluation",
    "EvalFidelity",
    "EvalState",
    "HFRequest",
    "HFRequestStatus",
    "ParetoPoint",
    "UPGRADE_COMMAND",
    "SchemaError",
    "SchemaStatus",
    "check_schema",
    "schema_status",
    "make_engine",
    "make_session_factory",
    "redact_url",
    "session_scope",
    "JSONValue",
    "Real",
    "UTCDateTime",
    "utcnow",
]
