"""Benchmark: the paper's controller study from three starts, LF-only vs MF vs HF-only.

Prob. "multifid-formulation" of the paper on the built-in reference plant (the OpenFAST
stand-in) with the real compiled ROSCO at high fidelity: minimize the Weibull-weighted
tower-base DEL_t over ``x_c = [omega_pc, zeta_pc, Fl_Kp, ptfm_freq]`` subject to
``max(omega_g) <= 1.25 omega_g,rated``, on 5 mean winds 10-18 m/s x 2 seeds, 300 s runs.

The DFSM is fitted once, on the HF runs at the paper's ``x_init`` (they are also the HF
evaluation of ``x_init``). Then, from each of the three fixed starts

    STARTS[0] = [0.18, 2.2, -4.9, 0.2]     (the paper's x_init)
    STARTS[1] = [0.24, 1.4, -12.0, 0.30]
    STARTS[2] = [0.14, 2.7, -22.0, 0.10]

(inside the bounds [0.1, 0.6, -40, 0] .. [0.3, 3.0, 0, 0.4]), three methods run, each with
its own HF cache so that HF calls are counted per run:

- LF only: COBYQA on DFSM + FastRosco (final radius 1e-2), its optimum then evaluated in HF;
- MF: the first-order consistent multi-fidelity trust region of
  :mod:`dfsm_core.optimize.trust_region` (options ``MF_OPTIONS``, batched subproblem solver);
- HF only: COBYQA on the reference plant + ROSCO with tight tolerances (``HF_OPTIONS``:
  final radius 1e-3 of the range), run to its own convergence.

The reference optimum is the best HF-feasible DEL_t found by any HF-only run; every gap is
the relative HF DEL_t difference to it. ``roundoff_spread`` is the relative HF DEL_t
difference between the MF run from ``STARTS[0]`` and the same run with every LF value
multiplied by ``1 + 1e-12``.

Prints a table per start and, as the last line, one JSON object with ``starts``,
``mf_converged`` (count), ``hf_calls_mf``, ``hf_batches_mf`` (sequential HF rounds: the HF
wall time with enough hifi workers), ``hf_calls_hf``, ``rel_gap_mf``, ``rel_gap_lf``,
``roundoff_spread``, ``wall_s`` and details.

    python -m benchmarks.multifidelity [--jobs 3] [--seeds 2] [--duration 300]

``--jobs N`` runs the starts in N processes (the figures do not depend on it).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context

from benchmarks._common import add_fit_options, fit_options
from dfsm_core.loadcases import dlc16_set
from dfsm_core.optimize import (
    EvalResult,
    InMemoryCache,
    SingleFidelityOptions,
    TrustRegionOptions,
    controller_problem,
)
from dfsm_core.optimize.drivers import run_high, run_low, run_multifidelity
from dfsm_core.optimize.evaluators import ControllerEvaluator
from dfsm_core.optimize.subproblem import solve_subproblem_batched
from dfsm_core.optimize.problem import OptimizeWarning
from dfsm_core.optimize.trust_region import hf_call_breakdown
from dfsm_core.studies import fit_dfsm_at

WINDS = (10.0, 12.0, 14.0, 16.0, 18.0)
NAMES = ("omega_pc", "zeta_pc", "Fl_Kp", "ptfm_freq")
STARTS = (
    dict(zip(NAMES, (0.18, 2.2, -4.9, 0.2))),
    dict(zip(NAMES, (0.24, 1.4, -12.0, 0.30))),
    dict(zip(NAMES, (0.14, 2.7, -22.0, 0.10))),
)
#: The MF method: FD slopes of 5 % of each range at every centre (near the balance of the DEL
#: roughness, 0.1-0.7 % of DEL_t by ``--noise``, and the truncation error), a noise bound of
#: 0.002 (the median roughness: a predicted reduction within it costs no HF run), radius floor
#: 2 %, a safety budget (reaching it is reported as not converged).
MF_OPTIONS = TrustRegionOptions(initial_radius=0.25, fd_step=0.05, radius_tol=0.02, gtol=1e-3, noise=0.002, max_hf=80)
SOLVER_ROUNDS = 4
#: HF-only and LF-only COBYQA: tight final radius, a budget it should not reach.
HF_OPTIONS = SingleFidelityOptions(max_evals=250, initial_radius=0.2, radius_tol=1e-3)
LF_OPTIONS = SingleFidelityOptions(max_evals=400, initial_radius=0.2, radius_tol=1e-2)
ROUNDOFF = 1e-12

_CTX: dict = {}


class _PerturbedLF:
    """LF metrics times ``1 + eps``; HF untouched."""

    def __init__(self, inner, eps: float):
        self.inner = inner
        self.eps = eps

    def evaluate(self, points, fidelity):
        out = self.inner.evaluate(points, fidelity)
        if fidelity != "low":
            return out
        return [EvalResult(metrics={k: v * (1.0 + self.eps) for k, v in r.metrics.items()}, reason=r.reason)
                if not r.failed else r for r in out]


def _fmt_x(x: dict) -> str:
    return "[" + ", ".join(f"{x[k]:.3g}" if abs(x[k]) < 10 else f"{x[k]:.2f}" for k in NAMES) + "]"


def _mf(ev, x0):
    return run_multifidelity(_CTX["problem"], ev, x0, options=MF_OPTIONS,
                             solver=lambda s, f: solve_subproblem_batched(s, f, rounds=SOLVER_ROUNDS))


def _fmt_breakdown(b: dict) -> str:
    return (f"start {b['start']} (centre + slope), slope points {b['slope']}, trials accepted {b['accepted']} / "
            f"rejected {b['rejected']} (at the floor {b['rejected_at_floor']}) / failed {b['failed']}; "
            f"{b['criticality_steps']} criticality step(s), {b['after_criticality']} trial(s) after them")


def _hf_batches(res) -> int:
    """Sequential HF rounds of a trust-region run: the start batch, then one per candidate
    and one per FD batch of an accepted centre (what n hifi workers wait for)."""
    n = 1
    for h in res.history:
        if h.actual is not None or h.note.startswith("high-fidelity evaluation failed"):
            n += 1
        if h.accepted:
            n += 1
    return n


def _run_start(k: int) -> dict:
    warnings.simplefilter("ignore", OptimizeWarning)
    problem, model = _CTX["problem"], _CTX["model"]
    x0 = STARTS[k]
    out: dict = {"start": k, "x0": x0}
    t0 = time.perf_counter()
    fit_ev = _CTX["fit_ev"]
    # the MF evaluator keeps the DFSM's training runs (the HF evaluation of x_init) in its cache;
    # HF calls are counted by the trust region (distinct points asked for), not by cache misses
    mf_ev = fit_ev.replace(model=model)
    if "mf" in _CTX["methods"]:  # MF first (the figures that matter most are printed as soon as they exist)
        t1 = time.perf_counter()
        r_mf = _mf(mf_ev, x0)
        mf_s = time.perf_counter() - t1
        brk = hf_call_breakdown(r_mf.history, r_mf.n_hf)
        print(f"start {k}: MF {r_mf.n_hf} HF + {r_mf.n_lf} LF calls in {mf_s:.0f} s, DEL_t,HF "
              f"{r_mf.metrics['del_t']:.6g}, overspeed {r_mf.metrics['overspeed_ratio']:.3f}, converged "
              f"{r_mf.converged}: {r_mf.message}; x = {_fmt_x(r_mf.x)}", flush=True)
        print(f"start {k}: MF HF calls: {_fmt_breakdown(brk)}", flush=True)
        if _CTX.get("trace"):
            for h in r_mf.history:
                print(f"  it {h.iteration:>2} r {h.radius:.3g} |s| "
                      f"{'-' if h.step_norm is None else f'{h.step_norm:.3g}'} "
                      f"pred {'-' if h.predicted is None else f'{h.predicted:.3g}'} "
                      f"act {'-' if h.actual is None else f'{h.actual:.3g}'} "
                      f"rho {'-' if h.ratio is None else f'{h.ratio:.3g}'} merit {h.merit:.6g} "
                      f"n_hf {h.n_hf} {h.note}", flush=True)
        if k == 0:  # round-off: the same MF run with LF values perturbed by 1e-12 (HF cache shared)
            r_p = _mf(_PerturbedLF(mf_ev, ROUNDOFF), x0)
            out["mf_perturbed"] = {"x": r_p.x, "n_hf": r_p.n_hf, "converged": r_p.converged,
                                   "del_t_hf": r_p.metrics["del_t"], "message": r_p.message}
            print(f"start 0: MF with LF x (1 + {ROUNDOFF:g}): DEL_t,HF {r_p.metrics['del_t']:.6g}, "
                  f"{r_p.n_hf} HF calls", flush=True)
        out["mf"] = {"x": r_mf.x, "n_hf": r_mf.n_hf, "hf_breakdown": brk, "n_lf": r_mf.n_lf,
                     "hf_batches": _hf_batches(r_mf), "converged": r_mf.converged, "status": r_mf.status,
                     "message": r_mf.message, "at_bounds": r_mf.at_bounds, "del_t_hf": r_mf.metrics["del_t"],
                     "overspeed_hf": r_mf.metrics["overspeed_ratio"], "feasible_hf": r_mf.feasible,
                     "nit": r_mf.nit, "wall_s": round(mf_s, 1)}
    if "hf" in _CTX["methods"]:
        hf_ev = fit_ev.replace(cache=InMemoryCache())
        t2 = time.perf_counter()
        r_hf = run_high(problem, hf_ev, x0, options=_CTX["hf_options"])
        hf_s = time.perf_counter() - t2
        print(f"start {k}: HF-only {r_hf.n_hf} HF calls in {hf_s:.0f} s, DEL_t,HF {r_hf.metrics['del_t']:.6g}, "
              f"feasible {r_hf.feasible}: {r_hf.message}", flush=True)
        out["hf"] = {"x": r_hf.x, "n_hf": r_hf.n_hf, "converged": r_hf.converged, "message": r_hf.message,
                     "at_bounds": r_hf.at_bounds, "del_t_hf": r_hf.metrics["del_t"],
                     "overspeed_hf": r_hf.metrics["overspeed_ratio"], "feasible_hf": r_hf.feasible,
                     "wall_s": round(hf_s, 1)}
        out["t_hf_point_s"] = round(hf_ev.stats()["high"]["per_point_s"], 3)
    if "lf" in _CTX["methods"]:
        lf_ev = mf_ev.replace(cache=InMemoryCache())
        r_lf = run_low(problem, lf_ev, x0, options=LF_OPTIONS)
        # HF at the LF optimum (the MF and HF results are HF values already)
        ver = fit_ev.replace(cache=InMemoryCache())
        at_lf = ver.evaluate([dict(r_lf.x)], "high")[0].metrics
        out["lf"] = {"x": r_lf.x, "n_lf": r_lf.n_lf, "converged": r_lf.converged, "message": r_lf.message,
                     "del_t_hf": at_lf["del_t"], "overspeed_hf": at_lf["overspeed_ratio"],
                     "feasible_hf": bool(at_lf["overspeed_ratio"] <= 1.25)}
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out


def _noise_probe(problem, ev, x0, half: float = 0.1, points: int = 9) -> dict:
    """Roughness of the HF metrics around ``x0``: along each variable, ``points`` HF runs on
    ``x0 + t e_i``, ``|t| <= half`` of the range (one batch); a quadratic in ``t`` is fitted
    per variable and the RMS residual (relative to the value at ``x0``) is the noise that no
    smooth model explains. Returns ``{metric: [rms per variable]}`` and the median."""
    import numpy as np

    u0 = problem.to_unit(x0, "x0")
    ts = np.linspace(-half, half, points)
    pts, where = [], []
    for i in range(u0.size):
        for t in ts:
            u = u0.copy()
            u[i] = min(max(u[i] + t, 0.0), 1.0)
            pts.append(problem.from_unit(u))
            where.append((i, u[i] - u0[i]))
    res = ev.evaluate(pts, "high")
    out: dict = {}
    for name in ("del_t", "overspeed_ratio"):
        vals = np.array([r.metrics[name] for r in res])
        ref = float(np.median(vals[[j for j, (i, t) in enumerate(where) if abs(t) < 1e-12]]))
        rms = []
        for i in range(u0.size):
            idx = [j for j, (q, _) in enumerate(where) if q == i]
            t = np.array([where[j][1] for j in idx])
            y = vals[idx] / ref
            coef = np.polyfit(t, y, 2)
            rms.append(float(np.sqrt(np.mean((np.polyval(coef, t) - y) ** 2))))
        out[name] = rms
        out[name + "_median"] = float(np.median(rms))
    return out


def _merge_baseline(path: str, key: dict, r: dict) -> None:
    """Store the HF-only/LF-only results of run ``r`` in the baseline file, and fill those
    ``r`` lacks from it (the file must have been made with the same ``key``)."""
    import os

    base = {"key": key, "runs": {}}
    if os.path.exists(path):
        with open(path) as fh:
            base = json.load(fh)
        if base.get("key") != key:
            raise SystemExit(f"--baseline {path}: made with other settings ({base.get('key')}); expected {key}")
    have = base["runs"].setdefault(str(r["start"]), {})
    for m in ("hf", "lf", "t_hf_point_s"):
        if m in r:
            have[m] = r[m]
        elif m in have:
            r[m] = have[m]
    with open(path, "w") as fh:
        json.dump(base, fh, indent=1)


def _baseline_key(args, hf_options) -> dict:
    """What the HF-only and LF-only results depend on (not the MF options)."""
    return {"winds": args.winds, "seeds": args.seeds, "duration": args.duration, "transient": args.transient,
            "dt": args.dt, "fit": fit_options(args), "hf_options": hf_options.to_dict(),
            "lf_options": LF_OPTIONS.to_dict(), "starts": [STARTS[i] for i in range(len(STARTS))]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--winds", type=str, default=",".join(f"{w:g}" for w in WINDS))
    ap.add_argument("--seeds", type=int, default=2, help="seeds per mean wind")
    ap.add_argument("--duration", type=float, default=300.0, help="run length incl. transient [s]")
    ap.add_argument("--transient", type=float, default=100.0)
    ap.add_argument("--dt", type=float, default=0.05, help="controller and input step [s]")
    ap.add_argument("--starts", type=str, default="0,1,2", help="indices into STARTS")
    ap.add_argument("--jobs", type=int, default=1, help="processes (one start each)")
    ap.add_argument("--hf-max-evals", type=int, default=HF_OPTIONS.max_evals,
                    help="budget of the HF-only runs (a smoke test only: the benchmark's is not reached)")
    ap.add_argument("--methods", type=str, default="mf,hf,lf",
                    help="which of mf, hf (HF-only), lf (LF-only) to run; the others come from --baseline")
    ap.add_argument("--baseline", type=str, default=None,
                    help="JSON file of HF-only and LF-only results: written after they run, read for the "
                         "starts they are not run for (refused when winds, seeds, duration, options differ)")
    ap.add_argument("--trace", action="store_true", help="print every MF iteration")
    ap.add_argument("--noise", action="store_true",
                    help="only measure the HF roughness around x_init (9 runs per variable over +-10 %% of "
                         "its range, RMS residual of a quadratic fit, relative) and stop")
    add_fit_options(ap)
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore", OptimizeWarning)
    t_start = time.perf_counter()
    winds = [float(w) for w in args.winds.split(",")]
    cases = dlc16_set(winds, args.seeds, args.duration, args.dt, transient=args.transient)
    problem = controller_problem()
    print(f"load cases: {len(cases)} ({len(winds)} mean winds x {args.seeds} seeds, {args.duration:g} s, "
          f"transient {args.transient:g} s, dt {args.dt:g} s); Weibull mass covered {sum(cases.weights):.3f}",
          flush=True)
    fit_ev = ControllerEvaluator(cases, cache=InMemoryCache())
    if args.noise:
        t0 = time.perf_counter()
        noise = _noise_probe(problem, fit_ev, STARTS[0])
        noise.update(cases=len(cases), duration=args.duration, wall_s=round(time.perf_counter() - t0, 1))
        print(json.dumps(noise))
        return noise
    fit = {"margin": 0.01, **fit_options(args)}
    model, info = fit_dfsm_at(fit_ev, STARTS[0], fit=fit)
    print(f"DFSM: {info['hf_runs']} HF runs in {info['hf_s']:.1f} s, fit {info['fit_s']:.1f} s "
          f"(margin {info['margin']:g}, bins {info['winds']})", flush=True)
    hf_options = SingleFidelityOptions.from_dict({**HF_OPTIONS.to_dict(), "max_evals": args.hf_max_evals})
    _CTX.update(problem=problem, cases=cases, model=model, fit_ev=fit_ev, hf_options=hf_options,
                methods=set(args.methods.split(",")), trace=args.trace)
    starts = [int(s) for s in args.starts.split(",")]
    runs = []

    def done(r):  # each start's figures as soon as they exist (one JSON line per start)
        runs.append(r)
        if args.baseline:  # saved per start: a cut run keeps the HF-only results it has
            _merge_baseline(args.baseline, _baseline_key(args, hf_options), r)
        if not {"mf", "hf", "lf"} <= set(r):
            return
        print(f"start {r['start']} done in {r['wall_s']:.0f} s: " + json.dumps(
            {"mf": {k: r["mf"][k] for k in ("n_hf", "hf_batches", "converged", "del_t_hf", "feasible_hf",
                                            "message")},
             "hf": {k: r["hf"][k] for k in ("n_hf", "converged", "del_t_hf", "feasible_hf")},
             "lf": {k: r["lf"][k] for k in ("n_lf", "del_t_hf", "feasible_hf")}}), flush=True)

    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("fork")) as pool:
            for fut in as_completed([pool.submit(_run_start, k) for k in starts]):
                done(fut.result())
    else:
        for k in starts:
            done(_run_start(k))
    runs.sort(key=lambda r: r["start"])
    if args.baseline:
        for r in runs:
            _merge_baseline(args.baseline, _baseline_key(args, hf_options), r)
    missing = [(r["start"], m) for r in runs for m in ("mf", "hf", "lf") if m not in r]
    if missing:
        print(f"partial run: no results for (start, method) {missing}; figures below use what exists", flush=True)
        for r in runs:
            for m in ("mf", "hf", "lf"):
                r.setdefault(m, None)
        r0m = next((r for r in runs if r.get("mf_perturbed")), None)
        feas_hf = [r["hf"]["del_t_hf"] for r in runs if r["hf"] and r["hf"]["feasible_hf"]]
        ref = min(feas_hf) if feas_hf else math.nan
        result = {"partial": True, "starts": [r["x0"] for r in runs],
                  "mf_converged": sum(1 for r in runs if r["mf"] and r["mf"]["converged"]),
                  "hf_calls_mf": [r["mf"] and r["mf"]["n_hf"] for r in runs],
                  "hf_breakdown_mf": [r["mf"] and r["mf"]["hf_breakdown"] for r in runs],
                  "hf_calls_hf": [r["hf"] and r["hf"]["n_hf"] for r in runs],
                  "del_t_mf": [r["mf"] and r["mf"]["del_t_hf"] for r in runs],
                  "rel_gap_mf": [r["mf"] and r["mf"]["del_t_hf"] / ref - 1 for r in runs],
                  "mf_messages": [r["mf"] and r["mf"]["message"] for r in runs],
                  "x_mf": [r["mf"] and r["mf"]["x"] for r in runs],
                  "roundoff_spread": None if r0m is None else
                  abs(r0m["mf_perturbed"]["del_t_hf"] / r0m["mf"]["del_t_hf"] - 1),
                  "ref_del_t": ref, "mf_options": MF_OPTIONS.to_dict(), "cases": len(cases),
                  "wall_s": round(time.perf_counter() - t_start, 1)}
        print(json.dumps(result))
        return result

    feas_hf = [r["hf"]["del_t_hf"] for r in runs if r["hf"]["feasible_hf"]]
    ref = min(feas_hf) if feas_hf else math.nan
    for r in runs:
        k = r["start"]
        print(f"\nstart {k}: x0 = {_fmt_x(r['x0'])}")
        print(f"{'Fidelity':<15} {'LF calls':>8} {'HF calls':>8}  {'x_c':<32} {'DEL_t,HF':>12} "
              f"{'w_g/w_g,rated':>13} {'vs ref':>8}  converged")
        for name, key, nl, nh in (("Low-fidelity", "lf", r["lf"]["n_lf"], "--"),
                                  ("Multi-fidelity", "mf", r["mf"]["n_lf"], r["mf"]["n_hf"]),
                                  ("High-fidelity", "hf", "--", r["hf"]["n_hf"])):
            m = r[key]
            print(f"{name:<15} {nl!s:>8} {nh!s:>8}  {_fmt_x(m['x']):<32} {m['del_t_hf'] / 1e3:>9.5g} kNm "
                  f"{m['overspeed_hf']:>13.3f} {100 * (m['del_t_hf'] / ref - 1):>7.2f}%  "
                  f"{'yes' if m['converged'] else 'no'}")
        print(f"  MF: {r['mf']['message']}; {r['mf']['hf_batches']} sequential HF batches; at bounds "
              f"{r['mf']['at_bounds']}")
        print(f"  MF HF calls: {_fmt_breakdown(r['mf']['hf_breakdown'])}")
        print(f"  HF-only: {r['hf']['message']}")
    r0 = next((r for r in runs if "mf_perturbed" in r), None)
    spread = None
    if r0 is not None:
        spread = abs(r0["mf_perturbed"]["del_t_hf"] / r0["mf"]["del_t_hf"] - 1)
        print(f"\nround-off: MF from start 0 with LF x (1 + {ROUNDOFF:g}): DEL_t,HF {r0['mf_perturbed']['del_t_hf']:.6g} "
              f"vs {r0['mf']['del_t_hf']:.6g} (relative {spread:.3g}), {r0['mf_perturbed']['n_hf']} HF calls")
    hf_mf = [r["mf"]["n_hf"] for r in runs]
    hf_hf = [r["hf"]["n_hf"] for r in runs]
    result = {
        "starts": [r["x0"] for r in runs],
        "mf_converged": sum(1 for r in runs if r["mf"]["converged"]),
        "hf_calls_mf": hf_mf,
        "hf_batches_mf": [r["mf"]["hf_batches"] for r in runs],
        "hf_breakdown_mf": [r["mf"]["hf_breakdown"] for r in runs],
        "hf_calls_hf": hf_hf,
        "lf_calls_mf": [r["mf"]["n_lf"] for r in runs],
        "lf_calls_lf": [r["lf"]["n_lf"] for r in runs],
        "rel_gap_mf": [r["mf"]["del_t_hf"] / ref - 1 for r in runs],
        "rel_gap_lf": [r["lf"]["del_t_hf"] / ref - 1 for r in runs],
        "rel_gap_hf": [r["hf"]["del_t_hf"] / ref - 1 for r in runs],
        "mf_feasible_hf": [r["mf"]["feasible_hf"] for r in runs],
        "lf_feasible_hf": [r["lf"]["feasible_hf"] for r in runs],
        "hf_converged": sum(1 for r in runs if r["hf"]["converged"]),
        "roundoff_spread": spread,
        "median_hf_calls_mf": sorted(hf_mf)[len(hf_mf) // 2],
        "hf_call_ratio_mf_vs_hf": [a / b for a, b in zip(hf_mf, hf_hf)],
        "ref_del_t": ref,
        "mf_messages": [r["mf"]["message"] for r in runs],
        "mf_at_bounds": [r["mf"]["at_bounds"] for r in runs],
        "x_mf": [r["mf"]["x"] for r in runs], "x_hf": [r["hf"]["x"] for r in runs],
        "t_hf_point_s": [r["t_hf_point_s"] for r in runs],
        "mf_options": MF_OPTIONS.to_dict(), "hf_options": hf_options.to_dict(),
        "cases": len(cases), "winds": winds, "seeds": args.seeds, "duration": args.duration,
        "jobs": args.jobs,
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    sys.stdout.flush()
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
