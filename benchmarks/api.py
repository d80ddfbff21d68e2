"""Benchmark: poll and submit latency of the REST API while a study is being computed.

The service runs as in production, on this machine (every process is named in the output):

- the API: uvicorn serving ``service.app:create_app`` with ``--api-workers`` processes
  (default 2, one per core; with Redis set the app is stateless: no executor runs in it);
- a fresh PostgreSQL database (created through ``--pg-admin-url``, migrated with ``dfsm db
  upgrade``, dropped at the end) and Redis (``--redis-url``; every key under a private
  prefix, deleted at the end);
- one Celery worker (``dfsm worker`` on the control, lofi and hifi queues, ``--worker-concurrency``
  pool processes at ``nice --worker-nice``: it is the background load) computing the
  running study, the paper's multi-fidelity controller study (``examples/controller_mf.yaml``,
  minutes of work: it is still running when the measurement ends, the output says so).

The load: ``--clients`` concurrent clients (default 50) in this process, each with its own
keep-alive HTTP/1.1 connection (a minimal client on asyncio streams: httpx spends about 2 ms
of CPU per request, as much as the server, on the same two cores). Once the worker computes
the study and every client made two warm-up requests:

1. **polls and submits**: every client polls every ``--poll-interval`` seconds (default
   0.25 s, from a random phase), alternately ``GET /v1/studies/{id}`` and
   ``GET /v1/studies/{id}/iterations?after=<last seq seen>``, ``--polls`` times, and at one
   random slot in the middle submits a small study instead (``POST /v1/studies``). Latency
   is measured from the *scheduled* send time (a late answer delays the next request and
   that delay is counted: no coordinated omission). These are the headline figures.
2. **submit burst**: ``--burst`` studies submitted at the same instant over separate connections.
3. **closed loop**: every client sends ``--closed-polls`` study polls back to back (no
   pause): the throughput ceiling; its latency is clients / throughput (Little's law).

The load average (the machine is shared) and the CPU seconds each role used during phase 1
are reported. Phase 1 is repeated ``--rounds`` times (default 5): ``poll_p99_ms`` and ``submit_p99_ms``
are the median over the rounds of each round's p99, ``*_p99_worst_ms`` the worst round. The
API runs with ``DFSM_SERVER_TIMING=1``: each answer says how long the request spent in the app
(``Server-Timing``), so the output splits each p99 into the time in the app (handlers,
database, thread pool) and the rest (event loop, sockets, the OS scheduler). Last line: one
JSON object with ``poll_p50_ms``, ``poll_p99_ms``, ``submit_p50_ms``, ``submit_p99_ms``,
``clients`` and the other figures.

    python -m benchmarks.api [--clients 50] [--poll-interval 0.25] [--polls 40] [--rounds 5] [--api-workers 2]
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any, Optional

import httpx
import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
STUDY_FILE = ROOT / "examples" / "controller_mf.yaml"
#: What the clients submit: a small study (its work only queues behind the running one).
SMALL_STUDY = {
    "name": "api-bench", "kind": "controller", "fidelity": "multi",
    "variables": [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18},
                  {"name": "zeta_pc", "lower": 0.6, "upper": 3.0, "x0": 2.2}],
    "objectives": ["del_t"], "constraints": [{"name": "overspeed_ratio", "upper": 1.25}],
    "load_cases": {"mean_winds": [14], "seeds": 1, "duration": 120, "transient": 30},
    "dfsm": {"build": {"fit": {"transient": 30, "min_duration": 30}}},
    "optimizer": {"trust_region": {"max_iter": 2, "lf_maxiter": 4, "lf_fd_scheme": "forward"}},
}
ACTIVE = ("running", "awaiting_hf")


# ----------------------------------------------------------------------------- the client
class Connection:
    """One keep-alive HTTP/1.1 connection; requests are sequential (like a polling client)."""

    def __init__(self, host: str, port: int, headers: dict[str, str]):
        self.host, self.port = host, port
        self._head = f"Host: {host}:{port}\r\n" + "".join(f"{k}: {v}\r\n" for k, v in headers.items())
        self._reader: Optional[asyncio.StreamReader] = None
        self._writer: Optional[asyncio.StreamWriter] = None
        self.app_ms = float("nan")  # the server's time in the app for the last answer (Server-Timing)

    async def open(self) -> "Connection":
        self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
        return self

    async def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            try:
                await self._writer.wait_closed()
            except OSError:
                pass

    async def request(self, method: str, path: str, body: Any = None) -> tuple[int, Any]:
        """Send one request, read the whole answer; ``(status, decoded JSON body)``.

        A connection the server closed while idle (keep-alive timeout) is opened again and
        the request sent once more, as HTTP clients do.
        """
        data = b"" if body is None else json.dumps(body).encode()
        head = f"{method} {path} HTTP/1.1\r\n{self._head}"
        if body is not None:
            head += f"Content-Type: application/json\r\nContent-Length: {len(data)}\r\n"
        message = head.encode() + b"\r\n" + data
        try:
            self._writer.write(message)
            raw = await self._reader.readuntil(b"\r\n\r\n")
        except (asyncio.IncompleteReadError, ConnectionError) as exc:
            if isinstance(exc, asyncio.IncompleteReadError) and exc.partial:
                raise
            await self.close()
            await self.open()
            self._writer.write(message)
            raw = await self._reader.readuntil(b"\r\n\r\n")
        lines = raw.split(b"\r\n")
        status, length = int(lines[0].split()[1]), 0
        self.app_ms = float("nan")
        for line in lines[1:]:
            name, _, value = line.partition(b":")
            name = name.strip().lower()
            if name == b"content-length":
                length = int(value)
            elif name == b"server-timing" and b"dur=" in value:
                self.app_ms = float(value.split(b"dur=")[1].split(b";")[0])
            elif name == b"transfer-encoding":
                raise RuntimeError(f"{method} {path}: chunked answers are not read by this client")
        payload = await self._reader.readexactly(length) if length else b""
        return status, (json.loads(payload) if payload else None)


async def _checked(conn: Connection, method: str, path: str, body: Any = None) -> Any:
    status, payload = await conn.request(method, path, body)
    if status >= 400:
        raise RuntimeError(f"{method} {path}: {status} {str(payload)[:300]}")
    return payload


# ----------------------------------------------------------------------------- the phases
async def _wait_active(conn: Connection, sid: int, timeout: float) -> dict:
    """Wait until the worker computes study ``sid`` (running, or waiting on its HF rows)."""
    t_end = time.monotonic() + timeout
    while True:
        st = await _checked(conn, "GET", f"/v1/studies/{sid}")
        if st["status"] in ACTIVE or time.monotonic() > t_end:
            return st
        await asyncio.sleep(0.5)


async def _paced_client(conn: Connection, sid: int, polls: int, interval: float, t0: float,
                        submit_slot: int, name: str) -> tuple[list[float], list[float]]:
    """Poll every ``interval`` s from ``t0``; the request of slot ``submit_slot`` is a submit."""
    poll, submit, poll_app, submit_app = [], [], [], []
    last_index = 0
    n_poll = 0
    for k in range(polls + 1):
        scheduled = t0 + k * interval
        delay = scheduled - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        if k == submit_slot:
            await _checked(conn, "POST", "/v1/studies", {"spec": SMALL_STUDY, "name": name})
            submit.append((time.perf_counter() - scheduled) * 1e3)
            submit_app.append(conn.app_ms)
            continue
        if n_poll % 2 == 0:
            await _checked(conn, "GET", f"/v1/studies/{sid}")
        else:
            page = await _checked(conn, "GET", f"/v1/studies/{sid}/iterations?after={last_index}")
            if page["data"]:
                last_index = page["data"][-1]["seq"]
        n_poll += 1
        poll.append((time.perf_counter() - scheduled) * 1e3)
        poll_app.append(conn.app_ms)
    return poll, submit, poll_app, submit_app


async def _timed(conn: Connection, method: str, path: str, body: Any = None) -> float:
    t = time.perf_counter()
    await _checked(conn, method, path, body)
    return (time.perf_counter() - t) * 1e3


async def _bench(host: str, port: int, key: str, spec: dict, args, cpu_probe) -> dict:
    headers = {"Authorization": f"Bearer {key}"}
    conns = await asyncio.gather(*[Connection(host, port, headers).open() for _ in range(args.clients)])
    burst_conns: list[Connection] = []
    main = conns[0]
    try:
        sid = (await _checked(main, "POST", "/v1/studies", {"spec": spec}))["id"]
        before = await _wait_active(main, sid, timeout=180.0)
        if before["status"] not in ACTIVE:
            raise RuntimeError(f"study {sid} is {before['status']!r} 180 s after its submission: is the worker up?")
        await asyncio.sleep(2.0)  # let the worker get into its stride
        for _ in range(2):  # warm-up: every connection, the pools, prepared statements
            await asyncio.gather(*[_checked(c, "GET", f"/v1/studies/{sid}") for c in conns])
            await asyncio.gather(*[_checked(c, "GET", f"/v1/studies/{sid}/iterations?after=0") for c in conns])

        # 1. paced polls with one submit per client, repeated --rounds times
        status_start = (await _checked(main, "GET", f"/v1/studies/{sid}"))["status"]
        load_start, cpu_start = os.getloadavg(), cpu_probe()
        rng = random.Random(5)
        rounds = []
        paced_wall = 0.0
        lo, hi = args.polls // 4, max(args.polls // 4 + 1, (3 * args.polls) // 4)
        for r in range(args.rounds):
            t0 = time.perf_counter() + 0.05
            results = await asyncio.gather(*[
                _paced_client(c, sid, args.polls, args.poll_interval, t0 + rng.uniform(0.0, args.poll_interval),
                              rng.randrange(lo, hi), f"api-bench-{r}-{i}") for i, c in enumerate(conns)])
            wall = time.perf_counter() - t0
            paced_wall += wall
            rounds.append({"poll": [x for p in results for x in p[0]], "submit": [x for p in results for x in p[1]],
                           "poll_app": [x for p in results for x in p[2]],
                           "submit_app": [x for p in results for x in p[3]], "wall_s": wall,
                           "load_1m": os.getloadavg()[0]})
        cpu_end, load_end = cpu_probe(), os.getloadavg()
        poll = [x for rd in rounds for x in rd["poll"]]
        submit = [x for rd in rounds for x in rd["submit"]]
        status_mid = (await _checked(main, "GET", f"/v1/studies/{sid}"))["status"]

        # 2. a burst of simultaneous submits (over fresh connections, each used once before)
        burst_conns = await asyncio.gather(*[Connection(host, port, headers).open() for _ in range(args.burst)])
        await asyncio.gather(*[_checked(c, "GET", f"/v1/studies/{sid}") for c in burst_conns])
        await asyncio.sleep(0.5)
        burst = await asyncio.gather(*[_timed(c, "POST", "/v1/studies", {"spec": SMALL_STUDY, "name": f"burst-{i}"})
                                       for i, c in enumerate(burst_conns)])

        # 3. closed loop: back-to-back polls
        await asyncio.sleep(0.5)

        async def closed(c: Connection) -> list[float]:
            return [await _timed(c, "GET", f"/v1/studies/{sid}") for _ in range(args.closed_polls)]

        t1 = time.perf_counter()
        closed_lat = [x for lst in await asyncio.gather(*[closed(c) for c in conns]) for x in lst]
        closed_wall = time.perf_counter() - t1

        st = await _checked(main, "GET", f"/v1/studies/{sid}")
        # stop the background work: cancel every study of the team (their queued work is then skipped)
        listed = (await _checked(main, "GET", "/v1/studies?limit=1000"))["data"]
        for s in listed:
            if s["status"] not in ("done", "failed", "cancelled"):
                await _checked(main, "POST", f"/v1/studies/{s['id']}/cancel")
    finally:
        await asyncio.gather(*[c.close() for c in conns + burst_conns])
    return {"poll": poll, "submit": submit, "rounds": rounds, "burst": list(burst), "closed": closed_lat,
            "paced_wall_s": paced_wall, "closed_wall_s": closed_wall, "study_id": sid,
            "status": [status_start, status_mid, st["status"]], "progress_end": st.get("progress") or {},
            "load_start": load_start, "load_end": load_end,
            "cpu_s": {k: round(cpu_end[k] - cpu_start[k], 2) for k in cpu_end}, "cpu_wall_s": paced_wall}


# ----------------------------------------------------------------------------- processes
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dfsm(args, cwd, env, **kw):
    return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=cwd, env=env, text=True,
                          capture_output=True, **kw)


def _redact(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def _pg_database(stack: ExitStack, admin_url: str) -> str:
    """A new empty PostgreSQL database on ``admin_url``'s server, dropped when ``stack`` closes."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url
    from sqlalchemy.pool import NullPool

    from service.store.settings import normalize_database_url

    admin = make_url(normalize_database_url(admin_url))
    engine = create_engine(admin, isolation_level="AUTOCOMMIT", poolclass=NullPool, connect_args={"connect_timeout": 5})
    name = f"dfsm_bench_{secrets.token_hex(5)}"
    try:
        with engine.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
    except Exception as exc:  # noqa: BLE001
        engine.dispose()
        sys.exit(f"cannot create a database on {_redact(str(admin))}: {getattr(exc, 'orig', exc)}\n"
                 "(the benchmark needs PostgreSQL: --pg-admin-url names a user allowed to CREATE DATABASE)")

    def drop() -> None:
        with engine.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        engine.dispose()

    stack.callback(drop)
    return admin.set(database=name).render_as_string(hide_password=False)


def _redis_prefix(stack: ExitStack, url: str) -> str:
    """A private Redis key prefix; its keys are deleted when ``stack`` closes."""
    import redis

    client = redis.Redis.from_url(url, socket_timeout=5)
    try:
        client.ping()
    except redis.RedisError as exc:
        sys.exit(f"Redis is not reachable at {url}: {exc}")
    prefix = f"dfsm-bench-{secrets.token_hex(5)}:"

    def clean() -> None:
        keys = list(client.scan_iter(match=prefix + "*", count=1000))
        if keys:
            client.delete(*keys)
        client.close()

    stack.callback(clean)
    return prefix


def _stop(proc: subprocess.Popen, grace: float) -> None:
    """SIGTERM the process group of ``proc`` (started with ``start_new_session``), then SIGKILL."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    except ProcessLookupError:
        pass


def _nice(level: int):
    def pre() -> None:
        os.nice(level)
    return pre


def _deprioritize(pid: int, level: int) -> str:
    """Lower the CPU share of ``pid``'s session (it was started with ``start_new_session``).

    With the kernel's autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled``)
    CPU time is shared between sessions first, and a process's own nice value only counts
    within its session: the worker's ``nice`` alone would still take as much CPU as the
    API's session. So the session's autogroup gets the nice value too.
    """
    try:
        with open(f"/proc/{pid}/autogroup", "w") as f:
            f.write(str(level))
        with open(f"/proc/{pid}/autogroup") as f:
            return f"process nice {level}, session {f.read().split()[0].lstrip('/')} nice {level}"
    except OSError:
        return f"process nice {level} (no autogroup scheduling here)"


_TICK = os.sysconf("SC_CLK_TCK")


def _group_cpu_s(pgid: int) -> float:
    """CPU seconds (user + system) of the live processes of process group ``pgid``."""
    total = 0
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            fields = open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid:
            total += int(fields[11]) + int(fields[12])
    return total / _TICK


def _wait_up(base: str, proc: subprocess.Popen, what: str) -> None:
    for _ in range(300):
        if proc.poll() is not None:
            sys.exit(f"{what} exited with code {proc.returncode}")
        try:
            if httpx.get(f"{base}/v1/health", timeout=1.0).status_code < 500:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    sys.exit(f"{what} did not come up")


def _pct(values, q) -> float:
    return round(float(np.percentile(np.asarray(values), q)), 2)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=50, help="Concurrent clients (one connection each).")
    ap.add_argument("--poll-interval", type=float, default=0.25, help="Seconds between a client's polls.")
    ap.add_argument("--polls", type=int, default=40, help="Polls per client (one more slot is its submit).")
    ap.add_argument("--rounds", type=int, default=5, help="Repetitions of the paced phase (median and worst p99).")
    ap.add_argument("--no-gc-freeze", action="store_true", help="Run the API without freezing its heap "
                                                                 "(DFSM_GC_FREEZE=0), for comparison.")
    ap.add_argument("--burst", type=int, default=50, help="Simultaneous submits of the burst phase.")
    ap.add_argument("--closed-polls", type=int, default=10, help="Back-to-back polls per client (closed loop).")
    ap.add_argument("--api-workers", type=int, default=2, help="uvicorn worker processes.")
    ap.add_argument("--worker-concurrency", type=int, default=2, help="Celery pool processes computing the study.")
    ap.add_argument("--worker-nice", type=int, default=10, help="Niceness of the Celery worker (background load).")
    ap.add_argument("--pg-admin-url", default=os.environ.get("DFSM_BENCH_POSTGRES_URL",
                                                             "postgresql://postgres@127.0.0.1:5432/test"),
                    help="PostgreSQL connection allowed to CREATE DATABASE.")
    ap.add_argument("--redis-url", default=os.environ.get("DFSM_BENCH_REDIS_URL", "redis://127.0.0.1:6379/0"))
    args = ap.parse_args(argv)
    spec = yaml.safe_load(STUDY_FILE.read_text())
    try:
        import uvloop  # the client's loop; uvicorn uses it too when installed
    except ImportError:  # pragma: no cover
        uvloop = None
    with ExitStack() as stack:
        tmp = stack.enter_context(tempfile.TemporaryDirectory())
        db_url = _pg_database(stack, args.pg_admin_url)
        prefix = _redis_prefix(stack, args.redis_url)
        env = {k: v for k, v in os.environ.items() if k not in ("REDIS_URL", "DATABASE_URL")}
        env.update({
            "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
            "DFSM_ENV": "production",
            "DFSM_DATABASE_URL": db_url,
            "DFSM_REDIS_URL": args.redis_url,
            "DFSM_REDIS_KEY_PREFIX": prefix,
            "DFSM_ARTIFACT_DIR": str(Path(tmp) / "artifacts"),
            "DFSM_API_KEY_PEPPER": secrets.token_urlsafe(32),
            "DFSM_SERVER_TIMING": "1",
            "DFSM_GC_FREEZE": "0" if args.no_gc_freeze else "1",
        })
        up = _dfsm(["db", "upgrade"], tmp, env, timeout=300)
        if up.returncode:
            sys.exit(f"dfsm db upgrade failed: {up.stderr}")
        made = _dfsm(["team", "create", "bench"], tmp, env, timeout=120)
        if made.returncode:
            sys.exit(f"dfsm team create failed: {made.stderr}")
        key = made.stdout.strip().splitlines()[-1].strip()

        worker_log = open(Path(tmp) / "worker.log", "w")
        stack.callback(worker_log.close)
        worker = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "worker", "--queues", "control,lofi,hifi",
             "--concurrency", str(args.worker_concurrency), "--loglevel", "WARNING", "-n", f"{prefix[:-1]}@%h"],
            cwd=tmp, env=env, stdout=worker_log, stderr=subprocess.STDOUT, start_new_session=True,
            preexec_fn=_nice(args.worker_nice))
        stack.callback(_stop, worker, 10.0)
        priority = _deprioritize(worker.pid, args.worker_nice)
        port = _free_port()
        server = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "service.app:create_app", "--factory", "--host", "127.0.0.1",
             "--port", str(port), "--workers", str(args.api_workers), "--log-level", "warning"],
            cwd=tmp, env=env, start_new_session=True)
        stack.callback(_stop, server, 20.0)
        _wait_up(f"http://127.0.0.1:{port}", server, "the API server")
        where = {
            "api": f"uvicorn service.app:create_app --workers {args.api_workers} (process group {server.pid}), "
                   f"http://127.0.0.1:{port}; the app sends work to Celery, runs none",
            "worker": f"dfsm worker -Q control,lofi,hifi -c {args.worker_concurrency} at {priority} "
                      f"(process group {worker.pid}), computing the study",
            "database": f"PostgreSQL {_redact(db_url)}",
            "broker": f"Redis {args.redis_url} (key prefix {prefix})",
            "clients": f"{args.clients} clients + {args.burst} burst connections, asyncio in this process "
                       f"(pid {os.getpid()})",
        }
        for k, v in where.items():
            print(f"{k}: {v}")

        def cpu_probe() -> dict:
            return {"api": _group_cpu_s(server.pid), "worker": _group_cpu_s(worker.pid),
                    "clients": time.process_time()}

        run = (lambda c: uvloop.run(c)) if uvloop is not None else asyncio.run
        res = run(_bench("127.0.0.1", port, key, spec, args, cpu_probe))
    poll, sub, burst, closed = res["poll"], res["submit"], res["burst"], res["closed"]
    p = res["progress_end"]
    print(f"running study {res['study_id']} ({STUDY_FILE.name}): {res['status'][0]!r} at the start, "
          f"{res['status'][1]!r} after the polls, {res['status'][2]!r} at the end (phase {p.get('phase')!r}, "
          f"n_hf {p.get('n_hf')}, n_lf {p.get('n_lf')})")
    print(f"load average (1, 5, 15 min): {' '.join(f'{x:.2f}' for x in res['load_start'])} before the polls, "
          f"{' '.join(f'{x:.2f}' for x in res['load_end'])} after")
    cpu = res["cpu_s"]
    print(f"CPU seconds during the {res['cpu_wall_s']:.1f} s of polls: api {cpu['api']:.1f}, "
          f"worker {cpu['worker']:.1f}, clients {cpu['clients']:.1f}")
    print(f"{args.clients} clients polling every {args.poll_interval:g} s ({len(poll)} polls, "
          f"{len(poll) / res['paced_wall_s']:.0f} requests/s): p50 {_pct(poll, 50)} ms, p99 {_pct(poll, 99)} ms, "
          f"max {max(poll):.1f} ms")
    print(f"{len(sub)} submits among them: p50 {_pct(sub, 50)} ms, p99 {_pct(sub, 99)} ms, max {max(sub):.1f} ms")
    per_round = []
    for i, rd in enumerate(res["rounds"]):
        pa = [x for x in rd["poll_app"] if x == x]
        sa = [x for x in rd["submit_app"] if x == x]
        row = {"poll_p99_ms": _pct(rd["poll"], 99), "submit_p99_ms": _pct(rd["submit"], 99),
               "poll_p50_ms": _pct(rd["poll"], 50), "submit_p50_ms": _pct(rd["submit"], 50),
               "poll_app_p99_ms": _pct(pa, 99) if pa else None, "submit_app_p99_ms": _pct(sa, 99) if sa else None,
               "load_1m": round(rd["load_1m"], 2)}
        per_round.append(row)
        print(f"round {i + 1}: poll p50 {row['poll_p50_ms']} / p99 {row['poll_p99_ms']} ms (in the app: p99 "
              f"{row['poll_app_p99_ms']} ms), submit p50 {row['submit_p50_ms']} / p99 {row['submit_p99_ms']} ms "
              f"(in the app: p99 {row['submit_app_p99_ms']} ms), load {row['load_1m']}")
    med = lambda k: round(float(np.median([r[k] for r in per_round])), 2)  # noqa: E731
    worst = lambda k: round(float(max(r[k] for r in per_round)), 2)  # noqa: E731
    print(f"over {len(per_round)} rounds: poll p99 median {med('poll_p99_ms')} / worst {worst('poll_p99_ms')} ms, "
          f"submit p99 median {med('submit_p99_ms')} / worst {worst('submit_p99_ms')} ms")
    print(f"burst of {len(burst)} simultaneous submits: p50 {_pct(burst, 50)} ms, p99 {_pct(burst, 99)} ms")
    print(f"closed loop, {args.clients} clients back to back: {len(closed) / res['closed_wall_s']:.0f} requests/s, "
          f"p50 {_pct(closed, 50)} ms, p99 {_pct(closed, 99)} ms")
    result = {
        "poll_p50_ms": _pct(poll, 50),
        "poll_p99_ms": med("poll_p99_ms"),
        "poll_p99_worst_ms": worst("poll_p99_ms"),
        "submit_p50_ms": _pct(sub, 50),
        "submit_p99_ms": med("submit_p99_ms"),
        "submit_p99_worst_ms": worst("submit_p99_ms"),
        "rounds": len(per_round),
        "poll_app_p99_ms_median": med("poll_app_p99_ms") if all(r["poll_app_p99_ms"] is not None
                                                                for r in per_round) else None,
        "submit_app_p99_ms_median": med("submit_app_p99_ms") if all(r["submit_app_p99_ms"] is not None
                                                                    for r in per_round) else None,
        "per_round": per_round,
        "gc_freeze": not args.no_gc_freeze,
        "clients": args.clients,
        "poll_interval_s": args.poll_interval,
        "polls": len(poll),
        "submits": len(sub),
        "poll_rps": round(len(poll) / res["paced_wall_s"], 1),
        "submit_burst": len(burst),
        "submit_burst_p50_ms": _pct(burst, 50),
        "submit_burst_p99_ms": _pct(burst, 99),
        "closed_loop_rps": round(len(closed) / res["closed_wall_s"], 1),
        "closed_loop_p50_ms": _pct(closed, 50),
        "closed_loop_p99_ms": _pct(closed, 99),
        "api_workers": args.api_workers,
        "worker_concurrency": args.worker_concurrency,
        "worker_nice": args.worker_nice,
        "database": "postgresql",
        "broker": "redis",
        "study_status_during": res["status"][:2],
        "cpu_s_during_polls": cpu,
        "load_avg_1m": [round(res["load_start"][0], 2), round(res["load_end"][0], 2)],
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
