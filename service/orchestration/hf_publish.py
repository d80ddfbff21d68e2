"""HF requests of a study whose HF rows are answered by uploads (``external``): publishing,
closing, and the studies an answer makes ready (see :mod:`.runner`, *HF requests*)."""
from __future__ import annotations

import logging
import tempfile
from datetime import timedelta
from typing import Iterable, Mapping, Optional

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.store import repository as repo
from service.store.models import Evaluation, HFRequest, HFRequestStatus, Study

from .plans import Plan
from .context import (AWAITING, _EV_DONE, _EV_FAILED, _EV_PENDING, _EV_RUNNING, _EXTERNAL, _rows_by_id, team_fields)

__all__ = ["studies_ready", "open_hf_requests"]

logger = logging.getLogger(__name__)


def _hf_room(ctx: Context, s: Session, team_id: int, exclude: Iterable[int] = ()) -> int:
    """How many more HF tasks the team may have in the queues (``DFSM_TEAM_MAX_QUEUED_HF`` minus
    its rows running or queued; a row queued longer ago than the redispatch time counts as lost)."""
    cut = repo.db_now(s) - timedelta(seconds=float(ctx.config.redispatch_after_s))
    ex = [int(i) for i in exclude]
    where = [Evaluation.team_id == team_id, Evaluation.backend != _EXTERNAL,
             (Evaluation.state == _EV_RUNNING) | ((Evaluation.state == _EV_PENDING) & (Evaluation.queued_at > cut))]
    if ex:
        where.append(Evaluation.id.not_in(ex))
    busy = s.scalar(select(func.count()).select_from(Evaluation).where(*where)) or 0
    return max(0, int(ctx.config.team_max_queued_hf) - int(busy))


def open_hf_requests(s: Session, team_id: int, evaluation_ids: Iterable[int]) -> list[HFRequest]:
    """The team's pending HF requests that hold any of ``evaluation_ids``."""
    ids = {int(i) for i in evaluation_ids}
    reqs = s.scalars(select(HFRequest).join(Study, Study.id == HFRequest.study_id)
                     .where(Study.team_id == team_id, HFRequest.status == HFRequestStatus.PENDING.value)
                     .order_by(HFRequest.id)).all()
    return [r for r in reqs if ids & {int(i) for i in (r.evaluation_ids or [])}]


def _publish_hf_requests(ctx: Context, s: Session, study_id: int, team_id: int, plan: Plan, pend: Mapping,
                         rows: Mapping[int, Evaluation]) -> list[int]:
    """One HF request per design point of ``pend`` for its pending rows no open request holds."""
    covered = {int(i) for r in open_hf_requests(s, team_id, [i for g in pend["rows"] for i in g])
               for i in r.evaluation_ids}
    created = []
    for point, group in zip(pend["points"], pend["rows"]):
        ids = [i for i in dict.fromkeys(group) if rows[i].state == _EV_PENDING and i not in covered]
        if not ids:
            continue
        req = repo.create_hf_request(s, study_id, ids)
        with tempfile.TemporaryDirectory(prefix="hf-request-") as tmp:
            try:
                with team_fields(ctx, team_id):  # TurbSim cases ship the team's field
                    bundle = plan.write_hf_request(point, [rows[i].load_case for i in ids],
                                                   [rows[i].content_key for i in ids], tmp, request_id=str(req.id))
            except ValueError as exc:  # the point cannot be tuned, the deck cannot be rewritten: its rows fail
                s.delete(req)
                s.flush()
                for i in ids:
                    repo.put_evaluation_result(s, i, _EV_FAILED, reason=f"HF request not published: {exc}")
                logger.warning("study %s: no HF request for %s: %s", study_id, point, exc)
                covered.update(ids)
                continue
            from dfsm_core.hf.external import read_manifest

            manifest = read_manifest(bundle)
            rel, _ = ctx.artifacts.store_file(bundle, "hf_requests")
        repo.attach_hf_bundle(s, req.id, rel, manifest)
        covered.update(ids)
        created.append(req.id)
        logger.info("study %s: published HF request %s (%d case(s))", study_id, req.id, len(ids))
    return created


def _close_hf_requests(s: Session, study_id: int, consumed: Iterable[int]) -> None:
    """Mark the study's answered (``uploaded``) requests whose rows it now consumes ``done``."""
    ids = {int(i) for i in consumed}
    for r in s.scalars(select(HFRequest).where(HFRequest.study_id == study_id,
                                               HFRequest.status == HFRequestStatus.UPLOADED.value)):
        if {int(i) for i in r.evaluation_ids} <= ids:
            repo.set_hf_request_status(s, r.id, HFRequestStatus.DONE.value,
                                       expected=[HFRequestStatus.UPLOADED.value])


def studies_ready(s: Session, team_id: int, evaluation_ids: Iterable[int], *,
                  exclude: Optional[int] = None) -> list[int]:
    """Ids of the team's studies waiting (``awaiting_hf``) on any of ``evaluation_ids`` whose
    rows are now all finished: the ones to advance after those rows were written."""
    ids = {int(i) for i in evaluation_ids}
    targets = []
    for st in s.scalars(select(Study).where(Study.team_id == team_id, Study.status == AWAITING)).all():
        waits = (st.progress or {}).get("hf_rows") or []
        if st.id == exclude or not ids & {int(i) for i in waits}:
            continue
        rows = _rows_by_id(s, waits)
        if all(r.state in (_EV_DONE, _EV_FAILED) for r in rows.values()):
            targets.append(st.id)
    return targets
