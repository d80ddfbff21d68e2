"""The ``hifi`` work: one design point at one load case, an evaluation row of the team's cache."""
from __future__ import annotations

import contextlib
import copy
import logging
import os
import shutil
import socket
import tempfile
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from dfsm_core.cancel import Cancelled, PollingCheck, cancel_scope
from service.store import repository as repo
from service.store.models import Evaluation, Study
from service.store.session import session_scope

from .plans import CaseOutcome
from .context import (
    AWAITING, TERMINAL, _EV_DONE, _EV_FAILED, _EV_PENDING, _EXTERNAL, _Heartbeat, _fault,
    _studies_waiting_on, public_reason, team_fields,
)
from .hf_publish import studies_ready
from ..store.series import store_series

__all__ = ["run_hifi", "on_chord_error"]

logger = logging.getLogger(__name__)


def _hf_unwanted(ctx: Context, evaluation_id: int, study_id: int) -> bool:
    """True when no unfinished study wants the row any more: its study finished or was
    cancelled, and no other study of the team waits on it (the HF cache is shared)."""
    with session_scope(ctx.sessions) as s:
        st = s.get(Study, study_id)
        if st is not None and st.status not in TERMINAL:
            return False
        row = s.get(Evaluation, evaluation_id)
        if row is None:
            return True
        return not _studies_waiting_on(s, evaluation_id, row.team_id)


def _staging_folder(ctx: Context, stack: contextlib.ExitStack, evaluation_id: int) -> str:
    """The HF task's work folder: in the artifact store's staging area, named after this worker
    process (``hifi-<host>-<pid>-<evaluation>-``), so that the sweeper can remove the folder of
    a killed task (:func:`sweep_staging`)."""
    if ctx.artifacts is None:
        return stack.enter_context(tempfile.TemporaryDirectory(prefix="dfsm-hf-"))
    root = ctx.artifacts.ensure().root / ctx.artifacts.STAGING
    folder = tempfile.mkdtemp(prefix=f"hifi-{socket.gethostname()}-{os.getpid()}-{evaluation_id}-", dir=root)
    stack.callback(shutil.rmtree, folder, True)
    return folder


def run_hifi(ctx: Context, evaluation_id: int, study_id: int, in_chord: bool = False) -> str:
    """Run one HF evaluation row (a point at one load case) for ``study_id``; idempotent.

    While it runs, a cancel check (:mod:`dfsm_core.cancel`, asked every ``DFSM_CANCEL_POLL_S``)
    stops the simulation (or kills OpenFAST) once no unfinished study wants the row; the row
    then goes back to ``pending`` (not failed: a later study or a resume may want it)."""
    me = f"hifi@{ctx.worker}"
    with session_scope(ctx.sessions) as s:
        try:
            row = repo.get_evaluation(s, evaluation_id)
        except repo.NotFound:
            return "missing"
        s.execute(update(Evaluation).where(Evaluation.id == evaluation_id, Evaluation.queued_at.is_not(None))
                  .values(queued_at=None).execution_options(synchronize_session=False))  # the message is taken
        if row.state in (_EV_DONE, _EV_FAILED):
            outcome = "finished already"
            team_id = row.team_id
            claimed = None
        elif row.backend == _EXTERNAL:
            return "skipped: the row is answered by the upload of an HF request"
        else:
            try:
                st = repo.get_study(s, study_id)
            except repo.NotFound:
                st = None
            if (st is None or st.status in TERMINAL) and not _studies_waiting_on(s, evaluation_id, row.team_id):
                return "skipped: the study is gone or finished"  # cooperative cancellation
            if st is None or st.status in TERMINAL:
                st = s.get(Study, _studies_waiting_on(s, evaluation_id, row.team_id)[0])
            claimed = repo.claim_evaluation(s, evaluation_id, me)
            if claimed is None:
                return "busy"  # another worker runs it (or it just finished)
            team_id = row.team_id
            snap = (dict(st.spec), copy.deepcopy(st.optimizer_state), dict(claimed.design_point),
                    copy.deepcopy(claimed.load_case))
    if claimed is not None:
        spec, state, point, load_case = snap
        stop = PollingCheck(lambda: _hf_unwanted(ctx, evaluation_id, study_id), ctx.config.cancel_poll_s)
        try:
            with _Heartbeat(ctx, lambda s: repo.heartbeat_evaluation(s, evaluation_id, me),
                            f"evaluation {evaluation_id}"):
                _fault("hifi", evaluation_id=evaluation_id, study_id=study_id)
                plan = ctx.plans.get(spec, None)
                with contextlib.ExitStack() as stack:
                    workdir = _staging_folder(ctx, stack, evaluation_id)
                    try:
                        with cancel_scope(stop), team_fields(ctx, team_id):
                            result = plan.run_hf_case(point, load_case, workdir=str(workdir))
                    except Exception as exc:  # noqa: BLE001 - a simulation error fails this row alone
                        if type(exc).__name__ in ("SoftTimeLimitExceeded", "TimeLimitExceeded"):
                            result = CaseOutcome.fail(f"time limit exceeded ({ctx.config.hf_time_limit_s:g} s)")
                        else:
                            logger.warning("evaluation %s failed", evaluation_id, exc_info=True)
                            result = CaseOutcome.fail(public_reason(exc))
                    artifacts = None
                    if ctx.artifacts is not None and (result.series is not None or result.files):
                        artifacts = {}
                        if result.series is not None:
                            artifacts["timeseries"] = store_series(ctx.artifacts, result.series)
                        for role, path in result.files.items():  # e.g. the OpenFAST output and log
                            if os.path.isfile(path):
                                artifacts[role] = ctx.artifacts.store_file(path, "hf_outputs")[0]
        except Cancelled:
            logger.info("evaluation %s: cancelled (no unfinished study wants it); the row is pending again",
                        evaluation_id)
            with session_scope(ctx.sessions) as s:
                repo.release_evaluation(s, evaluation_id, me)
            return "cancelled"
        except SQLAlchemyError:
            raise  # the row stays running; its heartbeat stops and the sweeper puts it back
        except Exception as exc:
            # the task itself broke (not the simulation): fail the row with the reason, then
            # raise so that Celery records the failure (the chord's error callback advances the study)
            logger.exception("HF task of evaluation %s failed", evaluation_id)
            with session_scope(ctx.sessions) as s:
                repo.put_evaluation_result(s, evaluation_id, _EV_FAILED,
                                           reason=f"HF task failed: {public_reason(exc)}")
            _notify(ctx, evaluation_id, team_id, study_id, in_chord)
            raise
        with session_scope(ctx.sessions) as s:
            if result.failed:
                reason = (result.reason or "failed").replace("\x00", "")  # PostgreSQL text holds no NUL
                repo.put_evaluation_result(s, evaluation_id, _EV_FAILED, reason=reason, artifacts=artifacts)
            else:
                repo.put_evaluation_result(s, evaluation_id, _EV_DONE, metrics=result.metrics, artifacts=artifacts)
        outcome = "failed" if result.failed else "done"
    _notify(ctx, evaluation_id, team_id, study_id, in_chord)
    return outcome


def _notify(ctx: Context, evaluation_id: int, team_id: int, study_id: int, in_chord: bool) -> None:
    """Advance the studies waiting on this row whose rows are all finished (the chord's own study
    is advanced by the chord callback), and the team's studies with HF rows never sent for the
    team's limit of queued HF tasks (a place is free now)."""
    with session_scope(ctx.sessions) as s:
        targets = studies_ready(s, team_id, [evaluation_id], exclude=study_id if in_chord else None)
        targets += [t for t in _studies_with_unsent_rows(s, team_id) if t not in targets and t != study_id]
    for t in targets:
        ctx.dispatcher.advance(t)


def _studies_with_unsent_rows(s: Session, team_id: int) -> list[int]:
    """The team's studies waiting (``awaiting_hf``) on a pending row no task was sent for."""
    out = []
    for st in s.scalars(select(Study).where(Study.team_id == team_id, Study.status == AWAITING)).all():
        ids = [int(i) for i in (st.progress or {}).get("hf_rows") or []]
        if ids and s.scalar(select(func.count()).select_from(Evaluation).where(
                Evaluation.id.in_(ids), Evaluation.state == _EV_PENDING, Evaluation.queued_at.is_(None),
                Evaluation.backend != _EXTERNAL)):
            out.append(st.id)
    return out


def on_chord_error(ctx: Context, study_id: int, exc: Any = None) -> None:
    """A header task of a study's HF fan-out raised: log it and advance the study anyway.

    The task marks its row failed itself whenever it can (simulation errors, time limits);
    a row it could not mark (database down, worker killed) stays ``running`` until the
    sweeper puts it back, so the study never hangs on a lost callback.
    """
    logger.error("HF fan-out of study %s: a task failed (%s); advancing the study", study_id, exc)
    ctx.dispatcher.advance(study_id)
