"""Benchmark: does refitting the DFSM on the HF runs a study pays for help the optimizer?

Runs the multi-fidelity controller study of ``examples/controller_mf.yaml`` (reference plant,
12/14/16 m/s, 300 s) twice in process (:func:`dfsm_core.studies.run_study`), with
``dfsm.build.refit_from_hf`` off and on (both with the default training design), and
prints per run the HF calls (the optimizer's and the training's), the HF objective at the
optimum, the refits and whether the run converged. Last line: one JSON object.

    python -m benchmarks.refit [--max-hf 20]
"""
from __future__ import annotations

import argparse
import copy
import json
import time
import warnings
from pathlib import Path

import yaml

from dfsm_core.optimize import InMemoryCache
from dfsm_core.studies import StudySpec, run_study

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "controller_mf.yaml"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-hf", type=int, default=20, help="HF budget of the optimizer")
    args = ap.parse_args(argv)
    base = yaml.safe_load(EXAMPLE.read_text())
    base["optimizer"]["max_hf"] = args.max_hf
    out: dict = {"max_hf": args.max_hf}
    for label, refit in (("refit_off", False), ("refit_on", True)):
        d = copy.deepcopy(base)
        d["dfsm"]["build"]["refit_from_hf"] = refit
        spec = StudySpec.from_dict(d, base_dir=EXAMPLE.parent)
        events = []
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = run_study(spec, progress=lambda ev, info: events.append((ev, info)), cache=InMemoryCache())
        wall = time.perf_counter() - t0
        stats = [i for e, i in events if e == "done"][0]["stats"]
        r = {"objective_hf": float(res.objective), "n_hf": int(res.n_hf), "n_lf": int(res.n_lf),
             "hf_simulated": int(stats["high"]["simulated"]), "refits": sum(e == "dfsm_refit" for e, _ in events),
             "converged": bool(getattr(res, "converged", False)), "feasible": bool(res.feasible),
             "message": res.message, "x": res.x, "wall_s": round(wall, 1)}
        print(f"{label}: DEL_t {r['objective_hf']:.4g} (HF), {r['n_hf']} optimizer HF calls, "
              f"{r['hf_simulated']} HF simulated in all, {r['refits']} refits, converged {r['converged']}, "
              f"{wall:.0f} s", flush=True)
        out[label] = r
    off, on = out["refit_off"], out["refit_on"]
    out["objective_change"] = on["objective_hf"] / off["objective_hf"] - 1
    out["hf_change"] = on["hf_simulated"] - off["hf_simulated"]
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
