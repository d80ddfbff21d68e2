"""``dfsm compare``: the paper's surrogate comparison (DFSM vs n4sid vs LSTM) on your runs.

Registered on the ``dfsm`` app by :func:`register` (a few lines in :mod:`service.cli`).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer
from rich.table import Table

from .cli_common import _controller_factory, _fail, _load_spec, err, out


def register(app: typer.Typer) -> None:
    app.command("compare", context_settings={"ignore_unknown_options": True, "allow_interspersed_args": True})(compare)


def _split(paths: List[str]) -> tuple[list[Path], list[Path]]:
    if "--validate" not in paths:
        raise ValueError("give the validation runs after --validate: dfsm compare TRAIN... --validate RUNS...")
    i = paths.index("--validate")
    train, valid = paths[:i], paths[i + 1:]
    if "--validate" in valid:
        raise ValueError("--validate given twice")
    stray = [p for p in train + valid if p.startswith("--")]
    if stray:
        raise ValueError(f"unknown option(s) {stray}")
    if not train:
        raise ValueError("no training runs given before --validate")
    if not valid:
        raise ValueError("no validation runs given after --validate")
    return [Path(p) for p in train], [Path(p) for p in valid]


def compare(
    paths: List[str] = typer.Argument(..., metavar="TRAIN... --validate RUNS...",
                                      help="Training runs, then --validate and the runs to replay (OpenFAST .outb/.out, CSV, Parquet)."),
    models: str = typer.Option("dfsm,n4sid,lstm", help="Comma-separated models among dfsm, n4sid, lstm."),
    discon: Path = typer.Option(..., help="The ROSCO parameter file the validation runs used."),
    controller: str = typer.Option("rosco", help="'rosco' (the real compiled library) or 'fast' (vectorized)."),
    spec_file: Optional[Path] = typer.Option(None, "--spec", help="YAML/JSON: {dfsm: FitSpec fields, n4sid: {spec:, options:}, lstm: {spec:, options:}}."),
    open_loop: bool = typer.Option(True, "--open-loop/--no-open-loop", help="Also replay with the recorded commands."),
    t_start: float = typer.Option(100.0, help="Transient dropped before comparing [s]."),
    plot: Optional[Path] = typer.Option(None, help="Write the error-versus-time figure (PNG) here."),
    summary: Optional[Path] = typer.Option(None, help="Write the JSON result to this file."),
    save_models: Optional[Path] = typer.Option(None, help="Folder to save the fitted models to."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as one JSON object."),
) -> None:
    """Fit the DFSM and the paper's baselines on the same runs; compare them in closed and open loop."""
    from dfsm_core import DFSMError
    from dfsm_core.baselines.compare import MODELS, TABLE_COLUMNS, compare_models, json_ready, plot_comparison, table_rows
    from dfsm_core.io import read_run

    try:
        train_p, valid_p = _split(paths)
    except ValueError as exc:
        _fail(str(exc))
    kinds = [m.strip() for m in models.split(",") if m.strip()]
    bad = [m for m in kinds if m not in MODELS]
    if bad or not kinds:
        _fail(f"--models: unknown model(s) {bad}; choose among {', '.join(MODELS)}")
    options = _load_spec(spec_file)
    unknown = set(options) - set(MODELS)
    if unknown:
        _fail(f"--spec: unknown key(s) {sorted(unknown)}; expected {', '.join(MODELS)}")
    if "lstm" in kinds:
        from dfsm_core.baselines.lstm import TORCH_MISSING, torch_available

        if not torch_available():
            err.print(f"[yellow]lstm skipped:[/] {TORCH_MISSING}")
            kinds.remove("lstm")
            if not kinds:
                _fail("no model left to compare")
    make = _controller_factory(controller, discon)

    def progress(kind, stage):
        if not as_json:
            err.print(f"{kind}: {stage}")

    try:
        train = [read_run(p) for p in train_p]
        valid = [read_run(p) for p in valid_p]
        result = compare_models(train, valid, make, models=kinds, options=options, open_loop=open_loop,
                                t_start=t_start, progress=progress)
    except (DFSMError, ValueError, OSError) as exc:
        _fail(str(exc))
    if save_models is not None:
        save_models.mkdir(parents=True, exist_ok=True)
        result["model_files"] = {k: str(m.save(save_models / f"{k}.{'dfsm' if k == 'dfsm' else k}.npz"))
                                 for k, m in result["_models"].items()}
    if plot is not None:
        result["plot"] = str(plot_comparison(result, plot))
    doc = json_ready(result)
    if summary is not None:
        summary.parent.mkdir(parents=True, exist_ok=True)
        summary.write_text(json.dumps(doc, indent=1))
    if as_json:
        print(json.dumps(doc))
        return
    table = Table(title=f"surrogates fitted on {len(train)} runs, replayed on {len(valid)} runs with {controller}")
    from rich.markup import escape

    for col in TABLE_COLUMNS:
        table.add_column(escape(col), justify="right")  # "[deg]", "[rpm]" are units, not markup
    for row in table_rows(doc):
        table.add_row(*row)
    out.print(table)
    for kind in kinds:
        for r in doc[kind].get("failed_runs", []):
            out.print(f"{kind}: {Path(r['source']).name} failed: {r['reason']}")
