"""The dfsm command line, driven as a user would."""
from __future__ import annotations

import json

from typer.testing import CliRunner

from service.cli import app

runner = CliRunner()


def test_example_data_then_fit_json(tmp_path):
    res = runner.invoke(app, ["example-data", str(tmp_path / "ex"), "--duration", "400"])
    assert res.exit_code == 0, res.output
    files = sorted((tmp_path / "ex").glob("*.csv"))
    assert len(files) == 6
    out = tmp_path / "m.dfsm.npz"
    res = runner.invoke(app, ["fit", *map(str, files), "-o", str(out), "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["max_real_eig_grid"] < 0
    assert len(report["bins"]) == 3
    assert out.exists()


def test_fit_table_output(tmp_path):
    runner.invoke(app, ["example-data", str(tmp_path / "ex"), "--duration", "400"])
    files = sorted((tmp_path / "ex").glob("*.csv"))
    res = runner.invoke(app, ["fit", *map(str, files), "-o", str(tmp_path / "m.npz"), "--no-refine"])
    assert res.exit_code == 0, res.output
    assert "DFSM fit report" in res.stdout
    assert "max real eigenvalue over the scheduled range" in res.stdout


def test_fit_bad_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "run.csv"
    bad.write_text("Time,wind\n0,1\n0.1,1\n")
    res = runner.invoke(app, ["fit", str(bad), "-o", str(tmp_path / "m.npz")])
    assert res.exit_code == 2
    assert "run.csv" in res.output and "missing channel 'surge'" in res.output
    assert "Traceback" not in res.output


def test_fit_unknown_spec_field(tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text("bogus: 1\n")
    bad = tmp_path / "run.csv"
    bad.write_text("Time,wind\n0,1\n0.1,1\n")
    res = runner.invoke(app, ["fit", str(bad), "-o", str(tmp_path / "m.npz"), "--spec", str(spec)])
    assert res.exit_code == 2
    assert "unknown field(s) bogus" in res.output


def _example_fit(tmp_path, *extra):
    runner.invoke(app, ["example-data", str(tmp_path / "ex"), "--duration", "400"])
    files = sorted((tmp_path / "ex").glob("*.csv"))
    return runner.invoke(app, ["fit", *map(str, files), "-o", str(tmp_path / "m.npz"), "--json", *extra])


def test_fit_refine_flag_switches_the_refinement(tmp_path):
    """``--refine`` runs the simulation-error refinement (off by default), ``--no-refine`` skips it."""
    on = _example_fit(tmp_path, "--refine")
    assert on.exit_code == 0, on.output
    rep_on = json.loads(on.stdout.strip().splitlines()[-1])
    assert all(b["refine_nfev"] > 0 for b in rep_on["bins"])
    off = _example_fit(tmp_path, "--no-refine")
    rep_off = json.loads(off.stdout.strip().splitlines()[-1])
    assert all(not b["refine_nfev"] for b in rep_off["bins"])


def test_help_text_keeps_its_units():
    """rich markup would eat ``[s]``, ``[1/s]``, ``[default 100]``: the help is plain text."""
    res = runner.invoke(app, ["fit", "--help"])
    text = " ".join(res.stdout.split())
    assert "[s]" in text and "[default 100]" in text and "[1/s]" in text and "[default 0.05]" in text
    sim = " ".join(runner.invoke(app, ["simulate", "--help"]).stdout.split())
    assert "[m/s]" in sim and "[N m]" in sim and "[rad/s]" in sim


def test_simulate_refuses_winds_outside_the_model_bins(tmp_path):
    fit = _example_fit(tmp_path)
    assert fit.exit_code == 0, fit.output
    from dfsm_core.dfsm import DFSM

    winds = DFSM.load(tmp_path / "m.npz").winds
    far = float(min(winds)) - 5.0
    res = runner.invoke(app, ["simulate", str(tmp_path / "m.npz"), "--wind", f"{far:g}", "--duration", "60",
                              "--transient", "10"])
    assert res.exit_code == 2
    msg = " ".join(res.output.split())
    assert f"--wind {far:g}: outside the model's bins" in msg and "--extrapolate" in msg
    assert "Traceback" not in res.output
    # inside the bins it runs, with the package's default DISCON.IN, SI units in the table
    ok = runner.invoke(app, ["simulate", str(tmp_path / "m.npz"), "--wind", f"{float(winds[0]):g}", "--duration",
                             "60", "--transient", "10", "--dt", "0.05"])
    assert ok.exit_code == 0, ok.output
    assert "del_twr_bs_my [N m]" in " ".join(ok.stdout.split())
