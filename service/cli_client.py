"""The ``dfsm`` client of a running service, over HTTP (no database, no queue)::

    dfsm submit STUDY.yaml [--name N] [--wait]     POST /v1/studies (the YAML as it is); prints the id
    dfsm studies list [--status S] | show ID | cancel ID | resume ID | delete ID
    dfsm optimum ID [--json]                       the optimum with its x0 baseline and improvement
    dfsm pareto ID [--json]                        the Pareto front of a ccd study
    dfsm evaluations ID [--csv] [-o FILE]          the study's evaluations (metrics with units)
    dfsm datasets upload FILES... [--name N]       a new dataset (OpenFAST outputs or tables)
    dfsm models fit DATASET_ID... [--spec F] [--wait] | upload FILE | download ID [-o F] | list | show ID
    dfsm key list | dfsm key revoke KEY_ID         the team's API keys

The server is ``--url`` (or ``$DFSM_URL``, default ``http://127.0.0.1:8000``), the team API key
``--key`` (or ``$DFSM_API_KEY``). Ids go to stdout, everything else to stderr; exit code 2
with the server's message on any refusal, 3 when a study finished without a feasible point.
"""
from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from .cli_common import EXIT_INFEASIBLE, optimum_table
from .cli_hf import _URL, _KEY, _detail

__all__ = ["register"]

err = Console(stderr=True, soft_wrap=True)
out = Console(width=None if sys.stdout.isatty() else 160)

studies_app = typer.Typer(rich_markup_mode=None, no_args_is_help=True, help="The team's studies on the service.")
datasets_app = typer.Typer(rich_markup_mode=None, no_args_is_help=True, help="The team's datasets on the service.")
models_app = typer.Typer(rich_markup_mode=None, no_args_is_help=True,
                         help="DFSM models on the service: fit on datasets, upload, download.")

TERMINAL = ("done", "failed", "cancelled")


def _fail(msg: str, code: int = 2) -> None:
    err.print(f"[bold red]error:[/] {escape(msg)}", highlight=False)
    raise typer.Exit(code=code)


def _client(url: str, key: str):
    """An HTTP client on the service with the team's key."""
    import httpx

    return httpx.Client(base_url=url.rstrip("/"), headers={"Authorization": f"Bearer {key}"},
                        timeout=httpx.Timeout(30.0, read=600.0, write=600.0))


def _call(url: str, key: str, method: str, path: str, *, ok=(200,), **kw):
    import httpx

    try:
        with _client(url, key) as c:
            r = c.request(method, path, **kw)
    except httpx.HTTPError as exc:
        _fail(f"cannot reach the service at {url}: {exc}")
    if r.status_code not in ok:
        _fail(_detail(r))
    return r


def _json(url, key, method, path, **kw):
    r = _call(url, key, method, path, **kw)
    return r.json() if r.content else None


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return "-" if v is None else str(v)


def _progress_line(st: dict) -> str:
    p = st.get("progress") or {}
    best = (p.get("best") or {}).get("objective")
    parts = [f"study {st['id']} {st['status']}", str(p.get("phase") or ""),
             f"iteration {p.get('iteration', 0)}", f"HF {p.get('n_hf', 0)}", f"LF {p.get('n_lf', 0)}"]
    if isinstance(p.get("radius"), (int, float)):
        parts.append(f"radius {p['radius']:.3g}")
    if isinstance(best, (int, float)):
        parts.append(f"best {best:.6g}")
    return "  ".join(x for x in parts if x)


def _wait_study(url: str, key: str, study_id: int, interval: float) -> dict:
    last = None
    while True:
        st = _json(url, key, "GET", f"/v1/studies/{study_id}")
        line = _progress_line(st)
        if line != last:
            err.print(line, highlight=False)
            last = line
        if st["status"] in TERMINAL:
            return st
        if st["status"] == "awaiting_hf":
            ids = ", ".join(str(i) for i in (st.get("progress") or {}).get("hf_requests") or [])
            err.print(f"study {study_id} waits for HF request(s) {ids}: answer them with `dfsm hf pull/push`",
                      highlight=False)
        time.sleep(interval)


def _show_optimum(url: str, key: str, study_id: int, as_json: bool) -> dict:
    opt = _json(url, key, "GET", f"/v1/studies/{study_id}/optimum")
    if as_json:
        print(json.dumps(opt))
    else:
        from types import SimpleNamespace

        st = _json(url, key, "GET", f"/v1/studies/{study_id}")
        objs = [SimpleNamespace(name=o if isinstance(o, str) else o.get("name"),
                                sense="min" if isinstance(o, str) else o.get("sense", "min"))
                for o in (st.get("spec") or {}).get("objectives") or []]
        out.print(optimum_table(opt, title=f"study {study_id} ({st['name']}, fidelity {opt.get('fidelity')})",
                                objectives=objs))
        print(f"optimum: {json.dumps(opt['x'])}")
    return opt


def _finish_exit(opt: dict) -> None:
    if not opt.get("feasible"):
        err.print(f"study {opt['study_id']}: no feasible point found; the point shown is the least infeasible",
                  highlight=False)
        raise typer.Exit(code=EXIT_INFEASIBLE)


# ----------------------------------------------------------------------------- submit
def submit(study_file: Path = typer.Argument(..., metavar="STUDY.yaml", help="Study specification (YAML or JSON)."),
           name: Optional[str] = typer.Option(None, help="Display name (default: the spec's name)."),
           wait: bool = typer.Option(False, "--wait", help="Follow the study until it finishes, then print the "
                                                           "optimum (exit 3 if infeasible, 2 if it failed)."),
           interval: float = typer.Option(2.0, help="Polling interval with --wait [s]."),
           as_json: bool = typer.Option(False, "--json", help="Print the study (or with --wait the optimum) as JSON."),
           url: str = _URL, key: str = _KEY) -> None:
    """Submit a study to the service; prints its id on stdout."""
    try:
        text = study_file.read_text()
    except OSError as exc:
        _fail(f"study file not found or unreadable: {study_file} ({exc.strerror})")
    import yaml

    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        _fail(f"{study_file}: not valid YAML ({' '.join(str(exc).split())})")
    if not isinstance(doc, dict):
        _fail(f"{study_file}: a study file must be a mapping of spec fields")
    if name:
        st = _json(url, key, "POST", "/v1/studies", ok=(201,), json={"spec": doc, "name": name})
    else:  # the file as it is: the service reads YAML
        st = _json(url, key, "POST", "/v1/studies", ok=(201,), content=text.encode("utf-8"),
                   headers={"Content-Type": "application/yaml"})
    err.print(f"study {st['id']} submitted ({st['status']})", highlight=False)
    if not wait:
        print(json.dumps(st) if as_json else st["id"])
        return
    if not as_json:
        print(st["id"])
    st = _wait_study(url, key, st["id"], interval)
    if st["status"] != "done":
        _fail(f"study {st['id']} {st['status']}: {st.get('error') or (st.get('progress') or {}).get('message') or ''}")
    if st["kind"] == "ccd":
        _show_pareto(url, key, st["id"], as_json)
        return
    _finish_exit(_show_optimum(url, key, st["id"], as_json))


# ----------------------------------------------------------------------------- studies
@studies_app.command("list")
def studies_list(status: Optional[str] = typer.Option(None, help="Only this status."),
                 limit: int = typer.Option(100, help="At most this many (newest first)."),
                 as_json: bool = typer.Option(False, "--json", help="Print the page as JSON."),
                 url: str = _URL, key: str = _KEY) -> None:
    """The team's studies, newest first (ids on stdout with --json off: a table)."""
    params = {"limit": limit, **({"status": status} if status else {})}
    body = _json(url, key, "GET", "/v1/studies", params=params)
    if as_json:
        print(json.dumps(body))
        return
    t = Table(title=f"{body['count']} studies")
    for col in ("id", "name", "kind", "fidelity", "status", "phase", "iteration", "HF", "LF", "best objective",
                "created"):
        t.add_column(col, justify="right" if col in ("id", "iteration", "HF", "LF", "best objective") else "left")
    for s in body["data"]:
        p = s.get("progress") or {}
        t.add_row(str(s["id"]), escape(s["name"]), s["kind"], s["fidelity"], s["status"], escape(str(p.get("phase") or "")),
                  _fmt(p.get("iteration")), _fmt(p.get("n_hf")), _fmt(p.get("n_lf")),
                  _fmt((p.get("best") or {}).get("objective")), str(s["created_at"])[:19])
    out.print(t)


@studies_app.command("show")
def studies_show(study_id: int = typer.Argument(..., help="The study."),
                 as_json: bool = typer.Option(False, "--json", help="Print the study as JSON."),
                 url: str = _URL, key: str = _KEY) -> None:
    """One study: status, progress, error."""
    st = _json(url, key, "GET", f"/v1/studies/{study_id}")
    if as_json:
        print(json.dumps(st))
        return
    print(_progress_line(st))
    if st.get("error"):
        print(f"error: {st['error']}")
    msg = (st.get("progress") or {}).get("message")
    if msg:
        print(f"message: {msg}")


def _action(verb: str):
    def cmd(study_id: int = typer.Argument(..., help="The study."), url: str = _URL, key: str = _KEY) -> None:
        st = _json(url, key, "POST", f"/v1/studies/{study_id}/{verb}")
        err.print(f"study {study_id}: {st['status']}", highlight=False)
    cmd.__doc__ = {"cancel": "Cancel a study (running work finishes its step).",
                   "resume": "Resume a cancelled or failed study from its last saved state."}[verb]
    return cmd


studies_app.command("cancel")(_action("cancel"))
studies_app.command("resume")(_action("resume"))


@studies_app.command("delete")
def studies_delete(study_id: int = typer.Argument(..., help="The study (done, failed or cancelled)."),
                   url: str = _URL, key: str = _KEY) -> None:
    """Delete a finished study (its evaluations stay in the team's HF cache)."""
    _call(url, key, "DELETE", f"/v1/studies/{study_id}", ok=(204,))
    err.print(f"study {study_id} deleted", highlight=False)


# ----------------------------------------------------------------------------- results
def optimum(study_id: int = typer.Argument(..., help="The study."),
            as_json: bool = typer.Option(False, "--json", help="Print the optimum as JSON."),
            url: str = _URL, key: str = _KEY) -> None:
    """The optimum of a finished study, with the x0 baseline and the improvement (exit 3 if infeasible)."""
    _finish_exit(_show_optimum(url, key, study_id, as_json))


def _show_pareto(url, key, study_id: int, as_json: bool) -> None:
    from dfsm_core.units import label

    body = _json(url, key, "GET", f"/v1/studies/{study_id}/pareto")
    if as_json:
        print(json.dumps(body))
        return
    pts = body["data"]
    xs = sorted({k for p in pts for k in (p["x"] or {})}) if pts and isinstance(pts[0]["x"], dict) else []
    objs = sorted({k for p in pts for k in (p["objectives"] or {})}) if pts else []
    t = Table(title=f"Pareto front of study {study_id}: {body['count']} points")
    for col in ["label"] + [label(x) for x in xs] + [label(o) for o in objs]:
        t.add_column(escape(col), justify="right")
    for p in pts:
        t.add_row(escape(str(p["label"])), *[_fmt(p["x"].get(x)) for x in xs],
                  *[_fmt(p["objectives"].get(o)) for o in objs])
    out.print(t)


def pareto(study_id: int = typer.Argument(..., help="The study."),
           as_json: bool = typer.Option(False, "--json", help="Print the front as JSON."),
           url: str = _URL, key: str = _KEY) -> None:
    """The Pareto front of a ccd study."""
    _show_pareto(url, key, study_id, as_json)


def evaluations(study_id: int = typer.Argument(..., help="The study."),
                as_csv: bool = typer.Option(False, "--csv", help="Write CSV (headers with units) instead of a table."),
                output: Optional[Path] = typer.Option(None, "-o", "--output", help="CSV file (default: stdout)."),
                url: str = _URL, key: str = _KEY) -> None:
    """Every evaluation the study used, in order: design point, load case, state, metrics (with units)."""
    from dfsm_core.units import label

    rows, offset = [], 0
    while True:
        page = _json(url, key, "GET", f"/v1/studies/{study_id}/evaluations", params={"offset": offset, "limit": 1000})
        rows += page["data"]
        offset += len(page["data"])
        if not page["data"] or offset >= page["count"]:
            break
    xs = list(dict.fromkeys(k for r in rows for k in (r["design_point"] or {})))
    ms = list(dict.fromkeys(k for r in rows for k in (r["metrics"] or {})))
    head = (["seq", "id", "fidelity", "state", "cached"] + [label(x) for x in xs]
            + ["mean_wind [m/s]", "seed"] + [label(m) for m in ms] + ["reason"])

    def cells(r):
        lc = r["load_case"] if isinstance(r["load_case"], dict) else {}
        return ([r["seq"], r["id"], r["fidelity"], r["state"], r["cached"]]
                + [(r["design_point"] or {}).get(x) for x in xs]
                + [lc.get("mean_wind"), lc.get("seed")] + [(r["metrics"] or {}).get(m) for m in ms]
                + [r.get("reason") or ""])

    if as_csv:
        fh = open(output, "w", newline="") if output else sys.stdout
        try:
            w = csv.writer(fh)
            w.writerow(head)
            for r in rows:
                w.writerow(["" if v is None else v for v in cells(r)])
        finally:
            if output:
                fh.close()
        if output:
            err.print(f"wrote {len(rows)} evaluations to {output}", highlight=False)
        return
    t = Table(title=f"{len(rows)} evaluations of study {study_id}")
    for col in head:
        t.add_column(escape(col), justify="right")
    for r in rows:
        t.add_row(*[escape(_fmt(v)) for v in cells(r)])
    out.print(t)


# ----------------------------------------------------------------------------- datasets
@datasets_app.command("upload")
def datasets_upload(files: List[Path] = typer.Argument(..., help="OpenFAST .outb/.out files, or .csv/.parquet tables."),
                    name: Optional[str] = typer.Option(None, help="Dataset name (default: the first file's)."),
                    url: str = _URL, key: str = _KEY) -> None:
    """Upload runs as one new dataset; prints its id."""
    missing = [f for f in files if not f.is_file()]
    if missing:
        _fail(f"file not found: {missing[0]}")
    handles = [open(f, "rb") for f in files]
    try:
        body = _json(url, key, "POST", "/v1/datasets", ok=(201,),
                     files=[("files", (f.name, h, "application/octet-stream")) for f, h in zip(files, handles)],
                     data={"name": name} if name else None)
    finally:
        for h in handles:
            h.close()
    err.print(f"dataset {body['id']} ({body['name']}): {len(body.get('files') or [])} file(s)", highlight=False)
    print(body["id"])


@datasets_app.command("list")
def datasets_list(url: str = _URL, key: str = _KEY) -> None:
    """The team's datasets (id, name, files)."""
    body = _json(url, key, "GET", "/v1/datasets", params={"limit": 1000})
    for d in body["data"]:
        print(f"{d['id']}\t{d['name']}\t{len(d.get('files') or [])} file(s)")


# ----------------------------------------------------------------------------- models
def _model_line(m: dict) -> str:
    s = m.get("summary") or {}
    winds = s.get("winds")
    return (f"model {m['id']} ({m['name']}): {m['status']}"
            + (f", bins {winds} m/s, max Re(eig) {_fmt(s.get('max_real_eig_grid'))} 1/s" if winds else "")
            + (f", error: {m['error']}" if m.get("error") else ""))


@models_app.command("fit")
def models_fit(dataset_ids: List[int] = typer.Argument(..., help="Datasets to fit on."),
               name: Optional[str] = typer.Option(None, help="Model name."),
               spec_file: Optional[Path] = typer.Option(None, "--spec", help="YAML/JSON file of FitSpec fields."),
               wait: bool = typer.Option(False, "--wait", help="Wait until the fit is done or failed."),
               interval: float = typer.Option(1.0, help="Polling interval with --wait [s]."),
               url: str = _URL, key: str = _KEY) -> None:
    """Fit a DFSM on the team's datasets as a job; prints the model id."""
    fit = {}
    if spec_file is not None:
        import yaml

        try:
            fit = yaml.safe_load(spec_file.read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            _fail(f"{spec_file}: cannot read fit spec ({exc})")
    body = {"dataset_ids": list(dataset_ids), "fit": fit, **({"name": name} if name else {})}
    m = _json(url, key, "POST", "/v1/models", ok=(201,), json=body)
    print(m["id"])
    while wait and m["status"] not in ("done", "failed"):
        time.sleep(interval)
        m = _json(url, key, "GET", f"/v1/models/{m['id']}")
    err.print(_model_line(m), highlight=False)
    if m["status"] == "failed":
        raise typer.Exit(code=2)


@models_app.command("upload")
def models_upload(file: Path = typer.Argument(..., help="A model file written by `dfsm fit` (.dfsm.npz)."),
                  name: Optional[str] = typer.Option(None, help="Model name (default: the file name)."),
                  url: str = _URL, key: str = _KEY) -> None:
    """Store a DFSM fitted elsewhere; prints its id (use it with `dfsm: {model_id: N}`)."""
    if not file.is_file():
        _fail(f"file not found: {file}")
    with open(file, "rb") as fh:
        m = _json(url, key, "POST", "/v1/models/upload", ok=(201,),
                  files=[("file", (file.name, fh, "application/octet-stream"))], data={"name": name} if name else None)
    err.print(_model_line(m), highlight=False)
    print(m["id"])


@models_app.command("download")
def models_download(model_id: int = typer.Argument(..., help="The model (done)."),
                    output: Optional[Path] = typer.Option(None, "-o", "--output",
                                                          help="File to write (default model_<id>.dfsm.npz)."),
                    url: str = _URL, key: str = _KEY) -> None:
    """Download a model file (`DFSM.load` reads it)."""
    r = _call(url, key, "GET", f"/v1/models/{model_id}/file")
    target = output or Path(f"model_{model_id}.dfsm.npz")
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(r.content)
    err.print(f"model {model_id}: {len(r.content)} bytes -> {target}", highlight=False)
    print(target)


@models_app.command("list")
def models_list(url: str = _URL, key: str = _KEY) -> None:
    """The team's models."""
    for m in _json(url, key, "GET", "/v1/models", params={"limit": 1000})["data"]:
        print(_model_line(m))


@models_app.command("show")
def models_show(model_id: int = typer.Argument(..., help="The model."),
                as_json: bool = typer.Option(False, "--json", help="Print the model with its fit report as JSON."),
                url: str = _URL, key: str = _KEY) -> None:
    """One model: status, bins, stability (the full fit report with --json)."""
    m = _json(url, key, "GET", f"/v1/models/{model_id}")
    print(json.dumps(m) if as_json else _model_line(m))


# ----------------------------------------------------------------------------- keys
def key_list(url: str = _URL, key: str = _KEY) -> None:
    """The team's API keys (prefixes; keys are never stored) over HTTP."""
    body = _json(url, key, "GET", "/v1/teams/me/keys")
    for k in body["data"]:
        print(f"{k['id']}\t{k.get('prefix', '')}\t{k.get('label') or ''}\t"
              f"{'revoked' if k.get('revoked_at') else 'active'}")


def key_revoke(key_id: int = typer.Argument(..., help="The key's id (`dfsm key list`)."),
               url: str = _URL, key: str = _KEY) -> None:
    """Revoke one of the team's API keys over HTTP."""
    _json(url, key, "DELETE", f"/v1/teams/me/keys/{key_id}")
    err.print(f"key {key_id} revoked", highlight=False)


def register(app: typer.Typer, key_app: typer.Typer) -> None:
    """Add the client commands to the ``dfsm`` app (``key list/revoke`` to its ``key`` group)."""
    app.command("submit")(submit)
    app.add_typer(studies_app, name="studies")
    app.command("optimum")(optimum)
    app.command("pareto")(pareto)
    app.command("evaluations")(evaluations)
    app.add_typer(datasets_app, name="datasets")
    app.add_typer(models_app, name="models")
    key_app.command("list")(key_list)
    key_app.command("revoke")(key_revoke)
