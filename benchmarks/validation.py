"""Benchmark: the paper's closed-loop validation protocol on the reference plant.

High-fidelity data come from the reference plant (the built-in stand-in for OpenFAST) in
closed loop with the real ROSCO on IEC Kaimal (class B) wind and JONSWAP waves at
rated-region mean winds, 5 training seeds each; the DFSM (default FitSpec) is fitted on
them (first 100 s dropped) and validated in closed loop with the real ROSCO on held-out
seeds, driven by the recorded wind and waves. Errors as fractions. Last line: one JSON
object.

    python -m benchmarks.validation [--winds 12 14 16] [--train-seeds 5] [--test-seeds 2] [--duration 400]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from benchmarks._common import add_fit_options, fit_and_validate, fit_options, quiet_fortran, shared_data
from dfsm_core.control.rosco import RoscoController
from dfsm_core.loadcases import LoadCase
from dfsm_core.plants.reference import ReferencePlant
from dfsm_core.simulate import simulate


def reference_runs(cases, discon, dt):
    """Reference plant + real ROSCO on each load case (one batch); list of TimeSeries."""
    gen = [c.generate() for c in cases]
    env = {"wind": np.array([g[1] for g in gen]), "wave": np.array([g[2] for g in gen])}
    with quiet_fortran():
        ctrl = RoscoController(discon, dt, n=len(cases))
        try:
            res = simulate(ReferencePlant(), ctrl, env, dt)
        finally:
            ctrl.close()
    runs = []
    for i, c in enumerate(cases):
        ts = res.series(i)
        ts.source = f"reference U{c.mean_wind:g} seed {c.seed}"
        ts.meta["nominal_wind"] = c.mean_wind
        runs.append(ts)
    return runs


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--winds", type=float, nargs="+", default=[12.0, 14.0, 16.0])
    ap.add_argument("--train-seeds", type=int, default=5)
    ap.add_argument("--test-seeds", type=int, default=2)
    ap.add_argument("--duration", type=float, default=400.0)
    ap.add_argument("--dt", type=float, default=0.025)
    add_fit_options(ap)
    args = ap.parse_args(argv)
    discon = shared_data() / "openfast" / "DISCON.IN"
    train_cases = [LoadCase(w, seed=100 * int(w) + s, duration=args.duration, dt=args.dt)
                   for w in args.winds for s in range(1, args.train_seeds + 1)]
    test_cases = [LoadCase(w, seed=100 * int(w) + 50 + s, duration=args.duration, dt=args.dt)
                  for w in args.winds for s in range(1, args.test_seeds + 1)]
    t0 = time.perf_counter()
    train = reference_runs(train_cases, discon, args.dt)
    test = reference_runs(test_cases, discon, args.dt)
    hf_s = time.perf_counter() - t0
    print(f"high fidelity (reference plant + ROSCO): {len(train)} training and {len(test)} test runs "
          f"of {args.duration:g} s in {hf_s:.1f} s")
    fit = fit_options(args)
    model, rep, fit_s = fit_and_validate(train, test, discon, fit=fit)
    print(f"\n{'run':<26}{'pitch MSE':>10}{'power mean':>11}{'power range':>12}{'DEL err':>9}")
    for r in rep.runs:
        if r["failed"]:
            print(f"{r['source']:<26} FAILED: {r['reason']}")
            continue
        s = r["signals"]
        print(f"{r['source']:<26}{s['pitch']['mse']:10.3f}{s['gen_power']['mean_err']:+11.2%}"
              f"{s['gen_power']['range_err']:+12.2%}{r['del_rel_err']:+9.1%}")
    summ = rep.summary()
    result = {
        "pitch_mse_deg2": summ.get("pitch_mse"),
        "power_mean_err": summ.get("gen_power_mean_err"),
        "power_range_err": summ.get("gen_power_range_err"),
        "del_err": summ.get("del_rel_err"),
        "genspeed_rms_rpm": summ.get("gen_speed_rms"),
        "pitch_std_ratio": summ.get("pitch_std_ratio"),
        "failed_cases": summ["failed_cases"],
        "runs_train": len(train),
        "runs_test": len(test),
        "fit_s": round(fit_s, 3),
        "hf_s": round(hf_s, 1),
        "fit": fit,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
