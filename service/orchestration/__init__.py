"""Study and model work, called by the API, the CLI and the task adapters alike.

- the control loop of a study: :mod:`.runner` (one control step, :func:`~.runner.advance`),
  :mod:`.persist`, :mod:`.hf_publish`, :mod:`.lofi`, :mod:`.hifi`, :mod:`.ccd`,
  :mod:`.sweeper`, and what they share, :mod:`.context`;
- a study as the loop sees it: :mod:`.drivers` (resumable ask/tell drivers), :mod:`.plans`,
  :mod:`.plan_cache`, :mod:`.study_specs` (stored specs <-> :mod:`dfsm_core.studies`);
- what the API and the CLI call: :mod:`.studies` (submit, cancel, resume, kick),
  :mod:`.models` (DFSM models from datasets) and the fit job :mod:`.model_fits`;
- :mod:`.dispatch`: the :class:`~.dispatch.Dispatcher` interface work is sent through.

It imports :mod:`service.store` and :mod:`dfsm_core`, never the API or :mod:`workers`
(``tests/unit/test_architecture.py``).
"""
