"""The bridge between stored study specs and :mod:`dfsm_core.studies`.

- :func:`parse_spec` validates a spec document (the message of every error starts with the
  path of the field: ``variables[0].lower: ...``), :func:`normalize_spec` gives the form the
  service stores (defaults filled in, paths absolute).
- :func:`training` says which high-fidelity runs the study's DFSM is fitted on (``None``
  when the study needs no fit: fidelity ``high``, or a ``dfsm.model`` file given).
- :func:`plan_from_spec` builds the :class:`~service.orchestration.plans.ControllerPlan` of a spec with
  :func:`dfsm_core.studies.build_study`; the DFSM comes from the spec's ``dfsm.model`` or,
  for a fitted one, from the model file the study's fit step stored (``model_path``). The
  task layer never fits inside ``build_study``: the training runs are HF evaluation rows
  like any other (distributed, cached, shared), and the fit is a ``lofi`` task.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Optional

from .plans import ControllerPlan, PlanBuildError

__all__ = ["parse_spec", "normalize_spec", "Training", "training", "plan_from_spec", "SUPPORTED_KINDS",
           "PLANNED_KINDS"]

#: Study kinds the service runs.
SUPPORTED_KINDS = ("controller", "ccd")
#: Kinds run by the control loop's plans (``ccd`` runs as one task, see :mod:`service.orchestration.runner`).
PLANNED_KINDS = ("controller",)


def parse_spec(d: Any, base_dir: str | Path | None = None, **context: Any):
    """:class:`dfsm_core.studies.StudySpec` of a document; raises ``StudySpecError`` (a ``ValueError``).

    ``context``: ``files`` and ``limits`` of :meth:`~dfsm_core.study_spec.StudySpec.from_dict`
    (a stored spec was checked at submit: it is re-read with neither)."""
    from dfsm_core.studies import StudySpec

    return StudySpec.from_dict(d, base_dir=base_dir, **context)


def normalize_spec(d: Any, base_dir: str | Path | None = None, **context: Any) -> dict:
    """Validated, normalized JSON form of a spec (what a study row stores)."""
    spec = parse_spec(d, base_dir, **context)
    return spec.to_dict()


@dataclass(frozen=True)
class Training:
    """The HF runs a study's DFSM is fitted on: the points of the training design (``point``,
    the build point, first), load cases and FitSpec fields."""

    point: dict
    load_cases: Any  # LoadCaseSet
    fit: dict
    points: tuple = ()  # every training point, ``point`` first (dfsm_core.studies.training_design)


def _spec(spec: Any):
    from dfsm_core.studies import StudySpec

    return spec if isinstance(spec, StudySpec) else parse_spec(spec)


def training(spec: Any) -> Optional[Training]:
    """The DFSM training runs of a study, or ``None`` when it needs no fit."""
    from dfsm_core.studies import DFSMBuildSpec, training_design

    s = _spec(spec)
    if s.fidelity == "high" or s.dfsm.model is not None:
        return None
    build = s.dfsm.build or DFSMBuildSpec()
    points = training_design(s, build)
    return Training(point=points[0], load_cases=build.load_cases(s.load_cases), fit=dict(build.fit),
                    points=tuple(points))


def plan_from_spec(spec: Mapping[str, Any], model_path: str | Path | None = None) -> ControllerPlan:
    """The plan of a stored spec (see the module docstring).

    Parameters
    ----------
    spec : dict
        The stored (normalized) spec.
    model_path : path, optional
        The fitted DFSM of the study (fidelity ``low``/``multi`` without ``dfsm.model``).
        Without it such a study gets a plan without LF model (enough for its training rows).

    Raises
    ------
    PlanBuildError
        The spec does not make a study the task layer can run.
    """
    from dfsm_core.studies import DFSMSpec, StudyError, build_study

    try:
        s = _spec(spec)
    except ValueError as exc:
        raise PlanBuildError(f"invalid study spec: {exc}") from None
    if s.kind not in PLANNED_KINDS:
        raise PlanBuildError(f"kind {s.kind!r} has no plan (only {list(PLANNED_KINDS)}); it runs as one task")
    if s.dfsm.build is not None and getattr(s.dfsm.build, "refit_from_hf", False):
        raise PlanBuildError("dfsm.build.refit_from_hf: not supported by the service yet (library runs only: "
                             "dfsm_core.studies.run_study)")
    needs_fit = training(s) is not None
    build_spec = s
    if needs_fit:
        if model_path is None:
            build_spec = s.replace(fidelity="high")  # the evaluator without a DFSM
        else:
            build_spec = s.replace(dfsm=DFSMSpec(model=Path(model_path), build=None))
    try:
        problem, evaluator, x0 = build_study(build_spec)
    except (StudyError, ValueError) as exc:
        raise PlanBuildError(str(exc)) from None
    opt = s.optimizer
    # the driver dfsm_core.studies.run_study uses: the trust region with the spec's options
    # (max_hf included) and subproblem solver
    return ControllerPlan(evaluator, fidelity=s.fidelity, problem=problem, x0=x0,
                          tr_options=opt.trust_region_options(), single_options=opt.single_options(),
                          method=opt.method, solver=opt.solver(), label=s.name)
