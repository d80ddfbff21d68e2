"""The storage contract of the service: id-based functions over a SQLAlchemy ``Session``.

Every function runs inside the caller's transaction and does not commit (use
:func:`service.store.session.session_scope` or the API's request session). Claims and other
conditional changes take effect, and release their locks, at that commit: commit promptly.

Rules that hold everywhere:

- A team-scoped read (``team_id`` given) raises :class:`NotFound` for an id that does not
  exist *and* for an id that belongs to another team; the two are indistinguishable. The
  exception's :attr:`NotFound.detail` is the fixed HTTP detail (``"Dataset not found"``).
- State changes that can race are single conditional statements (``UPDATE ... WHERE
  state = 'pending'`` with ``RETURNING``): two workers never both win a claim, a stale
  optimizer state is never saved over a newer one (:class:`StaleVersion`), and repeating a
  write that already happened is a logged no-op that returns ``False`` (or the existing row).
- Idempotency keys are uniqueness constraints: ``UNIQUE(team_id, content_key)`` for
  evaluations (a second insert returns the existing row), ``UNIQUE(study_id, index)`` for
  iterations, ``UNIQUE(study_id, label)`` for Pareto points. Inserts use ``INSERT ... ON
  CONFLICT DO NOTHING`` (SQLite and PostgreSQL), so a duplicate never aborts the transaction.
- Time comes from the database clock (:func:`service.store.types.utcnow`).
"""
from __future__ import annotations

from ._base import (  # noqa: F401
    Conflict,
    InvalidKey,
    MAX_PAGE,
    NotFound,
    RepositoryError,
    StaleVersion,
    SweepResult,
    TERMINAL_STUDY_STATUSES,
    db_now,
)
from .teams import (  # noqa: F401
    authenticate_key,
    create_api_key,
    create_team,
    get_team,
    get_team_by_name,
    list_api_keys,
    list_teams,
    revoke_api_key,
)
from .datasets import (  # noqa: F401
    NewDatasetFile,
    create_dataset,
    get_dataset,
    list_datasets,
)
from .dfsm_models import (  # noqa: F401
    claim_model,
    create_model,
    finish_model,
    get_model,
    heartbeat_model,
    list_models,
    sweep_stale_models,
)
from .studies import (  # noqa: F401
    claim_study,
    create_study,
    get_study,
    heartbeat_study,
    list_studies,
    request_cancel,
    save_optimizer_state,
    set_study_status,
    sweep_stale_studies,
)
from .iterations import (  # noqa: F401
    append_iteration,
    list_iterations,
)
from .evaluations import (  # noqa: F401
    claim_evaluation,
    claim_next_evaluation,
    find_evaluation,
    get_evaluation,
    get_or_create_evaluation,
    heartbeat_evaluation,
    list_evaluations,
    put_evaluation_result,
    release_evaluation,
    retry_evaluation,
    sweep_stale_evaluations,
)
from .hf_requests import (  # noqa: F401
    answer_hf_request,
    attach_hf_bundle,
    create_hf_request,
    get_hf_request,
    list_hf_requests,
    list_team_hf_requests,
    set_hf_request_status,
)
from .pareto import (  # noqa: F401
    list_pareto_points,
    replace_pareto_points,
)

__all__ = [
    # errors
    "RepositoryError", "NotFound", "Conflict", "StaleVersion", "InvalidKey",
    # value objects
    "NewDatasetFile", "SweepResult", "TERMINAL_STUDY_STATUSES",
    # clock
    "db_now",
    # teams and keys
    "create_team", "get_team", "get_team_by_name", "list_teams", "create_api_key", "list_api_keys",
    "revoke_api_key", "authenticate_key",
    # datasets
    "create_dataset", "get_dataset", "list_datasets",
    # models
    "create_model", "get_model", "list_models", "claim_model", "heartbeat_model", "finish_model",
    # studies
    "create_study", "get_study", "list_studies", "claim_study", "heartbeat_study", "set_study_status",
    "request_cancel", "save_optimizer_state", "sweep_stale_studies",
    # iterations
    "append_iteration", "list_iterations",
    # evaluations
    "get_or_create_evaluation", "get_evaluation", "find_evaluation", "list_evaluations",
    "claim_evaluation", "claim_next_evaluation", "heartbeat_evaluation", "put_evaluation_result",
    "retry_evaluation", "sweep_stale_evaluations",
    # HF requests
    "create_hf_request", "get_hf_request", "list_hf_requests", "list_team_hf_requests", "set_hf_request_status",
    "attach_hf_bundle", "answer_hf_request",
    # Pareto
    "replace_pareto_points", "list_pareto_points",
    # DFSM model fits (sweeper)
    "sweep_stale_models",
]
