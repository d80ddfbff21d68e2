"""The DFSM fitted on the real OpenFAST runs of the IEA-15 VolturnUS-S is stable everywhere."""
from __future__ import annotations

import numpy as np
import pytest

from dfsm_core.identify import FitSpec, fit_dfsm
from dfsm_core.io import read_run

TRAIN = ("U12_S12001.outb", "U14_S14001.outb", "U16_S16001.outb")


@pytest.fixture(scope="module")
def model(openfast_dir):
    runs = [read_run(openfast_dir / f) for f in TRAIN]
    return fit_dfsm(runs, FitSpec())


def test_stable_over_whole_wind_range(model):
    assert len(model.winds) == 3
    worst, _ = model.max_real_eig(n_grid=300)
    assert worst <= -model.report["margin"] * 0.999, worst
    for b in model.report["bins"]:
        assert b["modes"]["max_real"] <= -model.report["margin"] * 0.999


def test_defaults_pick_the_free_rotor_wind_and_the_torque_balance(model):
    st = model.structure
    assert st.inputs[0] == "wind_rotor_free"
    rows = dict(st.row_regressors)
    assert set(rows["gen_speed"]) == {"gen_speed", "wind_rotor_free", "gen_torque", "pitch", "d_surge",
                                      "d_ptfm_pitch", "d_tt_disp"}
    # the rotor's torque balance has the physical signs: more pitch, more generator torque and
    # more speed all decelerate the rotor; more wind accelerates it
    r = st.states.index("gen_speed")
    for i in range(len(model.winds)):
        assert model.A[i][r, r] < 0
        assert model.B[i][r, st.inputs.index("pitch")] < 0
        assert model.B[i][r, st.inputs.index("gen_torque")] < 0
        assert model.B[i][r, 0] > 0


def test_full_regression_is_unstable_on_closed_loop_data(openfast_dir):
    """The measured fact the stability projection answers (all rows on all regressors)."""
    runs = [read_run(openfast_dir / f) for f in TRAIN]
    m = fit_dfsm(runs, FitSpec(inputs=("wind", "gen_torque", "pitch", "wave"), row_regressors={}))
    assert all(b["ls_max_real"] > 0 for b in m.report["bins"])
    assert all(b["repaired"] for b in m.report["bins"])
    assert m.report["max_real_eig_grid"] <= -m.report["margin"] * 0.999


def test_fit_report_is_complete(model):
    for b in model.report["bins"]:
        for key in ("nrmse_xdot", "nrmse_y", "sim_nrmse", "modes", "solve_s", "runs"):
            assert key in b
        # the default fit is the stable least-squares one (refinement off): its simulation
        # error is the one reported before refinement (the refinement has its own test)
        assert b["refine_nfev"] == 0 and b["sim_cost"] == b["sim_cost_before_refine"]
        assert b["nrmse_y"]["gen_power"] < 0.1
        md = b["modes"]
        osc = [f for (re, im), f in zip(md["eigenvalues"], md["frequency_hz"]) if im > 0]
        # a platform mode below 0.05 Hz and a tower mode near 0.4 Hz are identified
        assert min(osc) < 0.05 and any(0.3 < f < 0.55 for f in osc), osc
    assert model.report["construction_s"] < 30
    assert all(t["sha256"] for t in model.meta["training"])


def test_refinement_lowers_the_simulation_error_of_the_stable_fit(openfast_dir):
    """``refine=True`` fits the multi-step prediction error: on a real OpenFAST run it must
    end clearly below the stable least-squares fit it starts from, and stay stable."""
    run = read_run(openfast_dir / "U14_S14001.outb")
    m = fit_dfsm([run], FitSpec(refine=True, max_nfev=2))
    (b,) = m.report["bins"]
    assert b["refine_nfev"] > 0
    # measured (3 bins, max_nfev=3): 0.44-0.63 of the stable fit's simulation error
    assert b["sim_cost"] < 0.8 * b["sim_cost_before_refine"], (b["sim_cost"], b["sim_cost_before_refine"])
    assert m.report["max_real_eig_grid"] <= -m.report["margin"] * 0.999
