"""Study specifications: validation messages name the field; a tiny MF study runs end to end."""
from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest

from dfsm_core.optimize import OptimizeResult
from dfsm_core.optimize.evaluators import EvaluatorError, default_discon_path
from dfsm_core.studies import (
    DEFAULT_DESIGN_POINTS,
    StudySpec,
    StudySpecError,
    build_study,
    load_study,
    run_study,
    training_design,
)

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"

BASE = {
    "name": "tiny",
    "kind": "controller",
    "fidelity": "multi",
    "variables": [
        {"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18},
        {"name": "Fl_Kp", "lower": -40.0, "upper": 0.0, "x0": -4.9},
    ],
    "objectives": ["del_t"],
    "constraints": [{"name": "overspeed_ratio", "upper": 1.25}],
    "load_cases": {"mean_winds": [14.0], "seeds": 1, "duration": 150.0, "transient": 50.0, "dt": 0.05},
}


def spec_with(**changes):
    d = copy.deepcopy(BASE)
    for path, value in changes.items():
        node = d
        keys = path.split("__")
        for k in keys[:-1]:
            node = node[int(k)] if isinstance(node, list) else node.setdefault(k, {})
        last = keys[-1]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return d


@pytest.mark.parametrize("changes, match", [
    ({"variables__0__lower": 0.5}, r"^variables\[0\]\.lower: lower bound 0\.5 must be below upper bound 0\.3"),
    ({"variables__1__x0": 5.0}, r"^variables\[1\]\.x0: 5 is outside the bounds"),
    ({"variables__1__name": "Kp"}, r"^variables\[1\]\.name: unknown variable 'Kp'"),
    ({"objectives": ["del"]}, r"^objectives\[0\]: unknown metric 'del'"),
    ({"objectives": ["del_t", "aep"]}, r"^objectives: a controller study needs exactly 1 objective"),
    ({"constraints": [{"name": "overspeed"}]}, r"^constraints\[0\]: unknown metric 'overspeed'"),
    ({"constraints": [{"name": "overspeed_ratio"}]}, r"^constraints\[0\]: give an upper or a lower bound"),
    ({"load_cases__mean_winds": [12.0, float("nan")]}, r"^load_cases\.mean_winds\[1\]: must be finite; got nan"),
    ({"load_cases__transient": 200.0}, r"^load_cases\.transient: 200 s must be below duration"),
    ({"load_cases__seeds": 0}, r"^load_cases\.seeds: must be >= 1"),
    ({"load_cases__waves": {"hs": -1}}, r"^load_cases\.waves\.hs: must be > 0"),
    ({"fidelity": "medium"}, r"^fidelity: must be one of \['low', 'high', 'multi'\]"),
    ({"kind": "pareto"}, r"^kind: must be one of"),
    ({"solver": "x"}, r"^solver: unknown field"),
    ({"load_cases__winds": [12]}, r"^load_cases\.winds: unknown field"),
    ({"load_cases__wind": {"field": "turbsim", "grid_points": 4}}, r"^load_cases\.wind\.grid_points: grid_points must be an odd"),
    ({"load_cases__wind": {"field": "uniform", "grid_points": 5}}, r"^load_cases\.wind: \['grid_points'\] apply to field 'turbsim' only"),
    ({"load_cases__wind": {"field": "full"}}, r"^load_cases\.wind\.field: "),
    ({"optimizer": {"trust_region": {"initial_radius": -1}}},
     r"^optimizer\.trust_region\.initial_radius: must be a positive finite number"),
    ({"optimizer": {"trust_region": {"radius": 1}}}, r"^optimizer\.trust_region\.radius: unknown field"),
    ({"optimizer": {"method": "BFGS"}}, r"^optimizer\.method: must be one of"),
    ({"hf": {"backend": "ansys"}}, r"^hf\.backend: must be one of \['reference', 'openfast', 'external'\]"),
    ({"hf": {"backend": "openfast"}}, r"^hf\.deck: required with backend 'openfast'"),
    ({"hf": {"backend": "openfast", "deck": "missing.fst"}}, r"^hf\.deck: file .*missing\.fst.* not found"),
    ({"hf": {"backend": "reference", "executable": "openfast"}}, r"^hf\.executable: only with backend 'openfast'"),
    ({"hf": {"backend": "external", "time_limit_s": 60}}, r"^hf\.time_limit_s: only with backend 'openfast'"),
    ({"hf": {"backend": "external", "version": "a b"}}, r"^hf\.version: must be 1-24 letters"),
    ({"hf": {"backend": "external", "plant": {"column_spacing": 50}}},
     r"^hf\.plant: plant parameters apply to the reference plant only"),
    ({"dfsm": {"model": "missing.dfsm.npz"}}, r"^dfsm\.model: file .* not found"),
    ({"dfsm": {"build": {"fit": {"margins": 1}}}}, r"^dfsm\.build\.fit\.margins: unknown field"),
    ({"dfsm": {"build": {"design_points": -1}}}, r"^dfsm\.build\.design_points: Input should be greater than or equal to 0"),
    ({"dfsm": {"build": {"design_points": 1.5}}}, r"^dfsm\.build\.design_points: Input should be a valid integer"),
    ({"variables__1": {"name": "column_spacing", "lower": 40, "upper": 60, "x0": 50}},
     r"^variables\[1\]\.name: plant variable 'column_spacing' needs fidelity 'high'"),
])
def test_validation_errors_name_the_field(changes, match):
    with pytest.raises(StudySpecError, match=match):
        StudySpec.from_dict(spec_with(**changes))


def test_ccd_validation():
    d = spec_with(kind="ccd", objectives=["del_t", "gen_speed_std"])
    spec = StudySpec.from_dict({**d, "ccd": {"designs": [45, 51.75, 58]}})
    assert spec.ccd.nominal_design == 51.75 and spec.ccd.weights[1] == (0.5, 0.5)
    with pytest.raises(StudySpecError, match=r"^ccd\.weights\[0\]: needs 2 weights"):
        StudySpec.from_dict({**d, "ccd": {"weights": [[1, 0, 0]]}})
    with pytest.raises(StudySpecError, match=r"^ccd\.designs\[1\]: must be finite"):
        StudySpec.from_dict({**d, "ccd": {"designs": [45, float("inf")]}})
    with pytest.raises(StudySpecError, match=r"^ccd\.nominal: 50 is not one of the designs"):
        StudySpec.from_dict({**d, "ccd": {"designs": [45, 58], "nominal": 50}})
    with pytest.raises(StudySpecError, match=r"^ccd: only allowed with kind 'ccd'"):
        StudySpec.from_dict({**BASE, "ccd": {}})
    with pytest.raises(StudySpecError, match=r"^objectives: a ccd study needs at least 2 objectives"):
        StudySpec.from_dict({**d, "objectives": ["del_t"]})
    with pytest.raises(StudySpecError, match=r"^hf\.backend: a ccd study needs backend 'reference'"):
        StudySpec.from_dict({**d, "hf": {"backend": "external"}})


def test_external_backend_spec_round_trips():
    d = spec_with(fidelity="high", hf={"backend": "external", "version": "openfast-5.0.0"})
    spec = StudySpec.from_dict(d)
    assert spec.hf_backend == "external" and spec.hf_options == {"version": "openfast-5.0.0"}
    assert spec.to_dict()["hf"] == {"backend": "external", "plant": {}, "version": "openfast-5.0.0"}
    assert StudySpec.from_dict(spec.to_dict()) == spec
    with pytest.raises(StudySpecError, match=r"^variables\[1\]\.name: plant variable 'column_spacing' needs "
                                             r"hf\.backend 'reference'"):
        StudySpec.from_dict({**d, "variables": [d["variables"][0], {"name": "column_spacing", "lower": 40,
                                                                    "upper": 60, "x0": 50}]})


def test_defaults_and_round_trip():
    spec = StudySpec.from_dict({"load_cases": {"mean_winds": [12, 14]}})
    assert [v.name for v in spec.variables] == ["omega_pc", "zeta_pc", "Fl_Kp", "ptfm_freq"]
    assert spec.x0 == {"omega_pc": 0.18, "zeta_pc": 2.2, "Fl_Kp": -4.9, "ptfm_freq": 0.2}
    assert spec.constraints[0].name == "overspeed_ratio" and spec.constraints[0].upper == 1.25
    assert spec.dfsm.build is not None and spec.dfsm.build.at == "x0"
    again = StudySpec.from_dict(spec.to_dict())
    assert again == spec
    lcs = spec.load_cases.to_set()
    assert len(lcs) == 2 and sum(lcs.weights) < 1


@pytest.mark.parametrize("name", ["controller_mf.yaml", "controller_lf.yaml", "controller_hf.yaml", "ccd.yaml"])
def test_examples_parse(name):
    spec = load_study(EXAMPLES / name)
    assert spec.name == name.removesuffix(".yaml")
    problem = spec.problem()
    assert problem.n_vars == 4
    assert spec.load_cases.to_set()


def test_load_study_names_the_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("kind: controller\nvariables: [{name: omega_pc, lower: 1, upper: 0}]\n")
    with pytest.raises(StudySpecError, match=r"bad\.yaml: variables\[0\]\.lower"):
        load_study(p)


def test_build_subset_of_load_cases():
    spec = StudySpec.from_dict(spec_with(load_cases={"mean_winds": [12, 14], "seeds": 3, "duration": 200,
                                                    "transient": 50},
                                         dfsm={"build": {"seeds": 1, "duration": 150}}))
    lcs = spec.dfsm.build.load_cases(spec.load_cases)
    assert [c.seed for c in lcs] == [12001, 14001]
    assert all(c.duration == 150 for c in lcs)


@pytest.fixture(scope="module")
def template():
    try:
        return default_discon_path()
    except EvaluatorError as exc:  # pragma: no cover - depends on the machine
        pytest.skip(str(exc))


@pytest.mark.filterwarnings("ignore::dfsm_core.optimize.problem.OptimizeWarning")  # budget reached
def test_tiny_multifidelity_study_runs_end_to_end(template):
    d = spec_with(optimizer={"trust_region": {"max_hf": 4, "max_iter": 2, "initial_radius": 0.3, "fd_step": 0.1},
                             "subproblem": {"solver": "batched", "rounds": 2}},
                  dfsm={"build": {"fit": {"margin": 0.01}}})
    events = []
    res = run_study(d, progress=lambda ev, info: events.append((ev, info)))
    assert isinstance(res, OptimizeResult) and res.fidelity == "multi"
    assert 1 <= res.n_hf <= 4 and res.n_lf > 0
    assert math.isfinite(res.metrics["del_t"]) and res.metrics["del_t"] > 0
    kinds = [e for e, _ in events]
    assert kinds[0] == "dfsm_built" and kinds[-1] == "done" and "evaluation" in kinds
    stats = events[-1][1]["stats"]
    # the DFSM training runs at x0 are the HF evaluation of x0 (counted once); the training
    # design's other points are HF runs too (a later request of one is a cache hit)
    assert res.n_hf <= stats["high"]["simulated"] <= res.n_hf + DEFAULT_DESIGN_POINTS
    assert stats["high"]["simulated"] > res.n_hf or DEFAULT_DESIGN_POINTS == 0
    # the result is what the high fidelity says at res.x (not an LF value, not another point's):
    # evaluated afresh, the same metrics, objective and feasibility
    # (the objective is scaled by its HF value at x0)
    _, ev, x0 = build_study(StudySpec.from_dict(spec_with(fidelity="high")))
    at_x0, again = ev.evaluate([dict(x0), dict(res.x)], "high")
    assert not again.failed and not at_x0.failed, (again.reason, at_x0.reason)
    assert res.metrics["del_t"] == pytest.approx(again.metrics["del_t"], rel=1e-9)
    assert res.fun == pytest.approx(again.metrics["del_t"] / at_x0.metrics["del_t"], rel=1e-9)
    assert res.feasible == (again.metrics["overspeed_ratio"] <= 1.25)


def test_build_study_returns_problem_evaluator_x0(template):
    problem, ev, x0 = build_study(StudySpec.from_dict(spec_with(fidelity="high")))
    assert problem.variable_names == ("omega_pc", "Fl_Kp")
    assert x0 == {"omega_pc": 0.18, "Fl_Kp": -4.9}
    assert ev.model is None and len(ev.load_cases) == 1


def test_multifidelity_study_solver_converges_and_reports_it():
    """The study path (batched subproblem solver, one first-order consistent trust region)
    reaches the HF optimum, counts distinct HF points and says it converged; a budget stop
    says it did not, with the reason."""
    from dfsm_core.optimize import (Constraint, FunctionEvaluator, Objective, Problem, TrustRegionOptions, Variable,
                                    run_multifidelity)
    from dfsm_core.optimize.subproblem import solve_subproblem_batched

    problem = Problem((Variable("a", 0.0, 1.0, 0.9), Variable("b", 0.0, 1.0, 0.9)), (Objective("f", scale=1.0),),
                      (Constraint("g", upper=1.5),))

    def high(p):
        return {"f": (p["a"] - 0.3) ** 2 + 2 * (p["b"] - 0.2) ** 2 + 0.1 * p["a"] * p["b"], "g": p["a"] + p["b"]}

    def low(p):  # biased and with a shifted optimum
        return {"f": 1.2 * (p["a"] - 0.35) ** 2 + 2 * (p["b"] - 0.25) ** 2 + 0.05, "g": p["a"] + p["b"]}

    # the HF optimum: grad = 0 -> 2(a - 0.3) + 0.1 b = 0, 4(b - 0.2) + 0.1 a = 0
    a_star, b_star = np.linalg.solve([[2.0, 0.1], [0.1, 4.0]], [0.6, 0.8])
    ev = FunctionEvaluator(low=low, high=high)
    opts = TrustRegionOptions(fd_step=1e-6, lf_fd_step=1e-6, radius_tol=1e-4, initial_radius=0.25)
    res = run_multifidelity(problem, ev, None, options=opts,
                            solver=lambda s, f: solve_subproblem_batched(s, f, rounds=3))
    distinct = {tuple(round(v, 12) for v in p.values()) for p in ev.calls["high"]}
    assert res.n_hf == len(distinct)
    assert res.converged and res.success and res.feasible, res.message
    assert res.x["a"] == pytest.approx(a_star, abs=1e-3) and res.x["b"] == pytest.approx(b_star, abs=1e-3)
    assert res.at_bounds == []
    ev2 = FunctionEvaluator(low=low, high=high)
    with pytest.warns(UserWarning, match="not converged: HF budget of 4 reached"):
        res2 = run_multifidelity(problem, ev2, None, options=TrustRegionOptions(fd_step=1e-6, max_hf=4),
                                 solver=lambda s, f: solve_subproblem_batched(s, f, rounds=2))
    assert not res2.converged and res2.status == 5 and res2.n_hf <= 4
    assert math.isfinite(res2.objective) and res2.objective <= high(problem.x0)["f"]


def test_optimizer_spec_stages_removed_and_max_hf_is_the_trust_region_budget():
    from dfsm_core.studies import StudySpec, StudySpecError

    base = {"name": "t", "fidelity": "multi", "objectives": ["del_t"],
            "variables": [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18}],
            "load_cases": {"mean_winds": [14.0], "seeds": 1, "duration": 150.0, "transient": 50.0}}

    def parse(opt):
        return StudySpec.from_dict({**base, "optimizer": opt}).optimizer

    with pytest.raises(StudySpecError, match=r"optimizer.stages: was removed"):
        parse({"stages": [{"gradient": "fd"}]})
    with pytest.raises(StudySpecError, match=r"optimizer.trust_region.gradient: 'zeroth' was removed"):
        parse({"trust_region": {"gradient": "zeroth"}})
    with pytest.raises(StudySpecError, match=r"optimizer.max_hf: differs"):
        parse({"max_hf": 5, "trust_region": {"max_hf": 6}})
    tr = parse({"max_hf": 12, "trust_region": {"fd_step": 0.03}}).trust_region_options()
    assert tr.max_hf == 12 and tr.fd_step == 0.03 and tr.gradient == "fd" and tr.hessian == "sr1"


def test_training_design_is_x_init_plus_space_filling_points():
    spec = StudySpec.from_dict(spec_with(dfsm={"build": {"design_points": 4}}))
    pts = training_design(spec, spec.dfsm.build)
    assert pts[0] == {"omega_pc": 0.18, "Fl_Kp": -4.9} and len(pts) == 5
    assert pts == training_design(spec, spec.dfsm.build)  # deterministic
    problem = spec.problem()
    u = np.array([problem.to_unit(p) for p in pts])  # inside the bounds (to_unit checks)
    d = np.linalg.norm(u[:, None] - u[None], axis=2)[np.triu_indices(5, 1)]
    # spread: 5 points in the unit square, closest pair at least 0.35 apart (a 3x3 grid has 0.5)
    assert d.min() > 0.35, d
    # default size; an update (ccd) trains at its point only
    default = StudySpec.from_dict(spec_with())
    assert len(training_design(default, default.dfsm.build)) == 1 + DEFAULT_DESIGN_POINTS
    assert len(training_design(default, default.dfsm.build, update=True)) == 1


@pytest.mark.filterwarnings("ignore::dfsm_core.optimize.problem.OptimizeWarning")
def test_refit_from_hf_adds_the_batch_runs_and_tells_the_trust_region(template):
    from dfsm_core.studies import _build, _RefitOnHF

    spec = StudySpec.from_dict(spec_with(dfsm={"build": {"design_points": 0, "refit_from_hf": True,
                                                         "fit": {"margin": 0.01}}}))
    (problem, ev, x0), runs = _build(spec, None, None)
    assert len(runs) == 1 and spec.dfsm.build.refit_from_hf
    r = _RefitOnHF(ev, runs, spec.dfsm.build, None)
    before = ev.model.fingerprint()
    x1 = {"omega_pc": 0.24, "Fl_Kp": -12.0}
    out = r.evaluate([x0, x1], "high")  # x0: paid for by the training (cached); x1: new runs
    assert [o.failed for o in out] == [False, False] and len(r.runs) == 2
    assert r.evaluate([x1], "high")[0].metrics == out[1].metrics and len(r.runs) == 2  # cached: nothing new

    class Machine:
        versions = []

        def set_lf_version(self, v):
            self.versions.append(v)
            return True

    m = Machine()
    assert r.apply(m) and m.versions == [1] and r.version == 1
    assert r.inner.model.fingerprint() != before
    assert r.inner.model.meta["warm_started_from"] == before
    assert not r.apply(m)  # nothing pending
    # a trust region without the hook keeps the first model, with a warning
    r2 = _RefitOnHF(ev, runs, spec.dfsm.build, None)
    r2.evaluate([{"omega_pc": 0.12, "Fl_Kp": -30.0}], "high")
    with pytest.warns(RuntimeWarning, match="keeps its first DFSM"):
        assert not r2.apply(object())
    assert r2.inner.model.fingerprint() == before


CCD_MULTI = {
    "name": "ccd_multi", "kind": "ccd", "fidelity": "multi",
    "variables": [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18}],
    "objectives": ["del_t", "gen_speed_std"],
    "load_cases": {"mean_winds": [14.0], "seeds": 1, "duration": 150.0, "transient": 50.0, "dt": 0.05},
    "dfsm": {"build": {"fit": {"margin": 0.01}}},
    "ccd": {"plant_variable": "column_spacing", "designs": [48.0, 51.75], "nominal": 51.75,
            "weights": [[1, 0], [0, 1]], "update": {"seeds": 1, "duration": 150.0, "prior_weight": 0.01}},
    "optimizer": {"trust_region": {"max_hf": 3, "max_iter": 1, "initial_radius": 0.3, "fd_step": 0.1},
                  "subproblem": {"solver": "batched", "rounds": 2}},
}


@pytest.mark.filterwarnings("ignore::dfsm_core.optimize.problem.OptimizeWarning")  # budget reached
def test_multifidelity_ccd_updates_the_dfsm_per_design_end_to_end(template):
    """Nested co-design at fidelity ``multi``: the nominal design's DFSM is built from HF runs,
    the other design's is *updated* from it on HF runs of that design's plant, and each
    design's controller problems run the trust region on its own DFSM."""
    events = []
    res = run_study(CCD_MULTI, progress=lambda ev, info: events.append((ev, info)))
    built = [info for e, info in events if e == "dfsm_built"]
    designs = [info["design"] for e, info in events if e == "design"]
    assert designs == [48.0, 51.75]
    # one build (the nominal design, before the sweep) and one update (the other design)
    assert [b["updated"] for b in built] == [False, True], built
    assert all(b["hf_runs"] >= 1 and b["max_real_eig_grid"] < 0 for b in built)
    # the update comes after the sweep entered design 48 and before its controller problems
    order = [e for e, _ in events if e in ("design", "dfsm_built")]
    assert order[:3] == ["dfsm_built", "design", "dfsm_built"], order
    assert res.designs == [48.0, 51.75] and len(res.fronts) == 2
    for k, front in enumerate(res.fronts):
        assert len(front.points) == 2  # one controller problem per weight
        for p in front.points:
            assert p.design == res.designs[k] and p.result is not None
            assert p.result.fidelity == "multi" and p.result.n_hf >= 1 and p.result.n_lf > 0
            assert 0.1 <= p.x["omega_pc"] <= 0.3
            assert math.isfinite(p.objectives["del_t"]) and p.objectives["del_t"] > 0
    pts = res.combined.front_points
    assert pts and all(p.design in (48.0, 51.75) for p in pts)
    vals = [(p.objectives["del_t"], p.objectives["gen_speed_std"]) for p in pts]
    for a in vals:  # the combined front is non-dominated
        assert not any(b[0] <= a[0] and b[1] <= a[1] and b != a for b in vals)
