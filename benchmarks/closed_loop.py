"""Benchmark: cost of one 700 s closed-loop load case at dt = 0.01 s (the paper's validation length).

Three loops in one run, all on a 14 m/s IEC Kaimal (class B) wind with JONSWAP waves:

- the DFSM + the vectorized ROSCO-compatible controller (FastRosco), batched over ``--batch``
  cases (different seeds): milliseconds per case = wall time / batch;
- the DFSM + the real compiled ROSCO, one case;
- the reference plant + the real compiled ROSCO, one case.

The DFSM is fitted on the real OpenFAST runs of ``shared/data/openfast`` (default FitSpec).
The DFSM loops run in the engine's compiled loops (numba, :mod:`dfsm_core._kernels`); they
are compiled (or loaded from numba's on-disk cache) in a warm-up on a short case before
anything is timed, and that warm-up is reported on its own (``jit_warmup_s``). Each timed
figure includes building the :class:`~dfsm_core.simulate.DFSMPlant` (discretization) and
allocating the recorded outputs. The machine is shared, so the two DFSM figures are the
best of ``--repeat`` runs (every run is listed, ``*_runs``; the first one also pays the
process's first touch of the output memory, 573 MB at the defaults), and the load average
is reported. ``dfsm_fast_loop_ms_per_case``: the compiled loop alone.
Last line: one JSON object.

    python -m benchmarks.closed_loop [--batch 256] [--duration 700] [--repeat 3]
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from benchmarks._common import quiet_fortran, shared_data
from dfsm_core import _kernels as K
from dfsm_core.control.fast import FastRosco
from dfsm_core.control.rosco import RoscoController
from dfsm_core.identify import FitSpec, fit_dfsm
from dfsm_core.io import read_run
from dfsm_core.loadcases import LoadCase, rotor_averaged_wind
from dfsm_core.plants.reference import ReferencePlant
from dfsm_core.simulate import DFSMPlant, simulate

RECORD = ("gen_speed", "pitch", "gen_torque", "twr_bs_my")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--duration", type=float, default=700.0)
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each DFSM loop (the best is reported)")
    args = ap.parse_args(argv)
    load_start = os.getloadavg()
    d = shared_data() / "openfast"
    discon = d / "DISCON.IN"
    model = fit_dfsm([read_run(d / f) for f in ("U12_S12001.outb", "U14_S14001.outb", "U16_S16001.outb")], FitSpec())

    cases = [LoadCase(14.0, seed=s, duration=args.duration, dt=args.dt) for s in range(1, args.batch + 1)]
    gen = [c.generate() for c in cases]
    wind = np.array([g[1] for g in gen])
    wave = np.array([g[2] for g in gen])
    env = {"wind": wind, "wave": wave, "wind_rotor_free": rotor_averaged_wind(wind, args.dt)}
    n_t = wind.shape[1]
    print(f"{args.batch} load cases of {args.duration:g} s at dt={args.dt:g} s ({n_t} steps each)")

    # 0. warm-up: compile the kernels (or load them from the cache) on 1 s of the first cases
    t0 = time.perf_counter()
    short = {k: v[:2, :int(round(1.0 / args.dt)) + 1] for k, v in env.items()}
    warm = DFSMPlant(model)
    simulate(warm, FastRosco(discon, args.dt, 2), short, args.dt, record=RECORD)
    with quiet_fortran():
        ctrl = RoscoController(discon, args.dt, n=1)
        simulate(warm, ctrl, {k: v[:1] for k, v in short.items()}, args.dt, record=RECORD)
        ctrl.close()
    warm_s = time.perf_counter() - t0
    kernels = (K.rosco_step, K.run_dfsm_fast, K.run_dfsm_discon, K.dfsm_advance, K.dfsm_outputs)
    compiled = sum(len(k.stats.cache_misses) for k in kernels)
    print(f"warm-up: {warm_s:.1f} s ({'compiled' if compiled else 'loaded from numba cache'}: the compiled loops), "
          "not timed below")

    # 1. DFSM + FastRosco, batched
    fast_runs, loop_runs = [], []
    for _ in range(max(1, args.repeat)):
        ctrl = FastRosco(discon, args.dt, args.batch)
        t0 = time.perf_counter()
        res = simulate(DFSMPlant(model), ctrl, env, args.dt, record=RECORD)
        fast_runs.append((time.perf_counter() - t0) / args.batch * 1e3)
        loop_runs.append(res.wall_s / args.batch * 1e3)
        if _ < args.repeat - 1:
            del res  # free the outputs before the next run
    fast_ms = min(fast_runs)
    print(f"DFSM + FastRosco ({res.engine} loop): {fast_ms:.1f} ms per case, best of "
          f"{', '.join(f'{v:.1f}' for v in fast_runs)} ms ({args.batch} cases per run; the loop alone "
          f"{min(loop_runs):.1f} ms); failed {int(res.failed.sum())}")

    one = {k: v[:1] for k, v in env.items()}
    # 2. DFSM + real ROSCO, one case
    rosco_runs = []
    with quiet_fortran():
        for _ in range(max(1, args.repeat)):
            ctrl = RoscoController(discon, args.dt, n=1)
            t0 = time.perf_counter()
            res_r = simulate(DFSMPlant(model), ctrl, one, args.dt, record=RECORD)
            rosco_runs.append((time.perf_counter() - t0) * 1e3)
            ctrl.close()
    rosco_s = min(rosco_runs) / 1e3
    print(f"DFSM + real ROSCO ({res_r.engine} loop): {rosco_s * 1e3:.0f} ms per case, best of "
          f"{', '.join(f'{v:.0f}' for v in rosco_runs)} ms")
    # same case, same plant: the two controllers in closed loop
    dp = np.sqrt(np.mean((res.outputs["pitch"][0] - res_r.outputs["pitch"][0]) ** 2)) * 180 / np.pi

    # 3. reference plant + real ROSCO, one case
    with quiet_fortran():
        ctrl = RoscoController(discon, args.dt, n=1)
        t0 = time.perf_counter()
        res_ref = simulate(ReferencePlant(), ctrl, {"wind": wind[:1], "wave": wave[:1]}, args.dt, record=RECORD)
        ref_s = time.perf_counter() - t0
        ctrl.close()
    print(f"reference plant + real ROSCO ({res_ref.engine} loop): {ref_s * 1e3:.0f} ms per case")
    result = {
        "dfsm_fast_ms_per_case": round(fast_ms, 2),
        "dfsm_rosco_ms_per_case": round(rosco_s * 1e3, 1),
        "reference_ms_per_case": round(ref_s * 1e3, 1),
        "reference_over_dfsm_fast": round(ref_s * 1e3 / fast_ms, 1),
        "batch": args.batch,
        "duration_s": args.duration,
        "dt_s": args.dt,
        "fast_vs_rosco_pitch_rms_deg": float(dp),
        "jit_warmup_s": round(warm_s, 2),
        "jit_compiled": bool(compiled),
        "dfsm_fast_loop_ms_per_case": round(min(loop_runs), 2),
        "dfsm_fast_ms_per_case_runs": [round(v, 2) for v in fast_runs],
        "dfsm_rosco_ms_per_case_runs": [round(v, 1) for v in rosco_runs],
        "load_average_start_end": [round(load_start[0], 2), round(os.getloadavg()[0], 2)],
        "engines": {"dfsm_fast": res.engine, "dfsm_rosco": res_r.engine, "reference": res_ref.engine},
        "failed_cases": int(res.failed.sum() + res_r.failed.sum() + res_ref.failed.sum()),
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
