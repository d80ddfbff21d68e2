"""Benchmark: does the DFSM rank controllers like OpenFAST?

Fits a DFSM on seed-1 OpenFAST runs twice: on the nominal controller's runs only
(``shared/data/openfast/U{12,14,16}_S*001``) and on those plus the seed-1 runs of the six other
ROSCO-toolbox design points (``shared/data/openfast-doe/c01..c06_U{14,16}_S*001``). Each model
is replayed with the REAL ROSCO library of each design point (``rosco-tuning/DISCON_KK.IN``)
on the seed-3 runs of the seven design points at 14 and 16 m/s (one wind field and one wave
train per wind speed) and compared with OpenFAST over 100-400 s: tower-base DEL (the same
DEL code on both sides), its Spearman rank correlation over the seven controllers per wind,
mean |relative DEL error|, failed runs and silent divergence (a run not failed whose generator
speed or power went negative).

    python -m benchmarks.controller_ranking [--judge seed3|seed1] [--emphasis F G]

Measured (default FitSpec, seed 3): nominal-only fit, 4 of 14 runs fail (power or speed out of
the physical band; the issue's two "silent" divergences among them), Spearman rho 0.80 / 0.90
and mean |DEL error| 12 % / 18 % on the 5 + 5 others; seven-controller fit, no failure, rho
0.96 / 0.79, mean |DEL error| 12 % / 20 %, nominal pitch RMS error 0.48 deg, DEL 13 %; mean signed DEL error (``del_bias_*``) +8 % / +17 %:
at 16 m/s the error is design 02's (``omega_pc`` 0.3, ``zeta_pc`` 3.0: +79 %), the other six
average 10 %.

``--fit-json '{"emphasis": [0.4, 10], "emphasis_rows": ["tt_disp"], "notch_harmonics": [3],
"notch_inputs": true}'`` (tower mode at OpenFAST's 0.53-0.55 Hz instead of on 3P): seed 3 rho
0.89 / 0.93, mean |DEL error| 18 % / 27 % (under-predicted: the 3P forcing is not an input),
nominal pitch RMS error 0.46 deg, 0 failed; ``--judge loo`` rho 0.89 / 0.71 (default 0.71 /
0.54), mean |DEL error| 25 % / 64 % (default 30 % / 66 %), 1 failed either way. Off by default.

``--judge seed1`` replays the seed-1 (training) runs instead, ``--judge loo`` too but each
of the six DOE designs with a model fitted without that design's runs (leave one controller
out): development checks that do not look at seed 3. Last line: one JSON object; top-level figures are those of the
all-controller fit, ``nominal_only`` holds the same figures for the nominal-only fit.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy.stats import spearmanr

from benchmarks._common import add_fit_options, fit_options, quiet_fortran, shared_data
from dfsm_core.control.rosco import RoscoController
from dfsm_core.identify import FitSpec, fit_dfsm
from dfsm_core.io import read_run
from dfsm_core.validate import validate_dfsm

WINDS = (14, 16)
DESIGNS = tuple(f"{k:02d}" for k in range(7))


def _doe_file(kk: str, wind: int, seed: int) -> str:
    return f"c{kk}_U{wind}_S{wind}{seed:03d}.outb"


def training_runs(data, nominal_only: bool) -> list:
    runs = []
    for w in (12, 14, 16):
        ts = read_run(data / "openfast" / f"U{w}_S{w}001.outb")
        ts.meta["controller"] = "DISCON_00"
        runs.append(ts)
    if not nominal_only:
        for kk in DESIGNS[1:]:
            for w in WINDS:
                ts = read_run(data / "openfast-doe" / _doe_file(kk, w, 1))
                ts.meta["controller"] = f"DISCON_{kk}"
                runs.append(ts)
    return runs


def judge_runs(data, judge: str) -> dict[str, list]:
    """Design point -> runs at 14 and 16 m/s to replay."""
    out = {}
    for kk in DESIGNS:
        runs = []
        for w in WINDS:
            if judge == "seed3":
                runs.append(read_run(data / "openfast-doe" / _doe_file(kk, w, 3)))
            elif kk == "00":
                runs.append(read_run(data / "openfast" / f"U{w}_S{w}001.outb"))
            else:
                runs.append(read_run(data / "openfast-doe" / _doe_file(kk, w, 1)))
        out[kk] = runs
    return out


def evaluate(model, runs_by_design: dict[str, list], data, models: dict | None = None) -> dict:
    """``models`` (design -> model) replays each design with its own model (leave-one-out)."""
    rows = []
    for kk, runs in runs_by_design.items():
        discon = data / "rosco-tuning" / f"DISCON_{kk}.IN"
        m = models[kk] if models else model
        with quiet_fortran():
            rep = validate_dfsm(m, runs, lambda dt, n: RoscoController(discon, dt, n=n))
        for w, entry, res in zip(WINDS, rep.runs, rep.results):
            gs = res.outputs["gen_speed"][0]
            pw = res.outputs["gen_power"][0]
            silent = (not entry["failed"]) and bool(np.nanmin(gs) < 0 or np.nanmin(pw) < 0)
            row = {"design": kk, "wind": w, "failed": entry["failed"], "reason": entry["reason"], "silent": silent}
            if not entry["failed"]:
                s = entry["signals"]
                row.update(del_sim=entry["del_sim"], del_ref=entry["del_ref"], del_err=entry["del_rel_err"],
                           pitch_rms=s["pitch"]["rms"], tower_peak_sim=entry["tower_peak_hz_sim"],
                           tower_peak_ref=entry["tower_peak_hz_ref"],
                           twr_peak_sim=s["twr_bs_my"]["psd_peaks_hz_sim"][:3],
                           twr_peak_ref=s["twr_bs_my"]["psd_peaks_hz_ref"][:3])
            rows.append(row)
    print(f"\n{'design':<8}{'wind':>5}{'DEL OF [MN-m]':>15}{'DEL DFSM':>10}{'err':>8}{'pitch rms':>10}"
          f"  tower-band peak OF / DFSM [Hz]")
    for r in rows:
        if r["failed"]:
            print(f"{r['design']:<8}{r['wind']:>5}  FAILED: {r['reason']}")
            continue
        print(f"{r['design']:<8}{r['wind']:>5}{r['del_ref'] / 1e6:15.2f}{r['del_sim'] / 1e6:10.2f}{r['del_err']:+8.1%}"
              f"{r['pitch_rms']:10.2f}  {r['tower_peak_ref']:.3f} / {r['tower_peak_sim']:.3f}"
              + ("  SILENT DIVERGENCE" if r["silent"] else ""))
    res: dict = {}
    for w in WINDS:
        ok = [r for r in rows if r["wind"] == w and not r["failed"]]
        if len(ok) >= 3:
            rho = spearmanr([r["del_sim"] for r in ok], [r["del_ref"] for r in ok]).statistic
            res[f"rho_{w}"] = float(rho)
        else:
            res[f"rho_{w}"] = None
        res[f"del_err_{w}"] = float(np.mean([abs(r["del_err"]) for r in ok])) if ok else None
        # bias (mean signed error) vs scatter: which part of the DEL error is common to all designs
        res[f"del_bias_{w}"] = float(np.mean([r["del_err"] for r in ok])) if ok else None
        res[f"n_ranked_{w}"] = len(ok)
    res["failed"] = sum(r["failed"] for r in rows)
    res["silent_divergence"] = sum(r["silent"] for r in rows)
    nom = [r for r in rows if r["design"] == "00" and not r["failed"]]
    res["pitch_rms_nominal"] = float(np.sqrt(np.mean([r["pitch_rms"] ** 2 for r in nom]))) if nom else None
    res["del_err_nominal"] = float(np.mean([abs(r["del_err"]) for r in nom])) if nom else None
    # tower band: the largest tower-base PSD peak in 0.25-0.8 Hz (dfsm_core.validate.compare_runs)
    ok = [r for r in rows if not r["failed"]]
    res["tower_peak_err"] = float(np.mean([abs(r["tower_peak_sim"] / r["tower_peak_ref"] - 1) for r in ok])) if ok else None
    res["tower_peak_within_5pct"] = sum(abs(r["tower_peak_sim"] / r["tower_peak_ref"] - 1) <= 0.05 for r in ok)
    res["tower_peaks_hz"] = [[r["design"], r["wind"], round(r["tower_peak_sim"], 3), round(r["tower_peak_ref"], 3)]
                             for r in ok]
    res["del_errs"] = [[r["design"], r["wind"], round(r["del_err"], 3)] for r in ok]
    res["failure_reasons"] = [f"c{r['design']} U{r['wind']}: {r['reason']}" for r in rows if r["failed"]]
    return res


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_fit_options(ap)
    ap.add_argument("--fit-json", default=None, help="further FitSpec fields as a JSON object (development)")
    ap.add_argument("--judge", choices=("seed3", "seed1", "loo"), default="seed3",
                    help="runs to replay: seed 3 (judging), the seed-1 training runs (development), or "
                         "'loo': seed 1, each DOE design replayed by a model fitted without its runs")
    ap.add_argument("--only", choices=("both", "nominal", "all"), default="both", help="which fits to run")
    args = ap.parse_args(argv)
    fit = fit_options(args)
    if args.fit_json:
        fit.update(json.loads(args.fit_json))
    data = shared_data()
    judge = judge_runs(data, args.judge)
    result: dict = {}
    for label, nominal_only in (("nominal_only", True), ("all_controllers", False)):
        if args.only == "nominal" and not nominal_only or args.only == "all" and nominal_only:
            continue
        train = training_runs(data, nominal_only)
        t0 = time.perf_counter()
        model = fit_dfsm(train, FitSpec.from_dict(dict(fit)))
        fit_s = time.perf_counter() - t0
        print(f"\n== {label}: DFSM fitted on {len(train)} runs in {fit_s:.1f} s; "
              f"max Re(eig) {model.report['max_real_eig_grid']:+.4f} 1/s")
        models = None
        if args.judge == "loo" and not nominal_only:  # each DOE design by a model that never saw it
            models = {kk: model if kk == "00" else fit_dfsm(
                [r for r in train if r.meta["controller"] != f"DISCON_{kk}"], FitSpec.from_dict(dict(fit)))
                for kk in DESIGNS}
        r = evaluate(model, judge, data, models)
        r["fit_s"] = round(fit_s, 1)
        r["n_train"] = len(train)
        result[label] = r
    top = result.get("all_controllers") or result.get("nominal_only")
    out = {k: top[k] for k in ("rho_14", "rho_16", "del_err_14", "del_err_16", "del_bias_14", "del_bias_16",
                               "failed", "silent_divergence",
                               "pitch_rms_nominal", "del_err_nominal", "tower_peak_err", "tower_peak_within_5pct")}
    out["fit"] = {"training": "all_controllers" if "all_controllers" in result else "nominal_only", **fit}
    out["judge"] = args.judge
    out.update({k: v for k, v in result.items()})
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
