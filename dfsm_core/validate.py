"""Closed-loop validation of a DFSM against high-fidelity runs (paper: "Closed-Loop
Simulation Validation Results").

Each high-fidelity run is replayed: the DFSM is driven in closed loop with the controller
by the run's recorded wind and waves, started at the run's initial operating point, and
its response is compared with the recorded one after the transient: mean squared error of
blade pitch, generator speed, power and tower-base moment, errors of mean and range, std
ratios, tower-base DEL error, and PSD peaks.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .derivatives import free_rotor_wind
from .metrics import damage_equivalent_load, psd, psd_peaks
from .simulate import RESET_STARTS, DFSMPlant, SimResult, recorded_state, simulate
from .timeseries import TimeSeries

__all__ = ["COMPARED", "compare_runs", "validate_dfsm", "ValidationReport", "plot_validation"]

#: Signals compared, with the factor to report units (deg, rpm, MW, MN·m, deg).
COMPARED = {
    "pitch": (180 / np.pi, "deg"),
    "gen_speed": (30 / np.pi, "rpm"),
    "gen_power": (1e-6, "MW"),
    "twr_bs_my": (1e-6, "MN-m"),
    "ptfm_pitch": (180 / np.pi, "deg"),
}


#: Frequency band [Hz] of the tower-base moment's spectral peak reported by :func:`compare_runs`.
TOWER_BAND_HZ = (0.25, 0.8)


def compare_runs(sim: TimeSeries, ref: TimeSeries, *, t_start: float = 100.0, m: float = 4.0) -> dict:
    """Compare a simulated run with a reference run on their common signals.

    Returns a dict with, per signal of :data:`COMPARED` present in both: ``mse``, ``rms``
    (reporting units), ``mean_err`` and ``range_err`` (fractions of the reference),
    ``std_ratio`` (sim/ref), ``psd_peaks_hz`` of both; and ``del_rel_err`` of the
    tower-base moment (Wöhler exponent ``m``), and ``tower_peak_hz_sim``/``_ref`` with
    ``tower_peak_rel_err``: the largest peak of its PSD in :data:`TOWER_BAND_HZ`.
    """
    a, b = sim.trim(t_start), ref.trim(t_start)
    n = min(a.n_t, b.n_t)
    out: dict = {"signals": {}}
    dt = b.dt
    for name, (scale, unit) in COMPARED.items():
        if name not in a or name not in b:
            continue
        x, y = a[name][:n] * scale, b[name][:n] * scale
        err = x - y
        ref_mean = float(np.mean(y))
        ref_range = float(np.ptp(y))
        fs, ps = psd(x, dt)
        fr, pr = psd(y, dt)
        out["signals"][name] = {
            "unit": unit,
            "mse": float(np.mean(err**2)),
            "rms": float(np.sqrt(np.mean(err**2))),
            "mean_sim": float(np.mean(x)), "mean_ref": ref_mean,
            "mean_err": float((np.mean(x) - ref_mean) / ref_mean) if ref_mean else float("nan"),
            "range_err": float((np.ptp(x) - ref_range) / ref_range) if ref_range else float("nan"),
            "std_sim": float(np.std(x)), "std_ref": float(np.std(y)),
            "std_ratio": float(np.std(x) / np.std(y)) if np.std(y) > 0 else float("nan"),
            "psd_peaks_hz_sim": [float(v) for v in psd_peaks(fs, ps, 3, fmax=1.0)],
            "psd_peaks_hz_ref": [float(v) for v in psd_peaks(fr, pr, 3, fmax=1.0)],
        }
    if "twr_bs_my" in a and "twr_bs_my" in b:
        # the tower band's spectral peak (3P and the tower fore-aft mode lie in 0.25-0.8 Hz for
        # the IEA-15), at a finer resolution than the Welch default (half-length segments)
        seg = 1 << int(np.log2(max(n // 2, 8)))
        peaks = {}
        for key, x in (("sim", a["twr_bs_my"][:n]), ("ref", b["twr_bs_my"][:n])):
            f, p = psd(x, dt, nperseg=seg)
            pk = psd_peaks(f, p, 1, fmin=TOWER_BAND_HZ[0], fmax=TOWER_BAND_HZ[1])
            peaks[key] = float(pk[0]) if pk.size else float("nan")
        out["tower_peak_hz_sim"], out["tower_peak_hz_ref"] = peaks["sim"], peaks["ref"]
        out["tower_peak_rel_err"] = (peaks["sim"] - peaks["ref"]) / peaks["ref"]
        d_sim = float(damage_equivalent_load(a["twr_bs_my"][:n], dt=dt, m=m))
        d_ref = float(damage_equivalent_load(b["twr_bs_my"][:n], dt=dt, m=m))
        out["del_sim"], out["del_ref"] = d_sim, d_ref
        out["del_rel_err"] = (d_sim - d_ref) / d_ref
    return out


@dataclass
class ValidationReport:
    """Per-run comparisons and their summary."""

    runs: list[dict] = field(default_factory=list)
    results: list[SimResult] = field(default_factory=list)
    references: list[TimeSeries] = field(default_factory=list)

    def summary(self) -> dict:
        ok = [r for r in self.runs if not r["failed"]]
        s: dict = {"runs": len(self.runs), "failed_cases": len(self.runs) - len(ok)}
        for name in COMPARED:
            vals = [r["signals"][name] for r in ok if name in r.get("signals", {})]
            if vals:
                s[f"{name}_mse"] = float(np.mean([v["mse"] for v in vals]))
                s[f"{name}_rms"] = float(np.sqrt(np.mean([v["mse"] for v in vals])))
                s[f"{name}_std_ratio"] = float(np.mean([v["std_ratio"] for v in vals]))
                s[f"{name}_mean_err"] = float(np.mean([abs(v["mean_err"]) for v in vals]))
                s[f"{name}_range_err"] = float(np.mean([abs(v["range_err"]) for v in vals]))
        dels = [abs(r["del_rel_err"]) for r in ok if "del_rel_err" in r]
        if dels:
            s["del_rel_err"] = float(np.mean(dels))
        tp = [abs(r["tower_peak_rel_err"]) for r in ok if np.isfinite(r.get("tower_peak_rel_err", np.nan))]
        if tp:
            s["tower_peak_rel_err"] = float(np.mean(tp))
        return s


def validate_dfsm(model, runs: list[TimeSeries], make_controller: Callable[[float, int], object], *,
                  dt: float | None = None, t_start: float = 100.0, start: str = "recorded") -> ValidationReport:
    """Replay each run in closed loop with the DFSM and compare.

    Parameters
    ----------
    model : DFSM
    runs : list of TimeSeries
        High-fidelity runs (canonical SI signals) with ``wind``, ``wave`` and the model's
        wind input (e.g. ``wind_rotor``), ``gen_torque`` and ``pitch``.
    make_controller : callable
        ``make_controller(dt, n)`` returns a fresh controller for ``n`` simulations (real
        ROSCO, fast controller). Runs of equal length and step are simulated as one batch.
    dt : float, optional
        Controller step [s]; default the runs' own step.
    t_start : float
        Transient dropped before comparing [s].
    start : {"recorded", "operating_point", "steady"}
        Initial state: ``"recorded"`` (default) the run's own first state, commands and
        scheduling wind; otherwise the start an optimizer's LF evaluation makes
        (:meth:`~dfsm_core.simulate.DFSMPlant.reset` with that ``start``), which shows what the
        choice of start costs.
    """
    if start not in ("recorded", *RESET_STARTS):
        raise ValueError(f"start must be 'recorded' or one of {RESET_STARTS}; got {start!r}")
    report = ValidationReport()
    refs = []
    for ts in runs:
        step = dt or ts.dt
        refs.append(ts if abs(ts.dt - step) < 1e-12 else ts.resample(step))
    # runs of the same length and step are simulated as one batch
    groups: dict[tuple, list[int]] = {}
    for i, ref in enumerate(refs):
        groups.setdefault((ref.n_t, round(ref.dt, 12)), []).append(i)
    entries: dict[int, tuple[dict, SimResult]] = {}
    for (n_t, step), idx in groups.items():
        batch = [refs[i] for i in idx]
        env = {k: np.array([r[k] for r in batch]) for k in ("wind", "wave", "wind_rotor") if all(k in r for r in batch)}
        if model.structure.inputs[0] == "wind_rotor_free":
            env["wind_rotor_free"] = np.array([free_rotor_wind(r) for r in batch])
        w_in = model.structure.inputs[0]
        n_tau = max(1, int(round(model.schedule_tau / step)))
        init = {"start": start} if start != "recorded" else {
                "gen_torque": np.array([r["gen_torque"][0] for r in batch]),
                "pitch": np.array([r["pitch"][0] for r in batch]),
                # the run's own initial state and operating point, not a steady state of a gust
                "x0": np.array([recorded_state(model, r) for r in batch]),
                "schedule": np.array([float(np.mean(env[w_in][j][:n_tau])) for j in range(len(batch))])}
        ctrl = make_controller(step, len(batch))
        try:
            res = simulate(DFSMPlant(model), ctrl, env, step, init=init)
        finally:
            close = getattr(ctrl, "close", None)
            if close:
                close()
        for j, i in enumerate(idx):
            ref = refs[i]
            entry = {"source": runs[i].source, "failed": bool(res.failed[j]), "reason": res.reasons[j],
                     "sim_ms": res.wall_s * 1e3 / len(idx)}
            if not res.failed[j]:
                sim_ts = TimeSeries(ref.time, {k: v[j] for k, v in res.outputs.items()}, f"dfsm:{ref.source}")
                entry.update(compare_runs(sim_ts, ref, t_start=t_start))
            one = SimResult(res.time, {k: v[j:j + 1] for k, v in res.outputs.items()}, res.failed[j:j + 1],
                            [res.reasons[j]], res.failed_at[j:j + 1], res.wall_s / len(idx))
            entries[i] = (entry, one)
    for i, ref in enumerate(refs):
        report.runs.append(entries[i][0])
        report.results.append(entries[i][1])
        report.references.append(ref)
    return report


def plot_validation(report: ValidationReport, folder: str | Path, *, t_start: float = 100.0,
                    label: str = "DFSM") -> list[Path]:
    """Write one PNG per run: time series and PSDs of the compared signals, sim vs reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for res, ref, entry in zip(report.results, report.references, report.runs):
        names = [n for n in COMPARED if n in ref and n in res.outputs]
        fig, axes = plt.subplots(len(names), 2, figsize=(13, 2.4 * len(names)), squeeze=False,
                                 gridspec_kw={"width_ratios": [3, 1]})
        keep = ref.time >= t_start
        for row, name in zip(axes, names):
            scale, unit = COMPARED[name]
            y = ref[name][keep] * scale
            row[0].plot(ref.time[keep], y, lw=0.8, label="high fidelity")
            if not entry["failed"]:
                x = res.outputs[name][0][keep] * scale
                row[0].plot(ref.time[keep], x, lw=0.8, label=label)
                f, p = psd(x, ref.dt)
                row[1].semilogy(f, p, lw=0.8, label=label)
            f, p = psd(y, ref.dt)
            row[1].semilogy(f, p, lw=0.8, label="high fidelity")
            row[0].set_ylabel(f"{name} [{unit}]")
            row[1].set_xlim(0, 0.6)
        axes[0, 0].legend(loc="upper right")
        axes[-1, 0].set_xlabel("time [s]")
        axes[-1, 1].set_xlabel("frequency [Hz]")
        fig.suptitle(f"{Path(entry['source']).name}: {label} vs high fidelity"
                     + (f" (FAILED: {entry['reason']})" if entry["failed"] else ""))
        fig.tight_layout()
        p = folder / (Path(entry["source"]).stem + "_validation.png")
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)
    return paths
