"""The batched ROSCO-compatible controller, :class:`dfsm_core.control.fast.FastRosco` (numba-compiled
law), against the real one.

Closed loop: a rigid rotor ``J dw/dt = Q_aero(w, beta, U_rel) - tau_g`` (direct drive, Cp
table of the IEA-15 deck) on a 1-DOF platform pitch ``I th'' + c th' + k th = H T(w, beta,
U_rel)`` driven by the rotor thrust (Ct table), ``U_rel = U - H th'``. The platform makes
the nacelle rotational acceleration ``nac_rot_acc = th''`` nonzero, so ROSCO's floating
feedback (``Fl_Mode = 2``) acts. Actuators are ideal: the plant applies the commands over
the next step. Wind: :func:`dfsm_core.loadcases.kaimal_wind`.

Agreement (IEA-15 UMaineSemi ``DISCON.IN``, 120 s, dt = 0.01 s, statistics over t >= 30 s;
measured on the development machine with the ROSCO 2.10.6 library):

======  ====================  =========================  ====================
wind    pitch RMS diff [deg]  torque RMS diff [% rated]  speed RMS diff [rpm]
======  ====================  =========================  ====================
8 m/s   4e-8                  1.6e-6                     1.5e-8
12 m/s  2.3e-7                1.6e-6                     2.2e-8
16 m/s  3.7e-7                1.1e-6                     2.3e-8
======  ====================  =========================  ====================

That is the single-precision round-off of ROSCO's swap array. Below rated, at fine pitch,
ROSCO's rate limiter ``y1 + ((u - y1)/dt) dt`` now and then leaves a ~1e-21 rad residue
below ``PC_MinPit``; its wind speed estimator then sees an input out of bounds and
restarts (``WE_Op = 0`` for one call), which shifts its torque by up to ~2 % of rated for
some seconds (e.g. 0.4 % RMS over a 60-s record with one such event). FastRosco passes
unsaturated inputs exactly and has no such events. The records here happen to have none,
but the 8 m/s torque tolerance allows for them.

``wind_estimator="measured"`` (TSR tracking and peak shaving on the measured hub wind
instead of ROSCO's extended Kalman filter) is a coarser approximation: 1.0 deg / 13 % /
0.43 rpm RMS at 8 m/s, 0.9 deg / 2.7 % / 0.20 rpm at 12 m/s, 0.3 deg / 2.1 % / 0.05 rpm at
16 m/s.
"""
from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from dfsm_core import DataError, DimensionError
from dfsm_core.control import Commands, Controller, Measurements, RoscoController
from dfsm_core.control.discon import DisconFile, read_discon
from dfsm_core.control.fast import FastRosco, FastRoscoError
from dfsm_core.loadcases import kaimal_wind
from dfsm_core.turbine import read_rotor_performance

pytestmark = pytest.mark.shared_data

DT = 0.01
T_END = 120.0
T_SKIP = 30.0                 # statistics over t >= T_SKIP
WINDS = (8.0, 12.0, 16.0)
R = 120.97                    # WE_BladeRadius [m]
RHO = 1.225                   # [kg/m^3]
J = 312456272.0               # WE_Jtot: rotor + generator inertia about the LSS [kg m^2]
GEN_EFF = 0.95756             # VS_GenEff / 100
RATED_SPEED = 0.79168         # [rad/s]
RATED_TORQUE = 1.97868e7      # VS_RtTq [N m]
HUB = 150.0                   # thrust lever arm and IMU height above the platform pivot [m]
PTFM_I = 8.3e10               # platform pitch inertia [kg m^2] (period ~27 s with PTFM_K)
PTFM_K = 4.5e9                # pitch restoring stiffness [N m/rad]
PTFM_C = 1.93e9               # pitch damping [N m s/rad] (~5 % of critical)
RAD2RPM = 30.0 / np.pi


# --------------------------------------------------------------------------- plant

class _Table:
    """Clamped bilinear lookup of Cp and Ct on the (TSR, pitch) grid, vectorized."""

    def __init__(self, perf):
        self.tsr, self.pitch = perf.tsr, perf.pitch
        self.cp, self.ct = perf.cp, perf.ct

    def __call__(self, tsr, pitch):
        x = np.clip(pitch, self.pitch[0], self.pitch[-1])
        y = np.clip(tsr, self.tsr[0], self.tsr[-1])
        j = np.minimum(np.searchsorted(self.pitch, x, side="right") - 1, self.pitch.size - 2)
        i = np.minimum(np.searchsorted(self.tsr, y, side="right") - 1, self.tsr.size - 2)
        wx = (x - self.pitch[j]) / (self.pitch[j + 1] - self.pitch[j])
        wy = (y - self.tsr[i]) / (self.tsr[i + 1] - self.tsr[i])
        out = []
        for t in (self.cp, self.ct):
            lo = t[i, j] + wx * (t[i, j + 1] - t[i, j])
            hi = t[i + 1, j] + wx * (t[i + 1, j + 1] - t[i + 1, j])
            out.append(lo + wy * (hi - lo))
        return out


class Plant:
    """Batch of rigid rotors on a pitching platform (semi-implicit Euler, zero-order hold).

    ``winds`` has shape (n, n_steps + 1); the platform starts at its static offset under
    the initial thrust, the rotor at ``omega0`` [rad/s] and ``pitch0`` [rad].
    """

    def __init__(self, table, winds, omega0, pitch0):
        self.table = table
        self.winds = np.atleast_2d(np.asarray(winds, dtype=float))
        n = self.winds.shape[0]
        self.k = 0
        self.omega = np.broadcast_to(np.asarray(omega0, dtype=float), (n,)).copy()
        self.pitch = np.broadcast_to(np.asarray(pitch0, dtype=float), (n,)).copy()
        self.thd = np.zeros(n)
        q, thrust = self.aero(self.winds[:, 0])
        self.th = HUB * thrust / PTFM_K
        self.thdd = np.zeros(n)
        self.torque = q

    def aero(self, wind):
        u = wind - HUB * self.thd
        cp, ct = self.table(self.omega * R / u, self.pitch)
        area = np.pi * R**2
        return 0.5 * RHO * area * u**3 * cp / self.omega, 0.5 * RHO * area * u**2 * ct

    def measure(self) -> Measurements:
        return Measurements(
            time=self.k * DT, gen_speed=self.omega, rot_speed=self.omega, gen_torque=self.torque,
            pitch=self.pitch, wind=self.winds[:, self.k], nac_rot_acc=self.thdd, tt_acc=HUB * self.thdd,
            gen_power=self.torque * self.omega * GEN_EFF,
        )

    def advance(self, cmd: Commands) -> None:
        self.torque = cmd.gen_torque.copy()
        self.pitch = cmd.pitch.copy()
        q, thrust = self.aero(self.winds[:, self.k])
        self.thdd = (HUB * thrust - PTFM_C * self.thd - PTFM_K * self.th) / PTFM_I
        self.omega = self.omega + DT * (q - self.torque) / J
        self.thd = self.thd + DT * self.thdd
        self.th = self.th + DT * self.thd
        self.k += 1


def steady_pitch(table, wind, omega=RATED_SPEED, torque=RATED_TORQUE):
    """Pitch [rad] at which the rotor at ``omega`` in steady ``wind`` delivers ``torque``."""
    grid = np.linspace(0.0, 0.5, 5001)
    cp, _ = table(np.full_like(grid, omega * R / wind), grid)
    q = 0.5 * RHO * np.pi * R**2 * wind**3 * cp / omega
    above = q > torque
    return 0.0 if not above[0] else float(grid[np.argmin(above)])


def initial_state(table, winds):
    omega0 = np.array([min(9.0 * u / R, RATED_SPEED) for u in winds])
    pitch0 = np.array([steady_pitch(table, u) if u > 11.0 else 0.0 for u in winds])
    return omega0, pitch0


def run(ctrl, plant, n_steps, record=("pitch", "gen_torque"), extra=None):
    """Closed loop; returns ({name: (n_steps + 1, n)}, controller seconds per step)."""
    out = {k: [] for k in record}
    out["omega"] = []
    extras = []
    cmd = ctrl.reset(plant.measure())
    spent = 0.0
    for k in range(n_steps + 1):
        for name in record:
            out[name].append(getattr(cmd, name))
        out["omega"].append(plant.omega)
        if extra is not None:
            extras.append(extra(ctrl))
        if k == n_steps:
            break
        plant.advance(cmd)
        meas = plant.measure()
        t0 = time.perf_counter()
        cmd = ctrl.step(meas)
        spent += time.perf_counter() - t0
    res = {k: np.array(v) for k, v in out.items()}
    if extra is not None:
        res["extra"] = np.array(extras)
    return res, spent / max(n_steps, 1)


# --------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def discon_path(openfast_dir: Path) -> Path:
    return openfast_dir / "DISCON.IN"


@pytest.fixture(scope="module")
def table(openfast_dir: Path) -> _Table:
    return _Table(read_rotor_performance(openfast_dir / "Cp_Ct_Cq.IEA15MW.txt"))


@pytest.fixture(scope="module")
def comparison(discon_path, table):
    """ROSCO, FastRosco and FastRosco(measured wind), each in its own closed loop, 3 winds."""
    n_steps = int(round(T_END / DT))
    winds = np.array([kaimal_wind(u, T_END, DT, seed=int(u))[1] for u in WINDS])
    omega0, pitch0 = initial_state(table, WINDS)
    plants = {k: Plant(table, winds, omega0, pitch0) for k in ("rosco", "fast", "measured")}
    ctrls = {
        "rosco": RoscoController(discon_path, DT, n=len(WINDS)),
        "fast": FastRosco(discon_path, DT, n=len(WINDS)),
        "measured": FastRosco(discon_path, DT, n=len(WINDS), wind_estimator="measured"),
    }
    rec = {k: {"pitch": [], "gen_torque": [], "omega": []} for k in ctrls}
    fl_pitch = []
    try:
        cmds = {k: ctrls[k].reset(plants[k].measure()) for k in ctrls}
        for step in range(n_steps + 1):
            for k in ctrls:
                rec[k]["pitch"].append(cmds[k].pitch)
                rec[k]["gen_torque"].append(cmds[k].gen_torque)
                rec[k]["omega"].append(plants[k].omega)
            fl_pitch.append(ctrls["fast"]._sig["fl_pitch"])
            if step == n_steps:
                break
            for k in ctrls:
                plants[k].advance(cmds[k])
                cmds[k] = ctrls[k].step(plants[k].measure())
    finally:
        ctrls["rosco"].close()
    out = {k: {s: np.array(v) for s, v in r.items()} for k, r in rec.items()}
    out["fl_pitch"] = np.array(fl_pitch)
    out["nac_rot_acc"] = plants["fast"].thdd
    return out


def _diff_stats(res, other, j):
    m = slice(int(round(T_SKIP / DT)), None)
    a, b = res["rosco"], res[other]
    dp = np.rad2deg(b["pitch"][m, j] - a["pitch"][m, j])
    dq = (b["gen_torque"][m, j] - a["gen_torque"][m, j]) / RATED_TORQUE * 100.0
    dw = (b["omega"][m, j] - a["omega"][m, j]) * RAD2RPM
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    return rms(dp), rms(dq), rms(dw)


# --------------------------------------------------------------------------- agreement

#: RMS tolerances (pitch [deg], torque [% of rated], generator speed [rpm]) per mean wind
TOL_DISCON = {8.0: (1e-3, 1.0, 0.05), 12.0: (1e-4, 1e-3, 1e-4), 16.0: (1e-4, 1e-3, 1e-4)}
TOL_MEASURED = {8.0: (2.0, 20.0, 0.8), 12.0: (1.5, 6.0, 0.4), 16.0: (0.6, 5.0, 0.15)}


@pytest.mark.parametrize("j,wind", list(enumerate(WINDS)))
def test_agrees_with_real_rosco_in_closed_loop(comparison, j, wind, record_property):
    dp, dq, dw = _diff_stats(comparison, "fast", j)
    record_property(f"fast_vs_rosco_U{wind:g}", {"pitch_deg": dp, "torque_pct": dq, "speed_rpm": dw})
    print(f"\nU = {wind:g} m/s FastRosco vs ROSCO, RMS: pitch {dp:.2e} deg, torque {dq:.2e} % rated, "
          f"gen speed {dw:.2e} rpm")
    tp, tq, tw = TOL_DISCON[wind]
    assert dp < tp, f"pitch RMS difference {dp:.3g} deg"
    assert dq < tq, f"torque RMS difference {dq:.3g} % of rated"
    assert dw < tw, f"generator speed RMS difference {dw:.3g} rpm"
    # the comparison is not trivial: the controller is active and the floating loop acts
    pitch = np.rad2deg(comparison["rosco"]["pitch"][int(T_SKIP / DT):, j])
    if wind > 11.0:
        assert pitch.std() > 0.5, "pitch barely moves; the comparison would prove little"
    fl = np.rad2deg(comparison["fl_pitch"][int(T_SKIP / DT):, j])
    assert np.sqrt(np.mean(fl**2)) > 0.05, "floating feedback contributes nothing"


@pytest.mark.parametrize("j,wind", list(enumerate(WINDS)))
def test_measured_wind_variant_is_close_to_rosco(comparison, j, wind, record_property):
    dp, dq, dw = _diff_stats(comparison, "measured", j)
    record_property(f"measured_vs_rosco_U{wind:g}", {"pitch_deg": dp, "torque_pct": dq, "speed_rpm": dw})
    print(f"\nU = {wind:g} m/s FastRosco(wind_estimator='measured') vs ROSCO, RMS: pitch {dp:.3f} deg, "
          f"torque {dq:.2f} % rated, gen speed {dw:.3f} rpm")
    tp, tq, tw = TOL_MEASURED[wind]
    assert dp < tp and dq < tq and dw < tw


def test_regulates_like_a_turbine_controller(comparison):
    m = slice(int(T_SKIP / DT), None)
    fast = comparison["fast"]
    omega = fast["omega"][m]
    # above rated: speed held at rated on average, torque mostly at rated (constant-torque
    # mode; the turbulent wind dips below rated now and then, more often at 12 m/s)
    for j in (1, 2):
        assert abs(omega[:, j].mean() - RATED_SPEED) / RATED_SPEED < 0.02
    assert fast["gen_torque"][m, 2].mean() > 0.95 * RATED_TORQUE
    assert fast["gen_torque"].max() <= RATED_TORQUE * (1 + 1e-12)
    # below rated: near fine pitch, torque below rated
    assert np.rad2deg(fast["pitch"][m, 0]).mean() < 1.0
    assert fast["gen_torque"][m, 0].mean() < 0.8 * RATED_TORQUE


# --------------------------------------------------------------------------- batch

def test_batch_equals_single_runs_exactly(discon_path, table):
    winds_mean = (7.0, 11.0, 18.0)
    n_steps = 1000
    winds = np.array([kaimal_wind(u, n_steps * DT, DT, seed=3 + i)[1] for i, u in enumerate(winds_mean)])
    omega0, pitch0 = initial_state(table, winds_mean)
    batch = FastRosco(discon_path, DT, n=3)
    res, _ = run(batch, Plant(table, winds, omega0, pitch0), n_steps)
    for j in range(3):
        single, _ = run(FastRosco(discon_path, DT, n=1), Plant(table, winds[j:j + 1], omega0[j], pitch0[j]), n_steps)
        for key in ("pitch", "gen_torque", "omega"):
            np.testing.assert_array_equal(res[key][:, j], single[key][:, 0], err_msg=f"{key}, member {j}")
    # a second run on the same instance starts from scratch
    again, _ = run(batch, Plant(table, winds, omega0, pitch0), 200)
    np.testing.assert_array_equal(again["pitch"], res["pitch"][:201])
    np.testing.assert_array_equal(again["gen_torque"], res["gen_torque"][:201])


# --------------------------------------------------------------------------- pieces

def test_gain_schedule_matches_discon_tables(discon_path, table):
    d = read_discon(discon_path)
    ctrl = FastRosco(d, DT)
    angles, kp, ki = d["PC_GS_angles"], d["PC_GS_KP"], d["PC_GS_KI"]
    gkp, gki = ctrl.gain_schedule(angles)
    np.testing.assert_array_equal(gkp, kp)
    np.testing.assert_array_equal(gki, ki)
    mid = 0.5 * (angles[:-1] + angles[1:])
    gkp, gki = ctrl.gain_schedule(mid)
    np.testing.assert_allclose(gkp, 0.5 * (kp[:-1] + kp[1:]), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(gki, 0.5 * (ki[:-1] + ki[1:]), rtol=1e-12, atol=1e-15)
    gkp, gki = ctrl.gain_schedule([angles[0] - 0.1, angles[-1] + 0.5])  # held outside the table
    assert gkp.tolist() == [kp[0], kp[-1]] and gki.tolist() == [ki[0], ki[-1]]
    # in a run, the gains used are the schedule at the filtered pitch feedback
    winds = kaimal_wind(15.0, 20.0, DT, seed=15)[1][None]
    omega0, pitch0 = initial_state(table, (15.0,))
    res, _ = run(ctrl, Plant(table, winds, omega0, pitch0), 2000,
                 extra=lambda c: [c._sig["pitch_f"][0], c._sig["pc_kp"][0], c._sig["pc_ki"][0]])
    pf, used_kp, used_ki = res["extra"].T
    np.testing.assert_array_equal(used_kp, np.interp(pf, angles, kp))
    np.testing.assert_array_equal(used_ki, np.interp(pf, angles, ki))
    assert np.ptp(used_kp) > 0.1 * np.ptp(kp), "the schedule was not exercised"
    # pitch_f lags the commanded pitch (2nd-order low-pass at F_LPFCornerFreq / 4)
    assert abs(pf[-1] - res["pitch"][-1, 0]) < np.deg2rad(2.0)


def test_rate_and_amplitude_limits_hold(discon_path, table):
    d = read_discon(discon_path)
    n_steps = 3000
    t = DT * np.arange(n_steps + 1)
    gust = np.vstack([
        np.where(t < 5.0, 8.0, 8.0 + np.minimum((t - 5.0) / 0.5, 1.0) * 14.0),    # 8 -> 22 m/s
        np.where(t < 5.0, 22.0, 22.0 - np.minimum((t - 5.0) / 0.5, 1.0) * 16.0),  # 22 -> 6 m/s
    ])
    omega0, pitch0 = initial_state(table, (8.0, 22.0))
    ctrl = FastRosco(d, DT, n=2)
    res, _ = run(ctrl, Plant(table, gust, omega0, pitch0), n_steps)
    pitch, tq = res["pitch"], res["gen_torque"]
    rate = np.diff(pitch, axis=0) / DT
    tq_rate = np.diff(tq, axis=0) / DT
    eps = 1e-9
    assert rate.max() <= d["PC_MaxRat"] * (1 + eps) and rate.min() >= d["PC_MinRat"] * (1 + eps)
    assert rate.max() > 0.99 * d["PC_MaxRat"] and rate.min() < 0.99 * d["PC_MinRat"], "pitch rate limit not reached"
    assert np.abs(tq_rate).max() <= d["VS_MaxRat"] * (1 + eps)
    assert np.abs(tq_rate).max() > 0.99 * d["VS_MaxRat"], "torque rate limit not reached"
    assert pitch.min() >= d["PC_MinPit"] and pitch.max() <= d["PC_MaxPit"]
    assert tq.min() >= max(d["VS_MinTq"], 0.0) and tq.max() <= d["VS_MaxTq"]
    assert pitch[-1, 0] > np.deg2rad(15.0) and pitch[-1, 1] < np.deg2rad(5.0)


def test_fl_kp_zero_disables_floating_feedback(discon_path):
    d = read_discon(discon_path)
    assert d["Fl_Mode"] == 2 and d["Fl_Kp"][0] != 0.0
    n_steps = 1500
    t = DT * np.arange(n_steps + 1)
    amp = np.array([0.0, 0.0005, 0.002])           # nac_rot_acc amplitudes [rad/s^2]

    def drive(ctrl):
        pitch = []
        for k in range(n_steps + 1):
            meas = Measurements(
                time=t[k], gen_speed=0.80 + 0.01 * np.sin(0.3 * t[k]), rot_speed=0.80 + 0.01 * np.sin(0.3 * t[k]),
                gen_torque=RATED_TORQUE, pitch=0.15, wind=14.0 + np.sin(0.1 * t[k]),
                nac_rot_acc=amp * np.sin(0.25 * t[k]), tt_acc=HUB * amp * np.sin(0.25 * t[k]),
                gen_power=15e6)
            cmd = ctrl.reset(meas) if k == 0 else ctrl.step(meas)
            pitch.append(cmd.pitch)
        return np.array(pitch)

    off = drive(FastRosco(d.with_values(Fl_Kp=[0.0]), DT, n=3))
    np.testing.assert_array_equal(off[:, 1], off[:, 0])   # the acceleration has no effect
    np.testing.assert_array_equal(off[:, 2], off[:, 0])
    np.testing.assert_array_equal(off, drive(FastRosco(d.with_values(Fl_Mode=0), DT, n=3)))
    on = drive(FastRosco(d, DT, n=3))
    np.testing.assert_array_equal(on[:, 0], off[:, 0])   # no motion: no contribution
    effect = np.rad2deg(np.abs(on[:, 2] - off[:, 2])).max()
    assert effect > 0.5, f"floating feedback moved pitch by only {effect:.3f} deg"
    # Fl_Mode 1 reads the tower-top translational acceleration instead
    fl1 = drive(FastRosco(d.with_values(Fl_Mode=1), DT, n=3))
    assert np.rad2deg(np.abs(fl1[:, 2] - off[:, 2])).max() > 0.01
    assert not np.array_equal(fl1, on)


def test_reads_every_tuning_discon_and_matches_rosco(shared_data, table):
    files = sorted((shared_data / "rosco-tuning").glob("DISCON*.IN"))
    if not files:
        pytest.skip("no DISCON files in rosco-tuning/")
    n_steps = 600
    winds = kaimal_wind(14.0, n_steps * DT, DT, seed=14)[1][None]
    omega0, pitch0 = initial_state(table, (14.0,))
    for f in files:
        d = read_discon(f)
        ctrl = FastRosco(f, DT)
        p = ctrl.params
        np.testing.assert_array_equal(p.PC_GS_KP, d["PC_GS_KP"], err_msg=f.name)
        np.testing.assert_array_equal(p.PC_GS_KI, d["PC_GS_KI"], err_msg=f.name)
        np.testing.assert_array_equal(p.Fl_Kp, np.atleast_1d(d["Fl_Kp"]), err_msg=f.name)
        np.testing.assert_array_equal(p.F_FlCornerFreq, d["F_FlCornerFreq"], err_msg=f.name)
        np.testing.assert_array_equal(ctrl.gain_schedule(d["PC_GS_angles"])[0], d["PC_GS_KP"])
        fast, _ = run(ctrl, Plant(table, winds, omega0, pitch0), n_steps)
        with RoscoController(f, DT) as ro:
            ref, _ = run(ro, Plant(table, winds, omega0, pitch0), n_steps)
        dp = np.rad2deg(np.abs(fast["pitch"] - ref["pitch"])).max()
        dq = np.abs(fast["gen_torque"] - ref["gen_torque"]).max() / RATED_TORQUE * 100
        assert dp < 1e-4 and dq < 1e-3, f"{f.name}: max pitch diff {dp:.2e} deg, torque {dq:.2e} %"


#: DISCON modifications whose modes the IEA-15 file leaves off, each checked against ROSCO
MODE_VARIANTS = {
    "VS_ControlMode=1 (k w^2 + PI transitions)": dict(VS_ControlMode=1),
    "VS_ControlMode=1, VS_ConstPower=1": dict(VS_ControlMode=1, VS_ConstPower=1),
    "VS_ConstPower=1": dict(VS_ConstPower=1),
    "VS_ControlMode=3 (power TSR)": dict(VS_ControlMode=3),
    "VS_ControlMode=4 (torque TSR)": dict(VS_ControlMode=4),
    "F_LPFType=1": dict(F_LPFType=1),
    "PA_Mode=0": dict(PA_Mode=0),
    "PA_Mode=1": dict(PA_Mode=1),
    "WE_Mode=0": dict(WE_Mode=0),
    "WE_Mode=1 (I&I)": dict(WE_Mode=1, WE_Gamma=0.3),
    "generator-speed notch": dict(F_GenSpdNotch_N=1, F_GenSpdNotch_Ind=[1]),
    "SS_Mode=0": dict(SS_Mode=0),
    "TD_Mode=1": dict(TD_Mode=1, FA_KI=0.05, FA_HPFCornerFreq=0.1, FA_IntSat=0.05),
    "PRC_Mode=1": dict(PRC_Mode=1, PRC_GenSpeeds=[0.70, 0.75]),
    "PRC_Mode=2": dict(PRC_Mode=2, PRC_R_Speed=0.95, PRC_R_Torque=0.9, PRC_R_Pitch=0.9),
    "Fl_Mode=1": dict(Fl_Mode=1, Fl_Kp=[-0.05]),
    "Fl_Kp scheduled on Fl_U": dict(Fl_Kp=[-5.0, -12.0], Fl_U=[10.0, 20.0]),
}


@pytest.mark.parametrize("variant", list(MODE_VARIANTS))
def test_other_modes_match_rosco(variant, discon_path, table, tmp_path):
    path = read_discon(discon_path).with_values(**MODE_VARIANTS[variant]).write(
        tmp_path / "DISCON.IN", absolute_perf_file=True)
    n_steps = 800
    means = (11.0, 16.0)  # pitch off the fine-pitch limit: no ROSCO round-off restarts
    winds = np.array([kaimal_wind(u, n_steps * DT, DT, seed=int(u) + 100)[1] for u in means])
    omega0, pitch0 = initial_state(table, means)
    fast, _ = run(FastRosco(path, DT, n=2), Plant(table, winds, omega0, pitch0), n_steps)
    with RoscoController(path, DT, n=2) as ro:
        ref, _ = run(ro, Plant(table, winds, omega0, pitch0), n_steps)
    dp = np.rad2deg(np.abs(fast["pitch"] - ref["pitch"])).max()
    dq = np.abs(fast["gen_torque"] - ref["gen_torque"]).max() / RATED_TORQUE * 100
    assert dp < 1e-4 and dq < 1e-3, f"{variant}: max pitch diff {dp:.2e} deg, torque {dq:.2e} % rated"


def test_time_per_step(discon_path, record_property):
    out = {}
    for n in (1, 100):
        ctrl = FastRosco(discon_path, DT, n=n)
        rng = np.random.default_rng(n)
        meas = Measurements(time=0.0, gen_speed=0.75 + 0.05 * rng.random(n), rot_speed=0.75, gen_torque=1.9e7,
                            pitch=0.1, wind=12.0 + rng.random(n), nac_rot_acc=0.001, gen_power=1.4e7)
        ctrl.reset(meas)
        steps = 300
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            for k in range(steps):
                meas.time[:] = (k + 1) * DT
                ctrl.step(meas)
            best = min(best, (time.perf_counter() - t0) / steps)
        out[n] = best
        record_property(f"fast_rosco_us_per_step_n{n}", round(best * 1e6, 1))
    print(f"\nFastRosco.step: n = 1 {out[1] * 1e6:.0f} us, n = 100 {out[100] * 1e6:.0f} us per step "
          f"({out[100] / 100 * 1e6:.2f} us per member)")
    assert out[100] < 10 * out[1], "cost grows with n: not vectorized"


# --------------------------------------------------------------------------- interface and errors

def _meas(n, **kw):
    base = dict(time=0.0, gen_speed=np.full(n, 0.7), rot_speed=0.7, gen_torque=1.5e7, pitch=0.0, wind=10.0)
    base.update(kw)
    return Measurements(**base)


def test_protocol_and_argument_errors(discon_path, tmp_path):
    ctrl = FastRosco(discon_path, DT, n=2)
    assert isinstance(ctrl, Controller) and ctrl.n == 2 and ctrl.dt == DT
    with pytest.raises(RuntimeError, match="reset"):
        ctrl.step(_meas(2))
    with pytest.raises(DimensionError, match="n = 2"):
        ctrl.reset(_meas(1))
    with pytest.raises(DataError, match="wind"):
        ctrl.reset(_meas(2, wind=[10.0, np.nan]))
    cmd = ctrl.reset(_meas(2, pitch=[0.0, 0.1]))
    np.testing.assert_array_equal(cmd.pitch, [0.0, 0.1])                # first command: measured pitch
    np.testing.assert_allclose(cmd.gen_torque, min(RATED_TORQUE, 3.28052e7 * 0.49))  # min(VS_RtTq, K w^2)
    cmd.pitch[:] = 99.0                                                 # commands are copies
    assert np.all(ctrl.step(_meas(2, time=DT)).pitch < 1.0)
    ctrl.close()
    ctrl.close()
    for bad in (0.0, -1.0, float("nan"), "x"):
        with pytest.raises(ValueError, match="dt"):
            FastRosco(discon_path, bad)
    with pytest.raises(ValueError, match="n must"):
        FastRosco(discon_path, DT, n=0)
    with pytest.raises(ValueError, match="wind_estimator"):
        FastRosco(discon_path, DT, wind_estimator="ekf")
    missing = tmp_path / "nope" / "DISCON.IN"
    with pytest.raises(DataError, match="DISCON") as ei:
        FastRosco(missing, DT)
    assert str(missing) in str(ei.value)


def test_discon_errors_name_parameter_and_file(discon_path, tmp_path):
    d = read_discon(discon_path)
    src = str(discon_path)
    with pytest.raises(FastRoscoError, match="IPC_ControlMode") as ei:
        FastRosco(d.with_values(IPC_ControlMode=1), DT)
    assert src in str(ei.value) and isinstance(ei.value, ValueError)
    with pytest.warns(RuntimeWarning, match="SD_Mode"):
        FastRosco(d.with_values(SD_Mode=1), DT, strict=False)
    with pytest.raises(FastRoscoError, match="F_LPFType"):
        FastRosco(d.with_values(F_LPFType=3), DT)
    with pytest.raises(FastRoscoError, match="PC_MaxRat"):
        FastRosco(d.with_values(PC_MaxRat=-0.1), DT)
    lines = [ln for ln in d.lines if "! PC_RefSpd" not in ln]
    with pytest.raises(FastRoscoError, match="'PC_RefSpd' is missing") as ei:
        FastRosco(DisconFile(lines, discon_path), DT)
    assert src in str(ei.value)
    # the EKF needs the rotor table PerfFileName names; the measured-wind variant does not
    moved = tmp_path / "DISCON.IN"
    d.write(moved)
    with pytest.raises(FastRoscoError, match="PerfFileName") as ei:
        FastRosco(moved, DT)
    assert str(moved) in str(ei.value)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        FastRosco(moved, DT, wind_estimator="measured").reset(_meas(1))
