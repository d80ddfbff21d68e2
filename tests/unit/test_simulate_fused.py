"""The engine's compiled loops (``simulate(engine="auto")``) against its generic loop.

A :class:`DFSMPlant` with a FastRosco or the compiled ROSCO runs in a compiled loop
(:mod:`dfsm_core._kernels`); every other combination, and ``engine="generic"``, in the
generic per-step loop. Both must give the same results: same arithmetic, same order, same
failure handling. The plant here is the known LPV system (bins 12/14/16 m/s), closed by the
IEA-15 ROSCO parameter file, 20 s at dt = 0.01 s.
"""
from __future__ import annotations

import numpy as np
import pytest

from dfsm_core import DataError
from dfsm_core.control.fast import FastRosco
from dfsm_core.control.replay import ReplayController
from dfsm_core.control.rosco import RoscoController
from dfsm_core.loadcases import kaimal_wind
from dfsm_core.simulate import DFSMPlant, simulate
from dfsm_core.synthetic import known_lpv_system

DT = 0.01
T_END = 20.0


@pytest.fixture(scope="module")
def discon(openfast_dir):
    return openfast_dir / "DISCON.IN"


def _env(means, seed0=1):
    n_t = int(round(T_END / DT)) + 1
    wind = np.array([kaimal_wind(u, T_END, DT, seed=seed0 + j)[1][:n_t] for j, u in enumerate(means)])
    t = DT * np.arange(n_t)
    wave = np.array([0.8 * np.sin(2 * np.pi * t / (8.0 + j)) for j in range(len(means))])
    return {"wind": wind, "wave": wave}


def _model(unstable_high_bin: bool = False):
    model = known_lpv_system((12.0, 14.0, 16.0)).as_dfsm()
    if unstable_high_bin:  # the rotor runs away where the schedule reaches the 16 m/s bin
        row = model.structure.states.index("gen_speed")
        model.A[2, row, row] = +0.5
    return model


def _assert_same(a, b):
    assert a.engine != b.engine
    np.testing.assert_array_equal(a.failed, b.failed)
    assert a.reasons == b.reasons
    np.testing.assert_array_equal(a.failed_at, b.failed_at)
    np.testing.assert_array_equal(a.time, b.time)
    assert list(a.outputs) == list(b.outputs)
    for name in a.outputs:
        np.testing.assert_allclose(a.outputs[name], b.outputs[name], rtol=1e-12, atol=0, err_msg=name)


@pytest.mark.shared_data
def test_fast_rosco_loop_equals_generic_with_one_member_diverging(discon):
    model = _model(unstable_high_bin=True)
    env = _env((12.0, 16.5, 12.5))
    runs = {}
    for engine in ("generic", "auto"):
        plant, ctrl = DFSMPlant(model), FastRosco(discon, DT, 3)
        # limits=None: the plant's own check inside the compiled loop (the physical band is
        # checked after either loop; with it this synthetic member fails at t = 0, its
        # unstable steady state having a negative generator speed)
        runs[engine] = (simulate(plant, ctrl, env, DT, engine=engine, limits=None), plant, ctrl)
    (gen, p_gen, c_gen), (fus, p_fus, c_fus) = runs["generic"], runs["auto"]
    assert gen.engine == "generic" and fus.engine == "fast"
    # the 16.5 m/s member fails by divergence, the others finish
    assert fus.failed.tolist() == [False, True, False]
    assert "generator speed" in fus.reasons[1] and fus.reasons[0] == fus.reasons[2] == ""
    assert 0.0 < fus.failed_at[1] < T_END
    k = int(np.searchsorted(fus.time, fus.failed_at[1]))
    assert np.isnan(fus.outputs["gen_speed"][1, k:]).all() and np.isfinite(fus.outputs["gen_speed"][1, :k]).all()
    assert np.isfinite(fus.outputs["pitch"][[0, 2]]).all()
    _assert_same(fus, gen)
    # plant and controller are left as the generic loop leaves them
    np.testing.assert_allclose(p_fus.x[[0, 2]], p_gen.x[[0, 2]], rtol=1e-12)
    np.testing.assert_array_equal(p_fus.s, p_gen.s)
    np.testing.assert_array_equal(p_fus.failed(), p_gen.failed())
    for name, v in c_gen.internals().items():
        np.testing.assert_allclose(c_fus.internals()[name], v, rtol=1e-12, err_msg=name)


@pytest.mark.shared_data
def test_compiled_rosco_loop_equals_generic(discon, capfd):
    model = _model()
    env = _env((12.0, 15.0), seed0=7)
    out = {}
    for engine in ("generic", "auto"):
        ctrl = RoscoController(discon, DT, 2)
        try:
            res = simulate(DFSMPlant(model), ctrl, env, DT, engine=engine, record=("gen_speed", "pitch", "gen_torque"))
            out[engine] = (res, ctrl.calls)
        finally:
            ctrl.close()
    capfd.readouterr()  # ROSCO's banners
    (gen, calls_gen), (fus, calls_fus) = out["generic"], out["auto"]
    assert fus.engine == "discon" and not fus.failed.any()
    assert calls_fus == calls_gen == 2 * env["wind"].shape[1]
    _assert_same(fus, gen)
    assert np.ptp(fus.outputs["pitch"][1]) > np.deg2rad(0.5)  # the controller acts


@pytest.mark.shared_data
def test_progress_and_engine_selection(discon):
    model = _model()
    env = _env((13.0,))
    calls = {}
    for engine in ("generic", "auto"):
        seen = []
        simulate(DFSMPlant(model), FastRosco(discon, DT, 1), env, DT, engine=engine, progress=seen.append)
        calls[engine] = seen
    assert calls["auto"] == calls["generic"] and len(calls["auto"]) == 20 and calls["auto"][-1] == 1.0
    n_t = env["wind"].shape[1]
    replay = ReplayController(np.full(n_t, 1.9e7), np.full(n_t, 0.05), DT)
    assert simulate(DFSMPlant(model), replay, env, DT).engine == "generic"
    with pytest.raises(ValueError, match="engine"):
        simulate(DFSMPlant(model), replay, env, DT, engine="numba")


@pytest.mark.shared_data
def test_non_finite_environment_is_refused_like_the_generic_loop(discon):
    model = _model()
    env = _env((13.0,))
    env["wind"][0, 500] = np.nan  # the hub wind the controller measures
    for engine in ("generic", "auto"):
        with pytest.raises(DataError, match="not finite"):
            simulate(DFSMPlant(model), FastRosco(discon, DT, 1), env, DT, engine=engine)


def test_compiled_table_lookup_is_numpy_interp():
    """The gain schedules and tables of the compiled law interpolate exactly as ``np.interp``."""
    from dfsm_core import _kernels as K

    rng = np.random.default_rng(3)
    xp = np.cumsum(rng.uniform(0.1, 1.0, 30))
    fp = rng.normal(size=30)
    x = np.concatenate([rng.uniform(xp[0] - 1, xp[-1] + 1, 5000), xp, [np.nan, np.inf, -np.inf]])
    out = np.empty_like(x)
    K.interp_array(x, np.vstack([xp, fp]), out)
    np.testing.assert_array_equal(out, np.interp(x, xp, fp))
