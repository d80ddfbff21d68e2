"""Multi-fidelity trust region on analytic problems: convergence, radius logic, resumability."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from dfsm_core.optimize import (
    Constraint,
    FunctionEvaluator,
    Objective,
    Problem,
    Request,
    SingleFidelityOptions,
    StateError,
    SubproblemResult,
    TrustRegion,
    TrustRegionOptions,
    Variable,
    run_high,
    run_multifidelity,
    solve_subproblem,
)


# ----------------------------------------------------------------------------- problems
def rosen(x, y):
    return (1.0 - x) ** 2 + 100.0 * (y - x * x) ** 2


def rosen_hf(p):
    return {"f": rosen(p["x"], p["y"])}


def rosen_lf(p):
    """Shifted and scaled Rosenbrock: optimum near (1.02, 0.99), curvature 0.9x."""
    return {"f": 0.9 * rosen(p["x"] - 0.02, p["y"] + 0.01) + 0.2}


ROSEN = Problem([Variable("x", -2.0, 2.0, -1.2), Variable("y", -2.0, 2.0, 1.0)], [Objective("f", scale=1.0)])
TIGHT = TrustRegionOptions(radius_tol=1e-4, xtol=1e-8, ftol=1e-12, fd_step=1e-6, lf_fd_step=1e-6, max_iter=300)


def drive(tr: TrustRegion, ev: FunctionEvaluator, *, roundtrip: bool = False, max_steps: int = 10_000):
    """Run ``tr`` to the end; with ``roundtrip`` the machine is rebuilt from JSON at every step."""
    steps = 0
    while steps < max_steps:
        if roundtrip:
            tr = TrustRegion.from_state(json.loads(json.dumps(tr.state_dict(), allow_nan=False)))
        req = tr.ask()
        if req.kind == "done":
            break
        if req.kind == "lf_subproblem":
            tr.tell(solve_subproblem(req.subproblem, lambda pts: ev.evaluate(pts, "low")))
        else:
            tr.tell(ev.evaluate(list(req.points), req.fidelity))
        steps += 1
    return tr


# ----------------------------------------------------------------------------- convergence
def test_rosenbrock_mf_reaches_hf_optimum_with_fewer_hf_calls_than_hf_only():
    ev = FunctionEvaluator(rosen_lf, rosen_hf)
    mf = run_multifidelity(ROSEN, ev, options=TIGHT)
    assert mf.success, mf.message
    assert mf.x["x"] == pytest.approx(1.0, abs=1e-2), f"MF x = {mf.x}"
    assert mf.x["y"] == pytest.approx(1.0, abs=2e-2), f"MF y = {mf.x}"
    assert mf.fun < 1e-4, f"HF objective at the MF optimum: {mf.fun}"
    assert mf.n_hf == ev.n_high, "n_hf must equal the HF evaluations actually performed"

    hf_only_ev = FunctionEvaluator(None, rosen_hf)
    hf_only = run_high(ROSEN, hf_only_ev, options=SingleFidelityOptions(radius_tol=1e-4, max_evals=1000))
    assert hf_only.x["x"] == pytest.approx(1.0, abs=1e-2), f"HF-only x = {hf_only.x}"
    assert mf.n_hf < 0.5 * hf_only.n_hf, f"MF used {mf.n_hf} HF calls, HF-only {hf_only.n_hf}"


def test_lf_optimum_is_not_the_hf_optimum():
    """Sanity: the LF model alone has its optimum at (1.02, 0.99), where HF is poor."""
    assert rosen_lf({"x": 1.02, "y": 0.99})["f"] == pytest.approx(0.2)
    assert rosen_hf({"x": 1.02, "y": 0.99})["f"] > 0.2


CON = Problem([Variable("x", 0.0, 2.0, 0.2), Variable("y", 0.0, 2.0, 0.4)],
              [Objective("f", scale=1.0)], [Constraint("c", upper=2.0)])


def con_hf(p):
    return {"f": (p["x"] - 1.5) ** 2 + (p["y"] - 1.5) ** 2, "c": p["x"] + p["y"]}


def con_lf(p):
    # biased objective and a constraint that is 0.3 too tight and curved
    return {"f": 1.2 * (p["x"] - 1.4) ** 2 + (p["y"] - 1.6) ** 2 + 0.1,
            "c": p["x"] + p["y"] + 0.3 + 0.05 * (p["x"] - 1.0) ** 2}


def test_biased_lf_constraint_converges_to_hf_constrained_optimum():
    opts = TrustRegionOptions(radius_tol=1e-5, xtol=1e-9, ftol=1e-12, fd_step=1e-4, lf_fd_step=1e-6)
    ev = FunctionEvaluator(con_lf, con_hf)
    res = run_multifidelity(CON, ev, options=opts)
    assert res.success, res.message
    assert res.feasible
    assert res.x["x"] == pytest.approx(1.0, abs=1e-3) and res.x["y"] == pytest.approx(1.0, abs=1e-3), res.x
    assert res.constraints["c"] == pytest.approx(2.0, abs=1e-4)
    assert res.objective == pytest.approx(0.5, abs=1e-3)
    # the LF constrained optimum would be elsewhere (x + y = 1.7)
    lf_c = con_lf({"x": 1.0, "y": 1.0})["c"]
    assert lf_c > 2.0


# ----------------------------------------------------------------------------- radius
LINE = Problem([Variable("x", 0.0, 1.0, 0.9)], [Objective("f", scale=1.0)])


def line_hf(p):
    return {"f": (p["x"] - 0.5) ** 2}


def line_lf(p):
    return {"f": 0.5 * (p["x"] - 0.5) ** 2}


def first_step(initial_radius):
    opts = TrustRegionOptions(initial_radius=initial_radius, fd_step=1e-3, lf_fd_step=1e-6, radius_tol=1e-6,
                              xtol=1e-9, ftol=1e-12, max_iter=1)
    tr = drive(TrustRegion(LINE, options=opts), FunctionEvaluator(line_lf, line_hf))
    return tr.history[0]


def test_radius_shrinks_on_poor_ratio():
    h = first_step(0.8)
    # the corrected surrogate runs to the lower bound 0.1 where HF is no better: rho ~ 0
    assert h.candidate[0] == pytest.approx(0.1, abs=1e-6)
    assert h.ratio == pytest.approx(0.0, abs=0.02), h
    assert not h.accepted
    assert h.new_radius == pytest.approx(0.4), "rejected step halves the radius"


def test_radius_grows_on_good_ratio_at_boundary():
    h = first_step(0.2)
    assert h.step_norm == pytest.approx(0.2), "the step reaches the trust-region boundary"
    assert h.ratio == pytest.approx(0.12 / 0.14, abs=0.01), h
    assert h.accepted
    assert h.new_radius == pytest.approx(0.4), "good ratio at the boundary doubles the radius"


def test_radius_not_grown_for_interior_step():
    opts = TrustRegionOptions(initial_radius=0.2, fd_step=1e-3, lf_fd_step=1e-6, radius_tol=1e-6, xtol=1e-9,
                              ftol=1e-12, max_iter=1)
    prob = Problem([Variable("x", 0.0, 1.0, 0.6)], [Objective("f", scale=1.0)])
    tr = drive(TrustRegion(prob, options=opts), FunctionEvaluator(line_hf, line_hf))  # exact LF
    h = tr.history[0]
    assert h.accepted and h.ratio == pytest.approx(1.0, abs=1e-3)
    assert h.candidate[0] == pytest.approx(0.5, abs=1e-5), "interior step to the optimum"
    assert h.new_radius <= h.radius, "an interior step does not grow the radius"


# ----------------------------------------------------------------------------- state
SHORT = TrustRegionOptions(radius_tol=1e-3, xtol=1e-8, ftol=1e-12, fd_step=1e-3, lf_fd_step=1e-6, max_iter=25)


def test_state_is_strict_json_and_roundtrip_at_every_step_gives_identical_run():
    ev1 = FunctionEvaluator(rosen_lf, rosen_hf)
    plain = drive(TrustRegion(ROSEN, options=SHORT), ev1)
    ev2 = FunctionEvaluator(rosen_lf, rosen_hf)
    tripped = drive(TrustRegion(ROSEN, options=SHORT), ev2, roundtrip=True)
    assert plain.done and tripped.done
    assert tripped.state_dict() == plain.state_dict()
    assert [h.to_dict() for h in tripped.history] == [h.to_dict() for h in plain.history]
    assert tripped.result().x == plain.result().x
    assert ev1.calls == ev2.calls, "same evaluations in the same order"


def test_restore_from_any_intermediate_state_gives_identical_trajectory():
    ev = FunctionEvaluator(rosen_lf, rosen_hf)
    tr = TrustRegion(ROSEN, options=SHORT)
    saved = []
    while True:
        saved.append(json.dumps(tr.state_dict(), allow_nan=False))
        req = tr.ask()
        saved.append(json.dumps(tr.state_dict(), allow_nan=False))  # with the request pending
        if req.kind == "done":
            break
        if req.kind == "lf_subproblem":
            tr.tell(solve_subproblem(req.subproblem, lambda pts: ev.evaluate(pts, "low")))
        else:
            tr.tell(ev.evaluate(list(req.points), req.fidelity))
    final = tr.state_dict()
    assert len(saved) > 20
    for k in range(0, len(saved), 7):
        restored = drive(TrustRegion.from_state(json.loads(saved[k])), FunctionEvaluator(rosen_lf, rosen_hf))
        assert restored.state_dict() == final, f"restored from saved state {k} diverged"


def test_ask_is_idempotent_and_tell_checks_the_request():
    tr = TrustRegion(ROSEN, options=SHORT)
    with pytest.raises(StateError, match="call ask"):
        tr.tell([])
    r1 = tr.ask()
    r2 = tr.ask()
    assert r1 == r2 and r1.kind == "lf" and r1.id == 0
    assert Request.from_dict(json.loads(json.dumps(r1.to_dict()))) == r1
    with pytest.raises(StateError, match="SubproblemResult"):
        tr.tell(SubproblemResult(candidate=(0.5, 0.5), metrics=None))
    ev = FunctionEvaluator(rosen_lf, rosen_hf)
    assert tr.tell(ev.evaluate(list(r1.points), "low"), r1.id) is True
    assert tr.tell(ev.evaluate(list(r1.points), "low"), r1.id) is False, "a repeated reply is a no-op"
    with pytest.raises(StateError, match="does not match"):
        tr.tell([], 99)


def test_evaluation_failures_are_rejections_not_errors():
    """HF fails (NaN with a reason) in part of the domain; the run avoids it and stays valid."""

    def hf(p):
        if p["x"] > 1.3:
            return {"f": float("nan")}
        return rosen_hf(p)

    ev = FunctionEvaluator(rosen_lf, hf)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_multifidelity(ROSEN, ev, options=TIGHT)
    assert res.x["x"] == pytest.approx(1.0, abs=2e-2)
    assert np.isfinite(res.fun)


def test_initial_point_failure_stops_with_status():
    ev = FunctionEvaluator(rosen_lf, lambda p: {"f": float("nan")})
    with pytest.warns(UserWarning, match="initial point"):
        res = run_multifidelity(ROSEN, ev, options=SHORT)
    assert res.status == -1 and not res.success
    # the centre and its n probes go out in one HF batch (wall time), nothing after that
    assert res.n_hf == ev.n_high == 1 + ROSEN.n_vars


def test_hf_budget_and_callback_stop():
    ev = FunctionEvaluator(rosen_lf, rosen_hf)
    opts = TrustRegionOptions(max_hf=8, fd_step=1e-3, lf_fd_step=1e-6)
    with pytest.warns(UserWarning, match="max_hf=8"):
        res = run_multifidelity(ROSEN, ev, options=opts)
    assert res.status == 5 and res.n_hf <= 8 and ev.n_high == res.n_hf

    seen = []
    with pytest.warns(UserWarning, match="callback"):
        res = run_multifidelity(ROSEN, FunctionEvaluator(rosen_lf, rosen_hf), options=SHORT,
                                callback=lambda m: seen.append(m.iteration) or m.iteration >= 3)
    assert res.status == 6 and res.nit == 3


def test_options_validation_names_the_field():
    for kw, field in [({"shrink": 1.5}, "shrink"), ({"fd_step": 0.0}, "fd_step"), ({"gradient": "bfgs"}, "gradient"),
                      ({"initial_radius": 2.0}, "initial_radius"), ({"max_iter": 0}, "max_iter")]:
        with pytest.raises(ValueError, match=field):
            TrustRegionOptions(**kw)
    with pytest.raises(ValueError, match="unknown field 'radius'"):
        TrustRegionOptions.from_dict({"radius": 0.1})
    with pytest.raises(ValueError, match="x0"):
        TrustRegion(ROSEN, x0={"x": 5.0, "y": 0.0})
