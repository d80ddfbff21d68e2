"""Benchmark: HF throughput of the real OpenFAST over 1 vs 2 Celery ``hifi`` workers.

A study on the ``openfast`` backend (IEA-15 UMaineSemi deck, ``../shared/bin/openfast``) whose
DFSM training stage orders ``--cases`` OpenFAST runs at once (one point x ``--cases`` seeds
of one mean wind, ``--duration`` s each): the control step fans them out as one chord of
``hifi`` tasks. With ``n`` hifi workers (each ``--pool=solo``, one OpenFAST at a time; a
separate worker serves ``control`` and ``lofi``), the throughput is runs / (last run finished
- first run started), from the evaluation rows' timestamps. Each configuration has its own
team (no result is shared) and its own seeds (no TurbSim-free shortcut: uniform wind).

Needs PostgreSQL and Redis (``DFSM_TEST_POSTGRES_URL``, ``DFSM_TEST_REDIS_URL``, defaults
127.0.0.1). The machine's load average is printed with the figures: on a machine shared with
other work the 2-worker figure is a lower bound of what two free cores give.

    python -m benchmarks.hf_throughput [--cases 4] [--duration 20] [--workers 1,2]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PG = os.environ.get("DFSM_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
REDIS = os.environ.get("DFSM_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
PEPPER = "benchmark-pepper"


def _shared() -> tuple[Path, Path]:
    env = os.environ.get("DFSM_SHARED_DATA")
    data = Path(env) if env else ROOT.parent / "shared" / "data"
    deck = data / "openfast-deck" / "IEA-15-240-RWT-UMaineSemi" / "IEA-15-240-RWT-UMaineSemi.fst"
    exe = (data / ".." / "bin" / "openfast").resolve()
    if not deck.is_file() or not exe.is_file():
        raise SystemExit(f"hf_throughput: needs {deck} and {exe}")
    return deck, exe


def _worker(env: dict, queues: str, name: str, log: Path) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "celery", "-A", "workers.celery_app", "worker", "-Q", queues,
                          "-c", "1", "--pool=solo", "-n", f"{name}@%h", "--without-mingle", "--without-gossip",
                          "--loglevel=INFO"], cwd=ROOT, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT)
    t0 = time.monotonic()
    while "ready." not in log.read_text():
        if p.poll() is not None or time.monotonic() - t0 > 600:
            raise SystemExit(f"worker {name} did not start: {log.read_text()[-2000:]}")
        time.sleep(0.2)
    return p


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=4, help="OpenFAST runs in the batch")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated s per run")
    ap.add_argument("--workers", default="1,2")
    args = ap.parse_args(argv)
    from sqlalchemy import create_engine, select, text
    from sqlalchemy.engine import make_url
    from sqlalchemy.pool import NullPool

    from service.store import repository as repo
    from service.store.models import Evaluation
    from service.store.schema import upgrade
    from service.store.session import make_engine, make_session_factory, session_scope
    from dfsm_core.study_spec import FileAccess
    from service.orchestration.studies import kick, submit_study
    from workers.celery_app import make_celery
    from workers.dispatch import CeleryDispatcher

    deck, exe = _shared()
    admin = create_engine(make_url(PG), isolation_level="AUTOCOMMIT", poolclass=NullPool)
    db = f"dfsm_bench_hf_{uuid.uuid4().hex[:8]}"
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{db}"'))
    url = make_url(PG).set(database=db).render_as_string(hide_password=False)
    prefix = f"dfsm_bench_{uuid.uuid4().hex[:8]}:"
    out: dict = {"cases": args.cases, "duration_s": args.duration, "runs": {}}
    tmp = Path(tempfile.mkdtemp(prefix="dfsm-hf-throughput-"))
    procs: list[subprocess.Popen] = []
    try:
        upgrade(url)
        engine = make_engine(url)
        sessions = make_session_factory(engine)
        env = {**os.environ, "DATABASE_URL": url, "REDIS_URL": REDIS, "DFSM_REDIS_KEY_PREFIX": prefix,
               "DFSM_ARTIFACT_DIR": str(tmp / "artifacts"), "DFSM_ENV": "test", "DFSM_API_KEY_PEPPER": PEPPER,
               "DFSM_OPENFAST": str(exe), "DFSM_HEARTBEAT_S": "2", "DFSM_SWEEP_INTERVAL_S": "2",
               "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
        os.environ["DFSM_REDIS_KEY_PREFIX"] = prefix
        from service.store.worker_settings import get_worker_settings

        get_worker_settings.cache_clear()
        dispatcher = CeleryDispatcher(make_celery(REDIS))
        procs.append(_worker(env, "control,lofi", "ctl", tmp / "ctl.log"))
        for k, n in enumerate(int(x) for x in args.workers.split(",")):
            hifi = [_worker(env, "hifi", f"hf{n}_{i}", tmp / f"hf{n}_{i}.log") for i in range(n)]
            procs.extend(hifi)
            spec = {"name": f"throughput_{n}", "kind": "controller", "fidelity": "multi",
                    "variables": [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18}],
                    "load_cases": {"mean_winds": [14], "seeds": [100 * k + j + 1 for j in range(args.cases)],
                                   "duration": args.duration, "transient": 5},
                    "hf": {"backend": "openfast", "deck": str(deck), "executable": str(exe),
                           "initial_conditions": "iea15"},
                    "dfsm": {"build": {"fit": {"transient": 5, "min_duration": 10}}},
                    "optimizer": {"trust_region": {"max_iter": 1}, "max_hf": 1}}
            with session_scope(sessions) as s:
                team = repo.create_team(s, f"bench-{n}-{uuid.uuid4().hex[:6]}")
                sid = submit_study(s, team.id, spec, files=FileAccess()).id  # the operator's own paths
            load0 = os.getloadavg()
            t0 = time.time()
            kick(dispatcher, sid)
            rows = []
            while time.time() - t0 < 3600:
                with session_scope(sessions) as s:
                    rows = sorted(s.scalars(select(Evaluation).where(Evaluation.team_id == team.id,
                                                                     Evaluation.fidelity == "high")),
                                  key=lambda r: r.id)[:args.cases]  # the training batch
                    done = [r for r in rows if r.state in ("done", "failed")]
                    snap = [(r.state, r.started_at, r.finished_at, r.reason) for r in rows]
                if len(rows) >= args.cases and len(done) == len(rows):
                    break
                time.sleep(1.0)
            load1 = os.getloadavg()
            failed = [x[3] for x in snap if x[0] == "failed"]
            start = min(x[1] for x in snap)
            end = max(x[2] for x in snap)
            span = (end - start).total_seconds()
            per_run = [(x[2] - x[1]).total_seconds() for x in snap]
            out["runs"][str(n)] = {"hifi_workers": n, "runs": len(snap), "failed": len(failed),
                                   "span_s": round(span, 1), "runs_per_hour": round(3600 * len(snap) / span, 1),
                                   "mean_run_wall_s": round(sum(per_run) / len(per_run), 1),
                                   "loadavg_before": [round(v, 2) for v in load0],
                                   "loadavg_after": [round(v, 2) for v in load1]}
            print(f"{n} hifi worker(s): {len(snap)} OpenFAST runs of {args.duration:g} s in {span:.0f} s "
                  f"({3600 * len(snap) / span:.0f} runs/h; mean run {sum(per_run) / len(per_run):.0f} s); "
                  f"load {load0[0]:.1f} -> {load1[0]:.1f}" + (f"; FAILED: {failed[0][:300]}" if failed else ""))
            with session_scope(sessions) as s:
                from service.orchestration.studies import cancel_study

                try:
                    cancel_study(s, team.id, sid)
                except Exception:  # noqa: BLE001 - finished already
                    pass
            for p in hifi:
                p.terminate()
                try:
                    p.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        r = out["runs"]
        if "1" in r and "2" in r:
            out["speedup_2_vs_1"] = round(r["2"]["runs_per_hour"] / r["1"]["runs_per_hour"], 3)
            print(f"speed-up with 2 hifi workers: {out['speedup_2_vs_1']:.2f}x (goal >= 1.8x)")
        out["nproc"] = os.cpu_count()
        engine.dispose()
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)'))
        admin.dispose()
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
