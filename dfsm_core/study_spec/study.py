"""The study: every part, the checks across parts, the stored and the public forms, files."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping, Optional

from pydantic import ConfigDict, Field, PrivateAttr, ValidationError, ValidationInfo, model_validator

from ..optimize.evaluators import PLANT_VARIABLE_NAMES
from ..optimize.problem import CONTROLLER_VARIABLES, Constraint, Objective, Problem, Variable
from ._base import KINDS, STUDY_FIDELITIES, StudySpecError, Text, _At, _Spec, _choice, _ctx, _limits, _spec_error
from .access import FileAccess, SpecLimits
from .backends import ControllerSpec, HFSpec
from .cases import DFSMBuildSpec, DFSMSpec, LoadCaseSpec
from .optimizer import CCDSpec, OptimizerSpec
from .parts import ConstraintSpec, ObjectiveSpec, VariableSpec

# ----------------------------------------------------------------------------- the study
_DEFAULT_VARIABLES = tuple(
    {"name": v.name, "lower": v.lower, "upper": v.upper, "x0": v.x0, "units": v.units} for v in CONTROLLER_VARIABLES)


class StudySpec(_Spec):
    """A validated study specification.

    Build with :meth:`from_dict` or :func:`load_study`; :meth:`to_dict` gives the normalized
    JSON form (defaults filled in; re-parses to an equal spec).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True, protected_namespaces=(),
                              title="StudySpec", json_schema_extra={
                                  "description": "A study: one controller optimization (kind controller) or one "
                                                 "nested control co-design sweep (kind ccd) at one fidelity."})

    name: Text = Field("study", description="Study name (default: the file's name, or 'study').")
    kind: Annotated[Literal[KINDS], _choice(KINDS)] = Field(  # type: ignore[valid-type]
        "controller", description="controller (one objective) or ccd (weighted-sum sweep over plant designs).")
    fidelity: Annotated[Literal[STUDY_FIDELITIES], _choice(STUDY_FIDELITIES)] = Field(  # type: ignore[valid-type]
        "multi", description="low (DFSM only), high (HF simulator only) or multi (multi-fidelity trust region).")
    variables: tuple[VariableSpec, ...] = Field(
        default_factory=lambda: tuple(VariableSpec(**v) for v in _DEFAULT_VARIABLES),
        json_schema_extra={"default": [dict(v) for v in _DEFAULT_VARIABLES]},
        description="Design variables (a list, or a mapping name -> {lower, upper, x0}); default the four "
                    "controller variables omega_pc, zeta_pc, Fl_Kp, ptfm_freq.")
    objectives: tuple[ObjectiveSpec, ...] = Field(
        (), json_schema_extra={"default": ["del_t"]}, description="Objectives (names or {name, sense, scale}); default [del_t] (controller) or "
                        "[del_t, gen_speed_std] (ccd).")
    constraints: tuple[ConstraintSpec, ...] = Field(
        default_factory=lambda: (ConstraintSpec(name="overspeed_ratio", upper=1.25),),
        json_schema_extra={"default": [{"name": "overspeed_ratio", "upper": 1.25}]},
        description="Bounds on metrics; default overspeed_ratio <= 1.25 (null or []: none).")
    load_cases: LoadCaseSpec = Field(default_factory=LoadCaseSpec, description="Load cases.")
    hf: HFSpec = Field(default_factory=HFSpec, description="High-fidelity backend.")
    controller: ControllerSpec = Field(default_factory=ControllerSpec, description="Controller.")
    dfsm: DFSMSpec = Field(default_factory=lambda: DFSMSpec(build=DFSMBuildSpec()),
                           description="The low-fidelity model (fidelity low / multi).")
    optimizer: OptimizerSpec = Field(default_factory=OptimizerSpec, description="Driver options.")
    ccd: Optional[CCDSpec] = Field(None, description="Control co-design sweep (kind ccd only).")

    _base_dir: Optional[Path] = PrivateAttr(None)

    # ------------------------------------------------------------------ validation
    @classmethod
    def _post(cls, d: dict, info: ValidationInfo) -> dict:
        kind = d.get("kind", "controller")
        raw_vars = d.get("variables")
        if raw_vars is not None:
            if isinstance(raw_vars, Mapping):
                raw_vars = [dict(v, name=k) if isinstance(v, Mapping) else v for k, v in raw_vars.items()]
            if not isinstance(raw_vars, (list, tuple)) or not raw_vars:
                raise _At("variables", "must be a non-empty list of {name, lower, upper, x0}")
            lim = _limits(info).max_variables
            if lim is not None and len(raw_vars) > lim:
                raise _At("variables", f"{len(raw_vars)} design variables is above the limit of {lim} "
                                       "(server setting DFSM_SPEC_MAX_VARIABLES)")
            d["variables"] = list(raw_vars)
        else:
            d.pop("variables", None)
        raw_obj = d.get("objectives", ["del_t"] if kind != "ccd" else ["del_t", "gen_speed_std"])
        if isinstance(raw_obj, (str, Mapping)):
            raw_obj = [raw_obj]
        if not isinstance(raw_obj, (list, tuple)) or not raw_obj:
            raise _At("objectives", "must be a non-empty list")
        d["objectives"] = list(raw_obj)
        if "constraints" in d:
            raw_con = d["constraints"]
            if raw_con is None:
                raw_con = []
            if not isinstance(raw_con, (list, tuple)):
                raise _At("constraints", "must be a list")
            d["constraints"] = list(raw_con)
        for k in ("load_cases", "hf", "controller", "optimizer"):
            if k in d and d[k] is None:
                d.pop(k)
        if d.get("dfsm") is None:
            d.pop("dfsm", None)
        return d

    @model_validator(mode="after")
    def _consistent(self, info: ValidationInfo) -> "StudySpec":
        kind, fidelity, backend = self.kind, self.fidelity, self.hf.backend
        seen: dict[str, VariableSpec] = {}
        for i, v in enumerate(self.variables):
            if v.name in seen:
                raise _At(f"variables[{i}].name", f"variable {v.name!r} appears more than once")
            seen[v.name] = v
            if v.name in PLANT_VARIABLE_NAMES:
                if kind == "ccd":
                    raise _At(f"variables[{i}].name", f"plant variable {v.name!r}: in a ccd study the plant "
                                                      "designs are listed in ccd.designs")
                if fidelity != "high":
                    raise _At(f"variables[{i}].name", f"plant variable {v.name!r} needs fidelity 'high' (a DFSM "
                                                      "describes one plant); use kind 'ccd' for plant designs")
        names = [o.name for o in self.objectives]
        if len(set(names)) != len(names):
            raise _At("objectives", f"objective names must be distinct; got {names}")
        if kind == "controller" and len(self.objectives) != 1:
            raise _At("objectives", f"a controller study needs exactly 1 objective; got {len(self.objectives)} "
                                    "(use kind 'ccd' for a weighted-sum sweep)")
        if kind == "ccd" and len(self.objectives) < 2:
            raise _At("objectives", f"a ccd study needs at least 2 objectives; got {len(self.objectives)}")
        if backend != "reference":
            if kind == "ccd":
                raise _At("hf.backend", f"a ccd study needs backend 'reference' (its plant designs are parameters "
                                        f"of the reference plant); got {backend!r}")
            for i, v in enumerate(self.variables):
                if v.name in PLANT_VARIABLE_NAMES:
                    raise _At(f"variables[{i}].name", f"plant variable {v.name!r} needs hf.backend 'reference' "
                                                      f"(the OpenFAST deck is the plant); got {backend!r}")
        build = self.dfsm.build
        if build is not None and isinstance(build.at, dict):
            for k, val in build.at.items():
                if k not in seen:
                    raise _At(f"dfsm.build.at.{k}", f"not a variable of the study; variables are {sorted(seen)}")
                v = seen[k]
                if not v.lower <= val <= v.upper:
                    raise _At(f"dfsm.build.at.{k}", f"{val:g} is outside the bounds [{v.lower:g}, {v.upper:g}] "
                                                    f"(variable {k!r})")
        if kind == "ccd":
            ccd = self.ccd if self.ccd is not None else CCDSpec()
            n = len(self.objectives)
            if "weights" in ccd.model_fields_set:
                for i, w in enumerate(ccd.weights):
                    if len(w) != n:
                        raise _At(f"ccd.weights[{i}]", f"needs {n} weights (one per objective); got {len(w)}")
            elif n != 2:
                ccd = ccd.model_copy(update={"weights": tuple(tuple(float(i == j) for j in range(n))
                                                              for i in range(n))})
            if ccd.plant_variable in self.hf.plant:
                raise _At("hf.plant", f"{ccd.plant_variable!r} is the ccd design variable; list it in ccd.designs")
            self._set(ccd=ccd)
        elif self.ccd is not None:
            raise _At("ccd", "only allowed with kind 'ccd'")
        base = _ctx(info).get("base_dir")
        self.__pydantic_private__["_base_dir"] = None if base is None else Path(base)
        return self

    @classmethod
    def from_dict(cls, d: Any, base_dir: str | Path | None = None, *, files: Optional[FileAccess] = None,
                  limits: Optional[SpecLimits] = None) -> "StudySpec":
        """Parse and validate a study dictionary (e.g. from YAML or JSON).

        Parameters
        ----------
        d : dict
        base_dir : path, optional
            Folder relative file paths are resolved against (local access only).
        files : FileAccess, optional
            How file fields resolve (default: any path this process can read).
        limits : SpecLimits, optional
            Bounds on the work (default: none).

        Raises
        ------
        StudySpecError
            The message starts with the path of the offending field.
        """
        if isinstance(d, StudySpec):
            d = d.to_dict()
        ctx = {"base_dir": None if base_dir is None else Path(base_dir), "files": files, "limits": limits}
        try:
            return cls.model_validate(d, context=ctx)
        except ValidationError as exc:
            raise _spec_error(exc) from None
        except RecursionError:
            raise StudySpecError("spec: nested too deeply") from None

    # ------------------------------------------------------------------ views
    def to_dict(self) -> dict:
        """JSON-ready normalized specification (re-parses to an equal spec)."""
        out = self.model_dump(mode="json", exclude={"ccd", "hf", "dfsm", "optimizer"})
        out["constraints"] = [{k: v for k, v in c.items() if v is not None} for c in out["constraints"]]
        out["hf"] = {"backend": self.hf.backend, "plant": dict(self.hf.plant), **self.hf.options}
        if self.dfsm.model is not None:
            out["dfsm"] = {"model": str(self.dfsm.model)}
            if self.dfsm.model_id is not None:
                out["dfsm"]["model_id"] = self.dfsm.model_id
        else:
            out["dfsm"] = {"build": self.dfsm.build.to_dict() if self.dfsm.build is not None else None}
        opt = self.optimizer
        out["optimizer"] = {"method": opt.method, "single": dict(opt.single), "trust_region": dict(opt.trust_region),
                            "stages": [dict(st) for st in opt.stages], "max_hf": opt.max_hf,
                            "subproblem": opt.subproblem.to_dict()}
        if self.ccd is not None:
            out["ccd"] = self.ccd.model_dump(mode="json")
        return json.loads(json.dumps(out))

    def replace(self, **changes: Any) -> "StudySpec":
        """A copy with some fields changed (``fidelity="high"``, ``dfsm=DFSMSpec(...)``); not re-validated."""
        return self.model_copy(update=changes)

    @property
    def base_dir(self) -> Optional[Path]:
        """Folder relative paths were resolved against."""
        return self._base_dir

    # the flat names the rest of the code reads
    @property
    def hf_backend(self) -> str:
        return self.hf.backend

    @property
    def plant(self) -> dict:
        return dict(self.hf.plant)

    @property
    def hf_options(self) -> dict:
        return self.hf.options

    @property
    def template(self) -> Optional[Path]:
        return self.controller.template

    @property
    def controller_dt(self) -> Optional[float]:
        return self.controller.dt

    @property
    def low_controller(self) -> str:
        return self.controller.low

    def problem(self) -> Problem:
        """The optimization :class:`Problem` (controller variables; all objectives)."""
        return Problem(
            variables=tuple(Variable(v.name, v.lower, v.upper, v.x0, v.units) for v in self.variables),
            objectives=tuple(Objective(o.name, o.sense, o.scale) for o in self.objectives),
            constraints=tuple(Constraint(c.name, c.upper, c.lower, c.scale) for c in self.constraints),
            name=self.name)

    @property
    def x0(self) -> dict[str, float]:
        """Initial point."""
        return {v.name: v.x0 for v in self.variables}


def public_spec(stored: Mapping[str, Any]) -> dict:
    """A stored (normalized) spec as shown to its team: ids, not server paths.

    ``dfsm.model`` of a model named by id (``dfsm.model_id``) is the server's business and is
    left out."""
    out = dict(stored)
    d = out.get("dfsm")
    if isinstance(d, Mapping) and d.get("model_id") is not None:
        out["dfsm"] = {"model_id": d["model_id"]}
    return out


def load_study(path: str | Path, *, files: Optional[FileAccess] = None,
               limits: Optional[SpecLimits] = None) -> StudySpec:
    """Read a study specification from a YAML or JSON file (paths relative to its folder)."""
    p = Path(path).expanduser()
    if not p.is_file():
        raise StudySpecError(f"{p}: study file not found")
    text = p.read_text(encoding="utf-8")
    try:
        if p.suffix.lower() == ".json":
            d = json.loads(text)
        else:
            import yaml
            d = yaml.safe_load(text)
    except Exception as exc:  # noqa: BLE001 - any parse error is a spec error
        raise StudySpecError(f"{p}: cannot parse ({exc})") from None
    try:
        spec = StudySpec.from_dict(d, base_dir=p.parent, files=files, limits=limits)
    except StudySpecError as exc:
        raise StudySpecError(f"{p}: {exc}") from None
    if not isinstance(d, Mapping) or "name" not in d:
        spec = spec.replace(name=p.stem)
    return spec
