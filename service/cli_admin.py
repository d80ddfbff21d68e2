"""Service commands of ``dfsm``: database, teams, keys, server.

Registered into the ``dfsm`` app by :func:`register` (called by :mod:`service.cli`)::

    dfsm db upgrade [--url URL] [--revision head]   apply the shipped migrations
    dfsm db current [--url URL]                     schema revision vs the head (exit 1 if behind)
    dfsm db downgrade REVISION [--url URL]          migrate down (``base`` = empty)
    dfsm team create NAME [--label L]               new team; prints its first API key once
    dfsm team list                                  teams by id
    dfsm key create TEAM [--label L]                another key for TEAM; prints it once
    dfsm serve [--host H] [--port P]                the API (uvicorn); refuses an old schema
    dfsm worker [--queues control,lofi,hifi]        a Celery worker (needs REDIS_URL)
    dfsm run STUDY.yaml [--json]                    run a whole study here, print the optimum
    dfsm hf list | pull ID | push ID FILES...       HF requests over HTTP (:mod:`service.cli_hf`)

The database is the one of the settings (``DFSM_DATABASE_URL`` / ``DATABASE_URL`` or the
embedded SQLite default) unless ``--url`` is given. Keys go to stdout alone on their line
(``KEY=$(dfsm team create acme)``); everything else goes to stderr. Exit code 2 on errors.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from .cli_client import register as register_client
from .cli_common import EXIT_INFEASIBLE, _converged_text, _fmt, optimum_table

__all__ = ["register"]

err = Console(stderr=True, soft_wrap=True)

db_app = typer.Typer(rich_markup_mode=None, no_args_is_help=True, help="Database schema (Alembic migrations).")
team_app = typer.Typer(rich_markup_mode=None, no_args_is_help=True, help="Teams (every study, dataset and result belongs to one).")
key_app = typer.Typer(rich_markup_mode=None, no_args_is_help=True,
                      help="Team API keys: create (on the database) | list, revoke (over HTTP, DFSM_URL/DFSM_API_KEY).")

_URL_HELP = "Database URL (default: DFSM_DATABASE_URL / DATABASE_URL / the embedded SQLite file)."


def _fail(msg: str) -> None:
    err.print(f"[bold red]error:[/] {msg}", highlight=False)
    raise typer.Exit(code=2)


def _settings(url: Optional[str] = None):
    from pydantic import ValidationError

    from .store.settings import Settings

    try:
        return Settings(database_url=url) if url else Settings()
    except ValidationError as exc:
        _fail(f"invalid settings: {exc.errors()[0].get('msg', exc)}")


def _checked_sessions(settings):
    """A session factory on a reachable database whose schema is at head (else exit 2)."""
    from sqlalchemy.exc import OperationalError

    from .store.schema import SchemaError, check_schema
    from .store.session import make_engine, make_session_factory, redact_url

    engine = make_engine(settings.database_url)
    try:
        check_schema(engine)
    except SchemaError as exc:
        engine.dispose()
        _fail(str(exc))
    except OperationalError as exc:
        engine.dispose()
        _fail(f"cannot reach the database {redact_url(settings.database_url)}: {exc.orig}")
    return engine, make_session_factory(engine)


@db_app.command("upgrade")
def db_upgrade(
    url: Optional[str] = typer.Option(None, "--url", help=_URL_HELP),
    revision: str = typer.Option("head", help="Target revision."),
) -> None:
    """Create or upgrade the schema by applying the shipped migrations."""
    from sqlalchemy.exc import SQLAlchemyError

    from .store.schema import head_revisions, upgrade
    from .store.session import redact_url

    settings = _settings(url)
    try:
        upgrade(settings.database_url, revision)
    except SQLAlchemyError as exc:
        _fail(f"upgrade of {redact_url(settings.database_url)} failed: {getattr(exc, 'orig', None) or exc}")
    except Exception as exc:  # alembic CommandError (unknown revision, ...)
        _fail(f"upgrade of {redact_url(settings.database_url)} failed: {exc}")
    target = ",".join(head_revisions()) if revision == "head" else revision
    err.print(f"database {redact_url(settings.database_url)} is at revision {target}", highlight=False)


@db_app.command("current")
def db_current(url: Optional[str] = typer.Option(None, "--url", help=_URL_HELP)) -> None:
    """Print the database's schema revision and the head; exit 1 when they differ."""
    from sqlalchemy.exc import OperationalError

    from .store.schema import UPGRADE_COMMAND, schema_status
    from .store.session import make_engine, redact_url

    settings = _settings(url)
    engine = make_engine(settings.database_url)
    try:
        st = schema_status(engine)
    except OperationalError as exc:
        _fail(f"cannot reach the database {redact_url(settings.database_url)}: {exc.orig}")
    finally:
        engine.dispose()
    print(f"current: {','.join(st.current) or '(empty)'}  head: {','.join(st.heads)}")
    if not st.at_head:
        err.print(f"the schema is not at head: run `{UPGRADE_COMMAND}`")
        raise typer.Exit(code=1)


@db_app.command("downgrade")
def db_downgrade(
    revision: str = typer.Argument(..., help="Target revision; 'base' drops every table."),
    url: Optional[str] = typer.Option(None, "--url", help=_URL_HELP),
) -> None:
    """Migrate the schema down to REVISION."""
    from .store.schema import downgrade
    from .store.session import redact_url

    settings = _settings(url)
    try:
        downgrade(settings.database_url, revision)
    except Exception as exc:  # noqa: BLE001
        _fail(f"downgrade of {redact_url(settings.database_url)} failed: {exc}")
    err.print(f"database {redact_url(settings.database_url)} is at revision {revision}", highlight=False)


@team_app.command("create")
def team_create(
    name: str = typer.Argument(..., help="Team name (unique, at most 100 characters)."),
    label: Optional[str] = typer.Option("initial", help="Label of the first API key."),
    url: Optional[str] = typer.Option(None, "--url", help=_URL_HELP),
) -> None:
    """Create a team and its first API key; the key is printed once, on stdout."""
    from .store import repository as repo
    from .store.session import session_scope

    settings = _settings(url)
    engine, sessions = _checked_sessions(settings)
    try:
        with session_scope(sessions) as s:
            team = repo.create_team(s, name)
            _, key = repo.create_api_key(s, team.id, settings.pepper(), label=label)
            team_id = team.id
    except (repo.Conflict, ValueError) as exc:
        _fail(str(exc))
    finally:
        engine.dispose()
    err.print(f"team {name!r} created (id {team_id}); its API key, shown only now:", highlight=False)
    print(key)


@team_app.command("list")
def team_list(url: Optional[str] = typer.Option(None, "--url", help=_URL_HELP)) -> None:
    """List the teams (id and name)."""
    from .store import repository as repo
    from .store.session import session_scope

    engine, sessions = _checked_sessions(_settings(url))
    try:
        with session_scope(sessions) as s:
            for t in repo.list_teams(s):
                print(f"{t.id}\t{t.name}")
    finally:
        engine.dispose()


@key_app.command("create")
def key_create(
    team: str = typer.Argument(..., help="Team name."),
    label: Optional[str] = typer.Option(None, help="What the key is for."),
    url: Optional[str] = typer.Option(None, "--url", help=_URL_HELP),
) -> None:
    """Issue another API key for TEAM; the key is printed once, on stdout."""
    from .store import repository as repo
    from .store.session import session_scope

    settings = _settings(url)
    engine, sessions = _checked_sessions(settings)
    try:
        with session_scope(sessions) as s:
            t = repo.get_team_by_name(s, team)
            _, key = repo.create_api_key(s, t.id, settings.pepper(), label=label)
    except repo.NotFound:
        _fail(f"no team named {team!r} (create it with `dfsm team create {team}`)")
    finally:
        engine.dispose()
    err.print(f"new API key for team {team!r}, shown only now:", highlight=False)
    print(key)


def serve(
    host: str = typer.Option("127.0.0.1", help="Interface to listen on."),
    port: int = typer.Option(8000, help="TCP port."),
    log_level: str = typer.Option("info", help="uvicorn log level."),
    workers: int = typer.Option(1, min=1, help="API processes. More than 1 needs DFSM_REDIS_URL: the studies then "
                                               "run on Celery workers, not in the API (the in-process executor "
                                               "runs in one process)."),
) -> None:
    """Run the API with uvicorn (docs at /docs). Refuses a database whose schema is not at head."""
    from sqlalchemy.exc import OperationalError

    from .app import create_app
    from .store.schema import SchemaError
    from .store.session import redact_url

    settings = _settings()
    try:
        app = create_app(settings)
    except SchemaError as exc:
        _fail(str(exc))
    except OperationalError as exc:
        _fail(f"cannot reach the database {redact_url(settings.database_url)}: {exc.orig}")
    import uvicorn

    err.print(f"serving on http://{host}:{port} (docs: http://{host}:{port}/docs), database "
              f"{redact_url(settings.database_url)}", highlight=False)
    if workers == 1:
        uvicorn.run(app, host=host, port=port, log_level=log_level)
        return
    if not settings.redis_url:
        _fail("--workers > 1 needs DFSM_REDIS_URL (Celery runs the studies); without it the in-process "
              "executor runs studies in the API process, so serve with one worker")
    app.state.db.engine.dispose()  # each worker process builds its own app from the same environment
    uvicorn.run("service.app:create_app", factory=True, host=host, port=port, log_level=log_level, workers=workers)


def worker(
    queues: str = typer.Option("control,lofi,hifi", "--queues", "-Q",
                               help="Comma-separated queues to consume: control, lofi, hifi."),
    concurrency: Optional[int] = typer.Option(None, "--concurrency", "-c",
                                              help="Worker processes (default: the number of CPUs)."),
    pool: str = typer.Option("prefork", "--pool", help="prefork (enforces time limits), solo or threads."),
    loglevel: str = typer.Option("INFO", "--loglevel", help="Log level."),
    hostname: Optional[str] = typer.Option(None, "--hostname", "-n", help="Worker node name (default dfsm-<queues>@%h)."),
) -> None:
    """Run a Celery worker on the given queues (needs REDIS_URL and a migrated database).

    A worker that consumes ``control`` also runs the sweeper (lost work is put back). HF
    simulations scale out with more ``hifi`` workers on any number of machines; all workers
    need the same DATABASE_URL, REDIS_URL and a shared DFSM_ARTIFACT_DIR.
    """
    from service.store.worker_settings import QUEUES

    settings = _settings()
    if not settings.redis_url:
        _fail("dfsm worker needs REDIS_URL (the Celery broker), e.g. REDIS_URL=redis://127.0.0.1:6379/0; "
              "without it `dfsm serve` and `dfsm run` run the tasks in-process")
    names = [q.strip() for q in queues.split(",") if q.strip()]
    unknown = [q for q in names if q not in QUEUES]
    if not names or unknown:
        _fail(f"--queues: unknown queue {unknown[0]!r}; the queues are {', '.join(QUEUES)}" if unknown
              else f"--queues: give at least one of {', '.join(QUEUES)}")
    if pool not in ("prefork", "solo", "threads"):
        _fail(f"--pool must be prefork, solo or threads; got {pool!r}")
    engine, _ = _checked_sessions(settings)
    engine.dispose()
    from workers.celery_app import app as celery_app

    argv = ["worker", "-Q", ",".join(names), f"--pool={pool}", f"--loglevel={loglevel}",
            "-n", hostname or f"dfsm-{'-'.join(names)}@%h"]
    if concurrency is not None:
        argv += ["-c", str(concurrency)]
    from .store.session import redact_url

    err.print(f"worker on queues {', '.join(names)}, database {redact_url(settings.database_url)}", highlight=False)
    celery_app.worker_main(argv=argv)


def _embedded_sessions(settings):
    """Sessions on the run database; an embedded SQLite file without schema is migrated first."""
    from sqlalchemy.exc import OperationalError

    from .store.schema import SchemaError, check_schema, schema_status, upgrade
    from .store.session import make_engine, make_session_factory, redact_url

    engine = make_engine(settings.database_url)
    try:
        if settings.is_sqlite and schema_status(engine).empty:
            err.print(f"creating the database {redact_url(settings.database_url)} (dfsm db upgrade)", highlight=False)
            upgrade(settings.database_url)
        check_schema(engine)
    except SchemaError as exc:
        engine.dispose()
        _fail(str(exc))
    except OperationalError as exc:
        engine.dispose()
        _fail(f"cannot reach the database {redact_url(settings.database_url)}: {exc.orig}")
    return engine, make_session_factory(engine)


def run(
    study_file: Path = typer.Argument(..., metavar="STUDY.yaml", help="Study specification (YAML or JSON)."),
    db: Optional[str] = typer.Option(None, "--db", help="Database URL (default: DFSM_DATABASE_URL, else the "
                                                        "embedded SQLite file ./.dfsm/dfsm.db)."),
    team: str = typer.Option("local", "--team", envvar="DFSM_TEAM",
                             help="Team the study belongs to (created if missing; env DFSM_TEAM; "
                                  "`dfsm team list` shows it)."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as one JSON object."),
) -> None:
    """Run a whole study on this machine and print the optimum.

    Needs no Redis and no PostgreSQL: the study, its iterations and every HF evaluation go
    to the embedded SQLite database (./.dfsm, shared with `dfsm serve`), and the tasks run
    in this process, exactly as Celery workers would run them. HF evaluations already in
    the database (same team) are reused. Ctrl-C cancels the study.
    """
    import json
    import time

    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    from dfsm_core.studies import FileAccess, load_study

    from .store.artifacts import ArtifactStore
    from .store import repository as repo
    from .store.session import redact_url, session_scope
    from .orchestration import studies as svc

    try:
        spec = load_study(study_file.resolve())
    except (ValueError, OSError) as exc:
        _fail(str(exc))
    import logging

    cfg_log = logging.getLogger("service.store.settings")
    was = cfg_log.disabled
    cfg_log.disabled = True  # the API key pepper does not matter to a local run
    try:
        settings = _settings(db)
    finally:
        cfg_log.disabled = was
    engine, sessions = _embedded_sessions(settings)
    from workers.executor import InProcessExecutor

    try:
        with session_scope(sessions) as s:
            try:
                t = repo.get_team_by_name(s, team)
                created = False
            except repo.NotFound:
                t = repo.create_team(s, team)
                created = True
            study = svc.submit_study(s, t.id, spec.to_dict(), artifacts=ArtifactStore(settings.artifact_dir),
                                       settings=settings, files=FileAccess())  # the user's own files
            study_id, team_id = study.id, t.id
        err.print(f"study {study_id} of team {team!r}{' (team created)' if created else ''} in "
                  f"{redact_url(settings.database_url)}", highlight=False)
        executor = InProcessExecutor(sessions, ArtifactStore(settings.artifact_dir).ensure())
        svc.kick(executor, study_id)
        t0 = time.perf_counter()
        quiet = as_json or not err.is_terminal
        progress = Progress(SpinnerColumn(), TextColumn("[bold]{task.description}"), TextColumn("{task.fields[info]}"),
                            TimeElapsedColumn(), console=err, disable=quiet, transient=True)
        last = {"line": None}

        def show(label: str) -> None:
            with session_scope(sessions) as s:
                st = repo.get_study(s, study_id)
                p = dict(st.progress or {})
            best = (p.get("best") or {}).get("objective")
            info = (f"iteration {p.get('iteration', 0)}  HF {p.get('n_hf', 0)}  LF {p.get('n_lf', 0)}"
                    + (f"  radius {p['radius']:.3g}" if isinstance(p.get("radius"), float) else "")
                    + (f"  best {best:.6g}" if isinstance(best, float) else ""))
            shown = svc.public_status(st.status, p)
            progress.update(task, description=f"study {study_id} {shown}: {p.get('phase', '')}", info=info)
            if quiet and not as_json and info != last["line"]:
                err.print(f"study {study_id}: {p.get('phase', '')}  {info}", highlight=False)
                last["line"] = info

        with progress:
            task = progress.add_task(f"study {study_id} queued", info="", total=None)
            try:
                executor.run_pending(on_task=show)
            except KeyboardInterrupt:
                with session_scope(sessions) as s:
                    svc.cancel_study(s, team_id, study_id)
                _fail(f"interrupted: study {study_id} cancelled (its HF evaluations are kept for the next run)")
        wall = time.perf_counter() - t0
        with session_scope(sessions) as s:
            st = repo.get_study(s, study_id)
            status, error, prog = st.status, st.error, dict(st.progress or {})
            rows = svc.study_rows(st)
            from .store.models import Evaluation

            cached = sum(1 for r in rows if (s.get(Evaluation, r).study_id or 0) != study_id)
    finally:
        engine.dispose()
    opt = prog.get("optimum")
    front = prog.get("ccd")
    if as_json:
        print(json.dumps({"study_id": study_id, "team": team, "status": status, "error": error, "wall_s": wall,
                          "hf_rows": len(rows), "hf_rows_cached": cached, "optimum": opt,
                          **({"pareto": [p for p in front["points"] if p["on_front"]]} if front else {})},
                         default=lambda v: None))
    if status == "awaiting_hf" and prog.get("hf_requests"):
        ids = ", ".join(str(i) for i in prog["hf_requests"])
        _fail(f"study {study_id} waits for the results of HF request(s) {ids} (hf backend "
              f"{spec.hf_backend!r}): serve this database with `dfsm serve`, answer them with "
              f"`dfsm hf pull ID` / `dfsm hf push ID FILES...`; the study then resumes in the server")
    if status != "done" or not (opt or front):
        _fail(f"study {study_id} {status}: {error or prog.get('message') or 'no optimum'}")
    infeasible = bool(opt) and not opt.get("feasible")
    if as_json:
        if infeasible:
            raise typer.Exit(code=EXIT_INFEASIBLE)
        return
    if front:
        _print_front(study_id, spec, front, wall)
        return
    from rich.console import Console

    Console().print(optimum_table(opt, title=f"study {study_id} ({spec.name}, fidelity {spec.fidelity}, team "
                                             f"{team!r})", objectives=spec.objectives,
                                  converged=_converged_text(opt, spec), extra=[("HF rows (cached)", f"{len(rows)} ({cached})"),
                                         ("wall time [s]", f"{wall:.1f}")]))
    print(f"optimum: {json.dumps(opt['x'])}")
    print(f"converged: {_converged_text(opt, spec)}")
    print(f"objective: {opt.get('objective')}  status {opt.get('status')}: {opt.get('message')}")
    if infeasible:
        err.print(f"study {study_id}: no feasible point found (max scaled violation "
                  f"{_fmt(opt.get('max_violation'))}); the point shown is the least infeasible", highlight=False)
        raise typer.Exit(code=EXIT_INFEASIBLE)



def _print_front(study_id: int, spec, front: dict, wall: float) -> None:
    """The combined Pareto front of a ccd study."""
    import json

    from rich.console import Console
    from rich.table import Table

    names = [o.name for o in spec.objectives]
    pts = [p for p in front["points"] if p["on_front"]]
    table = Table(title=f"Pareto front of study {study_id} ({spec.name}): {len(pts)} of {len(front['points'])} "
                        f"points, {wall:.1f} s")
    for col in [front["plant_variable"]] + [v.name for v in spec.variables] + names + ["converged"]:
        table.add_column(col, justify="right")
    for p in pts:
        conv = p.get("converged")
        table.add_row(_fmt(p["design"]), *[_fmt(p["x"].get(v.name)) for v in spec.variables],
                      *[_fmt(p["objectives"].get(n)) for n in names],
                      "yes" if conv else ("?" if conv is None else "no"))
    Console().print(table)
    for p in pts:
        if p.get("converged") is False:
            print(f"not converged: {p['label']}: {p.get('message')}")
    best = front.get("best_design_index")
    if best is not None:
        print(f"best design: {front['plant_variable']} = {front['designs'][best]}")
    print(f"pareto: {json.dumps([{'x': p['x'], 'objectives': p['objectives']} for p in pts], default=lambda v: None)}")


def register(app: typer.Typer) -> None:
    """Add the service commands (``db``, ``team``, ``key``, ``serve``, ``worker``, ``run``) to the ``dfsm`` app."""
    app.add_typer(db_app, name="db")
    app.add_typer(team_app, name="team")
    app.add_typer(key_app, name="key")
    app.command("serve")(serve)
    app.command("worker")(worker)
    app.command("run")(run)
    from .cli_hf import hf_app

    app.add_typer(hf_app, name="hf")
    register_client(app, key_app)
