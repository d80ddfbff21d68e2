"""The sweeper: lost work put back, idle studies advanced, stale staging folders removed."""
from __future__ import annotations

import logging
import os
import shutil
import socket
import time
from datetime import timedelta

from sqlalchemy import select

from service.store import repository as repo
from service.store.models import Evaluation, Study
from service.store.session import session_scope

from .dispatch import send_once
from .context import (
    AWAITING, QUEUED, _EV_DONE, _EV_FAILED, _EV_RUNNING, _rows_by_id, _studies_waiting_on, _terminal,
    _waiting_study,
)

__all__ = ["sweep", "sweep_staging"]

logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- sweeper
def sweep(ctx: Context) -> dict:
    """Put lost work back and nudge idle studies; returns what it did (ids)."""
    cfg = ctx.config
    report: dict[str, list] = {"evaluations_requeued": [], "evaluations_failed": [], "studies_requeued": [],
                               "studies_failed": [], "kicked": [], "redispatched": []}
    sends: list[tuple] = []
    with session_scope(ctx.sessions) as s:
        ev = repo.sweep_stale_evaluations(s, cfg.stale_after_s, cfg.max_attempts)
        st = repo.sweep_stale_studies(s, cfg.stale_after_s, cfg.max_attempts)
        report["evaluations_requeued"], report["evaluations_failed"] = ev.requeued, ev.failed
        report["studies_requeued"], report["studies_failed"] = st.requeued, st.failed
        for eid in ev.requeued:
            row = s.get(Evaluation, eid)
            target = row.study_id if row is not None else None
            target = _waiting_study(s, eid, row.team_id) if target is None or _terminal(s, target) else target
            if target is not None:
                sends.append(("hifi", eid, target))
        for eid in ev.failed:
            row = s.get(Evaluation, eid)
            for sid in _studies_waiting_on(s, eid, row.team_id if row is not None else None):
                sends.append(("advance", sid, False))
        for sid in st.requeued:
            sends.append(("advance", sid, False))
        now = repo.db_now(s)
        kick_cut = now - timedelta(seconds=cfg.kick_after_s)
        redo_cut = now - timedelta(seconds=cfg.redispatch_after_s)
        for row in s.scalars(select(Study).where(Study.status == QUEUED, Study.updated_at < kick_cut)):
            sends.append(("advance", row.id, False))
            report["kicked"].append(row.id)
        for row in s.scalars(select(Study).where(Study.status == AWAITING, Study.updated_at < kick_cut)):
            ids = (row.progress or {}).get("hf_rows") or []
            rows = _rows_by_id(s, ids)
            states = [r.state for r in rows.values()]
            if all(x in (_EV_DONE, _EV_FAILED) for x in states):
                sends.append(("advance", row.id, False))
                report["kicked"].append(row.id)
            elif _EV_RUNNING not in states and row.updated_at < redo_cut:
                sends.append(("advance", row.id, True))
                report["redispatched"].append(row.id)
    seen = set()
    for call in sends:
        if call in seen:
            continue
        seen.add(call)
        name, *args = call
        send_once(ctx.dispatcher, name, *args)  # never a second copy of a message still queued
    report["staging_removed"] = sweep_staging(ctx)
    if any(report.values()):
        logger.info("sweeper: %s", {k: v for k, v in report.items() if v})
    return report


def sweep_staging(ctx: Context) -> list[str]:
    """Remove the work folders of HF tasks killed on this host (``hifi-<host>-<pid>-...`` whose
    process is gone), and any staging folder older than the visibility timeout (no task or
    upload lives that long). Returns the names removed."""
    if ctx.artifacts is None:
        return []
    root = ctx.artifacts.root / ctx.artifacts.STAGING
    if not root.is_dir():
        return []
    host = socket.gethostname()
    too_old = time.time() - float(ctx.config.visibility_timeout_s or 86400.0)
    removed = []
    for entry in root.iterdir():
        try:
            if not entry.is_dir() or entry.is_symlink():
                continue
            dead = False
            parts = entry.name.split("-")
            if entry.name.startswith(f"hifi-{host}-") and len(parts) >= 4 and parts[-3].isdigit():
                dead = not _pid_alive(int(parts[-3]))
            if dead or entry.stat().st_mtime < too_old:
                shutil.rmtree(entry, ignore_errors=True)
                removed.append(entry.name)
        except OSError:
            continue
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
