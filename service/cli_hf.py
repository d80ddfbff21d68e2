"""``dfsm hf``: answer the HF requests of ``external`` studies from an HPC machine.

Talks to a running service over HTTP (no database, no queue)::

    dfsm hf list [--status pending] [--study ID]       the team's requests
    dfsm hf pull REQUEST_ID [-o DIR] [--no-extract]    download (and unpack) the bundle
    dfsm hf push REQUEST_ID FILE [FILE ...]            upload one OpenFAST output per case
    dfsm hf push REQUEST_ID --runs-dir DIR             ... taking DIR/<run_name>.outb per case
    dfsm hf agent --work DIR [--deck T.fst] [--submit 'sbatch {script}'] [--once]
                                                       answer requests unattended (service/hf_agent.py)

The server is ``--url`` (or ``$DFSM_URL``, default ``http://127.0.0.1:8000``), the team API
key ``--key`` (or ``$DFSM_API_KEY``). Exit code 2 with the server's message on any refusal.
"""
from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

__all__ = ["hf_app"]

err = Console(stderr=True, soft_wrap=True)

hf_app = typer.Typer(rich_markup_mode=None, no_args_is_help=True,
                     help="HF requests of external studies: list, download the bundle, upload the OpenFAST outputs.")

_URL = typer.Option("http://127.0.0.1:8000", "--url", envvar="DFSM_URL", help="The service ($DFSM_URL).")
_KEY = typer.Option(..., "--key", envvar="DFSM_API_KEY", help="The team's API key ($DFSM_API_KEY).")


def _fail(msg: str) -> None:
    err.print(f"[bold red]error:[/] {msg}", highlight=False)
    raise typer.Exit(code=2)


def _client(url: str, key: str):
    """An HTTP client on the service with the team's key (tests replace this)."""
    import httpx

    return httpx.Client(base_url=url.rstrip("/"), headers={"Authorization": f"Bearer {key}"},
                        timeout=httpx.Timeout(30.0, read=600.0, write=600.0))


def _detail(r) -> str:
    try:
        d = r.json().get("detail")
    except ValueError:
        d = r.text
    if isinstance(d, list):  # request validation: FastAPI's list of field errors
        d = "; ".join(f"{'.'.join(str(x) for x in e.get('loc', []))}: {e.get('msg')}" for e in d)
    return f"{r.status_code}: {d}"


def _get(client, path: str, **params) -> dict:
    import httpx

    try:
        r = client.get(path, params={k: v for k, v in params.items() if v is not None})
    except httpx.HTTPError as exc:
        _fail(f"cannot reach the service: {exc}")
    if r.status_code != 200:
        _fail(_detail(r))
    return r.json()


def _describe(req: dict) -> None:
    design = ", ".join(f"{k}={v:g}" for k, v in (req.get("design", {}).get("controller") or {}).items())
    err.print(f"HF request {req['id']} of study {req['study_id']} ({req['status']}); design: {design or '-'}",
              highlight=False)
    for c in req["cases"]:
        err.print(f"  {c['case_id']}: run {c.get('run_name') or '-'}, {c['mean_wind']:g} m/s, seed {c['seed']}, "
                  f"{c['duration']:g} s -> upload {c['expected_files'][0]}", highlight=False)


@hf_app.command("list")
def hf_list(status: Optional[str] = typer.Option("pending", help="Only this status (pending, uploaded, done); "
                                                                 "'all' for every request."),
            study: Optional[int] = typer.Option(None, help="Only this study's requests."),
            as_json: bool = typer.Option(False, "--json", help="Print the list as JSON."),
            url: str = _URL, key: str = _KEY) -> None:
    """The team's HF requests (default: the pending ones)."""
    with _client(url, key) as c:
        body = _get(c, "/v1/hf-requests", status=None if status == "all" else status, study_id=study, limit=1000)
    if as_json:
        print(json.dumps(body))
        return
    if not body["data"]:
        err.print("no HF requests", highlight=False)
    for req in body["data"]:
        _describe(req)
        print(req["id"])


@hf_app.command("pull")
def hf_pull(request_id: int = typer.Argument(..., help="The HF request."),
            output: Path = typer.Option(Path("."), "-o", "--output", help="Folder for the bundle."),
            extract: bool = typer.Option(True, "--extract/--no-extract",
                                         help="Also unpack it into OUTPUT/hf_request_<id>/."),
            url: str = _URL, key: str = _KEY) -> None:
    """Download the bundle of a request (manifest.json, README.txt, DISCON.IN, inputs per case)."""
    import httpx

    output.mkdir(parents=True, exist_ok=True)
    target = output / f"hf_request_{request_id}.zip"
    part = target.with_name(target.name + ".part")
    with _client(url, key) as c:
        req = _get(c, f"/v1/hf-requests/{request_id}")
        try:
            with c.stream("GET", f"/v1/hf-requests/{request_id}/bundle") as r:
                if r.status_code != 200:
                    r.read()
                    _fail(_detail(r))
                with open(part, "wb") as fh:
                    for chunk in r.iter_bytes():
                        fh.write(chunk)
        except httpx.HTTPError as exc:
            part.unlink(missing_ok=True)
            _fail(f"download failed: {exc}")
    part.replace(target)
    _describe(req)
    where = target
    if extract:
        where = output / f"hf_request_{request_id}"
        with zipfile.ZipFile(target) as zf:
            zf.extractall(where)
        err.print(f"unpacked into {where} (read README.txt there)", highlight=False)
    print(where)


def _from_runs_dir(req: dict, runs_dir: Path) -> list[tuple[str, Path]]:
    out = []
    for c in req["cases"]:
        name = c.get("run_name")
        found = [runs_dir / f"{name}{ext}" for ext in (".outb", ".out") if name and (runs_dir / f"{name}{ext}").is_file()]
        if not found:
            _fail(f"--runs-dir: no {name}.outb or {name}.out in {runs_dir} for case {c['case_id']}")
        out.append((f"{c['case_id']}{found[0].suffix}", found[0]))
    return out


@hf_app.command("push")
def hf_push(request_id: int = typer.Argument(..., help="The HF request."),
            files: Optional[List[Path]] = typer.Argument(None, help="OpenFAST outputs, one per case, named "
                                                                    "<case_id>.outb (or .out)."),
            runs_dir: Optional[Path] = typer.Option(None, "--runs-dir", help="Take each case's output from "
                                                    "DIR/<run_name>.outb (or .out) and send it as <case_id>.outb."),
            url: str = _URL, key: str = _KEY) -> None:
    """Upload the OpenFAST outputs of a request; the server checks them all, stores them and resumes the study."""
    import httpx

    if bool(files) == (runs_dir is not None):
        _fail("give the output files, or --runs-dir, not both")
    with _client(url, key) as c:
        if runs_dir is not None:
            pairs = _from_runs_dir(_get(c, f"/v1/hf-requests/{request_id}"), runs_dir)
        else:
            pairs = [(p.name, p) for p in files]
            missing = [str(p) for _, p in pairs if not p.is_file()]
            if missing:
                _fail(f"file not found: {missing[0]}")
        handles = [open(p, "rb") for _, p in pairs]
        try:
            r = c.post(f"/v1/hf-requests/{request_id}/results",
                       files=[("files", (name, fh, "application/octet-stream")) for (name, _), fh in zip(pairs, handles)])
        except httpx.HTTPError as exc:
            _fail(f"upload failed: {exc}")
        finally:
            for fh in handles:
                fh.close()
    if r.status_code != 200:
        _fail(_detail(r))
    body = r.json()
    err.print(f"HF request {request_id}: {len(body.get('uploads') or [])} file(s) accepted, status {body['status']}; "
              f"study {body['study_id']} resumes", highlight=False)
    for u in body.get("uploads") or []:
        err.print(f"  {u['file']} -> case {u['case_id']} (evaluation {u['evaluation_id']})", highlight=False)
    print(body["status"])


@hf_app.command("agent")
def hf_agent(work: Path = typer.Option(Path("hf-agent"), "--work", help="The agent's folder (state, bundles, "
                                       "case decks, outputs); keep it to resume after a restart."),
             deck: Optional[Path] = typer.Option(None, "--deck", help="Template OpenFAST deck (.fst) to write the "
                                                 "case decks from (else the bundles' own decks)."),
             openfast: str = typer.Option("openfast", "--openfast", envvar="DFSM_OPENFAST",
                                          help="OpenFAST executable the job scripts run ($DFSM_OPENFAST)."),
             submit: str = typer.Option("sh {script}", "--submit", help="Command submitting one job script: "
                                        "'sh {script}' (here), 'sbatch {script}', 'qsub {script}'; {script}, "
                                        "{case}, {dir} are substituted."),
             jobs: int = typer.Option(1, "--jobs", min=1, help="Cases running at once."),
             poll: float = typer.Option(10.0, "--poll", min=0.05, help="Seconds between polls."),
             job_timeout: float = typer.Option(86400.0, "--job-timeout", help="Longest wait for one case [s]."),
             once: bool = typer.Option(False, "--once", help="Stop when no request is pending."),
             url: str = _URL, key: str = _KEY) -> None:
    """Answer the team's pending HF requests unattended: run each case, wait, upload the outputs."""
    from .hf_agent import Agent, AgentError

    if deck is not None and not deck.is_file():
        _fail(f"--deck: {deck} not found")
    with _client(url, key) as c:
        agent = Agent(c, work, openfast=openfast, submit=submit, deck=deck, jobs=jobs, job_timeout_s=job_timeout,
                      poll_s=poll, echo=lambda m: err.print(m, highlight=False))
        try:
            done = agent.run(once=once)
        except AgentError as exc:
            _fail(str(exc))
    for rid, status in done.items():
        print(f"{rid} {status}")
