"""The closed-loop engine and the DFSM as a plant."""
from __future__ import annotations

import numpy as np
import pytest

from dfsm_core.control.replay import ReplayController
from dfsm_core.simulate import DFSMPlant, simulate
from dfsm_core.synthetic import known_lpv_system, simulate_known


@pytest.fixture(scope="module")
def known14():
    sysm = known_lpv_system((14.0,))
    ts = simulate_known(sysm, 14.0, 200.0, 0.01, seed=4)
    return sysm, ts


def test_dfsm_plant_reproduces_the_known_system_with_recorded_controls(known14):
    sysm, ts = known14
    plant = DFSMPlant(sysm.as_dfsm())
    ctrl = ReplayController(ts["gen_torque"], ts["pitch"], 0.01)
    env = {"wind": ts["wind"], "wave": ts["wave"]}
    # the known system starts at its equilibrium under the first commands: so does the plant
    res = simulate(plant, ctrl, env, 0.01, init={"gen_torque": ts["gen_torque"][:1], "pitch": ts["pitch"][:1],
                                                 "start": "steady"})
    assert not res.failed.any()
    for name in ("surge", "ptfm_pitch", "tt_disp", "gen_speed", "twr_bs_my"):
        err = res.outputs[name][0] - ts[name]
        # zero-order hold of the inputs against the reference's first-order hold: O(dt) error
        assert np.sqrt(np.mean(err**2)) / ts[name].std() < 0.02, name


def test_batch_equals_single_runs(known14):
    sysm, ts = known14
    model = sysm.as_dfsm()
    env = {"wind": np.vstack([ts["wind"], ts["wind"] + 1.0]), "wave": np.vstack([ts["wave"], -ts["wave"]])}
    tq = np.vstack([ts["gen_torque"], ts["gen_torque"]])
    pt = np.vstack([ts["pitch"], ts["pitch"] + 0.01])
    both = simulate(DFSMPlant(model), ReplayController(tq, pt, 0.01), env, 0.01)
    for i in range(2):
        one = simulate(DFSMPlant(model), ReplayController(tq[i], pt[i], 0.01),
                       {"wind": env["wind"][i], "wave": env["wave"][i]}, 0.01)
        np.testing.assert_allclose(both.outputs["gen_speed"][i], one.outputs["gen_speed"][0], rtol=1e-12)


def test_divergence_fails_one_case_not_the_batch(known14):
    sysm, ts = known14
    model = sysm.as_dfsm()
    model.A[0, 3, 3] = +0.5  # make the rotor row unstable: generator speed runs away
    env = {"wind": np.vstack([ts["wind"], ts["wind"]]), "wave": ts["wave"]}
    tq = np.vstack([ts["gen_torque"], ts["gen_torque"]])
    pt = np.vstack([ts["pitch"], ts["pitch"]])
    plant = DFSMPlant(model)
    res = simulate(plant, ReplayController(tq, pt, 0.01), env, 0.01)
    assert res.failed.all()
    assert "generator speed" in res.reasons[0]
    assert np.isfinite(res.failed_at).all()
    with pytest.raises(ValueError, match="simulation 0 failed"):
        res.series(0)


def test_stable_model_stays_bounded_at_coarse_step(known14):
    sysm, ts = known14
    model = sysm.as_dfsm()
    k = slice(None, None, 50)  # 0.5 s step: exact discretization stays stable
    res = simulate(DFSMPlant(model), ReplayController(ts["gen_torque"][k], ts["pitch"][k], 0.5),
                   {"wind": ts["wind"][k], "wave": ts["wave"][k]}, 0.5,
                   init={"gen_torque": ts["gen_torque"][:1], "pitch": ts["pitch"][:1], "start": "steady"})
    assert not res.failed.any()
    assert np.abs(res.outputs["gen_speed"][0] - ts["gen_speed"][k]).max() < 0.05


def test_reset_starts_at_the_training_operating_point_by_default():
    model = known_lpv_system((12.0, 16.0)).as_dfsm()
    model.x_op[1] += 0.3  # an operating point that is not the equilibrium: the start must be it, not a solve
    plant = DFSMPlant(model)
    plant.reset(np.array([12.0, 13.0, 16.0]), np.zeros(3))
    np.testing.assert_allclose(plant.x[0], model.x_op[0], rtol=1e-12)
    np.testing.assert_allclose(plant.x[1], 0.75 * model.x_op[0] + 0.25 * model.x_op[1], rtol=1e-12)
    np.testing.assert_allclose(plant.x[2], model.x_op[1], rtol=1e-12)
    # the operating point's commands: u_op interpolated the same way
    i = model.structure.inputs.index("gen_torque")
    np.testing.assert_allclose(plant._cmd[0][1], 0.75 * model.u_op[0, i] + 0.25 * model.u_op[1, i], rtol=1e-12)


def test_reset_steady_start_is_the_open_loop_equilibrium():
    model = known_lpv_system((12.0, 16.0)).as_dfsm()
    plant = DFSMPlant(model)
    plant.reset(np.array([13.0]), np.zeros(1), start="steady")
    m = model.matrices(13.0)
    u = m["u_op"].copy()
    u[0] = 13.0
    np.testing.assert_allclose(m["A"] @ plant.x[0] + m["B"] @ u + m["c"], 0.0, atol=1e-9)
    with pytest.raises(ValueError, match="start must be one of"):
        plant.reset(np.array([13.0]), np.zeros(1), start="equilibrium")


def test_missing_environment_signal_is_named(known14):
    sysm, ts = known14
    with pytest.raises(ValueError, match="missing signal 'wind'"):
        simulate(DFSMPlant(sysm.as_dfsm()), ReplayController(ts["gen_torque"], ts["pitch"], 0.01),
                 {"wave": ts["wave"]}, 0.01)
