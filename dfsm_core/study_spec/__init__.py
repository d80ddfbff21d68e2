"""The study specification: one pydantic model for the YAML of ``dfsm run``, the API and the workers.

:class:`StudySpec` is both the schema (``StudySpec.model_json_schema()``, in the OpenAPI
document and printed by ``dfsm spec schema``) and the validated, frozen object the rest of the
code reads (``spec.load_cases.duration``, ``spec.optimizer.stage_options()``...). Every error
is a :class:`StudySpecError` whose message starts with the path of the offending field
(``variables[1].lower: ...``, ``objectives[0]: unknown metric ...``) and names the allowed
values or the limit.

Validation takes a context (keyword arguments of :meth:`StudySpec.from_dict`):

- ``files`` (:class:`FileAccess`): how the file fields (``controller.template``,
  ``dfsm.model``, ``hf.deck``) resolve. The default reads any path its user can (the local
  ``dfsm run``); the service passes a restricted one: files the team owns by id
  (``dfsm.model_id``) or paths under the operator's allow-listed folders, and one answer for
  "not allowed" whether the file exists or not.
- ``limits`` (:class:`SpecLimits`): bounds on the work a spec asks for (load cases, seeds,
  duration, dt, budgets, variables), checked before anything costly; the service takes them
  from its settings (``DFSM_SPEC_MAX_*``).
- ``base_dir``: the folder relative paths are resolved against (the spec file's folder).

This module is pure (no web, database or queue import); how a spec becomes a problem and
evaluators is :mod:`dfsm_core.studies`.

The package: :mod:`._base` (errors, value types, the base model), :mod:`.access` (files and
limits), :mod:`.parts` (variables, objectives, constraints), :mod:`.cases` (load cases, the
DFSM), :mod:`.fit` (fit options), :mod:`.backends` (HF backend, controller),
:mod:`.optimizer` (driver options, ccd), :mod:`.study` (the study), :mod:`.reference` (JSON
Schema, README table).
"""
from __future__ import annotations

from ._base import FILE_FIELDS, KINDS, STUDY_FIDELITIES, StudySpecError
from .access import FileAccess, SpecLimits
from .backends import ControllerSpec, HFSpec
from .cases import DFSMBuildSpec, DFSMSpec, DFSMUpdateSpec, LoadCaseSpec, WavesSpec, WeibullSpec
from .fit import parse_fit_options
from .optimizer import CCDSpec, OptimizerSpec, SubproblemSpec
from .parts import ConstraintSpec, ObjectiveSpec, VariableSpec
from .reference import spec_reference_markdown, study_json_schema
from .study import StudySpec, load_study, public_spec

__all__ = [
    "StudySpecError", "StudySpec", "VariableSpec", "ObjectiveSpec", "ConstraintSpec", "LoadCaseSpec", "WavesSpec",
    "WeibullSpec", "HFSpec", "ControllerSpec", "DFSMBuildSpec", "DFSMUpdateSpec", "DFSMSpec", "OptimizerSpec",
    "SubproblemSpec", "CCDSpec", "KINDS", "STUDY_FIDELITIES", "FileAccess", "SpecLimits", "load_study",
    "parse_fit_options", "study_json_schema", "spec_reference_markdown", "public_spec", "FILE_FIELDS",
]
