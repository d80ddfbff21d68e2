"""Closed-loop validation: DFSM vs high fidelity, with the real ROSCO in the loop."""
from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from dfsm_core.control.fast import FastRosco
from dfsm_core.identify import FitSpec, fit_dfsm
from dfsm_core.loadcases import LoadCase
from dfsm_core.plants.reference import ReferencePlant
from dfsm_core.simulate import simulate
from dfsm_core.validate import validate_dfsm
from service.cli import app


def _reference_runs(cases, discon, dt):
    gen = [c.generate() for c in cases]
    env = {"wind": np.array([g[1] for g in gen]), "wave": np.array([g[2] for g in gen])}
    res = simulate(ReferencePlant(), FastRosco(discon, dt, len(cases)), env, dt)
    out = []
    for i, c in enumerate(cases):
        ts = res.series(i)
        ts.meta["nominal_wind"] = c.mean_wind
        ts.source = f"reference U{c.mean_wind:g} seed {c.seed}"
        out.append(ts)
    return out


def test_dfsm_fitted_on_reference_runs_keeps_every_validation_run_stable(openfast_dir):
    discon = openfast_dir / "DISCON.IN"
    dt = 0.05
    train = _reference_runs([LoadCase(w, seed=s, duration=300.0, dt=dt) for w in (12.0, 14.0, 16.0)
                             for s in (1, 2)], discon, dt)
    test = _reference_runs([LoadCase(w, seed=s, duration=300.0, dt=dt) for w in (12.0, 14.0, 16.0)
                            for s in (11, 12, 13)], discon, dt)
    model = fit_dfsm(train, FitSpec())
    assert model.report["max_real_eig_grid"] < 0
    rep = validate_dfsm(model, test, lambda step, n: FastRosco(discon, step, n), t_start=100.0)
    summary = rep.summary()
    assert summary["failed_cases"] == 0, [r["reason"] for r in rep.runs if r["failed"]]
    assert summary["runs"] == 9
    # the closed loop stays near the operating point: mean power within 5 % of the reference
    assert summary["gen_power_mean_err"] < 0.05, summary


def test_cli_validate_on_real_openfast_runs_writes_plots_and_summary(openfast_dir, tmp_path):
    runner = CliRunner()
    model = tmp_path / "of.dfsm.npz"
    train = [str(openfast_dir / f) for f in ("U12_S12001.outb", "U14_S14001.outb", "U16_S16001.outb")]
    res = runner.invoke(app, ["fit", *train, "-o", str(model), "--json"])
    assert res.exit_code == 0, res.output
    valid = [str(openfast_dir / "U14_S14003.outb")]
    res = runner.invoke(app, ["validate", str(model), *valid, "--controller", "fast", "--discon",
                              str(openfast_dir / "DISCON.IN"), "--plots", str(tmp_path / "plots"),
                              "--summary", str(tmp_path / "summary.json"), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout.strip().splitlines()[-1])
    s = out["summary"]
    assert s["failed_cases"] == 0
    # measured with this fit: pitch RMS 0.38 deg, generator speed RMS 0.14 rpm at 14 m/s
    assert s["pitch_rms"] < 0.8 and s["gen_speed_rms"] < 0.4, s
    assert abs(out["runs"][0]["del_rel_err"]) < 0.2
    assert (tmp_path / "plots" / "U14_S14003_validation.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "summary.json").read_text())["summary"] == s


def test_cli_validate_missing_discon_is_a_clear_error(tmp_path):
    res = CliRunner().invoke(app, ["validate", str(tmp_path / "m.npz"), str(tmp_path / "x.outb"),
                                   "--discon", str(tmp_path / "none.IN")])
    assert res.exit_code == 2
    assert "--discon: file not found" in res.output


def test_cli_simulate_batched_cases(openfast_dir, tmp_path):
    runner = CliRunner()
    model = tmp_path / "of.dfsm.npz"
    train = [str(openfast_dir / f) for f in ("U12_S12001.outb", "U14_S14001.outb", "U16_S16001.outb")]
    assert runner.invoke(app, ["fit", *train, "-o", str(model), "--json"]).exit_code == 0
    res = runner.invoke(app, ["simulate", str(model), "--wind", "12", "--wind", "16", "--seeds", "2",
                              "--duration", "200", "--dt", "0.05", "--discon", str(openfast_dir / "DISCON.IN"),
                              "-o", str(tmp_path / "sim"), "--json"])
    assert res.exit_code == 0, res.output
    cases = json.loads(res.stdout.strip().splitlines()[-1])["cases"]
    assert len(cases) == 4 and not any(c["failed"] for c in cases)
    for c in cases:
        assert 13e6 < c["mean_power"] < 16e6  # above rated: near 15 MW
        assert c["gen_speed_max"] < 1.25 * 7.56 * np.pi / 30 * 1.2
    assert len(list((tmp_path / "sim").glob("*.csv"))) == 4


def test_cli_json_stdout_is_one_document_with_the_real_rosco(openfast_dir, tmp_path):
    """ROSCO prints its banner on file descriptor 1; with --json stdout must parse as one
    JSON document, so a real process is run (CliRunner captures sys.stdout, not fd 1)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    model = tmp_path / "of.dfsm.npz"
    train = [str(openfast_dir / f) for f in ("U12_S12001.outb", "U14_S14001.outb", "U16_S16001.outb")]
    res = CliRunner().invoke(app, ["fit", *train, "-o", str(model), "--json"])
    assert res.exit_code == 0, res.output
    discon = str(openfast_dir / "DISCON.IN")
    cmds = [["validate", str(model), str(openfast_dir / "U14_S14003.outb"), "--controller", "rosco",
             "--discon", discon, "--json"],
            ["simulate", str(model), "--wind", "14", "--duration", "150", "--transient", "50", "--dt", "0.05",
             "--controller", "rosco", "--discon", discon, "--json"]]
    for cmd in cmds:
        p = subprocess.run([sys.executable, "-m", "service.cli", *cmd], cwd=root, capture_output=True, text=True,
                           timeout=600)
        assert p.returncode == 0, p.stderr[-2000:]
        doc = json.loads(p.stdout)  # the whole of stdout, nothing before or after
        assert ("summary" in doc) if cmd[0] == "validate" else ("cases" in doc)
        assert "ROSCO" in p.stderr  # the banner was forwarded, not lost
