"""The real OpenFAST v5 (``../shared/bin``) through real Celery ``hifi`` workers.

- A multi-fidelity study on the ``openfast`` backend with a TurbSim full-field load case: the
  workers make the team's field once, run OpenFAST on it (InflowWind WindType 3), fit the
  study's own DFSM from the run it ordered and run the trust region with OpenFAST as HF; the
  evaluations hold the runs' metrics and outputs.
- OpenFAST failures (a deck OpenFAST refuses, the time limit) become ``failed`` evaluations
  whose reason quotes OpenFAST's own console output.
- A worker whose configured OpenFAST is missing or fails ``-v`` refuses to start, saying why.

Cases are short (100 s simulated at most); this file took about 15 minutes at load average 10-20
on the 2-core machine (most of it the MF study's 100 s OpenFAST runs).
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service.store.models import Study
from service.store.session import session_scope

from .test_worker import (  # noqa: F401 - fixtures
    ROOT,
    Worker,
    api,
    new_team,
    poll,
    redis_prefix,
    stack,
    study_rows,
    submit,
)

pytestmark = pytest.mark.shared_data

VARS = [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18},
        {"name": "zeta_pc", "lower": 0.6, "upper": 3.0, "x0": 2.2}]


def _allow(api, *folders) -> None:
    """The operator allows spec files (the deck, the executable) under ``folders`` (DFSM_SPEC_FILE_ROOTS)."""
    st = api.app.state.settings
    api.app.state.settings = st.model_copy(update={"spec_file_roots": os.pathsep.join(str(f) for f in folders)})


def _spec(deck, exe, **hf):
    return {
        "name": "openfast_mf", "kind": "controller", "fidelity": "multi", "variables": VARS[:1],
        "objectives": ["del_t"], "constraints": [{"name": "overspeed_ratio", "upper": 1.25}],
        "load_cases": {"mean_winds": [14], "seeds": 1, "duration": 100, "transient": 20,
                       "wind": {"field": "turbsim", "grid_points": 5}},
        "hf": {"backend": "openfast", "deck": str(deck), "executable": str(exe), "time_limit_s": 900,
               "initial_conditions": "iea15", **hf},
        # one training run (x_init), 80 s after the transient: a DFSM fitted on 40 s replays its own
        # run into negative power at ~40 s (benchmarks.openfast_fidelity, "LF start"), on 80 s it holds
        "dfsm": {"build": {"design_points": 0, "fit": {"transient": 20, "min_duration": 60, "margin": 0.01}}},
        "optimizer": {"trust_region": {"max_iter": 1, "lf_maxiter": 3, "lf_fd_scheme": "forward"}},
    }


def test_openfast_study_fits_its_dfsm_and_runs_mf_through_celery(stack, api, openfast_deck, openfast_exe,
                                                                  turbsim_exe):
    team_id, h = new_team(stack, "openfast")
    _allow(api, openfast_deck.parents[2], openfast_exe.parent)
    w = Worker(stack, DFSM_TURBSIM=turbsim_exe, DFSM_OPENFAST=openfast_exe)
    try:
        sid = submit(api, h, _spec(openfast_deck, openfast_exe))
        body = poll(api, h, sid, timeout=900)
    finally:
        w.stop()
    assert body["status"] == "done", (body.get("error"), body["progress"])
    rows = study_rows(stack, sid)
    hf = [r for r in rows if r.fidelity == "high"]
    assert hf, "the study ordered no HF run"
    for r in hf:
        assert r.backend == "openfast" and r.state == "done", (r.state, r.reason)
        assert r.backend_version.startswith("openfast-5.0.0+deck-"), r.backend_version
        assert r.load_case["wind_field"] == "turbsim" and r.load_case["grid_points"] == 5
        assert 1e7 < r.metrics["del"] < 1e10 and 0.8 < r.metrics["overspeed_ratio"] < 1.5, r.metrics
        assert {"timeseries", "output", "log"} <= set(r.artifacts), r.artifacts
        out = stack["artifacts"] / r.artifacts["output"]
        assert out.suffix == ".outb" and out.stat().st_size > 10_000
        log = (stack["artifacts"] / r.artifacts["log"]).read_text(errors="replace")
        assert "OpenFAST terminated normally" in log
    # the DFSM of the study was fitted on the OpenFAST run it ordered at x0
    with session_scope(stack["sessions"]) as s:
        st = s.get(Study, sid)
        assert st.model_id is not None, "the study fitted no DFSM"
        n_lf = st.progress["optimum"]["n_lf"]
    assert n_lf > 0
    # the team's TurbSim field was made once and kept as an artifact
    fields = list((stack["artifacts"] / "turbsim" / f"team-{team_id}").glob("*.bts"))
    assert len(fields) == 1, fields


def _edited_deck(src_fst: Path, tmp: Path, param: str, line: str) -> Path:
    """A copy of the deck (links) whose ElastoDyn line ``param`` is replaced by ``line``."""
    src_root = src_fst.parents[1]
    dst_root = tmp / f"deck-{param}"
    for d in src_root.iterdir():
        if d.is_dir():
            (dst_root / d.name).mkdir(parents=True, exist_ok=True)
            for f in d.iterdir():
                if f.suffix == ".fst":  # a real file: the spec's deck path is resolved (links followed)
                    (dst_root / d.name / f.name).write_bytes(f.read_bytes())
                else:
                    os.symlink(f, dst_root / d.name / f.name)
    ed = dst_root / src_fst.parent.name / "IEA-15-240-RWT-UMaineSemi_ElastoDyn.dat"
    text = ed.read_text()
    ed.unlink()
    ed.write_text("".join(line if f" {param} " in ln else ln for ln in text.splitlines(True)))
    return dst_root / src_fst.parent.name / src_fst.name


def _bad_deck(src_fst: Path, tmp: Path) -> Path:
    """A deck OpenFAST refuses at input (NumBl = 7)."""
    return _edited_deck(src_fst, tmp, "NumBl", "          7   NumBl       - Number of blades (-)\n")


def _runaway_deck(src_fst: Path, tmp: Path) -> Path:
    """A deck whose case diverges in OpenFAST's time integration: the rotor starts at 60 rpm
    (8 x rated), the blade tips pass Mach 1 and AeroDyn's unsteady aerodynamics aborts the run
    at its first step, with OpenFAST's own error."""
    return _edited_deck(src_fst, tmp, "RotSpeed", "       60.0   RotSpeed    - Initial or fixed rotor speed (rpm)\n")


def _high(deck, exe, **hf):
    return {"name": "openfast_fail", "kind": "controller", "fidelity": "high", "variables": VARS,
            "load_cases": {"mean_winds": [14], "seeds": 1, "duration": 20, "transient": 5},
            "hf": {"backend": "openfast", "deck": str(deck), "executable": str(exe), **hf},
            "optimizer": {"single": {"max_evals": 1}}}


def test_openfast_failures_become_failed_evaluations_with_openfast_s_message(stack, api, openfast_deck,
                                                                             openfast_exe, tmp_path):
    team_id, h = new_team(stack, "openfast-fail")
    bad = _bad_deck(openfast_deck, tmp_path)
    _allow(api, openfast_deck.parents[2], openfast_exe.parent, tmp_path)
    w = Worker(stack, DFSM_OPENFAST=openfast_exe)
    try:
        sid_bad = submit(api, h, _high(bad, openfast_exe, time_limit_s=300))
        sid_slow = submit(api, h, _high(openfast_deck, openfast_exe, time_limit_s=4))
        sid_run = submit(api, h, _high(_runaway_deck(openfast_deck, tmp_path), openfast_exe, time_limit_s=300))
        bodies = [poll(api, h, sid, timeout=600) for sid in (sid_bad, sid_slow, sid_run)]
    finally:
        w.stop()
    for b in bodies:
        assert b["status"] in ("done", "failed"), b
    (bad_row,) = [r for r in study_rows(stack, sid_bad) if r.fidelity == "high"]
    assert bad_row.state == "failed"
    assert "OpenFAST run failed" in bad_row.reason and "exited with status" in bad_row.reason, bad_row.reason
    assert "FAST_InitializeAll" in bad_row.reason and "Aborting OpenFAST" in bad_row.reason, bad_row.reason
    assert bad_row.metrics is None or all(v is None for v in (bad_row.metrics or {}).values())
    (slow_row,) = [r for r in study_rows(stack, sid_slow) if r.fidelity == "high"]
    assert slow_row.state == "failed"
    assert "OpenFAST run failed" in slow_row.reason and "did not finish within 4 s and was killed" in slow_row.reason, \
        slow_row.reason
    (run_row,) = [r for r in study_rows(stack, sid_run) if r.fidelity == "high"]
    assert run_row.state == "failed"
    # OpenFAST's own words: where the run diverged, why, and that it aborted
    assert "OpenFAST run failed" in run_row.reason and "exited with status" in run_row.reason, run_row.reason
    assert "Mach number exceeds 1.0" in run_row.reason, run_row.reason
    assert "OpenFAST encountered an error at simulation time" in run_row.reason, run_row.reason
    assert "Aborting OpenFAST" in run_row.reason, run_row.reason


@pytest.mark.parametrize("exe, message", [
    ("/nonexistent/openfast", "not found or not executable"),
    ("/bin/false", "fails '-v'"),
])
def test_hifi_worker_refuses_to_start_with_a_broken_openfast(stack, exe, message, shared_data):
    env = {**stack["env"], "DFSM_OPENFAST": exe}
    proc = subprocess.run(
        [sys.executable, "-m", "celery", "-A", "workers.celery_app", "worker", "-Q", "hifi", "-c", "1",
         "--pool=solo", "-n", f"check{time.monotonic_ns()}@%h", "--without-mingle", "--without-gossip"],
        cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=120)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0, out[-2000:]
    assert "dfsm worker: OpenFAST executable" in out and message in out and "DFSM_OPENFAST" in out, out[-2000:]
