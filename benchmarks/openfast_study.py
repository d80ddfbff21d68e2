"""Benchmark: the paper's controller study with the real OpenFAST as high fidelity.

OpenFAST v5 on the IEA-15-240-RWT UMaineSemi deck (``../shared/data/openfast-deck``, the
ROSCO library of the ``rosco`` wheel, ElastoDyn initial states near the operating point),
one turbulent load case: a TurbSim full field (IEC Kaimal NTM class B, 21 x 21 grid, shear
0.14; InflowWind WindType 3) at 14 m/s, ``--duration`` s of which the first ``--transient``
are dropped, JONSWAP waves given to SeaState as elevation (WaveMod 5). Two design variables,
``omega_pc`` and ``zeta_pc`` (``Fl_Kp`` and ``ptfm_freq`` at x_init); minimize the tower-base
DEL subject to overspeed <= 1.25.

1. The DFSM is fitted on the OpenFAST run at x_init (the run is also the HF evaluation of
   x_init), driven on the LF side by the same field's hub and rotor-averaged winds.
2. LF only (COBYQA on DFSM + FastRosco), MF (the trust region with the options of
   ``benchmarks.multifidelity``, HF budget ``--mf-max-hf``) and HF only (COBYQA on OpenFAST)
   from x_init; HF only runs
   in a second process at the same time (the two share the cache, so x_init runs once).
3. Every optimum is evaluated in HF.

HF results are cached on disk (``--cache``, one JSON file per content key): a rerun is cheap
(only points not yet run cost OpenFAST runs). Counts are per method (distinct HF points each
method asked for), whatever the cache held.

    python -m benchmarks.openfast_study [--duration 250] [--transient 50] [--max-evals 40] [--mf-max-hf 12]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
X_INIT = {"omega_pc": 0.18, "zeta_pc": 2.2, "Fl_Kp": -4.9, "ptfm_freq": 0.2}
DESIGN = ("omega_pc", "zeta_pc")


class DirectoryCache:
    """:class:`~dfsm_core.optimize.cache.EvaluationCache` in a folder: ``<key>.json`` per result
    (atomic writes; first write wins; shared by processes)."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def _p(self, key: str) -> Path:
        return self.root / f"{key}.json"

    def get(self, key: str):
        from dfsm_core.optimize.problem import EvalResult

        p = self._p(key)
        if not p.is_file():
            return None
        return EvalResult.from_dict(json.loads(p.read_text()))

    def put(self, key: str, result) -> bool:
        from dfsm_core.optimize.problem import EvalResult

        p = self._p(key)
        if p.exists():
            return False
        tmp = p.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(EvalResult.coerce(result).to_dict()))
        os.replace(tmp, p)
        return True

    def contains(self, key: str) -> bool:
        return self._p(key).is_file()


def _shared_bin() -> Path:
    env = os.environ.get("DFSM_SHARED_DATA")
    for base in ([Path(env) / ".." / "bin"] if env else []) + [ROOT.parent / "shared" / "bin"]:
        if (base / "openfast").is_file():
            return base.resolve()
    raise SystemExit("openfast_study: ../shared/bin/openfast not found (set DFSM_SHARED_DATA or --openfast)")


def _deck() -> Path:
    env = os.environ.get("DFSM_SHARED_DATA")
    base = Path(env) if env else ROOT.parent / "shared" / "data"
    p = base / "openfast-deck" / "IEA-15-240-RWT-UMaineSemi" / "IEA-15-240-RWT-UMaineSemi.fst"
    if not p.is_file():
        raise SystemExit(f"openfast_study: deck {p} not found")
    return p


def _setup(args):
    from dfsm_core import turbsim
    from dfsm_core.loadcases import LoadCase, LoadCaseSet
    from dfsm_core.optimize import controller_problem
    from dfsm_core.optimize.evaluators import ControllerEvaluator
    from dfsm_core.optimize.problem import Problem

    binp = Path(args.openfast).parent if args.openfast else _shared_bin()
    openfast = args.openfast or str(binp / "openfast")
    ts_exe = args.turbsim or str(binp / "turbsim")
    work = Path(args.work).resolve()
    store = turbsim.FieldStore(work / "turbsim", ts_exe)
    lc = LoadCase(mean_wind=args.wind, seed=args.seed, duration=args.duration, dt=0.05, transient=args.transient,
                  wind_field="turbsim", grid_points=args.grid)
    cases = LoadCaseSet((lc,), (1.0,))
    full = controller_problem()
    problem = Problem(variables=tuple(v for v in full.variables if v.name in DESIGN), objectives=full.objectives,
                      constraints=full.constraints, name="controller-2d")
    ev = ControllerEvaluator(cases, cache=DirectoryCache(work / "cache"), hf_backend="openfast",
                             hf_options={"deck": str(_deck()), "executable": openfast, "time_limit_s": 3600.0,
                                         "initial_conditions": "iea15"},
                             workdir=str(work / "runs"))
    (work / "runs").mkdir(parents=True, exist_ok=True)
    return problem, ev, store, lc


class _Counting:
    """Distinct HF points one method asked for (cache hits included) and the OpenFAST time."""

    def __init__(self, inner, label: str = "") -> None:
        self.inner = inner
        self.label = label
        self.hf_points: set[str] = set()
        self.lf_points: set[str] = set()
        self.t0 = time.perf_counter()

    def evaluate(self, points, fidelity):
        for p in points:
            (self.hf_points if fidelity == "high" else self.lf_points).add(json.dumps(
                {k: round(float(v), 12) for k, v in sorted(p.items())}))
        out = self.inner.evaluate(points, fidelity)
        if fidelity == "high" and self.label:  # progress on stderr: a stopped run shows what it did
            for p, r in zip(points, out):
                m = r.metrics or {}
                print(f"[{self.label} HF {len(self.hf_points)} @ {time.perf_counter() - self.t0:.0f} s] "
                      f"{ {k: round(float(v), 5) for k, v in p.items()} } "
                      f"DEL {m.get('del_t', float('nan')) / 1e3:.5g} kN m overspeed {m.get('overspeed_ratio', float('nan')):.3f}"
                      f"{' FAILED: ' + str(r.reason)[:120] if r.failed else ''}", file=sys.stderr, flush=True)
        return out

    def __getattr__(self, name):
        return getattr(self.inner, name)


def _x(r) -> dict:
    return {k: float(v) for k, v in dict(r.x).items()}


def _run_hf_only(args) -> dict:
    from dfsm_core import turbsim
    from dfsm_core.optimize import SingleFidelityOptions
    from dfsm_core.optimize.drivers import run_high

    problem, ev, store, lc = _setup(args)
    with turbsim.use_store(store):
        store.ensure(lc)
        cnt = _Counting(ev, "HF-only")
        t0 = time.perf_counter()
        res = run_high(problem, cnt, {k: X_INIT[k] for k in DESIGN},
                       options=SingleFidelityOptions(max_evals=args.max_evals))
        wall = time.perf_counter() - t0
    st = ev.stats()["high"]
    return {"x": _x(res), "n_hf": res.n_hf, "n_hf_points": len(cnt.hf_points), "message": res.message,
            "converged": bool(getattr(res, "converged", res.success)), "success": bool(res.success),
            "wall_s": wall, "simulated": st["simulated"], "sim_wall_s": st["wall_s"]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--wind", type=float, default=14.0)
    ap.add_argument("--seed", type=int, default=14001)
    ap.add_argument("--duration", type=float, default=250.0, help="run length incl. transient [s]")
    ap.add_argument("--transient", type=float, default=50.0)
    ap.add_argument("--grid", type=int, default=21, help="TurbSim grid points per side")
    ap.add_argument("--max-evals", type=int, default=40,
                    help="HF-only budget of distinct OpenFAST points (set above what COBYQA needs to converge)")
    ap.add_argument("--mf-max-hf", type=int, default=12)
    ap.add_argument("--lf-max-evals", type=int, default=80)
    ap.add_argument("--work", default=str(ROOT / ".dfsm" / "openfast_study"),
                    help="cache, TurbSim fields and run folders")
    ap.add_argument("--openfast", default=None)
    ap.add_argument("--turbsim", default=None)
    ap.add_argument("--part", choices=("all", "hf"), default="all", help=argparse.SUPPRESS)
    ap.add_argument("--serial", action="store_true", help="run HF only after MF in this process")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    if args.part == "hf":
        out = _run_hf_only(args)
        print(json.dumps(out))
        return out

    import dataclasses

    from benchmarks.multifidelity import MF_OPTIONS, SOLVER_ROUNDS
    from dfsm_core import turbsim
    from dfsm_core.optimize import InMemoryCache, SingleFidelityOptions
    from dfsm_core.optimize.drivers import run_low, run_multifidelity
    from dfsm_core.optimize.subproblem import solve_subproblem_batched
    from dfsm_core.studies import fit_dfsm_at

    t_start = time.perf_counter()
    problem, ev, store, lc = _setup(args)
    x0 = {k: X_INIT[k] for k in DESIGN}
    with turbsim.use_store(store):
        t0 = time.perf_counter()
        fresh = not store.path(lc).is_file()
        store.ensure(lc)
        ts_s = time.perf_counter() - t0
        print(f"TurbSim field {store.path(lc).name[:16]}... ({args.grid}x{args.grid}, {args.duration:g} s): "
              f"{'made in' if fresh else 'cached,'} {ts_s:.1f} s")
        child = None

        def start_hf_only():
            if args.serial:
                return None
            cmd = [sys.executable, "-m", "benchmarks.openfast_study", "--part", "hf"] + [
                a for a in (argv if argv is not None else sys.argv[1:]) if a != "--serial"]
            return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)

        if ev.cache.contains(ev.key(X_INIT)):  # HF only in a second process once x_init is in the shared cache
            child = start_hf_only()
        # --- DFSM from the OpenFAST run at x_init (also the HF evaluation of x_init)
        t0 = time.perf_counter()
        model_file = Path(args.work) / f"dfsm_x_init_{ev.key(X_INIT)[:16]}.dfsm.npz"
        if model_file.is_file() and ev.cache.contains(ev.key(X_INIT)):  # a rerun: the fit of the cached run
            from dfsm_core.dfsm import DFSM

            model = DFSM.load(model_file)
            info = {"hf_runs": 0, "hf_s": 0.0, "fit_s": 0.0, "result": ev.evaluate([X_INIT], "high")[0]}
        else:
            model, info = fit_dfsm_at(ev, X_INIT, fit={"margin": 0.01})
            model.save(model_file)
        build_s = time.perf_counter() - t0
        if child is None:
            child = start_hf_only()
        mf_ev = ev.replace(model=model, keep_counts=True)
        init = info["result"].metrics
        lf_init = mf_ev.evaluate([X_INIT], "low")[0].metrics
        print(f"DFSM: {info['hf_runs']} OpenFAST run(s) {info['hf_s']:.0f} s, fit {info['fit_s']:.1f} s; at x_init "
              f"LF/HF DEL {lf_init['del_t'] / init['del_t']:.3f}, overspeed LF {lf_init['overspeed_ratio']:.3f} "
              f"HF {init['overspeed_ratio']:.3f}")

        # --- LF only
        lf_ev = _Counting(mf_ev.replace(cache=InMemoryCache()))
        t0 = time.perf_counter()
        res_lf = run_low(problem, lf_ev, x0, options=SingleFidelityOptions(max_evals=args.lf_max_evals))
        lf_s = time.perf_counter() - t0
        print(f"LF only: {res_lf.n_lf} LF calls in {lf_s:.0f} s; {res_lf.message}")

        # --- MF
        mf = _Counting(mf_ev, "MF")
        mf.hf_points.add(json.dumps({k: round(float(v), 12) for k, v in sorted(X_INIT.items())}))
        t0 = time.perf_counter()
        res_mf = run_multifidelity(problem, mf, x0, options=dataclasses.replace(MF_OPTIONS, max_hf=args.mf_max_hf),
                                   solver=lambda s, f: solve_subproblem_batched(s, f, rounds=SOLVER_ROUNDS))
        mf_s = time.perf_counter() - t0
        print(f"MF: {res_mf.n_lf} LF + {res_mf.n_hf} HF calls in {mf_s:.0f} s; {res_mf.message}")

        # --- HF only (second process, or here)
        if child is not None:
            out, _ = child.communicate()
            if child.returncode != 0:
                raise SystemExit(f"openfast_study: the HF-only process failed (exit {child.returncode})")
            hf = json.loads(out.strip().splitlines()[-1])
        else:
            hf = _run_hf_only(args)
        print(f"HF only: {hf['n_hf']} HF calls in {hf['wall_s']:.0f} s; {hf['message']}")

        # --- HF at every optimum
        at = {name: mf_ev.evaluate([{**X_INIT, **x}], "high")[0].metrics
              for name, x in (("lf", _x(res_lf)), ("mf", _x(res_mf)), ("hf", hf["x"]))}
    d_hf = at["hf"]["del_t"]
    rel_mf = at["mf"]["del_t"] / d_hf - 1
    print()
    print(f"x_init = {x0}: DEL_HF {init['del_t'] / 1e3:.5g} kN m, overspeed {init['overspeed_ratio']:.3f}")
    for name, nl, nh, x, m in (("Low-fidelity", res_lf.n_lf, "--", _x(res_lf), at["lf"]),
                               ("Multi-fidelity", res_mf.n_lf, res_mf.n_hf, _x(res_mf), at["mf"]),
                               ("High-fidelity", "--", hf["n_hf"], hf["x"], at["hf"])):
        print(f"{name:<15} LF {nl!s:>5} HF {nh!s:>4}  omega_pc {x['omega_pc']:.4f} zeta_pc {x['zeta_pc']:.4f}  "
              f"DEL_HF {m['del_t'] / 1e3:.5g} kN m  overspeed {m['overspeed_ratio']:.3f}  "
              f"vs HF opt {100 * (m['del_t'] / d_hf - 1):+.2f} %")
    st = ev.stats()["high"]
    n_runs = int(st["simulated"]) + int(hf.get("simulated", 0))
    run_wall = float(st["wall_s"]) + float(hf.get("sim_wall_s", 0.0))
    s_per_sim_s = run_wall / (n_runs * args.duration) if n_runs else float("nan")
    mf_conv = getattr(res_mf, "converged", None)
    if mf_conv is None:
        mf_conv = bool(res_mf.success) and "budget" not in (res_mf.message or "").lower()
    load = os.getloadavg()
    result = {
        "hf_calls_mf": int(res_mf.n_hf), "hf_calls_hf": int(hf["n_hf"]), "lf_calls_mf": int(res_mf.n_lf),
        "lf_calls_lf": int(res_lf.n_lf),
        "del_hf_at_init": init["del_t"], "del_hf_at_lf_opt": at["lf"]["del_t"],
        "del_hf_at_mf_opt": at["mf"]["del_t"], "del_hf_at_hf_opt": d_hf,
        "rel_gap_mf": rel_mf, "rel_gap_lf": at["lf"]["del_t"] / d_hf - 1,
        "mf_converged": bool(mf_conv), "mf_message": res_mf.message,
        "hf_converged": bool(hf["converged"]), "hf_message": hf["message"],
        "overspeed_hf_at_mf_opt": at["mf"]["overspeed_ratio"], "overspeed_hf_at_hf_opt": at["hf"]["overspeed_ratio"],
        "x_init": x0, "x_lf": _x(res_lf), "x_mf": _x(res_mf), "x_hf": hf["x"],
        "lf_hf_del_ratio_at_init": lf_init["del_t"] / init["del_t"],
        "openfast_s_per_sim_s": s_per_sim_s, "openfast_runs_this_invocation": n_runs,
        "turbsim_s": round(ts_s, 1), "dfsm_build_s": round(build_s, 1), "lf_s": round(lf_s, 1),
        "mf_s": round(mf_s, 1), "hf_s": round(hf["wall_s"], 1),
        "load_case": lc.to_dict(), "loadavg": [round(x, 2) for x in load],
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    sys.stdout.flush()
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
