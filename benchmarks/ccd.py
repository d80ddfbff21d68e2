"""Benchmark: a small nested control co-design (CCD) study on the reference plant.

Outer loop over three column spacings of the VolturnUS-S (the paper's plant variable);
for each design the DFSM is *updated* from the nominal one (51.75 m, fitted on the HF runs
at ``x_init``) with fewer, shorter HF runs (:func:`dfsm_core.identify.update_dfsm`, ridge
pull towards the nominal model), then weighted-sum problems of the two objectives
``DEL_t`` and generator-speed std, each normalized by its HF value at ``x_init`` on the
nominal design, are solved with the multi-fidelity trust region (the same first-order
consistent method and options as ``benchmarks.multifidelity``), subject to the overspeed
constraint. Every point reported is evaluated in HF and says whether its trust region
converged (``converged`` per point; a point whose run stopped on ``--max-hf`` is marked
not converged, with the reason). Prints each design's front, the combined front with the
design that contributes each point and, as the last line, one JSON object.

    python -m benchmarks.ccd [--designs 45,51.75,58] [--weights 1:0,0.5:0.5,0:1]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

from benchmarks.multifidelity import MF_OPTIONS
from dfsm_core.optimize.problem import OptimizeWarning
from dfsm_core.studies import StudySpec, run_study

X_INIT = {"omega_pc": 0.18, "zeta_pc": 2.2, "Fl_Kp": -4.9, "ptfm_freq": 0.2}


def spec_dict(args) -> dict:
    """The CCD study as a study specification (see ``examples/ccd.yaml``)."""
    return {
        "name": "ccd_benchmark",
        "kind": "ccd",
        "fidelity": "multi",
        "objectives": ["del_t", "gen_speed_std"],
        "constraints": [{"name": "overspeed_ratio", "upper": 1.25}],
        "load_cases": {"mean_winds": [float(w) for w in args.winds.split(",")], "seeds": args.seeds,
                       "duration": args.duration, "transient": args.transient, "dt": 0.05},
        "dfsm": {"build": {"at": "x0", "fit": {"margin": 0.01}}},
        "ccd": {
            "plant_variable": "column_spacing",
            "designs": [float(d) for d in args.designs.split(",")],
            "nominal": 51.75,
            "weights": [[float(v) for v in w.split(":")] for w in args.weights.split(",")],
            "normalization": "reference",
            "update": {"seeds": 1, "duration": args.update_duration, "prior_weight": 0.01,
                       "fit": {"margin": 0.01}},
        },
        "optimizer": {
            "trust_region": {k: v for k, v in MF_OPTIONS.to_dict().items()
                             if k in ("initial_radius", "fd_step", "radius_tol", "gtol", "gradient", "hessian")},
            "max_hf": args.max_hf,
            "subproblem": {"solver": "batched", "rounds": args.rounds},
        },
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--designs", default="45,51.75,58", help="column spacings [m]")
    ap.add_argument("--weights", default="1:0,0.5:0.5,0:1", help="weights on DEL_t:gen_speed_std")
    ap.add_argument("--winds", default="12,14,16")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--transient", type=float, default=100.0)
    ap.add_argument("--update-duration", type=float, default=250.0, help="length of the DFSM update runs [s]")
    ap.add_argument("--max-hf", type=int, default=40, help="HF budget of one weighted problem (reaching it: "
                                                          "the point is marked not converged)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the batched subproblem solver")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore", OptimizeWarning)
    t0 = time.perf_counter()
    spec = StudySpec.from_dict(spec_dict(args))
    events: list[tuple[str, dict]] = []
    t_design: dict[str, float] = {}

    def progress(event, info):
        events.append((event, info))
        if event == "design":
            t_design[str(info["design"])] = time.perf_counter()
            print(f"design column_spacing = {info['design']:g} m", flush=True)
        elif event == "dfsm_built":
            what = "updated" if info["updated"] else "fitted"
            print(f"  DFSM {what} on {info['hf_runs']} HF runs of {info['duration']:g} s (HF {info['hf_s']:.1f} s, "
                  f"fit {info['fit_s']:.1f} s, margin {info['margin']:g})", flush=True)

    res = run_study(spec, progress)
    stats = events[-1][1]["stats"]
    names = ("del_t", "gen_speed_std")
    print()
    out_fronts = []
    for i, (design, front) in enumerate(zip(res.designs, res.fronts)):
        print(f"column spacing {design:g} m: {len(front.points)} points, {len(front.front)} on its front")
        print(f"  {'w_DEL':>5} {'w_std':>5}  {'omega_pc':>8} {'zeta_pc':>7} {'Fl_Kp':>7} {'ptfm_f':>6}  "
              f"{'DEL_t [kN m]':>12} {'std [rpm]':>9} {'overspeed':>9} {'HF':>3} {'LF':>5} conv front")
        for j, p in enumerate(front.points):
            r = p.result
            w = p.weights or {}
            print(f"  {w.get('del_t', 0):5.2f} {w.get('gen_speed_std', 0):5.2f}  {p.x['omega_pc']:8.3f} "
                  f"{p.x['zeta_pc']:7.3f} {p.x['Fl_Kp']:7.2f} {p.x['ptfm_freq']:6.3f}  "
                  f"{p.objectives['del_t'] / 1e3:12.4g} {p.objectives['gen_speed_std'] * 60 / (2 * 3.14159265):9.4f} "
                  f"{r.metrics['overspeed_ratio']:9.3f} {r.n_hf:3d} {r.n_lf:5d} {'yes' if r.converged else 'no ':>4} "
                  f"{'*' if j in front.front else ''}")
            if not r.converged:
                print(f"    not converged: {r.message}")
        out_fronts.append({"design": design, "points": len(front.points), "front_points": len(front.front)})
    comb = res.combined
    print(f"\ncombined front ({len(comb.front)} of {len(comb.points)} points):")
    for p in comb.front_points:
        print(f"  column spacing {p.design:6g} m  DEL_t {p.objectives['del_t'] / 1e3:10.4g} kN m  "
              f"gen-speed std {p.objectives['gen_speed_std'] * 60 / (2 * 3.14159265):.4f} rpm  weights "
              f"{p.weights}")
    contrib = {f"{res.designs[i]:g}": n for i, n in res.contributions.items()}
    print(f"contributions to the combined front: {contrib}; best design "
          f"{res.designs[res.best_design_index] if res.best_design_index is not None else None}")
    hf_sim = sum(s["high"]["simulated"] for s in stats.values())
    hf_update = sum(s["training"]["hf_points"] for s in stats.values())
    hf_update_cases = sum(s["training"]["hf_cases"] for s in stats.values())
    lf_sim = sum(s["low"]["simulated"] for s in stats.values())
    hf_tr = sum(p.result.n_hf for f in res.fronts for p in f.points)
    runtime = time.perf_counter() - t0
    print(f"HF calls: {hf_sim} distinct HF evaluations ({len(spec.load_cases.to_set())} cases each) + "
          f"{hf_update} DFSM-update evaluations ({hf_update_cases} shorter runs); trust regions asked for "
          f"{hf_tr} (repeats across weights served by the cache); LF evaluations {lf_sim}; {runtime:.0f} s")
    result = {
        "designs": list(res.designs),
        "weights": [list(w) for w in spec.ccd.weights],
        "points_per_design": [f["points"] for f in out_fronts],
        "front_points_per_design": [f["front_points"] for f in out_fronts],
        "combined_front_points": len(comb.front),
        "combined_points": len(comb.points),
        "contributions": contrib,
        "best_design": res.designs[res.best_design_index] if res.best_design_index is not None else None,
        "hf_calls": hf_sim,
        "hf_calls_requested_by_tr": hf_tr,
        "hf_update_evaluations": hf_update,
        "hf_update_runs": hf_update_cases,
        "lf_calls": lf_sim,
        "combined_front": [{"design": p.design, "del_t": p.objectives["del_t"],
                            "gen_speed_std": p.objectives["gen_speed_std"], "weights": p.weights, "x": p.x}
                           for p in comb.front_points],
        "all_feasible": all(p.feasible for p in comb.points),
        "points_converged": sum(1 for p in comb.points if p.converged),
        "points_not_converged": [{"design": p.design, "weights": p.weights, "message": p.result.message}
                                 for p in comb.points if not p.converged],
        "front_converged": [bool(p.converged) for p in comb.front_points],
        "hf_calls_per_point": [p.result.n_hf for p in comb.points],
        "per_design_s": {k: round(v, 1) for k, v in _durations(t_design, t0, runtime).items()},
        "runtime_s": round(runtime, 1),
    }
    sys.stdout.flush()
    print(json.dumps(result))
    return result


def _durations(starts: dict[str, float], t0: float, runtime: float) -> dict[str, float]:
    keys = list(starts)
    ends = [starts[k] for k in keys[1:]] + [t0 + runtime]
    return {k: e - starts[k] for k, e in zip(keys, ends)}


if __name__ == "__main__":
    main()
