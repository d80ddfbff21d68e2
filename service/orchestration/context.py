"""What the work of the control loop shares: the process's :class:`Context`, claims and heartbeats,
the envelope of a study's optimizer state, fault hooks, the admission of held studies."""
from __future__ import annotations

import contextlib
import copy
import logging
import math
import os
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Optional

from sqlalchemy import func, select, update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from service.store import repository as repo
from service.store.models import EvalState, Evaluation, Study, StudyStatus, Team
from service.store.session import session_scope
from service.store.types import utcnow

from ..store.worker_settings import WorkerSettings
from .dispatch import Dispatcher
from .plan_cache import PlanCache
from .plans import PlanBuildError

__all__ = ["Context", "worker_id", "ENVELOPE_FORMAT", "new_envelope", "progress_of", "public_reason", "team_fields", "FAULT_HOOKS"]

logger = logging.getLogger(__name__)

ENVELOPE_FORMAT = 1
RUNNING, QUEUED, AWAITING = StudyStatus.RUNNING.value, StudyStatus.QUEUED.value, StudyStatus.AWAITING_HF.value
DONE, FAILED, CANCELLED = StudyStatus.DONE.value, StudyStatus.FAILED.value, StudyStatus.CANCELLED.value
TERMINAL = repo.TERMINAL_STUDY_STATUSES
_EV_DONE, _EV_FAILED, _EV_PENDING, _EV_RUNNING = (EvalState.DONE.value, EvalState.FAILED.value,
                                                  EvalState.PENDING.value, EvalState.RUNNING.value)
_LOFI_KINDS = ("lf", "lf_subproblem", "fit", "ccd")
_EXTERNAL = "external"  # the HF backend whose rows are answered by uploads
_MAX_LOOPS = 10_000

#: Hooks for tests (fault injection): ``name -> callable(stage, **info)``, called at the stages
#: ``control_step`` (claimed, nothing stored yet), ``lofi`` and ``hifi`` (work claimed, not done).
FAULT_HOOKS: dict[str, Callable[..., None]] = {}


def _slow_stages() -> dict[str, float]:
    """``DFSM_TEST_SLOW_STAGES="control_step=3,hifi=2"``: sleep that long at those stages (for the
    worker tests, which kill a worker in the middle of a stage). Unset in production."""
    out = {}
    for item in os.environ.get("DFSM_TEST_SLOW_STAGES", "").split(","):
        name, _, secs = item.partition("=")
        if name.strip() and secs.strip():
            out[name.strip()] = float(secs)
    return out


def _fault(stage: str, **info: Any) -> None:
    delay = _slow_stages().get(stage)
    if delay:
        logger.warning("DFSM_TEST_SLOW_STAGES: sleeping %g s in stage %s %s", delay, stage, info)
        time.sleep(delay)
    failing = [x.strip() for x in os.environ.get("DFSM_TEST_FAIL_STAGES", "").split(",")]
    if stage in failing:
        raise RuntimeError(f"DFSM_TEST_FAIL_STAGES: injected failure in stage {stage}")
    for hook in list(FAULT_HOOKS.values()):
        hook(stage, **info)


def worker_id() -> str:
    """``host:pid`` of this process."""
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass
class Context:
    """What the loop needs: sessions, where to send work, settings, plans, artifacts, identity."""

    sessions: sessionmaker
    dispatcher: Dispatcher
    config: WorkerSettings
    plans: PlanCache = field(default_factory=PlanCache)
    artifacts: Any = None  # service.store.artifacts.ArtifactStore
    worker: str = field(default_factory=worker_id)


# ----------------------------------------------------------------------------- small helpers
class _Heartbeat:
    """Refreshes a claim every ``period`` seconds in a thread (its own sessions) while running."""

    def __init__(self, ctx: Context, beat: Callable[[Session], bool], what: str):
        self.ctx, self.beat, self.what = ctx, beat, what
        self.lost = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"heartbeat {what}", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.ctx.config.heartbeat_s):
            try:
                with session_scope(self.ctx.sessions) as s:
                    if not self.beat(s):
                        if not self.lost:
                            logger.warning("%s: the claim was lost (swept or cancelled); the result will be "
                                           "accepted only if the work is still unfinished", self.what)
                        self.lost = True
            except Exception:  # noqa: BLE001 - a missed beat is not fatal; the next one retries
                logger.warning("%s: heartbeat failed", self.what, exc_info=True)

    def __enter__(self) -> "_Heartbeat":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


def _cas_claim(s: Session, study_id: int, expected: str, new: str) -> bool:
    """``claimed_by`` ``expected`` -> ``new`` of a running study (heartbeat refreshed)."""
    r = s.execute(update(Study).where(Study.id == study_id, Study.status == RUNNING, Study.claimed_by == expected)
                  .values(claimed_by=new, heartbeat_at=utcnow()).returning(Study.id)
                  .execution_options(synchronize_session=False))
    return r.first() is not None


def _release(s: Session, study_id: int, token: str, status: str, error: Optional[str] = None) -> bool:
    """Leave the claim ``token`` for ``status``; False when the claim was not ours any more."""
    values: dict[str, Any] = {"status": status, "claimed_by": None}
    if status in TERMINAL:
        values["finished_at"] = utcnow()
    if error is not None:
        values["error"] = error
    r = s.execute(update(Study).where(Study.id == study_id, Study.status == RUNNING, Study.claimed_by == token)
                  .values(**values).returning(Study.id).execution_options(synchronize_session=False))
    return r.first() is not None


def _heartbeat_claim(study_id: int, token: str) -> Callable[[Session], bool]:
    return lambda s: repo.heartbeat_study(s, study_id, token)


def new_envelope() -> dict:
    return {"format": ENVELOPE_FORMAT, "phase": "dfsm", "seq": 0, "dfsm": None, "driver": None,
            "pending": None, "lf_reply": None, "iterations": 0, "rows": []}


def _envelope(state: Optional[Mapping]) -> dict:
    if not state:
        return new_envelope()
    env = copy.deepcopy(dict(state))
    if env.get("format") != ENVELOPE_FORMAT:
        raise PlanBuildError(f"optimizer state format {env.get('format')!r} is not {ENVELOPE_FORMAT}")
    return env


def progress_of(study: Study) -> dict:
    return dict(study.progress or {})


def _model_path(ctx: Context, env: Mapping) -> Optional[str]:
    d = env.get("dfsm")
    if not d or not d.get("artifact"):
        return None
    return str(ctx.artifacts.path(d["artifact"]))


@dataclass
class _Snapshot:
    spec: dict
    state: Optional[dict]
    version: int
    team_id: int
    name: str
    progress: dict


def _fail_study(ctx: Context, study_id: int, token: str, reason: str) -> None:
    logger.error("study %s failed: %s", study_id, reason)
    with session_scope(ctx.sessions) as s:
        if not _release(s, study_id, token, FAILED, error=reason):
            repo.set_study_status(s, study_id, FAILED, expected=[RUNNING, QUEUED, AWAITING], error=reason)


def public_reason(exc: BaseException) -> str:
    """What a study's ``error`` says about an exception: its message, without the internal class
    name (``KeyError: 'x'`` -> ``'x'``), unless the message is empty."""
    msg = str(exc).strip()
    if isinstance(exc, KeyError) and msg:
        return f"missing entry {msg}"
    return msg or "internal error (see the worker's log)"


_ACTIVE = (QUEUED, RUNNING, AWAITING)


def _team_has_room(s: Session, team_id: int, study_id: int, limit: int) -> bool:
    """True when fewer than ``limit`` other studies of the team have started and not finished.
    The team's row is locked first (PostgreSQL), so two workers cannot both take the last place."""
    s.execute(select(Team.id).where(Team.id == team_id).with_for_update())
    n = s.scalar(select(func.count()).select_from(Study).where(
        Study.team_id == team_id, Study.id != study_id, Study.started_at.is_not(None), Study.status.in_(_ACTIVE)))
    return int(n or 0) < limit


def _start_held(ctx: Context, team_id: int) -> None:
    """Advance the team's oldest queued studies that never started, as many as have room (the
    ones :func:`advance` held back for the team's limit)."""
    try:
        with session_scope(ctx.sessions) as s:
            running = s.scalar(select(func.count()).select_from(Study).where(
                Study.team_id == team_id, Study.started_at.is_not(None), Study.status.in_(_ACTIVE))) or 0
            room = ctx.config.team_max_running - int(running)
            ids = list(s.scalars(select(Study.id).where(
                Study.team_id == team_id, Study.status == QUEUED, Study.started_at.is_(None))
                .order_by(Study.id).limit(max(0, room)))) if room > 0 else []
    except SQLAlchemyError:
        logger.warning("could not look for held studies of team %s (the sweeper will)", team_id, exc_info=True)
        return
    for sid in ids:
        ctx.dispatcher.advance(sid)


def _rows_by_id(s: Session, ids: Iterable[int]) -> dict[int, Evaluation]:
    ids = [int(i) for i in ids]
    if not ids:
        return {}
    rows = s.scalars(select(Evaluation).where(Evaluation.id.in_(ids)).execution_options(populate_existing=True))
    return {r.id: r for r in rows}


def _same_point(a: Mapping[str, float], b: Mapping[str, float]) -> bool:
    return set(a) == set(b) and all(math.isclose(float(a[k]), float(b[k]), rel_tol=1e-9, abs_tol=1e-12) for k in a)


def team_fields(ctx: Context, team_id: int):
    """The team's TurbSim field store for the block (``<artifacts>/turbsim/team-<id>/``):
    every study of a team shares its fields (made once per load case and TurbSim version)."""
    from dfsm_core import turbsim

    if ctx.artifacts is None:
        return contextlib.nullcontext(turbsim.current_store())
    return turbsim.use_store(turbsim.FieldStore(ctx.artifacts.root / "turbsim" / f"team-{int(team_id)}"))


def _terminal(s: Session, study_id: int) -> bool:
    st = s.get(Study, study_id)
    return st is None or st.status in TERMINAL


def _studies_waiting_on(s: Session, evaluation_id: int, team_id: Optional[int]) -> list[int]:
    where = [Study.status == AWAITING] + ([Study.team_id == team_id] if team_id is not None else [])
    return [st.id for st in s.scalars(select(Study).where(*where))
            if evaluation_id in ((st.progress or {}).get("hf_rows") or [])]


def _waiting_study(s: Session, evaluation_id: int, team_id: int) -> Optional[int]:
    ids = _studies_waiting_on(s, evaluation_id, team_id)
    return ids[0] if ids else None
