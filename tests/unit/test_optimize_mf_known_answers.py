"""Known answers of the multi-fidelity trust region (issue #9 items 3 and 4).

Analytic HF/LF pairs whose HF optimum is known exactly:

- ``WRONG_SIGN``: the LF gradient has the wrong sign on one side of the HF optimum (its own
  optimum lies elsewhere), so only a first-order consistent correction can find the HF one;
- ``OFFSET``: LF = 0.8 HF + a constant + a smooth (linear and quadratic) bias;
- ``CIRCLE``: an active nonlinear constraint (a disc), whose LF version is too tight and
  shifted; the LF objective is biased too.

For each, the MF must reach ``|x - x*|_inf <= 1e-3`` in scaled variables, say it
converged, and use fewer HF evaluations than HF-only COBYQA run to its own convergence on
the same problem. The robustness test perturbs the LF values by 1e-12 relative and reverses
the order of the evaluations inside every batch: the HF objective at the returned point must
not change by more than 0.2 % (every HF optimum value is positive: 1, 2, 0.5 and 1).
``test_correction_is_first_order_consistent_at_every_centre`` checks the cause named in the
issue directly: the corrected model's gradient at every trust-region centre is the HF one.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from dfsm_core.optimize import (
    Constraint,
    EvalResult,
    FunctionEvaluator,
    Objective,
    Problem,
    SingleFidelityOptions,
    TrustRegionOptions,
    Variable,
    run_high,
    run_multifidelity,
)

#: Tolerances of an analytic (noise-free) problem: small probe steps, a small radius floor.
EXACT = TrustRegionOptions(fd_step=1e-6, lf_fd_step=1e-6, radius_tol=1e-4, xtol=1e-9, ftol=1e-12, max_iter=200)
HF_ONLY = SingleFidelityOptions(radius_tol=1e-6, max_evals=3000)


# ----------------------------------------------------------------------------- problems
def _wrong_sign_hf(p):
    return {"f": 1.0 + (p["x"] - 0.3) ** 2 + 2.0 * (p["y"] - 0.6) ** 2 + 0.5 * (p["x"] - 0.3) * (p["y"] - 0.6)}


def _wrong_sign_lf(p):
    # d(bias)/dx = 0.6 at x = 0.3 and d(bias)/dy = 0.6 at y = 0.6: just below x* the LF
    # slopes are positive where the HF ones are negative; the LF optimum is near (0.05, 0.45)
    hf = _wrong_sign_hf(p)["f"]
    return {"f": hf + 0.2 * math.sin(3.0 * (p["x"] - 0.3)) + 0.3 * math.sin(2.0 * (p["y"] - 0.6))}


def _wrong_sign_sharp_lf(p):
    # the same wrong slopes at x* from a short-wave bias: the LF is non-convex, with
    # curvature up to 7.2 against the HF's 2-4, and its own minima nearby
    hf = _wrong_sign_hf(p)["f"]
    return {"f": hf + 0.05 * math.sin(12.0 * (p["x"] - 0.3)) + 0.05 * math.sin(12.0 * (p["y"] - 0.6))}


WRONG_SIGN = Problem([Variable("x", 0.0, 1.0, 0.9), Variable("y", 0.0, 1.0, 0.1)], [Objective("f", scale=1.0)])
WRONG_SIGN_X = (0.3, 0.6)


def _offset_hf(p):
    x, y, z = p["x"], p["y"], p["z"]
    return {"f": 2.0 + (x - 1.0) ** 2 + 3.0 * (y + 0.5) ** 2 + 0.5 * (z - 2.0) ** 2 + 0.4 * (x - 1.0) * (z - 2.0)}


def _offset_lf(p):
    x, y, z = p["x"], p["y"], p["z"]
    return {"f": 0.8 * _offset_hf(p)["f"] + 5.0 + 0.7 * x - 0.4 * y + 0.3 * z + 0.2 * (y - 1.0) ** 2}


OFFSET = Problem([Variable("x", -2.0, 3.0, -1.5), Variable("y", -2.0, 2.0, 1.5), Variable("z", 0.0, 4.0, 0.5)],
                 [Objective("f", scale=1.0)])
OFFSET_X = (1.0, -0.5, 2.0)


def _circle_hf(p):
    return {"f": (p["x"] - 1.5) ** 2 + (p["y"] - 1.5) ** 2, "c": p["x"] ** 2 + p["y"] ** 2}


def _circle_lf(p):
    x, y = p["x"], p["y"]
    return {"f": 1.3 * (x - 1.4) ** 2 + (y - 1.7) ** 2 + 0.2,
            "c": x ** 2 + y ** 2 + 0.3 + 0.2 * x - 0.1 * y * y}


CIRCLE = Problem([Variable("x", 0.0, 2.0, 0.2), Variable("y", 0.0, 2.0, 0.5)],
                 [Objective("f", scale=1.0)], [Constraint("c", upper=2.0)])
CIRCLE_X = (1.0, 1.0)  # on x^2 + y^2 = 2, the point nearest (1.5, 1.5)

def _rosen(x, y):
    return (1.0 - x) ** 2 + 100.0 * (y - x * x) ** 2


def _rosen_hf(p):
    return {"f": 1.0 + _rosen(p["x"], p["y"])}


def _rosen_lf(p):
    # the project's Rosenbrock pair (tests/unit/test_optimize_trust_region.py), on which the
    # old regression correction had the wrong gradient sign at new centres
    return {"f": 1.0 + 0.9 * _rosen(p["x"] - 0.02, p["y"] + 0.01) + 0.2}


ROSEN = Problem([Variable("x", -2.0, 2.0, -1.2), Variable("y", -2.0, 2.0, 1.0)], [Objective("f", scale=1.0)])
ROSEN_X = (1.0, 1.0)

CASES = {
    "rosenbrock": (ROSEN, _rosen_lf, _rosen_hf, ROSEN_X),
    "wrong_sign": (WRONG_SIGN, _wrong_sign_lf, _wrong_sign_hf, WRONG_SIGN_X),
    "offset": (OFFSET, _offset_lf, _offset_hf, OFFSET_X),
    "circle": (CIRCLE, _circle_lf, _circle_hf, CIRCLE_X),
}


def _scaled_error(problem: Problem, x: dict, x_star) -> float:
    u = problem.to_unit(x)
    return float(np.max(np.abs(u - problem.to_unit(dict(zip(problem.variable_names, x_star))))))


def _run_mf(problem, lf, hf, options=EXACT, evaluator=None):
    ev = evaluator or FunctionEvaluator(lf, hf)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_multifidelity(problem, ev, options=options), ev


# ----------------------------------------------------------------------------- item 4
@pytest.mark.parametrize("lf", [_wrong_sign_lf, _wrong_sign_sharp_lf])
def test_wrong_sign_lf_really_points_the_wrong_way(lf):
    """Sanity of the test problem: near x* the LF slope in x and y has the opposite sign."""
    p = {"x": 0.28, "y": 0.58}
    h = 1e-6
    for name in ("x", "y"):
        q = dict(p, **{name: p[name] + h})
        d_hf = (_wrong_sign_hf(q)["f"] - _wrong_sign_hf(p)["f"]) / h
        d_lf = (lf(q)["f"] - lf(p)["f"]) / h
        assert d_hf < 0 < d_lf, (name, d_hf, d_lf)


def test_sharp_wrong_sign_lf_still_converges_to_the_hf_optimum():
    """A harder LF: the MF still reaches x* and says so; its HF count is then about
    COBYQA's (measured 36 against 30: the SR1 curvature of a correction whose curvature
    changes quickly mispredicts a few steps), so no count is asserted here."""
    res, ev = _run_mf(WRONG_SIGN, _wrong_sign_sharp_lf, _wrong_sign_hf)
    err = _scaled_error(WRONG_SIGN, res.x, WRONG_SIGN_X)
    assert err <= 1e-3 and res.converged, (err, res.message)
    assert res.n_hf <= 60


@pytest.mark.parametrize("name", sorted(CASES))
def test_mf_converges_to_the_hf_optimum_with_fewer_hf_calls_than_hf_only(name):
    problem, lf, hf, x_star = CASES[name]
    res, ev = _run_mf(problem, lf, hf)
    err = _scaled_error(problem, res.x, x_star)
    assert err <= 1e-3, f"{name}: |x - x*| = {err:.3g} (scaled) at {res.x}; {res.message}"
    assert res.converged, f"{name}: not converged: {res.message}"
    assert res.feasible
    assert res.n_hf == ev.n_high

    hf_only = run_high(problem, FunctionEvaluator(None, hf), options=HF_ONLY)
    assert _scaled_error(problem, hf_only.x, x_star) <= 1e-3, f"HF-only COBYQA did not reach x*: {hf_only.x}"
    assert res.n_hf < hf_only.n_hf, f"{name}: MF used {res.n_hf} HF evaluations, HF-only COBYQA {hf_only.n_hf}"


def test_active_constraint_is_active_at_the_result():
    res, _ = _run_mf(CIRCLE, _circle_lf, _circle_hf)
    assert res.constraints["c"] == pytest.approx(2.0, abs=1e-3)
    assert res.at_bounds == []


# ----------------------------------------------------------------------------- item 3
class _Perturbed:
    """LF values times ``1 + eps`` (HF untouched), batches evaluated in reversed order."""

    def __init__(self, lf, hf, eps: float = 0.0, reverse: bool = False):
        self.inner = FunctionEvaluator(lf, hf)
        self.eps = eps
        self.reverse = reverse

    def evaluate(self, points, fidelity):
        order = list(range(len(points)))[::-1] if self.reverse else list(range(len(points)))
        out: list = [None] * len(points)
        for i in order:
            r = self.inner.evaluate([points[i]], fidelity)[0]
            if fidelity == "low" and self.eps:
                r = EvalResult(metrics={k: v * (1.0 + self.eps) for k, v in r.metrics.items()})
            out[i] = r
        return out

    @property
    def n_high(self):
        return self.inner.n_high


#: Loose options: the noise-robust defaults except for a small LF step (the result should not
#: hinge on round-off even when the run stops at the radius floor of 1 % of the range).
LOOSE = TrustRegionOptions(lf_fd_step=1e-6)


@pytest.mark.parametrize("name", sorted(CASES))
def test_result_is_robust_to_lf_roundoff_and_batch_order(name):
    problem, lf, hf, x_star = CASES[name]
    ref, _ = _run_mf(problem, lf, hf, LOOSE)
    f_ref = hf(ref.x)["f"]
    for eps, reverse in ((1e-12, False), (-1e-12, False), (0.0, True)):
        res, _ = _run_mf(problem, lf, hf, LOOSE, evaluator=_Perturbed(lf, hf, eps, reverse))
        f = hf(res.x)["f"]
        assert abs(f - f_ref) <= 2e-3 * abs(f_ref), \
            f"{name}: eps={eps:g} reverse={reverse}: HF objective {f:.6g} vs {f_ref:.6g}"


# ----------------------------------------------------------------------------- item 1
def _grad(fun, problem: Problem, u: np.ndarray, h: float = 1e-7) -> np.ndarray:
    """Central-difference gradient of ``fun(point)["f"]`` in unit coordinates."""
    g = np.empty(u.size)
    for i in range(u.size):
        up, dn = u.copy(), u.copy()
        up[i] += h
        dn[i] -= h
        g[i] = (fun(problem.from_unit(up))["f"] - fun(problem.from_unit(dn))["f"]) / (2 * h)
    return g


@pytest.mark.parametrize("name", ["rosenbrock", "wrong_sign", "wrong_sign_sharp", "offset"])
def test_correction_is_first_order_consistent_at_every_centre(name):
    """At every subproblem the correction slope E1 equals grad(hf - lf) at the centre.

    (With a probe step ``h`` the forward-difference error is about ``h/2 |e''|``; ``h = 1e-5``
    here, so the bound below leaves room only for that, not for slopes fitted over stale
    points one trust radius away.)"""
    from dfsm_core.optimize import TrustRegion, solve_subproblem

    problem, lf, hf, _ = CASES[name] if name in CASES else (WRONG_SIGN, _wrong_sign_sharp_lf, _wrong_sign_hf, None)
    opts = TrustRegionOptions(fd_step=1e-5, lf_fd_step=1e-6, radius_tol=1e-4, xtol=1e-9, ftol=1e-12, max_iter=60)
    ev = FunctionEvaluator(lf, hf)
    tr = TrustRegion(problem, options=opts)
    checked = 0
    while (req := tr.ask()).kind != "done":
        if req.kind == "lf_subproblem":
            sub = req.subproblem
            c = np.asarray(sub.center)
            _, e1 = sub.arrays()
            true = _grad(hf, problem, c) - _grad(lf, problem, c)
            err = float(np.max(np.abs(e1[0] - true)))
            assert err <= 1e-2 * (1.0 + float(np.max(np.abs(true)))), \
                f"{name}: at centre {c} E1 = {e1[0]} but grad(hf - lf) = {true}"
            checked += 1
            tr.tell(solve_subproblem(sub, lambda pts: ev.evaluate(pts, "low")), req.id)
        else:
            tr.tell(ev.evaluate(list(req.points), req.fidelity), req.id)
    assert checked >= 3


# ----------------------------------------------------------------------------- honest stops
def test_budget_stop_is_not_converged_and_says_so():
    problem, lf, hf, _ = CASES["rosenbrock"]
    opts = TrustRegionOptions(fd_step=1e-6, lf_fd_step=1e-6, radius_tol=1e-4, max_hf=8)
    res, ev = _run_mf(problem, lf, hf, opts)
    assert res.status == 5 and not res.converged and not res.success
    assert res.message.startswith("not converged: HF budget of 8 reached"), res.message
    assert res.n_hf <= 8 == opts.max_hf
    d = res.to_dict()
    assert d["converged"] is False and d["at_bounds"] == [] and "budget" in d["message"]


def test_optimum_on_a_bound_is_flagged():
    # HF optimum at x = 1 (upper bound), y = 0.25 interior
    prob = Problem([Variable("x", 0.0, 1.0, 0.2), Variable("y", 0.0, 1.0, 0.8)], [Objective("f", scale=1.0)])

    def hf(p):
        return {"f": 1.0 - p["x"] + (p["y"] - 0.25) ** 2}

    def lf(p):
        return {"f": 1.2 - 0.5 * p["x"] + 1.5 * (p["y"] - 0.35) ** 2}

    res, _ = _run_mf(prob, lf, hf)
    assert res.converged, res.message
    assert res.x["x"] == pytest.approx(1.0, abs=1e-9) and res.x["y"] == pytest.approx(0.25, abs=1e-3)
    assert res.at_bounds == ["x"]


# ----------------------------------------------------------------------------- LF changes
def test_lf_model_that_changes_between_iterations():
    """The LF is 'refitted' after every HF batch (each version closer to HF): the machine
    recomputes the correction at the centre for the new model and still converges to x*.
    A pending LF request is withdrawn by the change (its late reply is ignored)."""
    from dfsm_core.optimize import TrustRegion, solve_subproblem

    problem, _, hf, x_star = CASES["offset"]
    version = {"k": 0}

    def lf(p):
        w = 1.0 / (1.0 + version["k"])  # bias shrinks with every refit
        return {"f": 0.8 * hf(p)["f"] + w * (5.0 + 0.7 * p["x"] - 0.4 * p["y"] + 0.3 * p["z"] ** 2)}

    ev = FunctionEvaluator(lf, hf)
    tr = TrustRegion(problem, options=EXACT, lf_version=0)
    changes = 0
    withdrawn = None
    while (req := tr.ask()).kind != "done":
        if req.kind == "lf_subproblem":
            sub = req.subproblem
            # the correction at the centre matches the current LF: e0 = hf(c) - lf_k(c)
            c = problem.from_unit(np.asarray(sub.center))
            assert sub.correction_value[0] == pytest.approx(hf(c)["f"] - lf(c)["f"], abs=1e-12)
            tr.tell(solve_subproblem(sub, lambda pts: ev.evaluate(pts, "low")), req.id)
        elif req.kind == "hf":
            tr.tell(ev.evaluate(list(req.points), "high"), req.id)
            if changes < 6:  # refit after the HF batch
                version["k"] += 1
                assert tr.set_lf_version(version["k"]) is True
                assert tr.set_lf_version(version["k"]) is False, "same version: no-op"
                changes += 1
                nxt = tr.ask()
                if nxt.kind == "lf" and withdrawn is None:
                    # change the model once more while this LF request is pending
                    version["k"] += 1
                    tr.set_lf_version(version["k"])
                    withdrawn = nxt
        else:
            tr.tell(ev.evaluate(list(req.points), "low"), req.id)
    assert withdrawn is not None
    assert tr.tell([], withdrawn.id) is False, "a reply to a withdrawn request is ignored"
    st = tr.state_dict()
    assert st["lf_version"] == version["k"] and st["lf_changes"] == changes + 1
    res = tr.result()
    assert res.converged, res.message
    assert _scaled_error(problem, res.x, x_star) <= 1e-3


@pytest.mark.parametrize("gradient,hessian", [("regression", "sr1"), ("fd", "none")])
def test_the_other_slope_and_curvature_options_converge_too(gradient, hessian):
    """``gradient="regression"`` (interpolation set poised relative to the radius) and
    ``hessian="none"`` reach x* as well; they are not the defaults because they need more HF
    evaluations on these pairs (module docstring of ``trust_region``)."""
    import dataclasses

    res, _ = _run_mf(CIRCLE, _circle_lf, _circle_hf, dataclasses.replace(EXACT, gradient=gradient, hessian=hessian))
    assert res.converged and _scaled_error(CIRCLE, res.x, CIRCLE_X) <= 1e-3, res.message


# ----------------------------------------------------------------------------- noisy HF
def _rough(p, amp: float):
    # a deterministic roughness of relative size ~amp on a short wave (like rainflow DEL:
    # smooth at large scales, jagged at 1e-3 of the range), on the OFFSET pair's HF
    x, y, z = p["x"], p["y"], p["z"]
    return amp * (math.sin(997.0 * x + 2.0) + math.sin(1009.0 * y + 1.0) + math.sin(1013.0 * z)) / math.sqrt(1.5)


def _offset_hf_rough(p):
    f = _offset_hf(p)["f"]
    return {"f": f * (1.0 + _rough(p, 1e-3))}


#: Options of a noisy HF (RMS roughness 1e-3): FD step and radius floor for it, ``noise`` three
#: times the RMS (measured: 22 HF evaluations and status 2 with noise 0, 1e-3 or 2e-3; 12 and
#: status 3 with 3e-3, 0.38 % above f* against 0.04 %).
NOISY = TrustRegionOptions(fd_step=0.05, radius_tol=1e-2, lf_fd_step=1e-4, noise=3e-3)


def test_noise_aware_stop_converges_near_the_optimum_without_a_tail_of_rejected_steps():
    """With a rough HF (relative RMS roughness 1e-3) the run stops on the noise-aware test
    (status 3, converged) close to x*; without ``noise`` it spends HF evaluations on steps the
    noise rejects and shrinks down to the floor (status 2)."""
    res, ev = _run_mf(OFFSET, _offset_lf, _offset_hf_rough, NOISY)
    assert res.converged and res.status == 3, res.message
    assert "noise bound" in res.message, res.message
    assert _scaled_error(OFFSET, res.x, OFFSET_X) <= 0.05, res.x
    f_star = _offset_hf({"x": 1.0, "y": -0.5, "z": 2.0})["f"]
    assert _offset_hf(res.x)["f"] <= f_star * (1 + 5e-3)  # within the noise-limited accuracy
    plain, ev2 = _run_mf(OFFSET, _offset_lf, _offset_hf_rough,
                         TrustRegionOptions(fd_step=0.05, radius_tol=1e-2, lf_fd_step=1e-4))
    assert res.n_hf < plain.n_hf, (res.n_hf, plain.n_hf)


def test_noise_bound_grows_with_the_step_and_is_zero_without_noise():
    from dfsm_core.optimize import TrustRegion

    tr = TrustRegion(OFFSET, options=NOISY)
    assert tr.noise_bound(np.zeros(3)) == pytest.approx(math.sqrt(2) * 3e-3)
    assert tr.noise_bound(np.array([0.05, 0.0, 0.0])) == pytest.approx(math.sqrt(2) * 3e-3 * math.sqrt(2))
    assert tr.noise_bound(np.array([0.0, 0.15, 0.2])) == pytest.approx(math.sqrt(2) * 3e-3 * math.sqrt(26))
    assert TrustRegion(OFFSET, options=EXACT).noise_bound(np.ones(3)) == 0.0
    with pytest.raises(Exception, match="options.noise"):
        TrustRegionOptions(noise=-0.1)


@pytest.mark.parametrize("name", ["rosenbrock", "circle"])
def test_hf_call_breakdown_adds_up_to_the_hf_count(name):
    from dfsm_core.optimize.trust_region import hf_call_breakdown

    problem, lf, hf, _ = CASES[name]
    res, ev = _run_mf(problem, lf, hf)
    b = hf_call_breakdown(res.history, res.n_hf)
    parts = b["start"] + b["slope"] + b["accepted"] + b["rejected"] + b["failed"]
    assert parts == res.n_hf == ev.n_high, b
    n = problem.n_vars
    assert b["start"] == 1 + n  # the initial point and its forward differences
    assert b["slope"] == n * b["accepted"]  # n forward differences at every accepted centre
    assert b["accepted"] == sum(1 for h in res.history if h.accepted)
