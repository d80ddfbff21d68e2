"""The ``dfsm`` command line.

Numerical commands call :mod:`dfsm_core` only; service commands (later) import the web and
queue stacks lazily, so ``dfsm fit`` starts fast and needs no server.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.markup import escape
from rich.table import Table

from .cli_common import _controller_factory, _controller_output_to_stderr, _fail, _load_spec, err, out

app = typer.Typer(rich_markup_mode=None, add_completion=False, no_args_is_help=True,
                  help="DFSM multi-fidelity optimization: fit surrogates of floating wind turbines.")

#: ``dfsm simulate`` refuses mean winds further than this outside the model's bins [m/s].
SIMULATE_WIND_MARGIN = 1.0


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        from dfsm_core import __version__ as core

        try:
            dist = version("dfsm-service")
        except PackageNotFoundError:  # run from a source tree that is not installed
            dist = core
        print(f"dfsm {dist} (dfsm_core {core})")
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit.")) -> None:
    """DFSM multi-fidelity optimization: fit surrogates of floating wind turbines, run studies,
    talk to the service (DFSM_URL, DFSM_API_KEY)."""


@app.command()
def fit(
    data: List[str] = typer.Argument(..., help="Training runs: OpenFAST .outb/.out, .csv or .parquet; "
                                     "LABEL=PATH names the controller a run was made with (runs of several "
                                     "controllers are fitted together; the report splits the fit by label)."),
    output: Path = typer.Option(..., "-o", "--output", help="Model file to write (.dfsm.npz)."),
    spec_file: Optional[Path] = typer.Option(None, "--spec", help="YAML/JSON file of FitSpec fields."),
    wind: str = typer.Option("auto", help="Wind input and scheduling variable: 'auto' (rotor-free when the runs have "
                             "RtVAvgxh, else hub), 'hub' (Wind1VelX), 'rotor' (RtVAvgxh, relative), 'rotor-free' "
                             "(RtVAvgxh plus the hub's velocity)."),
    transient: Optional[float] = typer.Option(None, help="Seconds dropped at the start of every run [default 100]."),
    dt: Optional[float] = typer.Option(None, help="Common sample step [s] [default 0.05]."),
    margin: Optional[float] = typer.Option(None, help="Stability margin: every eigenvalue real part <= -margin [1/s]."),
    refine: Optional[bool] = typer.Option(None, "--refine/--no-refine",
                                          help="Run (or skip) the simulation-error refinement (Levenberg-Marquardt "
                                               "on 30 s predictions) [default: the spec's refine, off]."),
    as_json: bool = typer.Option(False, "--json", help="Print the fit report as one JSON object."),
) -> None:
    """Fit a stable LPV DFSM to time series and write it to one file."""
    from dfsm_core import DFSMError
    from dfsm_core.identify import FitSpec, fit_dfsm
    from dfsm_core.io import read_run

    fields = _load_spec(spec_file)
    winds = {"auto": None, "hub": "wind", "rotor": "wind_rotor", "rotor-free": "wind_rotor_free"}
    if wind not in winds:
        _fail(f"--wind must be one of {', '.join(winds)}; got {wind!r}")
    for key, val in (("transient", transient), ("dt", dt), ("margin", margin)):
        if val is not None:
            fields[key] = val
    if refine is not None:
        fields["refine"] = refine
    try:
        spec = FitSpec.from_dict(fields)
        if winds[wind] is not None:
            rest = tuple(spec.inputs[1:]) if spec.inputs else ("gen_torque", "pitch", "wave")
            spec.inputs = (winds[wind],) + rest
        runs = []
        for item in data:
            label, path = _labelled(item)
            ts = read_run(path)
            if label is not None:
                ts.meta["controller"] = label
            runs.append(ts)
        spec = spec.resolved(runs)
    except (DFSMError, ValueError, TypeError) as exc:
        _fail(str(exc))
    progress = Progress(TextColumn("[bold]fitting[/] {task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} bins"),
                        TimeElapsedColumn(), console=err, disable=as_json or not err.is_terminal)
    n_bins = len({round(r.meta.get("nominal_wind", r.mean("wind") if "wind" in r else 0.0) / spec.bin_width) for r in runs})
    with progress:
        task = progress.add_task("", total=n_bins)

        def cb(stage, w, rep):
            progress.update(task, advance=1, description=f"{w:.2f} m/s")
            if not as_json and not err.is_terminal:
                err.print(f"bin {w:.2f} m/s fitted in {rep['solve_s']:.2f} s")

        try:
            model = fit_dfsm(runs, spec, progress=cb)
        except (DFSMError, ValueError) as exc:
            _fail(str(exc))
    output.parent.mkdir(parents=True, exist_ok=True)
    model.save(output)
    if as_json:
        print(json.dumps({"model": str(output), "fingerprint": model.fingerprint(), **model.report}))
        return
    table = Table(title=escape(f"DFSM fit report: {len(runs)} runs -> {output}"))
    for col in ("bin [m/s]", "runs", "LS max Re", "repaired", "max Re [1/s]", "NRMSE xdot", "NRMSE y",
                "sim NRMSE", "modes [Hz] (zeta)", "solve [s]"):
        table.add_column(escape(col), justify="right")
    for b in model.report["bins"]:
        md = b["modes"]
        osc = [(f, z) for (re, im), f, z in zip(md["eigenvalues"], md["frequency_hz"], md["damping"]) if im > 0]
        modes = " ".join(f"{f:.3f}({z:.2f})" for f, z in osc)
        sim = b.get("sim_nrmse")
        table.add_row(f"{b['wind']:.2f}", str(b["n_runs"]), f"{b['ls_max_real']:+.4f}", "yes" if b["repaired"] else "no",
                      f"{md['max_real']:+.4f}", f"{_mean(b['nrmse_xdot']):.3f}", f"{_mean(b['nrmse_y']):.3f}",
                      "-" if sim is None else f"{_mean(sim):.3f}", modes, f"{b['solve_s']:.2f}")
    out.print(table)
    ctrls = model.report.get("controllers", {})
    if len(ctrls) > 1:
        split = Table(title="fit by controller (errors of the fitted model on each controller's runs)")
        for col in ("controller", "runs", "bins [m/s]", "NRMSE xdot", "NRMSE y"):
            split.add_column(col, justify="right")
        for lab, c in ctrls.items():
            split.add_row(lab, str(c["n_runs"]), " ".join(f"{w:.1f}" for w in c["winds"]),
                          f"{c['nrmse_xdot']:.3f}", f"{c['nrmse_y']:.3f}")
        out.print(split)
    out.print(f"max real eigenvalue over the scheduled range: {model.report['max_real_eig_grid']:+.5f} 1/s "
              f"(at {model.report['max_real_eig_at']:.2f} m/s); construction {model.report['construction_s']:.2f} s")


def _labelled(item: str) -> tuple[Optional[str], Path]:
    """``LABEL=PATH`` -> (label, path); a plain path (or one that exists as written) -> (None, path)."""
    if "=" in item and not Path(item).exists():
        label, _, path = item.partition("=")
        if label.strip() and path:
            return label.strip(), Path(path)
    return None, Path(item)


@app.command()
def validate(
    model_path: Path = typer.Argument(..., metavar="MODEL", help="Model file written by `dfsm fit`."),
    data: List[Path] = typer.Argument(..., help="High-fidelity runs to replay (OpenFAST .outb/.out, CSV, Parquet)."),
    controller: str = typer.Option("rosco", help="'rosco' (the real compiled library) or 'fast' (vectorized)."),
    discon: Path = typer.Option(..., help="The ROSCO parameter file the high-fidelity runs used."),
    plots: Optional[Path] = typer.Option(None, help="Folder for PNG plots (time series and PSDs)."),
    summary: Optional[Path] = typer.Option(None, help="Write the JSON summary to this file."),
    t_start: float = typer.Option(100.0, help="Transient dropped before comparing [s]."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as one JSON object."),
) -> None:
    """Drive the DFSM in closed loop with each run's recorded wind and waves and compare."""
    from dfsm_core import DFSMError
    from dfsm_core.dfsm import DFSM
    from dfsm_core.io import read_run
    from dfsm_core.validate import plot_validation, validate_dfsm

    make = _controller_factory(controller, discon)
    try:
        model = DFSM.load(model_path)
        runs = [read_run(p) for p in data]
        with _controller_output_to_stderr():
            report = validate_dfsm(model, runs, make, t_start=t_start)
    except (DFSMError, ValueError, OSError) as exc:
        _fail(str(exc))
    result = {"summary": report.summary(), "runs": report.runs}
    if plots is not None:
        result["plots"] = [str(p) for p in plot_validation(report, plots, t_start=t_start)]
    if summary is not None:
        summary.parent.mkdir(parents=True, exist_ok=True)
        summary.write_text(json.dumps(result, indent=1))
    if as_json:
        print(json.dumps(result))
        return
    table = Table(title=escape(f"closed-loop validation of {model_path.name} with {controller}"))
    for col in ("run", "failed", "pitch rms [deg]", "gen speed rms [rpm]", "power std ratio",
                "ptfm pitch std ratio", "DEL err", "tower PSD peak [Hz] DFSM / HF"):
        table.add_column(escape(col), justify="right")
    for r in report.runs:
        if r["failed"]:
            table.add_row(Path(r["source"]).name, f"yes: {r['reason']}", "", "", "", "", "", "")
            continue
        s = r["signals"]
        table.add_row(Path(r["source"]).name, "no", f"{s['pitch']['rms']:.2f}", f"{s['gen_speed']['rms']:.2f}",
                      f"{s['gen_power']['std_ratio']:.2f}", f"{s['ptfm_pitch']['std_ratio']:.2f}",
                      f"{r['del_rel_err']:+.1%}",
                      f"{r.get('tower_peak_hz_sim', float('nan')):.3f} / {r.get('tower_peak_hz_ref', float('nan')):.3f}")
    out.print(table)
    out.print(json.dumps(result["summary"]))


@app.command()
def simulate(
    model_path: Path = typer.Argument(..., metavar="MODEL", help="Model file written by `dfsm fit`."),
    wind: List[float] = typer.Option([14.0], "--wind", help="Mean wind speed(s) [m/s] (repeat the option)."),
    seeds: int = typer.Option(1, help="Turbulence/wave seeds per mean wind."),
    duration: float = typer.Option(700.0, help="Length of each load case [s]."),
    transient: float = typer.Option(100.0, help="Start-up time excluded from the metrics [s]."),
    dt: float = typer.Option(0.01, help="Controller step [s]."),
    controller: str = typer.Option("fast", help="'fast' (vectorized, batched) or 'rosco' (the real library)."),
    discon: Optional[Path] = typer.Option(None, help="ROSCO parameter file (DISCON.IN) [default: the package's "
                                                     "IEA-15-240-RWT file, dfsm_core/data/DISCON.IN]."),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="Folder for one CSV/Parquet table per case."),
    fmt: str = typer.Option("csv", "--format", help="Table format: csv or parquet."),
    as_json: bool = typer.Option(False, "--json", help="Print the per-case metrics as one JSON object."),
    extrapolate: bool = typer.Option(False, "--extrapolate", help="Allow mean winds more than 1 m/s outside the "
                                     "model's bins (the nearest bin is held: an extrapolation)."),
) -> None:
    """Simulate the DFSM in closed loop on generated load cases (IEC Kaimal wind, JONSWAP waves).

    Metrics in SI units, the same as studies and the API: tower-base DEL [N m], generator
    speed std and max [rad/s], mean power [W]."""
    import numpy as np

    from dfsm_core import DFSMError
    from dfsm_core.dfsm import DFSM
    from dfsm_core.io import write_table
    from dfsm_core.loadcases import LoadCase, rotor_averaged_wind
    from dfsm_core.metrics import damage_equivalent_load, gen_speed_std
    from dfsm_core.simulate import DFSMPlant, simulate as run_sim

    if fmt not in ("csv", "parquet"):
        _fail(f"--format must be csv or parquet; got {fmt!r}")
    if discon is None:
        from dfsm_core.turbine import default_discon_path

        discon = default_discon_path()
    make = _controller_factory(controller, discon)
    try:
        model = DFSM.load(model_path)
        lo, hi = float(np.min(model.winds)), float(np.max(model.winds))
        outside = [w for w in wind if not lo - SIMULATE_WIND_MARGIN <= w <= hi + SIMULATE_WIND_MARGIN]
        if outside and not extrapolate:
            _fail(f"--wind {outside[0]:g}: outside the model's bins ({lo:g}-{hi:g} m/s, "
                  f"+/- {SIMULATE_WIND_MARGIN:g} m/s); the DFSM would extrapolate (the nearest bin held). "
                  f"Fit bins there, or pass --extrapolate")
        cases = [LoadCase(w, seed=1000 * int(round(w)) + s, duration=duration, dt=dt, transient=transient)
                 for w in wind for s in range(1, seeds + 1)]
        gen = [c.generate() for c in cases]
    except (DFSMError, ValueError) as exc:
        _fail(str(exc))
    env = {"wind": np.array([g[1] for g in gen]), "wave": np.array([g[2] for g in gen])}
    env["wind_rotor"] = env["wind_rotor_free"] = rotor_averaged_wind(env["wind"], dt)
    rows = []
    groups = [list(range(len(cases)))] if controller == "fast" else [[i] for i in range(len(cases))]
    with Progress(TextColumn("[bold]simulating[/]"), BarColumn(), TimeElapsedColumn(), console=err,
                  disable=as_json or not err.is_terminal) as progress:
        task = progress.add_task("", total=len(groups))
        for idx in groups:
            with _controller_output_to_stderr():
                ctrl = make(dt, len(idx))
                try:
                    res = run_sim(DFSMPlant(model), ctrl, {k: v[idx] for k, v in env.items()}, dt)
                finally:
                    ctrl.close()
            for j, i in enumerate(idx):
                c = cases[i]
                row = {"mean_wind": c.mean_wind, "seed": c.seed, "failed": bool(res.failed[j]), "reason": res.reasons[j],
                       "extrapolated": not lo - SIMULATE_WIND_MARGIN <= c.mean_wind <= hi + SIMULATE_WIND_MARGIN}
                if not res.failed[j]:
                    ts = res.series(j)
                    keep = ts.trim(transient)
                    row.update({
                        "del_twr_bs_my": float(damage_equivalent_load(keep["twr_bs_my"], dt=dt)),
                        "gen_speed_std": float(gen_speed_std(keep["gen_speed"])),
                        "gen_speed_max": float(np.max(keep["gen_speed"])),
                        "mean_power": float(np.mean(keep["gen_power"])),
                    })
                    if output is not None:
                        output.mkdir(parents=True, exist_ok=True)
                        row["file"] = str(write_table(ts, output / f"case_U{c.mean_wind:g}_S{c.seed}.{fmt}"))
                rows.append(row)
            progress.update(task, advance=1)
    if as_json:
        print(json.dumps({"cases": rows}))
        return
    table = Table(title=escape(f"closed-loop simulation of {model_path.name} with {controller}"))
    for col in ("wind [m/s]", "seed", "failed", "del_twr_bs_my [N m]", "gen_speed_std [rad/s]", "mean_power [W]"):
        table.add_column(escape(col), justify="right")
    for r in rows:
        wtxt = f"{r['mean_wind']:g}" + (" (extrapolated)" if r["extrapolated"] else "")
        if r["failed"]:
            table.add_row(wtxt, str(r["seed"]), escape(f"yes: {r['reason']}"), "", "", "")
        else:
            table.add_row(wtxt, str(r["seed"]), "no", f"{r['del_twr_bs_my']:.4g}",
                          f"{r['gen_speed_std']:.4g}", f"{r['mean_power']:.4g}")
    out.print(table)


def _mean(d: dict) -> float:
    return float(sum(d.values()) / max(len(d), 1))


@app.command("example-data")
def example_data(
    folder: Path = typer.Argument(..., help="Folder to write the example runs to (CSV)."),
    duration: float = typer.Option(400.0, help="Length of each run [s]."),
) -> None:
    """Write example training runs of the built-in known LPV system (generated, not measured)."""
    from dfsm_core.io import write_table
    from dfsm_core.synthetic import example_runs

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for ts in example_runs(duration=duration):
        name = f"known_U{ts.meta['nominal_wind']:g}_S{ts.meta['seed']}.csv"
        paths.append(write_table(ts, folder / name))
    err.print(f"wrote {len(paths)} runs to {folder}")
    for p in paths:
        print(p)


spec_app = typer.Typer(rich_markup_mode=None, no_args_is_help=True, help="The study specification (the YAML of `dfsm run`, the spec of "
                                                   "POST /v1/studies).")
app.add_typer(spec_app, name="spec")


@spec_app.command("schema")
def spec_schema(inline: bool = typer.Option(False, "--inline", help="Without $defs/$ref (one self-contained "
                                                                     "schema).")) -> None:
    """Print the JSON Schema of a study specification."""
    from dfsm_core.study_spec import study_json_schema

    sys.stdout.write(json.dumps(study_json_schema(inline=inline), indent=2) + "\n")


@spec_app.command("reference")
def spec_reference(update: Optional[Path] = typer.Option(None, "--update", metavar="README.md",
                                                         help="Rewrite the table between the spec-reference markers "
                                                              "of this file instead of printing it.")) -> None:
    """Print the field reference (Markdown table: field, type, unit, default, meaning), as in the README."""
    import re

    from dfsm_core.study_spec import spec_reference_markdown

    table = spec_reference_markdown()
    if update is None:
        sys.stdout.write(table)
        return
    text = update.read_text(encoding="utf-8")
    pattern = re.compile(r"(<!-- spec-reference:start -->\n).*?(<!-- spec-reference:end -->)", re.S)
    if not pattern.search(text):
        _fail(f"{update}: no <!-- spec-reference:start --> ... <!-- spec-reference:end --> markers")
    update.write_text(pattern.sub(lambda m: m.group(1) + table + m.group(2), text), encoding="utf-8")


@spec_app.command("check")
def spec_check(study_file: Path = typer.Argument(..., metavar="STUDY.yaml", help="Study specification (YAML or JSON).")
               ) -> None:
    """Validate a study specification and print its normalized form (JSON); exit 2 naming the field if invalid."""
    from dfsm_core.study_spec import StudySpecError, load_study

    try:
        spec = load_study(study_file)
    except StudySpecError as exc:
        _fail(str(exc))
    sys.stdout.write(json.dumps(spec.to_dict(), indent=2) + "\n")


def _register_service_commands() -> None:
    """Service commands (db, team, serve, worker, run) live in :mod:`service.cli_admin`."""
    try:
        from service import cli_admin
    except ImportError as exc:  # the module not written yet, never a broken install
        if "cli_admin" not in str(exc):
            raise
        return
    cli_admin.register(app)


_register_service_commands()

from service import cli_compare as _cli_compare  # noqa: E402  (`dfsm compare`: DFSM vs the paper's baselines)

_cli_compare.register(app)


def main() -> None:  # console-script entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
