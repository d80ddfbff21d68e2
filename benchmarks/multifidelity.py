"""Benchmark: the paper's controller optimization study, LF vs HF vs multi-fidelity.

Prob. "multifid-formulation" of the paper on the built-in reference plant (the OpenFAST
stand-in) with the real compiled ROSCO at high fidelity: minimize the Weibull-weighted
tower-base DEL_t over ``x_c = [omega_pc, zeta_pc, Fl_Kp, ptfm_freq]`` subject to
``max(omega_g) <= 1.25 omega_g,rated``, from ``x_init = [0.18, 2.2, -4.9, 0.2]``, on
rated-region mean winds 10-18 m/s with a few seeds each and shortened runs.

1. The DFSM is fitted on the HF runs at ``x_init`` (those runs are also the HF
   evaluation of ``x_init``: the build costs no extra HF call).
2. LF only (COBYQA on DFSM + FastRosco), HF only (COBYQA on reference plant + ROSCO) and
   multi-fidelity (two trust-region stages with the batched subproblem solver:
   ``gradient="zeroth"`` over the whole box, then ``gradient="regression"`` locally) run
   from ``x_init``; each method has its own HF cache, so HF calls are counted per method.
3. Every optimum is evaluated in HF; a check of the controller step (0.05 s against
   0.01 s, same inputs) at ``x_init`` and at the MF optimum closes the run.

Prints a table like the paper's and, as the last line, one JSON object.

    python -m benchmarks.multifidelity [--seeds 2] [--duration 300] [--no-dt-check]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

import numpy as np

from benchmarks._common import add_fit_options, fit_options
from dfsm_core.loadcases import dlc16_set
from dfsm_core.optimize import InMemoryCache, SingleFidelityOptions, TrustRegionOptions, controller_problem
from dfsm_core.optimize.drivers import run_high, run_low
from dfsm_core.optimize.evaluators import ControllerEvaluator, solve_subproblem_batched
from dfsm_core.optimize.problem import OptimizeWarning
from dfsm_core.studies import fit_dfsm_at, run_multifidelity_stages

WINDS = (10.0, 12.0, 14.0, 16.0, 18.0)
X_INIT = {"omega_pc": 0.18, "zeta_pc": 2.2, "Fl_Kp": -4.9, "ptfm_freq": 0.2}

#: The multi-fidelity strategy (options of the existing engine; see the module docstring).
MF_STAGES = (
    TrustRegionOptions(gradient="zeroth", initial_radius=1.0, max_radius=1.0, max_hf=2),
    TrustRegionOptions(gradient="regression", initial_radius=0.25, fd_step=0.05, fit_factor=1.5),
)
MF_MAX_HF = 8
SOLVER_ROUNDS = 4


def _fmt_x(x: dict) -> str:
    return "[" + ", ".join(f"{x[k]:.3g}" if abs(x[k]) < 10 else f"{x[k]:.2f}" for k in X_INIT) + "]"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--winds", type=str, default=",".join(f"{w:g}" for w in WINDS))
    ap.add_argument("--seeds", type=int, default=2, help="seeds per mean wind")
    ap.add_argument("--duration", type=float, default=300.0, help="run length incl. transient [s]")
    ap.add_argument("--transient", type=float, default=100.0)
    ap.add_argument("--dt", type=float, default=0.05, help="controller and input step [s]")
    ap.add_argument("--max-evals", type=int, default=80, help="budget of the single-fidelity runs")
    ap.add_argument("--mf-max-hf", type=int, default=MF_MAX_HF)
    ap.add_argument("--no-dt-check", action="store_true")
    add_fit_options(ap)
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore", OptimizeWarning)
    t_start = time.perf_counter()
    winds = [float(w) for w in args.winds.split(",")]
    cases = dlc16_set(winds, args.seeds, args.duration, args.dt, transient=args.transient)
    problem = controller_problem()
    print(f"load cases: {len(cases)} ({len(winds)} mean winds x {args.seeds} seeds, {args.duration:g} s, "
          f"transient {args.transient:g} s, dt {args.dt:g} s); Weibull mass covered {sum(cases.weights):.3f}")

    # --- DFSM from the HF runs at x_init (the MF evaluator keeps them as its x_init evaluation)
    mf_ev = ControllerEvaluator(cases, cache=InMemoryCache())
    t0 = time.perf_counter()
    fit = {"margin": 0.01, **fit_options(args)}
    model, info = fit_dfsm_at(mf_ev, X_INIT, fit=fit)
    build_s = time.perf_counter() - t0
    mf_ev = mf_ev.replace(model=model, keep_counts=True)
    init = info["result"].metrics
    lf_init = mf_ev.evaluate([X_INIT], "low")[0].metrics
    print(f"DFSM: {info['hf_runs']} HF runs in {info['hf_s']:.1f} s, fit {info['fit_s']:.1f} s "
          f"(margin {info['margin']:g}, bins {info['winds']}); at x_init LF/HF DEL_t "
          f"{lf_init['del_t'] / init['del_t']:.3f}, overspeed {lf_init['overspeed_ratio']:.3f}/"
          f"{init['overspeed_ratio']:.3f}")

    # --- LF only
    lf_ev = mf_ev.replace(cache=InMemoryCache())
    t0 = time.perf_counter()
    res_lf = run_low(problem, lf_ev, X_INIT, options=SingleFidelityOptions(max_evals=args.max_evals))
    lf_s = time.perf_counter() - t0
    print(f"LF only: {res_lf.n_lf} LF calls in {lf_s:.0f} s; {res_lf.message}")

    # --- HF only
    hf_ev = ControllerEvaluator(cases, cache=InMemoryCache())
    t0 = time.perf_counter()
    res_hf = run_high(problem, hf_ev, X_INIT, options=SingleFidelityOptions(max_evals=args.max_evals))
    hf_s = time.perf_counter() - t0
    print(f"HF only: {res_hf.n_hf} HF calls in {hf_s:.0f} s; {res_hf.message}")

    # --- multi-fidelity
    t0 = time.perf_counter()
    res_mf = run_multifidelity_stages(problem, mf_ev, X_INIT, MF_STAGES, max_hf=args.mf_max_hf,
                                      solver=lambda s, f: solve_subproblem_batched(s, f, rounds=SOLVER_ROUNDS))
    mf_s = time.perf_counter() - t0
    print(f"MF: {res_mf.n_lf} LF + {res_mf.n_hf} HF calls in {mf_s:.0f} s; {res_mf.message}")

    # --- HF at every optimum (the HF-only cache already holds its own points)
    ver = hf_ev.replace()
    at = {name: ver.evaluate([dict(r.x)], "high")[0].metrics for name, r in
          (("lf", res_lf), ("mf", res_mf), ("hf", res_hf))}
    d_hf = at["hf"]["del_t"]
    rows = [("Low-fidelity", res_lf.n_lf, "--", res_lf.x, at["lf"]),
            ("Multi-fidelity", res_mf.n_lf, res_mf.n_hf, res_mf.x, at["mf"]),
            ("High-fidelity", "--", res_hf.n_hf, res_hf.x, at["hf"])]
    print()
    print(f"x_init = {_fmt_x(X_INIT)}: DEL_t,HF = {init['del_t'] / 1e3:.4g} kN m, overspeed ratio "
          f"{init['overspeed_ratio']:.3f}")
    print(f"{'Fidelity':<15} {'LF calls':>8} {'HF calls':>8}  {'x_c':<30} {'DEL_t,HF at x_c':>16} "
          f"{'w_g/w_g,rated':>13} {'vs HF opt':>9}")
    for name, nl, nh, x, m in rows:
        print(f"{name:<15} {nl!s:>8} {nh!s:>8}  {_fmt_x(x):<30} {m['del_t'] / 1e3:>11.4g} kN m "
              f"{m['overspeed_ratio']:>13.3f} {100 * (m['del_t'] / d_hf - 1):>8.2f}%")

    # --- controller step check
    dt_check = None
    if not args.no_dt_check:
        fine = ControllerEvaluator(cases, dt=0.01)
        coarse = ver
        t0 = time.perf_counter()
        pts = [X_INIT, dict(res_mf.x)]
        f_res = fine.evaluate(pts, "high")
        c_res = coarse.evaluate(pts, "high")
        dt_check = {
            "dt_fine": 0.01, "dt": args.dt, "wall_s": round(time.perf_counter() - t0, 1),
            "del_t_rel_diff": [round(c.metrics["del_t"] / f.metrics["del_t"] - 1, 4) for c, f in zip(c_res, f_res)],
            "overspeed_diff": [round(c.metrics["overspeed_ratio"] - f.metrics["overspeed_ratio"], 4)
                               for c, f in zip(c_res, f_res)],
            "gen_speed_std_rel_diff": [round(c.metrics["gen_speed_std"] / f.metrics["gen_speed_std"] - 1, 4)
                                       for c, f in zip(c_res, f_res)],
            "improvement_ratio_fine": round(f_res[1].metrics["del_t"] / f_res[0].metrics["del_t"], 4),
            "improvement_ratio": round(c_res[1].metrics["del_t"] / c_res[0].metrics["del_t"], 4),
        }
        print(f"\ncontroller step {args.dt:g} s vs 0.01 s (same inputs) at x_init and the MF optimum: DEL_t "
              f"{dt_check['del_t_rel_diff']}, overspeed {dt_check['overspeed_diff']}, gen-speed std "
              f"{dt_check['gen_speed_std_rel_diff']}; DEL_t(MF opt)/DEL_t(x_init) {dt_check['improvement_ratio']} "
              f"vs {dt_check['improvement_ratio_fine']} at 0.01 s")

    st_mf, st_hf, st_lf = mf_ev.stats(), hf_ev.stats(), lf_ev.stats()
    t_hf = st_hf["high"]["per_point_s"]
    t_lf = st_lf["low"]["per_point_s"]
    print(f"\ntiming: HF evaluation {t_hf:.2f} s per point ({len(cases)} cases, sequential), LF evaluation "
          f"{t_lf:.2f} s per point sequential, {st_mf['low']['per_point_s']:.2f} s per point in the MF's "
          f"batches; total {time.perf_counter() - t_start:.0f} s")
    result = {
        "hf_calls_mf": res_mf.n_hf,
        "hf_calls_hf": res_hf.n_hf,
        "lf_calls_mf": res_mf.n_lf,
        "lf_calls_lf": res_lf.n_lf,
        "del_hf_at_init": init["del_t"],
        "del_hf_at_lf_opt": at["lf"]["del_t"],
        "del_hf_at_mf_opt": at["mf"]["del_t"],
        "del_hf_at_hf_opt": d_hf,
        "rel_gap_mf_vs_hf": at["mf"]["del_t"] / d_hf - 1,
        "rel_gap_lf_vs_hf": at["lf"]["del_t"] / d_hf - 1,
        "overspeed_hf_at_init": init["overspeed_ratio"],
        "overspeed_hf_at_lf_opt": at["lf"]["overspeed_ratio"],
        "overspeed_hf_at_mf_opt": at["mf"]["overspeed_ratio"],
        "overspeed_hf_at_hf_opt": at["hf"]["overspeed_ratio"],
        "mf_feasible_hf": bool(at["mf"]["overspeed_ratio"] <= 1.25),
        "x_init": X_INIT, "x_lf": res_lf.x, "x_mf": res_mf.x, "x_hf": res_hf.x,
        "mf_message": res_mf.message,
        "lf_hf_del_ratio_at_init": lf_init["del_t"] / init["del_t"],
        "dfsm_build_s": round(build_s, 2),
        "dfsm_build_hf_runs": info["hf_runs"],
        "t_hf_eval_s": round(t_hf, 3),
        "t_lf_eval_s": round(t_lf, 3),
        "t_lf_eval_batched_s": round(st_mf["low"]["per_point_s"], 3),
        "lf_s": round(lf_s, 1), "hf_s": round(hf_s, 1), "mf_s": round(mf_s, 1),
        "dt_check": dt_check,
        "fit": fit,
        "cases": len(cases), "winds": winds, "seeds": args.seeds, "duration": args.duration,
        "transient": args.transient, "dt": args.dt,
        "runtime_s": round(time.perf_counter() - t_start, 1),
    }
    sys.stdout.flush()
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
