"""What the ``dfsm`` command modules share: the consoles, failing with a message, reading a
fit spec, the controller of a numerical command, the optimum table."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from dfsm_core.units import label

#: Exit code of ``dfsm run`` (and ``dfsm submit --wait``) when the study finished without a feasible point.
EXIT_INFEASIBLE = 3

err = Console(stderr=True)
out = Console(width=None if sys.stdout.isatty() else 160)


def _fail(msg: str) -> None:
    err.print(f"[bold red]error:[/] {msg}")
    raise typer.Exit(code=2)


def _load_spec(path: Optional[Path]) -> dict:
    if path is None:
        return {}
    import yaml

    try:
        d = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        _fail(f"{path}: cannot read fit spec ({exc})")
    if not isinstance(d, dict):
        _fail(f"{path}: a fit spec must be a mapping of FitSpec fields")
    return d


def _controller_output_to_stderr():
    """ROSCO prints its banner and warnings on the process's stdout (file descriptor 1):
    forward them to stderr, so stdout holds only what the command prints (one JSON document
    with ``--json``)."""
    from dfsm_core.control.rosco import forward_stdout

    return forward_stdout(2)


def _controller_factory(kind: str, discon: Path):
    if not discon.exists():
        _fail(f"--discon: file not found: {discon}")
    if kind == "rosco":
        from dfsm_core.control.rosco import RoscoController

        return lambda dt, n: RoscoController(discon, dt, n=n)
    if kind == "fast":
        from dfsm_core.control.fast import FastRosco

        return lambda dt, n: FastRosco(discon, dt, n)
    _fail(f"--controller must be 'rosco' or 'fast'; got {kind!r}")


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return "-" if v is None else str(v)


def optimum_table(opt: dict, *, title: str, objectives=(), extra=(), converged: Optional[str] = None):
    """The optimum as a rich table (``dfsm run``, ``dfsm optimum``): the point, objective and
    constraints, feasibility, convergence (when the result says), variables at a bound, the x0
    baseline and the relative improvement. An infeasible result is titled as such."""
    feasible = bool(opt.get("feasible"))
    head = "optimum" if feasible else "best INFEASIBLE point (no feasible point found)"
    table = Table(title=escape(f"{head} of {title}"), show_header=True)
    table.add_column("quantity")
    table.add_column("value", justify="right")
    table.add_column("baseline x0", justify="right")
    base = opt.get("baseline") or {}
    bx = base.get("x") or {}
    at_bounds = opt.get("at_bounds")
    bounds = {}
    if isinstance(at_bounds, dict):
        bounds = at_bounds
    elif isinstance(at_bounds, (list, tuple)):
        bounds = {str(k): "bound" for k in at_bounds}
    for k, v in (opt.get("x") or {}).items():
        flag = f" (at {bounds[k]} bound)" if k in bounds and bounds[k] in ("lower", "upper") else (
            " (at a bound)" if k in bounds else "")
        table.add_row(escape(label(k) + flag), _fmt(v), _fmt(bx.get(k)) if bx else "-")
    names = [f"{label(o.name)} ({o.sense})" for o in objectives] or ["objective"]
    for n in names:
        table.add_row(escape(f"objective {n}"), _fmt(opt.get("objective")), _fmt(base.get("objective")))
    for k, v in (opt.get("constraints") or {}).items():
        table.add_row(escape(f"constraint {label(k)}"), _fmt(v), _fmt((base.get("constraints") or {}).get(k)))
    table.add_row("feasible", "yes" if feasible else "NO", ("yes" if base.get("feasible") else "no") if base else "-")
    imp = opt.get("improvement")
    table.add_row("improvement over x0", "-" if imp is None else f"{100 * imp:+.2f} %", "")
    if converged is None and "converged" in opt:
        converged = _converged_text(opt, None)
    if converged is not None:
        table.add_row("converged", escape(converged), "")
    table.add_row("HF / LF evaluations", f"{opt.get('n_hf')} / {opt.get('n_lf')}", "")
    table.add_row("iterations", str(opt.get("nit")), "")
    for k, v in extra:
        table.add_row(escape(k), escape(str(v)), "")
    return table


def _converged_text(opt: dict, spec) -> str:
    """``yes``, or ``no - <reason>`` (a budget stop: ``no - HF budget of N reached``)."""
    if opt.get("converged"):
        return "yes"
    msg = str(opt.get("message") or "")
    if opt.get("status") == 5 and opt.get("fidelity") == "multi":
        opt_spec = getattr(spec, "optimizer", None)
        budget = (getattr(opt_spec, "max_hf", None) or (getattr(opt_spec, "trust_region", None) or {}).get("max_hf")
                  if opt_spec is not None else None)
        return f"no - HF budget of {budget if budget is not None else opt.get('n_hf')} reached"
    reason = msg[len("not converged: "):] if msg.startswith("not converged: ") else msg
    return f"no - {reason}" if reason else "no"
