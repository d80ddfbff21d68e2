"""The model-fit job: a DFSM fitted on the runs of the team's datasets (``POST /v1/models``).

:func:`run_model_fit` is the body of the Celery task ``dfsm.fit_model`` (queue ``lofi``) and
of the in-process executor's ``fit_model`` (the embedded default); it takes the model id and
re-reads everything from the database:

1. claim: ``queued`` -> ``running`` (:func:`service.store.repository.claim_model`, one
   conditional UPDATE); a redelivered message for a model that is running, done or failed
   does nothing;
2. read the training files of the model's spec from the artifact store with
   :func:`dfsm_core.io.read_run` (the reader the dataset upload validated them with), each
   named by the client's file name (messages and the report never show server paths);
3. fit with :func:`dfsm_core.identify.fit_dfsm` and the spec's FitSpec fields, heart-beating
   the claim meanwhile;
4. store the model file (:meth:`dfsm_core.dfsm.DFSM.save`, content-addressed
   ``models/<sha[:2]>/<sha>.dfsm.npz``) and finish the row ``done`` with the fit report
   (per bin, ``max_real_eig_grid``, ``construction_s``, winds, the resolved fit spec, the
   training runs) and the fingerprint.

Bad data (:class:`~dfsm_core.DataError`, :class:`~dfsm_core.DFSMError`: a run too short
to fit, a missing channel, ...) finishes the row ``failed`` with the library's message, which
names the file and the channel. Any other error fails it with its type and message (logged
with the traceback, never stored). Database errors propagate: the claim then goes stale and
:func:`sweep_models` puts the fit back.
"""
from __future__ import annotations

import hashlib
import logging
import os
import tempfile
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError

from service.store import repository as repo
from service.store.models import DFSMModel, ModelStatus
from service.store.session import session_scope

from .context import _fault, _Heartbeat, public_reason
from service.store.artifacts import ArtifactStore
from service.orchestration.models import parse_fit_spec

__all__ = ["run_model_fit", "sweep_models", "store_model_file", "MODEL_KIND", "MODEL_EXT"]

logger = logging.getLogger(__name__)

#: Artifact kind and extension of model files (the same names the studies' fits use).
MODEL_KIND, MODEL_EXT = "models", ".dfsm.npz"


def store_model_file(store: Any, model: Any) -> str:
    """Save ``model`` into staging and store it content-addressed; its relative artifact path."""
    store = store.ensure()
    with tempfile.TemporaryDirectory(dir=store.root / store.STAGING) as tmp:
        path = model.save(os.path.join(tmp, "model" + MODEL_EXT))
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        rel = ArtifactStore.content_name(MODEL_KIND, h.hexdigest(), MODEL_EXT)
        store.put(path, rel)
    return rel


def _read_training(ctx: Any, files: list) -> list:
    from dfsm_core.io import read_run

    runs = []
    for f in files:
        name = str(f.get("filename") or f.get("artifact_path"))
        path = ctx.artifacts.path(f["artifact_path"])
        try:
            ts = read_run(path)
        except ValueError as exc:
            raise type(exc)(str(exc).replace(str(path), name)) from None
        ts.source = name  # every later message (too short, missing channel) names the client's file
        ts.meta["dataset_id"] = f.get("dataset_id")
        # the controller the runs were made with: the dataset's label (the report's per-controller split)
        ts.meta["controller"] = f.get("controller") or f"dataset {f.get('dataset_id')}"
        runs.append(ts)
    return runs


def _fit(ctx: Any, model_id: int, spec: dict) -> dict:
    from dfsm_core.identify import fit_dfsm

    files = list(spec.get("files") or [])
    if not files:
        raise ValueError(f"model {model_id} has no training files in its spec")
    fit_spec = parse_fit_spec(spec.get("fit") or {})
    runs = _read_training(ctx, files)
    model = fit_dfsm(runs, fit_spec)
    rel = store_model_file(ctx.artifacts, model)
    report = dict(model.report)
    report.update(
        winds=[float(w) for w in model.winds],
        n_runs=len(runs),
        fit_spec=model.meta.get("fit_spec"),
        training=[{**t, "dataset_id": f.get("dataset_id")} for t, f in zip(model.meta.get("training") or [], files)],
        library_version=model.meta.get("library_version"),
    )
    return {"artifact": rel, "fingerprint": model.fingerprint(), "report": report}


def run_model_fit(ctx: Any, model_id: int) -> str:
    """Fit model ``model_id`` (see the module docstring); idempotent. Returns what it did."""
    me = f"fit@{ctx.worker}"
    with session_scope(ctx.sessions) as s:
        try:
            row = repo.claim_model(s, int(model_id), me)
        except repo.NotFound:
            return "missing"
        if row is None:
            return "skipped"  # done, failed, or running with another worker (the sweeper handles lost ones)
        spec = dict(row.spec or {})
    try:
        with _Heartbeat(ctx, lambda s: repo.heartbeat_model(s, int(model_id), me), f"model {model_id} fit"):
            _fault("model_fit", model_id=int(model_id))
            out = _fit(ctx, int(model_id), spec)
    except SQLAlchemyError:
        raise
    except ValueError as exc:  # DataError/DFSMError: bad training data, named by the library
        reason = str(exc)
        logger.info("model %s: fit failed: %s", model_id, reason)
        with session_scope(ctx.sessions) as s:
            repo.finish_model(s, int(model_id), ModelStatus.FAILED.value, error=reason)
        return "failed"
    except Exception as exc:  # noqa: BLE001 - recorded as the reason; the traceback goes to the log only
        logger.exception("model %s: fit failed unexpectedly", model_id)
        with session_scope(ctx.sessions) as s:
            repo.finish_model(s, int(model_id), ModelStatus.FAILED.value,
                              error=f"fit failed: {public_reason(exc)}")
        return "failed"
    with session_scope(ctx.sessions) as s:
        stored = repo.finish_model(s, int(model_id), ModelStatus.DONE.value, fit_report=out["report"],
                                   artifact_path=out["artifact"], fingerprint=out["fingerprint"])
    return "done" if stored else "already finished"


def sweep_models(ctx: Any) -> dict:
    """Put fits whose worker stopped heart-beating back (or fail them past the attempt cap) and
    send again the fits left queued for longer than ``DFSM_KICK_AFTER_S`` (a lost message)."""
    from datetime import timedelta

    cfg = ctx.config
    with session_scope(ctx.sessions) as s:
        res = repo.sweep_stale_models(s, cfg.stale_after_s, cfg.max_attempts)
        cut = repo.db_now(s) - timedelta(seconds=cfg.kick_after_s)
        kicked = list(s.scalars(select(DFSMModel.id).where(DFSMModel.status == ModelStatus.QUEUED.value,
                                                           DFSMModel.updated_at < cut)))
    for mid in dict.fromkeys([*res.requeued, *kicked]):
        ctx.dispatcher.fit_model(mid)
    report = {"models_requeued": res.requeued, "models_failed": res.failed, "models_kicked": kicked}
    if any(report.values()):
        logger.info("model sweeper: %s", {k: v for k, v in report.items() if v})
    return report


def queued_models(sessions: Any) -> list[int]:
    """Ids of every queued model (an embedded process resends them at start)."""
    with session_scope(sessions) as s:
        return list(s.scalars(select(DFSMModel.id).where(DFSMModel.status == ModelStatus.QUEUED.value)
                              .order_by(DFSMModel.id)))
