"""``dfsm hf agent``: answer a team's HF requests unattended (a cluster's login node, a workstation).

The agent polls the service for pending HF requests, and for each one:

1. downloads the bundle into ``<work>/request_<id>/`` and writes a case deck per case: the
   bundle's own (``deck/``, when the study's spec has ``hf.deck``), else one written from the
   agent's template deck (``--deck``) with the bundle's ``DISCON.IN`` and the case's load case
   (the same inputs the bundle holds: :func:`~dfsm_core.hf.openfast_runner.write_case_deck`);
2. writes a job script per case (``<case>.job.sh``: run OpenFAST on ``<case>.fst`` in the case
   folder, then record its exit status in ``<case>.done``) and submits it with the command
   template (``--submit``, default ``sh {script}``: run it here; ``sbatch {script}``,
   ``qsub {script}``...: a scheduler); ``{script}``, ``{case}``, ``{dir}`` are substituted;
3. waits for every case's ``.done`` (at most ``--jobs`` cases at once), then uploads the
   outputs (``<case_id>.outb``/``.out``) in one request; the service checks them as any
   upload (names, channels, inputs of the case...).

Restart safety: everything lives in files of ``<work>``. A case whose ``.done`` exists is
never run again; a case whose job script recorded its start (``<case>.started``, the shell's
pid) is waited for while that process lives (a local job keeps running when the agent is
killed: it runs in its own session) and run again only when it died without a ``.done``; a
case submitted to a scheduler (no local pid) is waited for until ``--job-timeout``. A request
whose upload the service answered (200, or 409 "already answered") is marked
``pushed`` in ``<work>/request_<id>/agent.json`` and left alone. A failed case (non-zero exit
status, no output) stops its request with the log tail; nothing is uploaded for it.
"""
from __future__ import annotations

import json
import logging
import os
import shlex
import signal
import subprocess
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Optional

__all__ = ["Agent", "AgentError"]

log = logging.getLogger(__name__)


class AgentError(RuntimeError):
    """The service refused something or a request cannot be run (the message says why)."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie child of this process is dead
        wpid, _ = os.waitpid(pid, os.WNOHANG)
        return wpid == 0
    except ChildProcessError:
        return True


@dataclass
class _Case:
    case_id: str
    dir: Path
    fst: Path

    @property
    def done_file(self) -> Path:
        return self.dir / f"{self.case_id}.done"

    @property
    def started_file(self) -> Path:
        return self.dir / f"{self.case_id}.started"

    @property
    def submitted_file(self) -> Path:
        return self.dir / f"{self.case_id}.submitted"

    @property
    def script(self) -> Path:
        return self.dir / f"{self.case_id}.job.sh"

    @property
    def log(self) -> Path:
        return self.dir / f"{self.case_id}.log"

    def output(self) -> Optional[Path]:
        for ext in (".outb", ".out"):
            p = self.fst.with_suffix(ext)
            if p.is_file():
                return p
        return None


class Agent:
    """The agent loop (see the module docstring).

    Parameters
    ----------
    client : httpx.Client-like
        ``get``, ``post``, ``stream`` on the service with the team's key.
    work : path-like
        Its folder (state, bundles, case decks, outputs).
    openfast : str
        OpenFAST executable the job scripts run (a path on the machines that run them).
    submit : str
        Command template submitting one job script (``{script}``, ``{case}``, ``{dir}``).
    deck : path-like, optional
        Template deck for bundles without case decks.
    jobs : int
        Cases running at once.
    job_timeout_s : float
        Longest wait for one case [s].
    poll_s : float
        Pause between polls of the service and of the jobs [s].
    """

    def __init__(self, client, work, *, openfast: str = "openfast", submit: str = "sh {script}",
                 deck: Optional[str | os.PathLike] = None, jobs: int = 1, job_timeout_s: float = 86400.0,
                 poll_s: float = 5.0, echo: Callable[[str], None] = print) -> None:
        self.client = client
        self.work = Path(work).resolve()
        self.work.mkdir(parents=True, exist_ok=True)
        self.openfast = str(openfast)
        self.submit = submit
        self.deck = Path(deck).resolve() if deck is not None else None
        self.jobs = max(1, int(jobs))
        self.job_timeout_s = float(job_timeout_s)
        self.poll_s = float(poll_s)
        self.echo = echo
        self._children: list[subprocess.Popen] = []

    # ------------------------------------------------------------------ service
    def _json(self, r) -> Any:
        try:
            return r.json()
        except ValueError:
            return {"detail": r.text}

    def pending(self) -> list[dict]:
        r = self.client.get("/v1/hf-requests", params={"status": "pending", "limit": 1000})
        if r.status_code != 200:
            raise AgentError(f"listing the HF requests: {r.status_code}: {self._json(r).get('detail')}")
        return list(r.json()["data"])

    def _download(self, rid: int, folder: Path) -> Path:
        bundle = folder / f"hf_request_{rid}.zip"
        if bundle.is_file():
            return bundle
        part = bundle.with_name(bundle.name + ".part")
        with self.client.stream("GET", f"/v1/hf-requests/{rid}/bundle") as r:
            if r.status_code != 200:
                r.read()
                raise AgentError(f"bundle of HF request {rid}: {r.status_code}: {self._json(r).get('detail')}")
            with open(part, "wb") as fh:
                for chunk in r.iter_bytes():
                    fh.write(chunk)
        part.replace(bundle)
        return bundle

    # ------------------------------------------------------------------ state
    def _state_path(self, rid: int) -> Path:
        return self.work / f"request_{rid}" / "agent.json"

    def _state(self, rid: int) -> dict:
        p = self._state_path(rid)
        try:
            return json.loads(p.read_text())
        except (OSError, ValueError):
            return {"request_id": rid, "status": "new"}

    def _save(self, rid: int, state: dict) -> None:
        p = self._state_path(rid)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(".tmp")
        tmp.write_text(json.dumps(state, indent=1))
        os.replace(tmp, p)

    # ------------------------------------------------------------------ cases
    def _prepare(self, rid: int) -> list[_Case]:
        """Bundle unpacked, one case deck per case (idempotent)."""
        from dfsm_core.control.discon import read_discon
        from dfsm_core.loadcases import LoadCase
        from dfsm_core.hf.openfast_runner import write_case_deck

        folder = self.work / f"request_{rid}"
        folder.mkdir(parents=True, exist_ok=True)
        bundle = self._download(rid, folder)
        unpacked = folder / "bundle"
        if not (unpacked / "manifest.json").is_file():
            with zipfile.ZipFile(bundle) as zf:
                zf.extractall(unpacked)
        manifest = json.loads((unpacked / "manifest.json").read_text())
        cases = []
        for c in manifest["cases"]:
            cid = c["case_id"]
            deck_fst = c.get("deck") if isinstance(c.get("deck"), str) else None
            if self.deck is None and deck_fst and (unpacked / deck_fst).is_file():  # the bundle's own case deck
                fst = unpacked / deck_fst
                cases.append(_Case(cid, fst.parent, fst))
                continue
            if self.deck is None:
                raise AgentError(f"HF request {rid}: its bundle has no case decks (the study's spec has no hf.deck); "
                                 "give the agent a template deck (--deck)")
            case_dir = folder / "cases" / cid
            marker = case_dir / "dfsm_case.json"
            if not marker.is_file():
                if case_dir.exists():
                    import shutil

                    shutil.rmtree(case_dir)
                written = write_case_deck(self.deck, case_dir, read_discon(unpacked / "DISCON.IN"),
                                          LoadCase.from_dict(c["load_case"]), root_name=cid,
                                          content_key=c["content_key"])
                fst = written.fst
            else:
                fst = case_dir / json.loads(marker.read_text())["fst"]
            cases.append(_Case(cid, fst.parent, fst))
        return cases

    def _write_script(self, case: _Case) -> None:
        q = shlex.quote
        text = "\n".join([
            "#!/bin/sh",
            f"# dfsm hf agent: OpenFAST on case {case.case_id}",
            f"cd {q(str(case.dir))} || exit 1",
            f"echo $$ > {q(case.started_file.name)}",
            f"{q(self.openfast)} {q(case.fst.name)} > {q(case.log.name)} 2>&1",
            "rc=$?",
            f"echo $rc > {q(case.done_file.name)}.tmp && mv {q(case.done_file.name)}.tmp {q(case.done_file.name)}",
            "exit $rc",
            "",
        ])
        case.script.write_text(text)
        case.script.chmod(0o755)

    def _submit(self, case: _Case) -> None:
        for p in (case.done_file, case.started_file, case.fst.with_suffix(".outb"), case.fst.with_suffix(".out")):
            p.unlink(missing_ok=True)
        self._write_script(case)
        argv = shlex.split(self.submit.format(script=str(case.script), case=case.case_id, dir=str(case.dir)))
        case.submitted_file.write_text(json.dumps({"pid": None, "t": time.time(), "argv": argv}))  # before the job
        proc = subprocess.Popen(argv, cwd=case.dir, stdout=open(case.dir / f"{case.case_id}.submit.log", "wb"),
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        self._children.append(proc)
        case.submitted_file.write_text(json.dumps({"pid": proc.pid, "t": time.time(), "argv": argv}))
        self.echo(f"case {case.case_id}: submitted ({' '.join(argv)})")

    def _status(self, case: _Case) -> str:
        """``done`` | ``failed`` | ``running`` | ``lost`` (must run again) | ``new``."""
        if case.done_file.is_file():
            try:
                rc = int(case.done_file.read_text().strip() or "1")
            except ValueError:
                rc = 1
            return "done" if rc == 0 and case.output() is not None else "failed"
        if case.started_file.is_file():  # the job runs (or ran): whatever the agent managed to record
            try:
                pid = int(case.started_file.read_text().strip())
            except ValueError:
                pid = -1
            if pid > 0 and _alive(pid):
                return "running"
            return "lost"  # the job's shell died without writing .done (killed, node lost)
        if not case.submitted_file.is_file():
            return "new"
        try:
            sub = json.loads(case.submitted_file.read_text())
        except ValueError:
            sub = {}
        if sub.get("pid") is None:  # killed between writing the record and starting the submit command
            return "lost" if time.time() - float(sub.get("t", 0)) > 30 else "running"
        if _alive(int(sub["pid"])):
            return "running"  # the submit command (or a local job not yet started) is alive
        if time.time() - float(sub["t"]) > self.job_timeout_s:
            return "lost"
        return "running"  # queued on a scheduler

    def _tail(self, case: _Case, n: int = 15) -> str:
        try:
            return "\n".join(case.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return "(no log)"

    # ------------------------------------------------------------------ one request
    def answer(self, rid: int) -> str:
        """Run (or resume) one request until it is pushed or failed; returns its final status."""
        state = self._state(rid)
        if state.get("status") in ("pushed", "failed"):
            return state["status"]
        cases = self._prepare(rid)
        state.update(status="running", cases=[c.case_id for c in cases])
        self._save(rid, state)
        runs = {c.case_id: state.get("runs", {}).get(c.case_id, 0) for c in cases}
        while True:
            st = {c.case_id: self._status(c) for c in cases}
            failed = [c for c in cases if st[c.case_id] == "failed"]
            if failed:
                c = failed[0]
                state.update(status="failed", error=f"case {c.case_id}: OpenFAST failed; last lines of its log:\n"
                                                    f"{self._tail(c)}")
                self._save(rid, state)
                self.echo(f"HF request {rid}: {state['error']}")
                return "failed"
            if all(s == "done" for s in st.values()):
                break
            active = sum(1 for s in st.values() if s == "running")
            for c in cases:
                if active >= self.jobs:
                    break
                if st[c.case_id] in ("new", "lost"):
                    if st[c.case_id] == "lost":
                        self.echo(f"case {c.case_id}: its job died without finishing; running it again")
                    runs[c.case_id] += 1  # recorded before the job starts
                    state["runs"] = runs
                    self._save(rid, state)
                    self._submit(c)
                    active += 1
            time.sleep(self.poll_s)
        return self._push(rid, cases, state)

    def _push(self, rid: int, cases: Iterable[_Case], state: dict) -> str:
        pairs = [(f"{c.case_id}{c.output().suffix}", c.output()) for c in cases]
        handles = [open(p, "rb") for _, p in pairs]
        try:
            r = self.client.post(f"/v1/hf-requests/{rid}/results",
                                 files=[("files", (name, fh, "application/octet-stream"))
                                        for (name, _), fh in zip(pairs, handles)])
        finally:
            for fh in handles:
                fh.close()
        detail = self._json(r).get("detail") if r.status_code != 200 else None
        if r.status_code == 200 or (r.status_code == 409 and "already answered" in str(detail)):
            state.update(status="pushed", pushed_at=time.time(), files=[n for n, _ in pairs])
            self._save(rid, state)
            self.echo(f"HF request {rid}: {len(pairs)} output(s) uploaded")
            return "pushed"
        state.update(status="failed", error=f"upload refused: {r.status_code}: {detail}")
        self._save(rid, state)
        self.echo(f"HF request {rid}: {state['error']}")
        return "failed"

    # ------------------------------------------------------------------ loop
    def run(self, *, once: bool = False, max_requests: Optional[int] = None) -> dict:
        """Poll and answer requests; ``once``: until no request is pending (else forever)."""
        seen: dict[int, str] = {}
        while True:
            todo = [q for q in self.pending() if self._state(int(q["id"])).get("status") not in ("pushed", "failed")]
            for q in todo:
                rid = int(q["id"])
                try:
                    seen[rid] = self.answer(rid)
                except AgentError as exc:
                    self.echo(f"HF request {rid}: {exc}")
                    st = self._state(rid)
                    st.update(status="failed", error=str(exc))
                    self._save(rid, st)
                    seen[rid] = "failed"
                if max_requests is not None and len(seen) >= max_requests:
                    return seen
            if once and not todo:
                return seen
            time.sleep(self.poll_s)

    def stop_children(self) -> None:
        """Kill the jobs this agent started locally (their process groups)."""
        for p in self._children:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except (ProcessLookupError, PermissionError):
                    pass
