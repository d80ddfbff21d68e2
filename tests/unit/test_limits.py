"""The physical band of a closed loop: derived from the controller, checked by simulate."""
from __future__ import annotations

import math

import numpy as np
import pytest

from dfsm_core.control.fast import FastRosco
from dfsm_core.control.limits import OperatingLimits, controller_limits
from dfsm_core.control.discon import DisconFile
from dfsm_core.simulate import DFSMPlant, check_band, simulate
from dfsm_core.synthetic import known_lpv_system

RPM = math.pi / 30.0


def test_band_of_a_discon_file():
    d = DisconFile.from_text(
        "0.950000 ! SD_MaxGenSpd - x\n0.79168 ! PC_RefSpd - x\n1.57 ! PC_MaxPit - x\n0.0 ! PC_MinPit - x\n"
        "15000000.0 ! VS_RtPwr - x\n")
    lim = OperatingLimits.from_discon(d)
    assert lim.gen_speed_max == pytest.approx(1.3 * 0.95)
    assert lim.gen_speed_min == 0.0
    assert lim.power_min == pytest.approx(-0.01 * 15e6)
    assert lim.pitch_min == pytest.approx(-math.radians(1)) and lim.pitch_max == pytest.approx(1.57 + math.radians(1))
    assert "SD_MaxGenSpd" in lim.basis
    # without SD_MaxGenSpd: 1.2 x the reference speed
    d2 = DisconFile.from_text("0.79168 ! PC_RefSpd - x\n")
    assert OperatingLimits.from_discon(d2).gen_speed_max == pytest.approx(1.3 * 1.2 * 0.79168)


def test_check_band_reason_in_user_units():
    t = np.arange(0.0, 400.0, 0.5)
    gs = np.full((2, t.size), 7.0 * RPM)
    k = int(np.searchsorted(t, 312.0))
    gs[1, k:] = -20.7 * RPM  # runs backwards from t = 312 s
    power = np.full((2, t.size), 10e6)
    power[1, k + 10:] = -53e6
    failed, at, why = np.zeros(2, bool), np.full(2, np.nan), ["", ""]
    band = [("gen_speed", 0.0, 11.8 * RPM, "x"), ("gen_power", -0.15e6, np.inf, "y")]
    check_band({"gen_speed": gs, "gen_power": power}, t, band, failed, at, why)
    assert failed.tolist() == [False, True]
    assert why[1] == "generator speed -20.7 rpm below 0 rpm at t = 312 s"
    assert at[1] == 312.0 and why[0] == ""
    # overspeed, and an earlier failure wins over a later one
    gs2 = gs.copy()
    gs2[0, 100:] = 12.5 * RPM
    failed, at, why = np.zeros(2, bool), np.full(2, np.nan), ["", ""]
    check_band({"gen_speed": gs2}, t, [("gen_speed", 0.0, 11.8 * RPM, "the overspeed bound")], failed, at, why)
    assert why[0] == "generator speed 12.5 rpm above 11.8 rpm (the overspeed bound) at t = 50 s"


@pytest.fixture(scope="module")
def discon(openfast_dir):
    return openfast_dir / "DISCON.IN"


def _env(n_t, means):
    rng = np.random.default_rng(3)
    return {"wind": np.array([m + 0.3 * rng.standard_normal(n_t).cumsum() / np.sqrt(n_t) for m in means]),
            "wave": np.zeros((len(means), n_t))}


@pytest.mark.shared_data
def test_simulate_fails_a_surrogate_that_leaves_the_band(discon):
    model = known_lpv_system((12.0, 14.0, 16.0)).as_dfsm()
    env = _env(1001, (14.0, 14.0))
    ctrl = FastRosco(discon, 0.02, 2)
    assert controller_limits(ctrl) == ctrl.limits
    ok = simulate(DFSMPlant(model), ctrl, env, 0.02, record=("twr_bs_my",))
    assert not ok.failed.any() and list(ok.outputs) == ["twr_bs_my"]  # band signals not kept
    # the power output shifted by -40 MW in the 2nd member's copy of the model: finite, stable, unphysical
    bad = known_lpv_system((12.0, 14.0, 16.0)).as_dfsm()
    bad.y0[:, bad.structure.outputs.index("gen_power")] -= 40e6
    res = simulate(DFSMPlant(bad), FastRosco(discon, 0.02, 2), env, 0.02)
    assert res.failed.all()
    assert res.reasons[0].startswith("power -") and " MW below -0.15 MW" in res.reasons[0]
    assert res.failed_at[0] == 0.0 and np.isnan(res.outputs["gen_power"][0]).all()
    # the same run with limits=None is a number
    assert not simulate(DFSMPlant(bad), FastRosco(discon, 0.02, 2), env, 0.02, limits=None).failed.any()
    # an explicit band applies to any plant; the training range of a fitted model is checked
    tight = OperatingLimits(gen_speed_max=0.5 * float(np.nanmax(ok_gs := simulate(
        DFSMPlant(model), FastRosco(discon, 0.02, 2), env, 0.02).outputs["gen_speed"])))
    res = simulate(DFSMPlant(model), FastRosco(discon, 0.02, 2), env, 0.02, limits=tight)
    assert res.failed.all() and "above" in res.reasons[0] and "rpm" in res.reasons[0]
    assert np.isfinite(ok_gs).all()
    ranged = known_lpv_system((12.0, 14.0, 16.0)).as_dfsm()
    ranged.meta["state_range"] = {"ptfm_pitch": [0.0, 1e-4]}
    res = simulate(DFSMPlant(ranged), FastRosco(discon, 0.02, 2), env, 0.02)
    assert res.failed.all() and res.reasons[0].startswith("platform pitch")
    assert "training range" in res.reasons[0]
