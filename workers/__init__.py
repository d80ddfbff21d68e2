"""The task layer: the control loop of a study, its Celery tasks and the in-process executor.

Modules
-------
- :mod:`service.orchestration.runner`: the control loop (:func:`~service.orchestration.runner.advance`), the ``lofi`` and
  ``hifi`` work, the sweeper. Plain functions over ids and the database; Celery and the
  embedded executor are two shells around them.
- :mod:`service.orchestration.drivers`: resumable ask/tell drivers with JSON state (the multi-fidelity trust
  region; ``run_single`` by deterministic replay for LF-only and HF-only studies).
- :mod:`service.orchestration.plans`: a study as the loop sees it (problem, driver, LF batches, HF rows of
  one point at one load case, aggregation), cached per process.
- :mod:`service.orchestration.study_specs`: stored specs <-> :mod:`dfsm_core.studies`.
- :mod:`workers.dispatch`: how work is sent (:class:`~workers.dispatch.Dispatcher`; Celery).
- :mod:`workers.executor`: the embedded default (no Redis): the same tasks in-process.
- :mod:`workers.celery_app`, :mod:`workers.tasks`: the Celery app (queues ``control``,
  ``lofi``, ``hifi``) and its thin tasks.
- :mod:`service.store.series`: HF time series as content-addressed artifacts.
- :mod:`service.store.worker_settings`: time limits, heartbeats, stale times, sweep period.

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
