"""The service's SQL store: models, engines/sessions, schema checks and the repository.

Public names are re-exported here; the storage contract is :mod:`service.store.repository`.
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
