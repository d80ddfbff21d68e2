"""The paper's accuracy-versus-cost comparison of surrogates (DFSM, n4sid, LSTM).

Each model is fitted on the same training runs; every validation run is then replayed
with each model as the plant, by the run's recorded wind and waves:

- **closed loop**: with a controller (the real ROSCO in the paper's test), from the run's
  initial operating point, comparing blade pitch, generator speed, power, tower-base moment
  and platform pitch with the recorded run after the transient, and the tower-base DEL;
- **open loop**: with the recorded generator torque and pitch (a replay controller).

Per model: construction (fit) time, simulation time per case scaled to a 700 s case (the
paper's case length), both wall-clock and CPU time of this process (less sensitive to a
loaded machine), MSE/RMS per signal, DEL error, failed runs (with reasons).
Simulation uses the engine's loops: the DFSM with ROSCO runs in the compiled loop, the
baselines in the generic loop (one Python call of plant and controller per step).
"""
from __future__ import annotations

import time as _time
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from .._validation import DFSMError
from ..control.replay import ReplayController
from ..derivatives import free_rotor_wind
from ..timeseries import TimeSeries
from ..validate import COMPARED, ValidationReport, compare_runs
from ._common import file_format

__all__ = ["MODELS", "fit_model", "load_model", "replay", "compare_models", "plot_comparison", "CASE_SECONDS"]

#: Model kinds :func:`compare_models` knows.
MODELS = ("dfsm", "n4sid", "lstm")
#: Simulation times are reported per case of this length [s] (the paper's 700 s cases).
CASE_SECONDS = 700.0


def fit_model(kind: str, runs: Sequence[TimeSeries], options: Mapping | None = None):
    """Fit a model of ``kind`` on ``runs``.

    ``options``: for ``dfsm`` the :class:`~dfsm_core.identify.FitSpec` fields; for the
    baselines ``{"spec": BaselineSpec fields, "options": N4SIDOptions / LSTMOptions fields}``.
    """
    options = dict(options or {})
    if kind == "dfsm":
        from ..identify import FitSpec, fit_dfsm

        return fit_dfsm(runs, FitSpec.from_dict(options))
    from ._common import BaselineSpec

    unknown = set(options) - {"spec", "options"}
    if unknown:
        raise DFSMError(f"{kind} options: unknown key(s) {sorted(unknown)}; expected 'spec' and 'options'")
    try:
        if kind == "n4sid":
            from .n4sid import N4SIDOptions, fit_n4sid

            return fit_n4sid(runs, BaselineSpec(**options.get("spec", {})), N4SIDOptions(**options.get("options", {})))
        if kind == "lstm":
            from .lstm import LSTMOptions, fit_lstm

            spec = {"dt": 0.5, **options.get("spec", {})}
            return fit_lstm(runs, BaselineSpec(**spec), LSTMOptions(**options.get("options", {})))
    except TypeError as exc:
        raise DFSMError(f"{kind} options: {exc}") from None
    raise DFSMError(f"unknown model kind {kind!r}; known: {', '.join(MODELS)}")


def load_model(path: str | Path):
    """Load a DFSM, n4sid or LSTM model file (by its format tag)."""
    fmt = file_format(path)
    if fmt == "dfsm-lpv/1":
        from ..dfsm import DFSM

        return DFSM.load(path)
    if fmt == "n4sid-ss/1":
        from .n4sid import N4SIDModel

        return N4SIDModel.load(path)
    if fmt == "lstm-rnn/1":
        from .lstm import LSTMModel

        return LSTMModel.load(path)
    raise DFSMError(f"{path}: not a DFSM, n4sid or LSTM model file (format {fmt!r})")


def model_kind(model) -> str:
    return getattr(model, "kind", "dfsm")


def _plant_and_init(model, batch: list[TimeSeries], step: float):
    """The plant for ``model`` and its ``reset`` arguments for this batch of runs."""
    if model_kind(model) == "dfsm":
        from ..simulate import DFSMPlant, recorded_state

        w_in = model.structure.inputs[0]
        plant = DFSMPlant(model)
        n_tau = max(1, int(round(model.schedule_tau / step)))
        env_wind = [free_rotor_wind(r) if w_in == "wind_rotor_free" else r[w_in] for r in batch]
        init = {"x0": np.array([recorded_state(model, r) for r in batch]),
                "schedule": np.array([float(np.mean(w[:n_tau])) for w in env_wind])}
    else:
        plant = model.plant()
        w_in = model.spec.inputs[0]
        env_wind = [free_rotor_wind(r) if w_in == "wind_rotor_free" else r[w_in] for r in batch]
        # a per-bin LTI model is the model of a load case's mean wind (the paper tests each at
        # the wind it was identified at): the bin nearest the run's mean wind, held throughout
        init = {"y_init": np.array([[r[n][0] for n in model.spec.outputs] for r in batch]),
                "schedule": np.array([float(np.mean(w)) for w in env_wind])}
    init["gen_torque"] = np.array([r["gen_torque"][0] for r in batch])
    init["pitch"] = np.array([r["pitch"][0] for r in batch])
    env = {"wind": np.array([r["wind"] for r in batch]), "wave": np.array([r["wave"] for r in batch]),
           w_in: np.array(env_wind)}
    return plant, init, env


def replay(model, runs: Sequence[TimeSeries], make_controller: Callable | Sequence[Callable] | None = None, *,
           t_start: float = 100.0, dt: float | None = None) -> ValidationReport:
    """Replay ``runs`` with ``model`` as the plant and compare (see the module docstring).

    Parameters
    ----------
    model : DFSM, N4SIDModel or LSTMModel
    runs : sequence of TimeSeries
        Recorded runs with ``wind``, ``wave``, ``gen_torque``, ``pitch`` and the compared signals.
    make_controller : callable, sequence of callables, or None
        ``make_controller(dt, n)`` -> a controller for ``n`` simulations (closed loop), or one
        such factory per run (runs with different controllers), or ``None``: open loop with
        the recorded commands.
    """
    from ..simulate import simulate

    refs = [ts if dt is None or abs(ts.dt - dt) < 1e-12 else ts.resample(dt) for ts in runs]
    factories = (list(make_controller) if isinstance(make_controller, (list, tuple))
                 else [make_controller] * len(refs))
    if len(factories) != len(refs):
        raise DFSMError(f"{len(factories)} controllers for {len(refs)} runs")
    groups: dict[tuple, list[int]] = {}
    for i, ref in enumerate(refs):
        groups.setdefault((ref.n_t, round(ref.dt, 12), id(factories[i])), []).append(i)
    entries: dict[int, dict] = {}
    results: dict[int, object] = {}
    for (n_t, step, _), idx in groups.items():
        batch = [refs[i] for i in idx]
        factory = factories[idx[0]]
        try:
            plant, init, env = _plant_and_init(model, batch, step)
            ctrl = (ReplayController(np.array([r["gen_torque"] for r in batch]), np.array([r["pitch"] for r in batch]),
                                     step) if factory is None else factory(step, len(batch)))
        except (DFSMError, ValueError) as exc:
            for i in idx:
                entries[i] = {"source": runs[i].source, "failed": True, "reason": f"setup: {exc}", "sim_ms": None}
            continue
        try:
            cpu0 = _time.process_time()
            res = simulate(plant, ctrl, env, step, init=init)
            cpu_ms = (_time.process_time() - cpu0) * 1e3 / len(idx)
        except (DFSMError, ValueError, FloatingPointError) as exc:  # e.g. non-finite measurements
            for i in idx:
                entries[i] = {"source": runs[i].source, "failed": True, "reason": f"simulation: {exc}", "sim_ms": None}
            continue
        finally:
            close = getattr(ctrl, "close", None)
            if close:
                close()
        per_case_ms = res.wall_s * 1e3 / len(idx)
        for j, i in enumerate(idx):
            ref = refs[i]
            scale = CASE_SECONDS / max(ref.duration, 1e-9)
            entry = {"source": runs[i].source, "failed": bool(res.failed[j]), "reason": res.reasons[j],
                     "sim_ms": per_case_ms, "sim_ms_per_case": per_case_ms * scale,
                     "sim_cpu_ms_per_case": cpu_ms * scale, "engine": res.engine}
            if not res.failed[j]:
                sim_ts = TimeSeries(ref.time, {k: v[j] for k, v in res.outputs.items()}, f"{model_kind(model)}:{ref.source}")
                entry.update(compare_runs(sim_ts, ref, t_start=t_start))
            entries[i] = entry
            results[i] = {k: v[j] for k, v in res.outputs.items()}
    rep = ValidationReport()
    for i, ref in enumerate(refs):
        rep.runs.append(entries[i])
        rep.references.append(ref)
    rep.series = results  # per run index: simulated signals (for plots)
    return rep


def _summary(rep: ValidationReport) -> dict:
    s = rep.summary()
    ms = [r["sim_ms_per_case"] for r in rep.runs if r.get("sim_ms_per_case") is not None]
    cpu = [r["sim_cpu_ms_per_case"] for r in rep.runs if r.get("sim_cpu_ms_per_case") is not None]
    out = {
        "cases": s["runs"], "failed": s["failed_cases"],
        "failed_runs": [{"source": r["source"], "reason": r["reason"]} for r in rep.runs if r["failed"]],
        "sim_ms_per_case": float(np.mean(ms)) if ms else None,
        "sim_cpu_ms_per_case": float(np.mean(cpu)) if cpu else None,
        "engines": sorted({r["engine"] for r in rep.runs if r.get("engine")}),
    }
    for name, (_, unit) in COMPARED.items():
        if f"{name}_mse" in s:
            out[f"{name}_mse"] = s[f"{name}_mse"]
            out[f"{name}_rms_{unit.lower().replace('-', '')}"] = s[f"{name}_rms"]
            out[f"{name}_std_ratio"] = s[f"{name}_std_ratio"]
    if "del_rel_err" in s:
        out["del_rel_err"] = s["del_rel_err"]
    # the names the benchmark's JSON uses
    out["pitch_rms_deg"] = s.get("pitch_rms")
    out["gen_speed_rms_rpm"] = s.get("gen_speed_rms")
    out["del_rel_err"] = s.get("del_rel_err")
    return out


def compare_models(train: Sequence[TimeSeries], valid: Sequence[TimeSeries],
                   make_controller: Callable | Sequence[Callable], *, models: Sequence[str] = MODELS,
                   options: Mapping[str, Mapping] | None = None, fitted: Mapping[str, object] | None = None,
                   open_loop: bool = True, t_start: float = 100.0,
                   progress: Callable[[str, str], None] | None = None) -> dict:
    """Fit each model on ``train``, replay ``valid`` closed loop (and open loop) and compare.

    Parameters
    ----------
    train, valid : sequences of TimeSeries
    make_controller : callable or one per validation run
        ``make_controller(dt, n)`` -> controller (e.g. the real ROSCO).
    models : sequence of str
        Among :data:`MODELS`.
    options : mapping, optional
        Per model kind, the options of :func:`fit_model`.
    fitted : mapping, optional
        Already fitted models by kind (not refitted; their ``fit_s`` is the construction
        time in their report when it has one).
    open_loop : bool
        Also replay open loop with the recorded commands.

    Returns
    -------
    dict
        Per model: ``fit_s``, ``sim_ms_per_case`` (closed loop, per 700 s case),
        ``pitch_rms_deg``, ``gen_speed_rms_rpm``, per-signal MSE/RMS, ``del_rel_err``,
        ``failed`` (runs), ``failed_runs`` (with reasons), ``open_loop`` (the same metrics),
        ``runs`` (per run), or ``{"fit_failed": reason, "failed": n_valid}`` when the fit failed.
        ``_models`` holds the fitted objects (not JSON).
    """
    bad = [m for m in models if m not in MODELS]
    if bad:
        raise DFSMError(f"unknown model(s) {bad}; known: {', '.join(MODELS)}")
    options = dict(options or {})
    fitted = dict(fitted or {})
    result: dict = {"_models": {}}
    for kind in models:
        if progress:
            progress(kind, "fit")
        fit_cpu_s = None
        if kind in fitted:
            model = fitted[kind]
            fit_s = float(getattr(model, "report", {}).get("construction_s", float("nan")))
        else:
            t0, c0 = _time.perf_counter(), _time.process_time()
            try:
                model = fit_model(kind, train, options.get(kind))
            except (DFSMError, ValueError, np.linalg.LinAlgError) as exc:
                result[kind] = {"fit_failed": str(exc), "failed": len(valid), "cases": len(valid),
                                "fit_s": _time.perf_counter() - t0}
                continue
            fit_s, fit_cpu_s = _time.perf_counter() - t0, _time.process_time() - c0
        result["_models"][kind] = model
        if progress:
            progress(kind, "closed loop")
        if valid:  # untimed warm-up (compiled loops load or compile on their first call)
            first = make_controller[0] if isinstance(make_controller, (list, tuple)) else make_controller
            try:
                replay(model, [valid[0].trim(valid[0].time[0], valid[0].time[0] + 2.0)], first, t_start=0.0)
            except (DFSMError, ValueError):
                pass
        closed = replay(model, valid, make_controller, t_start=t_start)
        entry = {"fit_s": fit_s, "fit_cpu_s": fit_cpu_s, **_summary(closed), "runs": closed.runs}
        if open_loop:
            if progress:
                progress(kind, "open loop")
            ol = replay(model, valid, None, t_start=t_start)
            entry["open_loop"] = {**_summary(ol), "runs": ol.runs}
        result[kind] = entry
        result.setdefault("_reports", {})[kind] = closed
    return result


def json_ready(result: dict) -> dict:
    """``result`` without the in-memory objects (fitted models, reports)."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


def plot_comparison(result: dict, path: str | Path, signal: str = "pitch") -> Path:
    """The paper's error-versus-time figure: per model, the closed-loop MSE of ``signal`` of
    each validation run against the simulation time per 700 s case (log axes), the models'
    means marked, fit time in the legend; a second panel for generator speed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    panels = [signal, "gen_speed"] if signal != "gen_speed" else [signal]
    fig, axes = plt.subplots(1, len(panels), figsize=(6.2 * len(panels), 4.6), squeeze=False)
    for ax, name in zip(axes[0], panels):
        unit = COMPARED[name][1]
        for c, kind in enumerate(k for k in MODELS if k in result):
            e = result[kind]
            if "runs" not in e:
                ax.plot([], [], "x", color=f"C{c}", label=f"{kind}: fit failed")
                continue
            pts = [(r["sim_ms_per_case"] / 1e3, r["signals"][name]["mse"]) for r in e["runs"]
                   if not r["failed"] and name in r.get("signals", {})]
            n_fail = e["failed"]
            lab = f"{kind} (fit {e['fit_s']:.1f} s" + (f", {n_fail} failed)" if n_fail else ")")
            if pts:
                x, y = zip(*pts)
                ax.scatter(x, y, s=22, color=f"C{c}", alpha=0.6, label=lab)
                ax.scatter([np.mean(x)], [np.mean(y)], s=120, marker="D", color=f"C{c}", edgecolor="k")
            else:
                ax.plot([], [], "x", color=f"C{c}", label=lab + ": all failed")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"simulation time per {CASE_SECONDS:g} s case [s]")
        ax.set_ylabel(f"closed-loop MSE of {name} [{unit}²]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("surrogates vs high fidelity: error vs simulation time (diamonds: means)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def table_rows(result: dict) -> list[list[str]]:
    """Rows of the comparison table (model, fit, sim time, RMS per signal, DEL error, failed)."""
    rows = []
    for kind in (k for k in MODELS if k in result):
        e = result[kind]
        if "fit_failed" in e:
            rows.append([kind, "failed", "", "", "", "", "", "", f"fit: {e['fit_failed']}"])
            continue
        f = lambda v, fmt: "-" if v is None else format(v, fmt)  # noqa: E731
        ol = e.get("open_loop", {})
        rows.append([kind, f(e["fit_s"], ".2f"), f(None if e["sim_ms_per_case"] is None else e["sim_ms_per_case"] / 1e3, ".2f"),
                     f(e.get("pitch_rms_deg"), ".3f"), f(e.get("gen_speed_rms_rpm"), ".3f"),
                     f(e.get("gen_power_rms_mw"), ".3f"), f(e.get("twr_bs_my_rms_mnm"), ".2f"),
                     f(e.get("del_rel_err"), ".1%"),
                     f"{e['failed']}/{e['cases']}" + (f" (open loop: {ol.get('failed')}/{ol.get('cases')}, "
                                                     f"gen speed rms {f(ol.get('gen_speed_rms_rpm'), '.3f')} rpm)"
                                                     if ol else "")])
    return rows


TABLE_COLUMNS = ("model", "fit [s]", f"sim [s/{CASE_SECONDS:g} s]", "pitch rms [deg]", "gen speed rms [rpm]",
                 "power rms [MW]", "tower-base My rms [MN-m]", "DEL err", "failed (closed loop)")
