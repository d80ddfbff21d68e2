"""Service settings, read from the environment (pydantic-settings).

Every setting is an environment variable with the prefix ``DFSM_`` (``DFSM_ARTIFACT_DIR``);
the database and Redis URLs also accept the conventional plain names ``DATABASE_URL`` and
``REDIS_URL`` (the ``DFSM_`` name wins when both are set).

With no configuration at all the service is the *embedded default*: a SQLite file in
``./.dfsm/dfsm.db``, artifacts in ``./.dfsm/artifacts`` and tasks run in-process (no Redis).

========================  ===================================  ==============================
variable                  default                              meaning
========================  ===================================  ==============================
DFSM_ENV                  ``development``                      ``development``, ``test``,
                                                               ``staging`` or ``production``
DFSM_DATABASE_URL         ``sqlite:///./.dfsm/dfsm.db``        SQLAlchemy URL (``postgresql://``
 / DATABASE_URL                                                means psycopg 3)
DFSM_REDIS_URL            unset                                broker; unset = in-process tasks
 / REDIS_URL
DFSM_ARTIFACT_DIR         ``./.dfsm/artifacts``                uploaded files, models, bundles
DFSM_MAX_UPLOAD_BYTES     ``200000000`` (200 MB)               total file bytes per upload
DFSM_MAX_BODY_BYTES       ``1000000`` (1 MB)                   any other request body (JSON),
                                                               refused (413) before parsing
DFSM_API_KEY_PEPPER       ``changethis`` (placeholder)         secret mixed into key hashes;
                                                               outside development at least 32
                                                               characters, not a placeholder
DFSM_GC_FREEZE            ``true``                             freeze the heap of an API process
                                                               after its imports (full garbage
                                                               collections of 180 ms were the
                                                               latency tail; not in ``test``)
DFSM_SERVER_TIMING        ``false``                            add ``Server-Timing: app;dur=ms``
                                                               to every answer (benchmarks.api)
DFSM_KEY_CACHE_S          ``2``                                seconds an API process remembers
                                                               a key's team (a key revoked via
                                                               another process: refused that late)
DFSM_GIL_SWITCH_MS        ``1``                                thread switch interval of an API
                                                               process (Python's default: 5 ms)
DFSM_DB_PING_IDLE_S       ``10``                               ping a pooled connection idle that
                                                               long before use (0: at every use)
DFSM_DB_POOL_SIZE         ``10``                               PostgreSQL connections an API
                                                               process keeps open
DFSM_DB_MAX_OVERFLOW      ``30``                               extra connections it may open
                                                               under a burst (closed after)
DFSM_SPEC_FILE_ROOTS      empty (no server path allowed)       folders (``os.pathsep``-separated)
                                                               a study spec submitted over HTTP
                                                               may name files under
DFSM_SPEC_MAX_*           see :class:`Settings` / README       bounds on the work of one study
                                                               spec (load cases, seeds, duration,
                                                               dt, budgets, variables)
========================  ===================================  ==============================

An API process runs its synchronous work on AnyIO's 40 threads, and its pool may open as many
connections (10 kept open, 30 more under a burst). Fewer is not safe: a request of the write
routes holds its connection between the thread hops of its dependencies, so with SQLAlchemy's
default 5 + 10 a burst of 70 simultaneous submissions to one process took every connection
and every thread, each waiting for the other, until the pool timeout (30 s, then 500 errors);
with 40, 70 at once go through (100 at once still lock: the cure is in the write routes, not
the pool). Two API processes at their peak use 80 of PostgreSQL's default 100 connections:
lower both numbers when more processes share the server. SQLite (one writer, a file) keeps SQLAlchemy's defaults.

The API key pepper is refused when it is a known placeholder outside ``DFSM_ENV=development``
(there it is only logged as a warning), and when it is shorter than :data:`MIN_PEPPER_LENGTH`
(32) characters in ``staging`` and ``production``: a known placeholder (:data:`PLACEHOLDER_SECRETS`: ``changethis``, ``changeme``, ``secret``, ...,
compared without surrounding blanks and case). Changing the pepper invalidates every issued
API key.

The per-team concurrency limits (``DFSM_TEAM_MAX_RUNNING``, ``DFSM_TEAM_MAX_QUEUED_HF``) are
settings of the workers, which enforce them: :mod:`service.store.worker_settings`.
"""
from __future__ import annotations

import logging
import os
from functools import lru_cache
from pathlib import Path
from typing import Literal, Optional

from pydantic import AliasChoices, Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from dfsm_core.study_spec import SpecLimits

__all__ = ["Settings", "get_settings", "normalize_database_url", "PLACEHOLDER_SECRET", "PLACEHOLDER_SECRETS",
           "MIN_PEPPER_LENGTH", "DEFAULT_DATABASE_URL"]

#: The value that :attr:`Settings.api_key_pepper` refuses outside development.
PLACEHOLDER_SECRET = "changethis"
#: Peppers refused outside development (compared stripped and lower-cased).
PLACEHOLDER_SECRETS = frozenset({PLACEHOLDER_SECRET, "changeme", "change-me", "change_me", "secret", "password",
                                 "pepper", "dfsm", "test", "example", "default", "xxx", "todo", "replaceme",
                                 "your-secret-here", "changethis-in-production"})
#: Shortest pepper accepted outside development.
MIN_PEPPER_LENGTH = 32
#: The embedded default database: a SQLite file relative to the working directory.
DEFAULT_DATABASE_URL = "sqlite:///./.dfsm/dfsm.db"

logger = logging.getLogger(__name__)


def normalize_database_url(url: str) -> str:
    """Return ``url`` with the driver this service ships with.

    ``postgres://`` and ``postgresql://`` (no driver given) become ``postgresql+psycopg://``
    (psycopg 3; SQLAlchemy would otherwise pick psycopg2, which is not installed). Other
    URLs are returned unchanged.
    """
    url = url.strip()
    for bare in ("postgres://", "postgresql://"):
        if url.startswith(bare):
            return "postgresql+psycopg://" + url[len(bare):]
    return url


class Settings(BaseSettings):
    """Configuration of the API, the CLI and the workers (see the module docstring)."""

    model_config = SettingsConfigDict(
        env_prefix="DFSM_",
        extra="ignore",
        populate_by_name=True,
        validate_default=True,
    )

    env: Literal["development", "test", "staging", "production"] = "development"
    database_url: str = Field(
        DEFAULT_DATABASE_URL,
        validation_alias=AliasChoices("DFSM_DATABASE_URL", "DATABASE_URL"),
        description="SQLAlchemy database URL; SQLite file (embedded default) or PostgreSQL.",
    )
    redis_url: Optional[str] = Field(
        None,
        validation_alias=AliasChoices("DFSM_REDIS_URL", "REDIS_URL"),
        description="Redis URL of the Celery broker; None runs tasks in-process.",
    )
    artifact_dir: Path = Field(Path("./.dfsm/artifacts"), description="Folder of stored files.")
    max_upload_bytes: int = Field(200_000_000, gt=0, description="Total file bytes accepted per upload request.")
    max_body_bytes: int = Field(1_000_000, gt=0, description="Largest request body other than an upload (JSON); "
                                                             "a larger one is 413 before it is parsed.")
    gc_freeze: bool = Field(True, description="Freeze the heap after the imports of an API process (gc.freeze): "
                                              "full garbage collections then skip the libraries' objects.")
    server_timing: bool = Field(False, description="Add a Server-Timing header (time in the app) to every "
                                                   "answer (benchmarks.api).")
    key_cache_s: float = Field(2.0, ge=0, le=60, description="Seconds an API process remembers the team of an API "
                                                         "key that authenticated (one database round trip less per "
                                                         "request); a key revoked through another API process is "
                                                         "refused at most this late. 0: look every key up.")
    gil_switch_ms: float = Field(1.0, ge=0, le=100, description="The interpreter's thread switch interval in an API "
                                                             "process [ms] (sys.setswitchinterval; Python's default is "
                                                             "5): how long a thread back from the database may wait "
                                                             "for the GIL held by another. 0: Python's default.")
    db_ping_idle_s: float = Field(10.0, ge=0, description="A pooled PostgreSQL connection idle longer than this is "
                                                          "pinged (SELECT 1) before an API request uses it, and "
                                                          "replaced if dead; 0: ping at every checkout.")
    db_pool_size: int = Field(10, ge=1, description="PostgreSQL connections an API process keeps in its pool.")
    db_max_overflow: int = Field(30, ge=0, description="Connections beyond the pool opened under a burst, closed "
                                                       "when returned.")
    api_key_pepper: SecretStr = Field(
        SecretStr(PLACEHOLDER_SECRET),
        description="Secret mixed into the SHA-256 of every API key (HMAC); never stored in the database.",
    )

    # study spec: files and limits (dfsm_core.study_spec.FileAccess / SpecLimits)
    spec_file_roots: str = Field("", description="Folders (separated by os.pathsep, ':' on Linux) under which a "
                                                 "study spec submitted over HTTP may name files (controller.template, "
                                                 "dfsm.model, hf.deck); empty: none (files by id only).")
    spec_max_load_cases: int = Field(100, ge=1, description="Load cases (mean winds x seeds) per case set of a study "
                                                           "(load_cases, dfsm.build, ccd.update).")
    spec_max_seeds: int = Field(20, ge=1, description="Seeds per mean wind.")
    spec_max_duration: float = Field(3600.0, gt=0, description="Length of one load case [s].")
    spec_min_dt: float = Field(1e-3, gt=0, description="Smallest input/controller step [s].")
    spec_max_case_steps: int = Field(200_000, ge=1, description="Steps per load case (duration / dt).")
    spec_max_hf: int = Field(500, ge=1, description="Budget of HF points (optimizer.max_hf, trust_region.max_hf).")
    spec_max_evals: int = Field(5000, ge=1, description="Evaluation budgets (single.max_evals, subproblem.line_points, "
                                                        "fit.max_nfev, fit.max_windows).")
    spec_max_iter: int = Field(500, ge=1, description="Iteration budgets (trust_region.max_iter, lf_maxiter, "
                                                      "single.maxiter, subproblem.rounds).")
    spec_max_variables: int = Field(16, ge=1, description="Design variables of a study.")
    spec_max_designs: int = Field(12, ge=1, description="Plant designs of a ccd study (and 4x as many weight vectors).")

    @field_validator("database_url")
    @classmethod
    def _normalize_url(cls, v: str) -> str:
        if not v or not v.strip():
            raise ValueError("the database URL is empty")
        return normalize_database_url(v)

    @field_validator("redis_url")
    @classmethod
    def _empty_redis_is_none(cls, v: Optional[str]) -> Optional[str]:
        return (v.strip() or None) if v is not None else None

    @model_validator(mode="after")
    def _refuse_placeholder_secret(self) -> "Settings":
        pepper = self.api_key_pepper.get_secret_value()
        problem = None
        if pepper.strip().lower() in PLACEHOLDER_SECRETS:
            problem = "is a placeholder"
        elif len(pepper.strip()) < MIN_PEPPER_LENGTH and self.env in ("staging", "production"):
            problem = f"is {len(pepper.strip())} characters long, shorter than {MIN_PEPPER_LENGTH}"
        if problem is not None:
            msg = (
                f"DFSM_API_KEY_PEPPER {problem}; set it to a long random "
                "secret (python -c 'import secrets; print(secrets.token_urlsafe(32))')"
            )
            if self.env == "development":
                logger.warning("%s before deploying", msg)
            else:
                raise ValueError(f"{msg}: refused because DFSM_ENV={self.env}")
        return self

    @property
    def is_sqlite(self) -> bool:
        """True when the database is SQLite (the embedded default)."""
        return self.database_url.startswith("sqlite")

    def engine_options(self) -> dict:
        """Keyword arguments of :func:`service.store.session.make_engine` for the API's engine:
        the pool size for PostgreSQL, nothing for SQLite."""
        if self.is_sqlite:
            return {}
        return {"pool_size": self.db_pool_size, "max_overflow": self.db_max_overflow,
                "ping_idle_s": self.db_ping_idle_s}

    def spec_roots(self) -> list[Path]:
        """The allow-listed folders of :attr:`spec_file_roots`."""
        return [Path(p).expanduser() for p in self.spec_file_roots.split(os.pathsep) if p.strip()]

    def spec_limits(self) -> SpecLimits:
        """The :class:`dfsm_core.study_spec.SpecLimits` of these settings."""
        return SpecLimits(max_load_cases=self.spec_max_load_cases, max_seeds=self.spec_max_seeds,
                          max_duration=self.spec_max_duration, min_dt=self.spec_min_dt,
                          max_case_steps=self.spec_max_case_steps, max_hf=self.spec_max_hf,
                          max_evals=self.spec_max_evals, max_iter=self.spec_max_iter,
                          max_variables=self.spec_max_variables, max_designs=self.spec_max_designs)

    def pepper(self) -> bytes:
        """The API key pepper as bytes (for :mod:`service.store.auth`)."""
        return self.api_key_pepper.get_secret_value().encode("utf-8")


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """Settings from the environment, read once per process."""
    return Settings()
