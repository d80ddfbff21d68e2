"""The paper's baselines (n4sid, LSTM) and the surrogate comparison.

Known answers: the synthetic LPV system at one wind (``dfsm_core.synthetic``) is linear, so
subspace identification must reproduce its response and its modes; the LSTM must learn it
well enough to predict an unseen run, and train bit-identically with a seed.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from dfsm_core.baselines import BaselineSpec, N4SIDModel, N4SIDOptions, fit_n4sid
from dfsm_core.baselines._common import prepare_sequences
from dfsm_core.baselines.compare import compare_models, load_model, plot_comparison, replay
from dfsm_core.baselines.lstm import TORCH_MISSING, LSTMModel, LSTMOptions, torch_available
from dfsm_core.simulate import DFSMPlant, simulate
from dfsm_core.control.replay import ReplayController
from dfsm_core.synthetic import known_lpv_system, simulate_known
from service.cli import app

WIND = 14.0
SPEC = BaselineSpec(inputs=("wind", "gen_torque", "pitch", "wave"), dt=0.1, transient=0.0)

needs_torch = pytest.mark.skipif(not torch_available(), reason=f"LSTM tests skipped: {TORCH_MISSING}")


@pytest.fixture(scope="module")
def system():
    return known_lpv_system((WIND,))


@pytest.fixture(scope="module")
def runs(system):
    train = [simulate_known(system, WIND, 400.0, 0.05, seed=s) for s in (1, 2)]
    valid = simulate_known(system, WIND, 400.0, 0.05, seed=7)
    return train, valid


@pytest.fixture(scope="module")
def n4sid_model(runs):
    return fit_n4sid(runs[0], SPEC, N4SIDOptions(max_order=13))


def _nrmse(pred, ref, skip):
    return (pred[skip:] - ref[skip:]).std(0) / ref[skip:].std(0)


# ------------------------------------------------------------------ n4sid
def test_n4sid_recovers_the_known_linear_system(runs, n4sid_model, system):
    _, valid = runs
    m = n4sid_model
    seq = prepare_sequences(valid, m.spec, transient=0.0)
    err = _nrmse(m.predict(seq.U), seq.Y, 500)  # after 50 s
    # an unseen run, predicted from the inputs alone: every output within 3 % of its std
    assert np.all(err < 0.03), dict(zip(m.spec.outputs, err.round(4)))
    # the identified model carries the system's oscillatory modes (platform pitch, tower)
    n = int(m.orders[0])
    lam = np.log(np.linalg.eigvals(m.A[0, :n, :n]).astype(complex)) / m.dt
    true = np.linalg.eigvals(system.A[0])
    for target in true[true.imag > 0.1]:  # pitch (0.037 Hz) and tower (0.48 Hz) modes
        closest = lam[np.argmin(np.abs(lam - target))]
        assert abs(closest - target) < 0.05 * abs(target), (target, closest)


def test_n4sid_save_load_round_trip_and_plant_matches_the_truth(runs, n4sid_model, system, tmp_path):
    m = n4sid_model
    p = m.save(tmp_path / "m.n4sid.npz")
    back = load_model(p)
    assert isinstance(back, N4SIDModel)
    for k in N4SIDModel._ARRAYS:
        np.testing.assert_array_equal(getattr(back, k), getattr(m, k))
    assert back.spec == m.spec
    # as a plant at the engine's finer step (0.05 s, not the model's 0.1 s), open loop with
    # the recorded commands: the response of the true system (the exact DFSM) is reproduced
    _, valid = runs
    dt = 0.05
    env = {"wind": valid["wind"][None], "wave": valid["wave"][None]}
    ctrl = lambda: ReplayController(valid["gen_torque"][None], valid["pitch"][None], dt)  # noqa: E731
    truth = simulate(DFSMPlant(system.as_dfsm()), ctrl(), env, dt,
                     init={"gen_torque": valid["gen_torque"][:1], "pitch": valid["pitch"][:1]})
    res = simulate(back.plant(), ctrl(), env, dt,
                   init={"gen_torque": valid["gen_torque"][:1], "pitch": valid["pitch"][:1]})
    assert not res.failed.any()
    k = 2000  # after 100 s
    for name in ("gen_speed", "ptfm_pitch", "twr_bs_my"):
        a, b = res.outputs[name][0, k:], truth.outputs[name][0, k:]
        assert np.std(a - b) < 0.05 * np.std(b), name


def test_a_diverging_baseline_run_is_reported_failed(runs, n4sid_model):
    valid = runs[1].resample(0.1)
    m = n4sid_model
    bad = N4SIDModel(**{**m.__dict__, "A": m.A * 1.05, "Ac": np.full_like(m.Ac, np.nan)})  # spectral radius > 1
    rep = replay(bad, [valid], None, t_start=100.0)
    assert rep.runs[0]["failed"] is True
    assert "generator speed" in rep.runs[0]["reason"] or "not finite" in rep.runs[0]["reason"]
    out = compare_models([], [valid], None, models=("n4sid",), fitted={"n4sid": bad}, open_loop=False)
    assert out["n4sid"]["failed"] == 1 and out["n4sid"]["cases"] == 1
    assert out["n4sid"]["failed_runs"][0]["reason"]
    # a fit that cannot be made is reported too (a 0.5 s run is too short)
    short = valid.trim(0.0, 0.5)
    out = compare_models([short], [valid], None, models=("n4sid",), open_loop=False)
    assert "fit_failed" in out["n4sid"] and out["n4sid"]["failed"] == 1


def test_compare_models_reports_every_metric_and_plots(runs, n4sid_model, tmp_path):
    train, valid = runs[0], runs[1].resample(0.1)
    out = compare_models(train, [valid], None, models=("n4sid",), fitted={"n4sid": n4sid_model})
    e = out["n4sid"]
    for key in ("fit_s", "fit_cpu_s", "sim_ms_per_case", "sim_cpu_ms_per_case", "pitch_rms_deg", "gen_speed_rms_rpm", "gen_power_rms_mw",
                "twr_bs_my_rms_mnm", "gen_speed_mse", "del_rel_err", "failed", "open_loop", "runs"):
        assert key in e, key
    assert e["failed"] == 0 and e["del_rel_err"] < 0.05 and e["sim_ms_per_case"] > 0
    png = plot_comparison(out, tmp_path / "cmp.png")
    assert png.stat().st_size > 10_000


# ------------------------------------------------------------------ LSTM
@pytest.fixture(scope="module")
def lstm_runs(system):
    # the LSTM steps at 0.5 s (the paper's): its runs are longer, sampled coarser
    train = [simulate_known(system, WIND, 600.0, 0.05, seed=s) for s in (1, 2)]
    valid = simulate_known(system, WIND, 600.0, 0.05, seed=7)
    return train, valid


LSTM_SPEC = BaselineSpec(inputs=("wind", "gen_torque", "pitch", "wave"), dt=0.5, transient=0.0)
LSTM_OPT = LSTMOptions(hidden=16, epochs=60, batch=8, seed=3)


@needs_torch
def test_lstm_learns_the_known_linear_system_and_trains_deterministically(lstm_runs, tmp_path):
    from dfsm_core.baselines.lstm import fit_lstm

    train, valid = lstm_runs
    m = fit_lstm(train, LSTM_SPEC, LSTM_OPT)
    again = fit_lstm(train, LSTM_SPEC, LSTM_OPT)
    for k in LSTMModel._ARRAYS:
        np.testing.assert_array_equal(getattr(m, k), getattr(again, k))
    short = {**LSTM_OPT.__dict__, "epochs": 1}
    a = fit_lstm(train, LSTM_SPEC, LSTMOptions(**short))
    b = fit_lstm(train, LSTM_SPEC, LSTMOptions(**{**short, "seed": 4}))
    assert not np.array_equal(a.W_ih, b.W_ih)  # the seed is what makes it repeatable
    assert m.report["loss"][-1] < 0.2 * m.report["loss"][0]
    # free-running on an unseen run (its own outputs fed back): the rotor and power follow
    seq = prepare_sequences(valid, m.spec, transient=0.0)
    err = dict(zip(m.spec.outputs, _nrmse(m.predict(seq.U, seq.Y[0]), seq.Y, 100)))
    assert err["gen_speed"] < 0.4 and err["gen_power"] < 0.4, err
    # save/load: the same predictions, without PyTorch at run time
    back = load_model(m.save(tmp_path / "m.lstm.npz"))
    np.testing.assert_array_equal(back.predict(seq.U, seq.Y[0]), m.predict(seq.U, seq.Y[0]))
    # and as a plant in the engine (0.1 s steps, the model's 0.5 s inside)
    valid = valid.resample(0.1)
    dt = 0.1
    res = simulate(back.plant(), ReplayController(valid["gen_torque"][None], valid["pitch"][None], dt),
                   {"wind": valid["wind"][None], "wave": valid["wave"][None]}, dt,
                   init={"y_init": seq.Y[:1]})
    assert not res.failed.any()
    gs = res.outputs["gen_speed"][0, ::5][:seq.Y.shape[0]]
    ref = seq.Y[:gs.size, list(m.spec.outputs).index("gen_speed")]
    assert np.std(gs[100:] - ref[100:]) < 0.5 * np.std(ref[100:])


# ------------------------------------------------------------------ CLI
def test_cli_compare_refuses_bad_input(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["compare", "a.csv", "--discon", str(tmp_path / "D.IN")])
    assert res.exit_code == 2 and "--validate" in res.output
    res = runner.invoke(app, ["compare", "a.csv", "--validate", "b.csv", "--models", "dfsm,arima",
                              "--discon", str(tmp_path / "D.IN")])
    assert res.exit_code == 2 and "arima" in res.output


@pytest.mark.shared_data
def test_cli_compare_on_real_openfast_runs(openfast_dir, tmp_path):
    """n4sid and (if PyTorch is there) a tiny LSTM vs the real ROSCO on one real OpenFAST run."""
    spec = tmp_path / "cmp.yaml"
    spec.write_text(json.dumps({"n4sid": {"options": {"max_order": 6}}, "lstm": {"options": {"epochs": 2}}}))
    runner = CliRunner()
    res = runner.invoke(app, ["compare", "--models", "n4sid,lstm", str(openfast_dir / "U14_S14001.outb"),
                              "--validate", str(openfast_dir / "U14_S14003.outb"), "--discon",
                              str(openfast_dir / "DISCON.IN"), "--spec", str(spec), "--no-open-loop",
                              "--plot", str(tmp_path / "cmp.png"), "--save-models", str(tmp_path / "models"),
                              "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout.strip().splitlines()[-1])
    kinds = ["n4sid"] + (["lstm"] if torch_available() else [])
    for kind in kinds:
        e = out[kind]
        assert e["cases"] == 1 and "fit_s" in e and "failed" in e, e
        if not e["failed"]:
            assert e["gen_speed_rms_rpm"] is not None and e["sim_ms_per_case"] > 0
        assert load_model(out["model_files"][kind]).kind == kind
    assert (tmp_path / "cmp.png").stat().st_size > 10_000


def test_without_pytorch_the_lstm_fit_says_why(runs, monkeypatch):
    """No torch on the machine: fitting says how to install it; the comparison reports it."""
    import sys

    from dfsm_core.baselines import lstm

    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` raises ImportError
    assert lstm.torch_available() is False
    assert "pip install" in lstm.TORCH_MISSING
    valid = runs[1].resample(0.5)
    out = compare_models(runs[0], [valid], None, models=("lstm",), open_loop=False)
    assert "PyTorch is not installed" in out["lstm"]["fit_failed"] and out["lstm"]["failed"] == 1
    monkeypatch.undo()  # the real module back (re-importing torch in one process breaks it)
    lstm.torch_available()
