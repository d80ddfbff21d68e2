"""The task adapters: Celery tasks and the in-process executor over the control loop.

The control loop itself (claim, advance, persist, enqueue) is :mod:`service.orchestration`;
this package only runs its functions: on Celery workers or in the API/CLI process.

Modules
-------
- :mod:`workers.celery_app`, :mod:`workers.tasks`: the Celery app (queues ``control``,
  ``lofi``, ``hifi``) and its thin tasks (``advance``, ``run_lofi``, ``run_hifi``, ``sweep``,
  ``run_model_fit`` of :mod:`service.orchestration`).
- :mod:`workers.dispatch`: :class:`~workers.dispatch.CeleryDispatcher`, the
  :class:`~service.orchestration.dispatch.Dispatcher` that sends Celery messages by task name.
- :mod:`workers.executor`: the embedded default (no Redis): the same functions in-process.

Settings of the work (time limits, heartbeats, stale times, sweep period) are
:mod:`service.store.worker_settings`.

Data flow of one study
----------------------
::

    POST /v1/studies -> studies row (queued) -> commit -> advance(study)          [control]
    advance: claim -> envelope (driver state, pending request) -> feed reply -> ask
        dfsm phase (fidelity low/multi without a model file):
            HF rows of the training runs at x0 -> fan-out -> fit task        [hifi, lofi]
        "lf" / "lf_subproblem" -> lofi(study, seq): solve on the DFSM in process  [lofi]
        "hf" -> rows get-or-create by content key (team cache) -> chord of
                hifi(row) per (point, load case) -> callback advance(study)    [hifi]
        "done" -> optimum in progress, status done
    save envelope (state_version lock) + iteration rows (UNIQUE index) -> release -> commit
    -> send the next work

``kind: ccd`` studies run their whole nested sweep as one ``lofi`` task
(:func:`dfsm_core.studies.run_study`) with persisted progress and write the Pareto front.
"""
