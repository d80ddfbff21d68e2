"""Settings of the task layer (queues, time limits, heartbeats, sweeping), from the environment.

Every variable has the prefix ``DFSM_``. The broker, the database and the artifact folder
come from :class:`service.store.settings.Settings` (``REDIS_URL``, ``DATABASE_URL``,
``DFSM_ARTIFACT_DIR``); these are the knobs of the work itself.

==============================  ========  =====================================================
variable                        default   meaning
==============================  ========  =====================================================
DFSM_HF_TIME_LIMIT_S            14400     hard time limit of one ``hifi`` task [s] (4 h); the
                                          soft limit is 95 % of it
DFSM_LF_TIME_LIMIT_S            3600      hard time limit of ``lofi`` and ``control`` tasks [s]
DFSM_VISIBILITY_TIMEOUT_S       derived   Redis visibility timeout [s]; default 1.25 x the
                                          largest hard limit + 60 s (it must exceed every hard
                                          limit, or a long simulation is delivered twice)
DFSM_HEARTBEAT_S                10        period of the heartbeats of running work [s]
DFSM_STALE_AFTER_S              120       a claim whose heartbeat is older is lost: the
                                          sweeper puts the work back (``attempts + 1``)
DFSM_MAX_ATTEMPTS               3         lost-worker retries of one evaluation or control step
                                          before it is failed with a reason
DFSM_SWEEP_INTERVAL_S           15        period of the sweeper in each control worker (0: off)
DFSM_REDISPATCH_AFTER_S         derived   a study waiting on HF rows with nothing running for
                                          this long gets its pending rows sent again (default:
                                          the visibility timeout)
DFSM_KICK_AFTER_S               derived   a queued study (or one whose HF rows are all finished)
                                          idle for this long is advanced again (default: the
                                          stale time)
DFSM_CANCEL_POLL_S              1         how often running LF/HF work asks the database
                                          whether its study was cancelled [s]; a cancelled
                                          step stops within about this long (OpenFAST: + 0.5 s)
DFSM_TEAM_MAX_RUNNING           2         studies of one team running at once (started, not
                                          finished); a team's further studies wait ``queued``
                                          and start as its running ones finish
DFSM_TEAM_MAX_QUEUED_HF         8         HF tasks of one team queued or running at once; the
                                          rest of a study's fan-out is sent as they finish
DFSM_REDIS_KEY_PREFIX           unset     prefix of every Redis key (queues, results): several
                                          deployments (or test runs) can share one Redis
==============================  ========  =====================================================
"""
from __future__ import annotations

from functools import lru_cache
from typing import Optional

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["WorkerSettings", "get_worker_settings", "QUEUES", "CONTROL", "LOFI", "HIFI"]

CONTROL, LOFI, HIFI = "control", "lofi", "hifi"
#: The three queues: control steps, low-fidelity work (DFSM), high-fidelity simulations.
QUEUES: tuple[str, ...] = (CONTROL, LOFI, HIFI)


class WorkerSettings(BaseSettings):
    """Knobs of the task layer (see the module docstring)."""

    model_config = SettingsConfigDict(env_prefix="DFSM_", extra="ignore", validate_default=True)

    hf_time_limit_s: float = Field(14400.0, gt=0)
    lf_time_limit_s: float = Field(3600.0, gt=0)
    visibility_timeout_s: Optional[float] = Field(None, gt=0)
    heartbeat_s: float = Field(10.0, gt=0)
    stale_after_s: float = Field(120.0, gt=0)
    max_attempts: int = Field(3, ge=0)
    sweep_interval_s: float = Field(15.0, ge=0)
    redispatch_after_s: Optional[float] = Field(None, gt=0)
    kick_after_s: Optional[float] = Field(None, gt=0)
    redis_key_prefix: Optional[str] = None
    cancel_poll_s: float = Field(1.0, gt=0)
    team_max_running: int = Field(2, ge=1)
    team_max_queued_hf: int = Field(8, ge=1)

    @model_validator(mode="after")
    def _derive(self) -> "WorkerSettings":
        longest = max(self.hf_time_limit_s, self.lf_time_limit_s)
        if self.visibility_timeout_s is None:
            self.visibility_timeout_s = 1.25 * longest + 60.0
        elif self.visibility_timeout_s <= longest:
            raise ValueError(
                f"DFSM_VISIBILITY_TIMEOUT_S ({self.visibility_timeout_s:g} s) must exceed the longest hard time "
                f"limit ({longest:g} s), or Redis delivers a running task a second time")
        if self.stale_after_s <= 2 * self.heartbeat_s:
            raise ValueError(f"DFSM_STALE_AFTER_S ({self.stale_after_s:g} s) must exceed twice DFSM_HEARTBEAT_S "
                             f"({self.heartbeat_s:g} s), or live work is swept")
        if self.redispatch_after_s is None:
            self.redispatch_after_s = self.visibility_timeout_s
        if self.kick_after_s is None:
            self.kick_after_s = self.stale_after_s
        return self

    @property
    def hf_soft_limit_s(self) -> float:
        return 0.95 * self.hf_time_limit_s

    @property
    def lf_soft_limit_s(self) -> float:
        return 0.95 * self.lf_time_limit_s


@lru_cache(maxsize=1)
def get_worker_settings() -> WorkerSettings:
    """Worker settings from the environment, read once per process."""
    return WorkerSettings()
