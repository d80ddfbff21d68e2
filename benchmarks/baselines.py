"""Benchmark: the DFSM against the paper's baselines (n4sid, LSTM) on real OpenFAST runs.

All three are fitted on the same training runs: the seed-1 runs of ``shared/data/openfast``
(12, 14, 16 m/s, nominal controller) and the controller-diverse seed-1 runs of
``shared/data/openfast-doe`` (14, 16 m/s, six ROSCO design points). Each model is then the
plant in a closed loop with the REAL ROSCO library, driven by the recorded wind and waves of
the seed-3 validation runs (the three of ``openfast/`` with their DISCON.IN and, unless
``--no-doe``, the fourteen of ``openfast-doe/``, each with the ROSCO parameter file it was
run with), and compared with OpenFAST after the first 100 s; and open loop with the
recorded commands. Fit time, simulation time per 700 s case (the paper's case length; the
runs are 400 s, the time is scaled), RMS of blade pitch and generator speed, DEL error and
failed runs per model, the figure (error vs simulation time) in ``--plot``.

Simulation: the DFSM with ROSCO runs in the engine's compiled loop, the baselines in its
generic loop (a Python call of plant and controller per 0.025 s step), which costs them
simulation time a compiled loop would not. Last line: one JSON object.

    python -m benchmarks.baselines [--epochs N] [--no-doe] [--plot out/baselines.png]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from benchmarks._common import quiet_fortran, shared_data
from dfsm_core.baselines.compare import TABLE_COLUMNS, compare_models, json_ready, plot_comparison, table_rows
from dfsm_core.baselines.lstm import TORCH_MISSING, torch_available
from dfsm_core.control.rosco import RoscoController
from dfsm_core.io import read_run

KEYS = ("fit_s", "fit_cpu_s", "sim_ms_per_case", "sim_cpu_ms_per_case", "pitch_rms_deg", "gen_speed_rms_rpm", "gen_power_rms_mw", "twr_bs_my_rms_mnm",
        "del_rel_err", "failed", "cases")
#: Lower is better for these (what "a baseline wins" is judged on).
JUDGED = ("fit_s", "fit_cpu_s", "sim_ms_per_case", "sim_cpu_ms_per_case", "pitch_rms_deg", "gen_speed_rms_rpm", "gen_power_rms_mw",
          "twr_bs_my_rms_mnm", "del_rel_err", "failed")


def _rounded(d: dict) -> dict:
    return {k: (round(v, 4) if isinstance(v, float) else _rounded(v) if isinstance(v, dict) else v) for k, v in d.items()}


def _factory(discon: Path):
    return lambda dt, n: RoscoController(discon, dt, n=n)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=100, help="LSTM training epochs (default: LSTMOptions' 100)")
    ap.add_argument("--no-doe", action="store_true", help="validate on the three openfast/ seed-3 runs only")
    ap.add_argument("--plot", type=Path, default=Path("out/baselines.png"), help="error-vs-time figure")
    ap.add_argument("--summary", type=Path, default=None, help="write the full result (per run) as JSON")
    args = ap.parse_args(argv)
    root = shared_data()
    d, doe, tuning = root / "openfast", root / "openfast-doe", root / "rosco-tuning"
    train_files = sorted(d.glob("U1?_S1?001.outb")) + sorted(doe.glob("c0?_U1?_S1?001.outb"))
    valid_files = [(p, d / "DISCON.IN") for p in sorted(d.glob("U1?_S1?003.outb"))]
    if not args.no_doe and doe.is_dir():
        for p in sorted(doe.glob("c0?_U1?_S1?003.outb")):
            valid_files.append((p, tuning / f"DISCON_{p.name[1:3]}.IN"))
    train = [read_run(p) for p in train_files]
    valid = [read_run(p) for p, _ in valid_files]
    factories = {}
    controllers = [factories.setdefault(str(c), _factory(c)) for _, c in valid_files]
    models = ["dfsm", "n4sid"]
    lstm_note = None
    if torch_available():
        import torch

        torch.set_num_threads(1)
        models.append("lstm")
    else:
        lstm_note = TORCH_MISSING
    print(f"training runs: {len(train)} ({', '.join(p.name for p in train_files)})")
    print(f"validation runs: {len(valid)} (seed 3; closed loop with the real ROSCO, each run's own DISCON)")
    t0 = time.perf_counter()

    def progress(kind, stage):
        print(f"[{time.perf_counter() - t0:7.1f} s] {kind}: {stage}", file=sys.stderr, flush=True)

    with quiet_fortran():
        result = compare_models(train, valid, controllers, models=models,
                                options={"lstm": {"options": {"epochs": args.epochs}}}, progress=progress)
    doc = json_ready(result)
    result["plot"] = str(plot_comparison(result, args.plot))
    print(f"\n{' | '.join(TABLE_COLUMNS)}")
    for row in table_rows(doc):
        print(" | ".join(row))
    for kind in models:
        e = doc[kind]
        if "fit_failed" in e:
            print(f"{kind}: fit failed: {e['fit_failed']}")
        for r in e.get("failed_runs", []):
            print(f"{kind}: {Path(r['source']).name} failed: {r['reason']}")
        if "runs" in e:
            print(f"{kind} per run (pitch rms deg / gen speed rms rpm / DEL err):")
            for r in e["runs"]:
                if not r["failed"]:
                    s = r["signals"]
                    print(f"   {Path(r['source']).name:<22}{s['pitch']['rms']:8.2f}{s['gen_speed']['rms']:8.2f}"
                          f"{r['del_rel_err']:+9.1%}")
    if args.summary:
        args.summary.parent.mkdir(parents=True, exist_ok=True)
        args.summary.write_text(json.dumps(doc, indent=1))
    out: dict = {}
    for kind in ("dfsm", "n4sid", "lstm"):
        if kind not in doc:
            out[kind] = {"skipped": lstm_note}
            continue
        e = doc[kind]
        row = {k: e.get(k) for k in KEYS}
        if "fit_failed" in e:
            row["fit_failed"] = e["fit_failed"]
        row["engine"] = ",".join(e.get("engines", []))
        if "open_loop" in e:
            ol = e["open_loop"]
            row["open_loop"] = {k: ol.get(k) for k in ("sim_ms_per_case", "sim_cpu_ms_per_case", "gen_speed_rms_rpm", "gen_power_rms_mw",
                                                       "twr_bs_my_rms_mnm", "ptfm_pitch_rms_deg", "del_rel_err",
                                                       "failed")}
        out[kind] = _rounded(row)
    dfsm = out.get("dfsm", {})
    wins = []
    for kind in ("n4sid", "lstm"):
        for k in JUDGED:
            a, b = out.get(kind, {}).get(k), dfsm.get(k)
            if a is not None and b is not None and a < b:
                wins.append(f"{kind} {k}")
        for k, a in out.get(kind, {}).get("open_loop", {}).items():
            b = dfsm.get("open_loop", {}).get(k)
            if a is not None and b is not None and a < b:
                wins.append(f"{kind} open_loop {k}")
    out["baseline_wins"] = wins
    out["validation_runs"] = len(valid)
    out["plot"] = result["plot"]
    out["load_average"] = [round(v, 2) for v in os.getloadavg()]
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
