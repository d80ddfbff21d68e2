"""Physics checks of the reference plant (the built-in OpenFAST stand-in).

Tolerances: natural periods within 10 % of the VolturnUS-S values (surge 140 s, heave 20 s,
pitch 27 s, tower fore-aft 0.5 Hz); steady values at 12/14/16 m/s within 30 % of the real
OpenFAST means (40 % for the small tower-top deflection, 5 % for power and rotor speed).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from dfsm_core import DFSMError
from dfsm_core.plants import Plant, ReferencePlant, ReferencePlantParams, STATE_NAMES
from dfsm_core.plants.reference import default_rotor_performance

RPM = 2 * np.pi / 60


@pytest.fixture(scope="module")
def rotor():
    try:
        return default_rotor_performance()
    except FileNotFoundError as exc:  # pragma: no cover - depends on the machine
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def plant(rotor):
    return ReferencePlant(rotor=rotor)


def _zero_crossing_periods(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    x = x - x.mean()
    i = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    tz = t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])
    return np.diff(tz)


def _run(plant, wind, wave, tau, pitch, dt, n_steps, record=("surge", "ptfm_pitch", "rot_speed")):
    out = {k: [] for k in record}
    for k in range(n_steps):
        y = plant.outputs()
        for name in record:
            out[name].append(y[name])
        w = wind[k] if np.ndim(wind) == 2 else wind
        e = wave[k] if np.ndim(wave) == 2 else wave
        plant.advance(dt, w, e, tau, pitch)
    return {k: np.array(v) for k, v in out.items()}


def test_is_a_plant(plant):
    """The :class:`Plant` protocol as the closed-loop engine uses it: ``reset`` starts ``n``
    simulations at the steady operating point of each wind, ``advance`` integrates them, and
    ``outputs``/``failed`` are per simulation."""
    assert isinstance(plant, Plant)
    wind = np.array([12.0, 16.0])
    plant.reset(wind, np.zeros(2))
    y = plant.outputs()
    assert set(plant.output_names) <= set(y)
    assert all(v.shape == (2,) for v in y.values())
    steady = plant.steady_state(wind)
    for k in ("gen_speed", "pitch", "gen_torque"):
        np.testing.assert_allclose(y[k], steady[k], rtol=1e-9, err_msg=k)
    assert plant.failed().shape == (2,) and not plant.failed().any()
    for _ in range(100):  # 1 s at the steady commands: the operating point holds
        plant.advance(0.01, wind, np.zeros(2), steady["gen_torque"], steady["pitch"])
    y1 = plant.outputs()
    np.testing.assert_allclose(y1["gen_speed"], steady["gen_speed"], rtol=1e-3)
    assert not plant.failed().any()


def test_steady_schedule_reaches_rated(plant):
    v_rated = plant.rated_wind_speed()
    assert 10.5 < v_rated < 10.8  # DISCON schedule: rated at 10.74 m/s
    ss = plant.steady_state(np.array([8.0, v_rated + 1e-3, 11.0, 14.0, 20.0]))
    assert ss["gen_power"][1:] == pytest.approx(15.0e6, rel=2e-3)
    assert ss["rot_speed"][1:] / RPM == pytest.approx(7.56, rel=1e-3)
    # below rated: optimal TSR, fine pitch, power below rated
    assert ss["tsr"][0] == pytest.approx(plant.tsr_opt, rel=1e-6)
    assert ss["pitch"][0] == pytest.approx(0.0, abs=1e-12)
    assert ss["gen_power"][0] < 8e6
    # above rated the pitch rises with wind speed
    assert np.all(np.diff(ss["pitch"][2:]) > 0) and ss["pitch"][2] > 0
    # below cut-in: parked
    parked = plant.steady_state(2.0)
    assert parked["rot_speed"] == 0.0 and parked["gen_power"] == 0.0


def test_free_decay_natural_periods(rotor):
    plant = ReferencePlant(ReferencePlantParams(rotor_locked=True), rotor=rotor)
    n = 4
    plant.reset(np.zeros(n), np.zeros(n))
    st = plant.state()
    plant.set_state(surge=st["surge"] + [8.0, 0, 0, 0], heave=st["heave"] + [0, 1.5, 0, 0],
                    ptfm_pitch=st["ptfm_pitch"] + np.deg2rad([0, 0, 2.0, 0]),
                    tt_disp=st["tt_disp"] + [0, 0, 0, 0.3])
    dt, T = 0.05, 440.0
    nsteps = int(T / dt)
    z = np.zeros(n)
    pitch = np.full(n, np.deg2rad(90.0))
    rec = np.empty((nsteps, 4, n))
    for k in range(nsteps):
        s = plant.state()
        rec[k] = [s["surge"], s["heave"], s["ptfm_pitch"], s["tt_disp"]]
        plant.advance(dt, z, z, z, pitch)
    t = np.arange(nsteps) * dt
    periods = {
        "surge": _zero_crossing_periods(rec[:, 0, 0], t).mean(),
        "heave": _zero_crossing_periods(rec[:, 1, 1], t).mean(),
        "pitch": _zero_crossing_periods(rec[:, 2, 2], t).mean(),
        "tower_fa": _zero_crossing_periods(rec[t < 40, 3, 3], t[t < 40]).mean(),
    }
    assert periods["surge"] == pytest.approx(140.0, rel=0.10)
    assert periods["heave"] == pytest.approx(20.0, rel=0.10)
    assert periods["pitch"] == pytest.approx(27.0, rel=0.10)
    assert 1.0 / periods["tower_fa"] == pytest.approx(0.5, rel=0.10)
    # the linear eigen-analysis agrees with the nonlinear free decay
    lin = plant.natural_periods()
    for k, v in periods.items():
        assert v == pytest.approx(lin[k], rel=0.03), k
    # each decay is damped (amplitude after a few cycles below the initial one)
    assert np.abs(rec[-2000:, 1, 1] - rec[-1, 1, 1]).max() < 1.5


@pytest.mark.shared_data
def test_steady_values_vs_openfast_means(plant, openfast_dir):
    from openfast_io.FAST_output_reader import FASTOutputFile

    cols = {"PtfmPitch_[deg]": ("ptfm_pitch", 180 / np.pi, 0.30),
            "PtfmSurge_[m]": ("surge", 1.0, 0.30),
            "PtfmHeave_[m]": ("heave", 1.0, 0.30),
            "RotThrust_[kN]": ("rot_thrust", 1e-3, 0.30),
            "TwrBsMyt_[kN-m]": ("twr_bs_my", 1e-3, 0.30),
            "BldPitch1_[deg]": ("pitch", 180 / np.pi, 0.30),
            "TTDspFA_[m]": ("tt_disp", 1.0, 0.40),
            "GenPwr_[kW]": ("gen_power", 1e-3, 0.05),
            "RotSpeed_[rpm]": ("rot_speed", 1 / RPM, 0.05)}
    winds, means = [], []
    for f in ("U12_S12001.outb", "U14_S14001.outb", "U16_S16001.outb"):
        df = FASTOutputFile(str(openfast_dir / f)).toDataFrame()
        d = df[df["Time_[s]"] >= 100.0]
        winds.append(d["Wind1VelX_[m/s]"].mean())
        means.append({c: d[c].mean() for c in cols})
    ss = plant.steady_state(np.array(winds))
    for i, m in enumerate(means):
        for c, (name, scale, tol) in cols.items():
            assert ss[name][i] * scale == pytest.approx(m[c], rel=tol), (winds[i], c)
    # RtVAvgxh (rotor-averaged relative wind along the shaft) is below the hub wind
    assert np.all(ss["wind_rotor"] < ss["wind"])


def test_column_spacing_changes_stiffness_and_mass(rotor):
    base = ReferencePlant(ReferencePlantParams(), rotor=rotor)
    wide = ReferencePlant(ReferencePlantParams(column_spacing=56.0), rotor=rotor)
    narrow = ReferencePlant(ReferencePlantParams(column_spacing=48.0), rotor=rotor)
    mb, mw, mn = (p.mass_properties() for p in (base, wide, narrow))
    assert mn["pitch_stiffness"] < mb["pitch_stiffness"] < mw["pitch_stiffness"]
    assert mn["total_mass"] < mb["total_mass"] < mw["total_mass"]
    assert mn["platform_pitch_inertia"] < mb["platform_pitch_inertia"] < mw["platform_pitch_inertia"]
    assert mw["heave_stiffness"] == pytest.approx(mb["heave_stiffness"])  # same waterplane area
    sb, sw = base.steady_state(14.0), wide.steady_state(14.0)
    assert sw["aero_thrust"] == pytest.approx(sb["aero_thrust"], rel=0.01)
    assert sw["ptfm_pitch"] < 0.9 * sb["ptfm_pitch"]
    assert wide.natural_periods()["pitch"] < base.natural_periods()["pitch"]


def _gusty_wind(t: np.ndarray, mean: np.ndarray) -> np.ndarray:
    return mean[None, :] + 1.5 * np.sin(2 * np.pi * t[:, None] / 37.0 + mean[None, :]) \
        + 0.7 * np.sin(2 * np.pi * t[:, None] / 4.3)


def test_batch_equals_single_runs(rotor):
    dt, nsteps = 0.05, 1000
    t = np.arange(nsteps) * dt
    means = np.array([9.0, 12.5, 17.0])
    wind = _gusty_wind(t, means)
    wave = 0.8 * np.sin(2 * np.pi * t / 9.0)[:, None] * np.ones((1, 3))
    batch = ReferencePlant(rotor=rotor)
    batch.reset(means, wave[0])
    ss = batch.steady_state(means)
    rec_b = _run(batch, wind, wave, ss["gen_torque"], ss["pitch"], dt, nsteps)
    for i in range(3):
        single = ReferencePlant(rotor=rotor)
        single.reset(means[i:i + 1], wave[0, i:i + 1])
        rec_s = _run(single, wind[:, i:i + 1], wave[:, i:i + 1], ss["gen_torque"][i:i + 1],
                     ss["pitch"][i:i + 1], dt, nsteps)
        for k in rec_b:
            # equal up to the last-bit rounding of BLAS kernels chosen by batch size
            np.testing.assert_allclose(rec_s[k][:, 0], rec_b[k][:, i], rtol=1e-12, atol=1e-12)
    assert np.ptp(rec_b["ptfm_pitch"], axis=0).min() > np.deg2rad(0.05)  # the inputs did excite


def test_open_loop_equilibrium_in_steady_wind(plant):
    winds = np.array([6.0, 9.0, 12.0, 14.0, 16.0, 22.0])
    n = winds.size
    plant.reset(winds, np.zeros(n))
    ss = plant.steady_state(winds)
    y0 = plant.outputs()
    for _ in range(2000):  # 100 s
        plant.advance(0.05, winds, np.zeros(n), ss["gen_torque"], ss["pitch"])
    y = plant.outputs()
    assert not plant.failed().any()
    np.testing.assert_allclose(y["surge"], y0["surge"], atol=1e-6)
    np.testing.assert_allclose(y["ptfm_pitch"], y0["ptfm_pitch"], atol=1e-8)
    np.testing.assert_allclose(y["tt_disp"], y0["tt_disp"], atol=1e-7)
    np.testing.assert_allclose(y["rot_speed"], y0["rot_speed"], atol=1e-8)
    np.testing.assert_allclose(y["gen_power"], ss["gen_power"], rtol=1e-8)
    np.testing.assert_allclose(y["tt_acc"], 0.0, atol=1e-8)
    # a rotor-speed perturbation decays with constant commands (aerodynamic damping)
    st = plant.state()
    plant.set_state(rot_speed=st["rot_speed"] + 0.3 * RPM)
    for _ in range(1200):  # 60 s
        plant.advance(0.05, winds, np.zeros(n), ss["gen_torque"], ss["pitch"])
    assert np.all(np.abs(plant.state()["rot_speed"] - ss["rot_speed"]) < 0.05 * RPM)


def test_failed_flags_nan_input_and_overspeed(plant):
    n = 3
    winds = np.array([10.0, 12.0, 14.0])
    plant.reset(winds, np.zeros(n))
    ss = plant.steady_state(winds)
    ref = ReferencePlant(rotor=plant.rotor)
    ref.reset(winds, np.zeros(n))
    bad_wind = winds.copy()
    bad_wind[1] = np.nan
    for _ in range(20):
        plant.advance(0.05, bad_wind, np.zeros(n), ss["gen_torque"], ss["pitch"])
        ref.advance(0.05, winds, np.zeros(n), ss["gen_torque"], ss["pitch"])
    assert plant.failed().tolist() == [False, True, False]
    good = [0, 2]
    assert plant.state()["surge"][good] == pytest.approx(ref.state()["surge"][good], rel=1e-12)
    # NaN pitch command
    plant.reset(winds, np.zeros(n))
    pitch = ss["pitch"].copy()
    pitch[2] = np.nan
    plant.advance(0.05, winds, np.zeros(n), ss["gen_torque"], pitch)
    assert plant.failed().tolist() == [False, False, True]
    # overspeed beyond 3x rated
    plant.reset(winds, np.zeros(n))
    plant.set_state(rot_speed=[7.56 * RPM, 3.1 * 7.56 * RPM, 7.56 * RPM])
    assert plant.failed().tolist() == [False, True, False]


def test_outputs_openfast_units(plant):
    plant.reset(np.array([14.0, 16.0]), np.zeros(2))
    si, of = plant.outputs(), plant.outputs_openfast()
    assert of["GenSpeed"] == pytest.approx(si["gen_speed"] * 60 / (2 * np.pi))
    assert of["PtfmPitch"] == pytest.approx(np.rad2deg(si["ptfm_pitch"]))
    assert of["TwrBsMyt"] == pytest.approx(si["twr_bs_my"] / 1e3)
    assert of["GenPwr"] == pytest.approx(si["gen_power"] / 1e3)
    assert of["NcIMURAys"] == pytest.approx(np.rad2deg(si["nac_rot_acc"]))
    assert {"RtVAvgxh", "Wave1Elev", "TTDspFA", "RotThrust", "GenTq", "BldPitch1"} <= set(of)


def test_rotor_averaging_filter_time_constant(rotor):
    plant = ReferencePlant(ReferencePlantParams(rotor_locked=True), rotor=rotor)
    plant.reset(np.array([12.0]), np.zeros(1))
    ss = plant.steady_state([12.0])
    tau = plant.params.rotor_avg_tau_factor * plant.params.turbine.rotor_radius / 12.0
    dt = 0.05
    for _ in range(int(round(tau / dt))):
        plant.advance(dt, np.array([12.0 + 1e-3]), np.zeros(1), ss["gen_torque"], ss["pitch"])
    rise = (plant.state()["wind_rotor_avg"][0] - 12.0) / 1e-3
    assert rise == pytest.approx(1 - math.exp(-1), abs=0.01)


def test_input_validation(plant, rotor):
    fresh = ReferencePlant(rotor=rotor)
    with pytest.raises(RuntimeError, match="reset"):
        fresh.advance(0.01, np.ones(1), np.zeros(1), np.zeros(1), np.zeros(1))
    with pytest.raises(DFSMError, match="wave"):
        plant.reset(np.array([10.0, 11.0]), np.zeros(3))
    plant.reset(np.array([10.0, 11.0]), np.zeros(2))
    with pytest.raises(ValueError, match="pitch"):
        plant.advance(0.01, np.ones(2), np.zeros(2), np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="dt"):
        plant.advance(0.0, np.ones(2), np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="column_spacing"):
        ReferencePlantParams(column_spacing=-1.0)
    with pytest.raises(ValueError, match="unknown state"):
        plant.set_state(yaw=np.zeros(2))
    assert len(STATE_NAMES) == len(plant.state())
