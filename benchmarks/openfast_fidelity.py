"""Benchmark: closed-loop fidelity of the DFSM against real OpenFAST runs.

Fits a DFSM (default FitSpec) on the training runs in ``shared/data/openfast`` (seed 1 of
each mean wind: 12, 14, 16 m/s), then drives it in closed loop with the REAL ROSCO library
(the parameter file the runs used) by the recorded wind and waves of the validation runs
(seed 3) and compares 100-400 s with OpenFAST. The reference plant (the built-in stand-in)
is driven by the same hub-height wind, waves and controller and compared too, so the README
can say how close it is. "LF start" (``lf_start`` in the JSON): the same runs, and one-run
DFSMs on their own training runs, simulated from the start an optimizer's LF evaluation makes
(no recorded state): the training operating point (the default) against the open-loop steady
state. Last line: one JSON object.

    python -m benchmarks.openfast_fidelity
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from benchmarks._common import add_fit_options, fit_and_validate, fit_options, quiet_fortran, shared_data
from dfsm_core.control.rosco import RoscoController
from dfsm_core.io import read_run
from dfsm_core.plants.reference import ReferencePlant
from dfsm_core.simulate import simulate
from dfsm_core.timeseries import TimeSeries
from dfsm_core.validate import compare_runs

TRAIN = ("U12_S12001.outb", "U14_S14001.outb", "U16_S16001.outb")
VALID = ("U12_S12003.outb", "U14_S14003.outb", "U16_S16003.outb")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_fit_options(ap)
    ap.add_argument("--fit-json", default=None, help="further FitSpec fields as a JSON object (development)")
    args = ap.parse_args(argv)
    fit = fit_options(args)
    if args.fit_json:
        fit.update(json.loads(args.fit_json))
    d = shared_data() / "openfast"
    discon = d / "DISCON.IN"
    train = [read_run(d / f) for f in TRAIN]
    valid = [read_run(d / f) for f in VALID]
    model, rep, fit_s = fit_and_validate(train, valid, discon, fit=fit)
    print(f"\n{'run':<18}{'pitch rms':>10}{'gs rms':>8}{'pitch std':>10}{'power std':>10}{'ptfm std':>9}{'DEL err':>9}")
    for r in rep.runs:
        if r["failed"]:
            print(f"{r['source'][-16:]:<18} FAILED: {r['reason']}")
            continue
        s = r["signals"]
        print(f"{r['source'][-16:]:<18}{s['pitch']['rms']:10.2f}{s['gen_speed']['rms']:8.2f}{s['pitch']['std_ratio']:10.2f}"
              f"{s['gen_power']['std_ratio']:10.2f}{s['ptfm_pitch']['std_ratio']:9.2f}{r['del_rel_err']:+9.1%}")
    summ = rep.summary()

    # the reference plant (stand-in) driven by the same wind, waves and controller
    print("\nreference plant (stand-in) vs OpenFAST, same hub wind, waves and ROSCO, 100-400 s:")
    print(f"{'run':<18}{'signal':<18}{'mean OF':>10}{'mean ref':>10}{'std OF':>9}{'std ref':>9}")
    ref_rows = []
    for ts in valid:
        dt = ts.dt
        with quiet_fortran():
            ctrl = RoscoController(discon, dt, n=1)
            try:
                res = simulate(ReferencePlant(), ctrl, {"wind": ts["wind"], "wave": ts["wave"]}, dt,
                               init={"gen_torque": ts["gen_torque"][:1], "pitch": ts["pitch"][:1]})
            finally:
                ctrl.close()
        sim = TimeSeries(ts.time, {k: v[0] for k, v in res.outputs.items()}, "reference")
        cmp = compare_runs(sim, ts, t_start=100.0)
        for name in ("pitch", "gen_power", "ptfm_pitch", "twr_bs_my"):
            s = cmp["signals"][name]
            print(f"{ts.source[-16:]:<18}{name + ' [' + s['unit'] + ']':<18}{s['mean_ref']:10.3f}{s['mean_sim']:10.3f}"
                  f"{s['std_ref']:9.3f}{s['std_sim']:9.3f}")
            ref_rows.append((name, s["mean_sim"] / s["mean_ref"] - 1, s["std_ratio"]))
        ref_rows.append(("del", cmp["del_rel_err"], np.nan))
    ref = {}
    for name in ("pitch", "gen_power", "ptfm_pitch", "twr_bs_my", "del"):
        vals = [(m, s) for n, m, s in ref_rows if n == name]
        ref[f"reference_{name}_mean_err"] = float(np.mean([abs(m) for m, _ in vals]))
        if name != "del":
            ref[f"reference_{name}_std_ratio"] = float(np.mean([s for _, s in vals]))
    starts = _lf_starts(model, train, valid, discon, fit)
    result = {
        "fit": fit,
        "pitch_rms_deg": summ.get("pitch_rms"),
        "genspeed_rms_rpm": summ.get("gen_speed_rms"),
        "pitch_std_ratio": summ.get("pitch_std_ratio"),
        "power_std_ratio": summ.get("gen_power_std_ratio"),
        "ptfm_pitch_std_ratio": summ.get("ptfm_pitch_std_ratio"),
        "del_rel_err": summ.get("del_rel_err"),
        "failed_cases": summ["failed_cases"],
        "fit_s": round(fit_s, 3),
        "wind_input": model.structure.inputs[0],
        **ref,
        "lf_start": starts,
    }
    print(json.dumps(result))
    return result


def _lf_starts(model, train, valid, discon, fit) -> dict:
    """The validation runs replayed from the start an LF evaluation makes (no recorded state):
    the training operating point (the default) and the open-loop steady state, for the model
    above and for one fitted on a single short run (60 s, 20 s transient: a study's training
    stage with one OpenFAST run at x_init)."""
    from dfsm_core.identify import FitSpec, fit_dfsm
    from dfsm_core.validate import validate_dfsm

    short_fit = {**(fit or {}), "transient": 20.0, "min_duration": 30.0, "margin": 0.01}
    short = fit_dfsm([train[1].trim(0.0, 60.0)], FitSpec.from_dict(short_fit))
    out: dict = {}
    print(f"\nLF start (no recorded state), 100-400 s vs OpenFAST:")
    print(f"{'model':<14}{'start':<17}{'failed':>7}{'pitch rms':>10}{'DEL err':>9}{'gs(0) rpm':>11}")
    for label, m in (("3 runs", model), ("1 short run", short)):
        for start in ("operating_point", "steady"):
            with quiet_fortran():
                rep = validate_dfsm(m, valid, lambda dt, n: RoscoController(discon, dt, n=n), start=start)
            summ = rep.summary()
            gs0 = [float(r.outputs["gen_speed"][0, 0]) * 30 / np.pi for r in rep.results]
            key = f"{'three_runs' if m is model else 'one_short_run'}_{start}"
            out[key] = {"failed": summ["failed_cases"], "pitch_rms_deg": summ.get("pitch_rms"),
                        "del_rel_err": summ.get("del_rel_err"), "gen_speed_t0_rpm": gs0,
                        "reasons": [r["reason"] for r in rep.runs if r["failed"]]}
            pr, de = summ.get("pitch_rms"), summ.get("del_rel_err")
            print(f"{label:<14}{start:<17}{summ['failed_cases']:>7}"
                  f"{pr if pr is not None else float('nan'):10.2f}{de if de is not None else float('nan'):9.1%}"
                  f"{'  ' + '/'.join(f'{g:.1f}' for g in gs0):>11}")
    # one-run DFSMs (20 s transient) replaying their own training run, as a study's LF case at x_init
    print("\none-run DFSM replaying its own run (first T s, 20 s transient) from the LF start:")
    own: dict = {}
    for ts in train:
        for T in (60.0, 80.0, 100.0):
            run = ts.trim(0.0, T)
            m = fit_dfsm([run], FitSpec.from_dict(short_fit))
            for start in ("operating_point", "steady"):
                with quiet_fortran():
                    rep = validate_dfsm(m, [run], lambda dt, n: RoscoController(discon, dt, n=n), start=start,
                                        t_start=20.0)
                r = rep.runs[0]
                own[f"{ts.source[-15:-5]}_T{T:g}_{start}"] = r["reason"] if r["failed"] else "ok"
                print(f"{ts.source[-15:]:<17}T {T:5.0f} s  {start:<17}{r['reason'] if r['failed'] else 'ok'}")
    out["own_run"] = own
    return out


if __name__ == "__main__":
    main()
