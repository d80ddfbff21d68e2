"""TurbSim full-field load cases: the input file, the content-addressed store (real TurbSim from
``../shared/bin``), the .bts reader, and the DFSM-side wind against a real OpenFAST run."""
from __future__ import annotations

import os
import threading

import numpy as np
import pytest

from dfsm_core import turbsim
from dfsm_core._validation import DFSMError
from dfsm_core.loadcases import LoadCase, dlc16_set, ntm_sigma

CASE = dict(mean_wind=14.0, seed=14001, duration=30.0, transient=5.0, wind_field="turbsim", grid_points=9)


def test_uniform_cases_keep_their_keys_and_turbsim_fields_enter_the_key():
    u = LoadCase(mean_wind=14.0, seed=14001)
    assert "wind_field" not in u.to_dict() and "grid_points" not in u.to_dict()
    t = LoadCase(**CASE)
    d = t.to_dict()
    assert d["wind_field"] == "turbsim" and d["grid_points"] == 9 and d["turbulence_model"] == "NTM"
    assert LoadCase.from_dict(d) == t and LoadCase.from_dict(d).key() == t.key()
    assert LoadCase(**{**CASE, "grid_points": 7}).key() != t.key()
    assert LoadCase(**{**CASE, "shear_exponent": 0.2}).key() != t.key()
    s = dlc16_set([12, 14], 1, 30.0, 0.05, transient=5.0, wind_field="turbsim", grid_points=5)
    assert all(c.wind_field == "turbsim" for c in s)
    for bad, msg in ((dict(grid_points=4), "odd integer"), (dict(wind_field="full"), "wind_field"),
                     (dict(turbulence_model="XYZ"), "turbulence_model"), (dict(shear_exponent=2.0), "shear")):
        with pytest.raises(DFSMError, match=msg):
            LoadCase(**{**CASE, **bad})


def test_uniform_key_is_unchanged_by_the_new_fields():
    import hashlib
    import json

    u = LoadCase(mean_wind=12.0, seed=12001, duration=400.0)
    legacy = {"generator": "dfsm_core.loadcases/1", "mean_wind": 12.0, "seed": 12001, "duration": 400.0,
              "dt": 0.05, "transient": 100.0, "turbulence_class": "B", "hs": 2.0, "tp": 9.0, "gamma": 3.3,
              "wave_seed": 512001, "hub_height": 150.0}
    text = json.dumps(legacy, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    assert u.key() == hashlib.sha256(text.encode("ascii")).hexdigest()


def test_turbsim_input_is_written_from_the_load_case():
    lc = LoadCase(**{**CASE, "turbulence_class": "A", "turbulence_model": "1ETM", "shear_exponent": 0.2})
    text = turbsim.turbsim_input(lc)
    vals = {ln.split()[1]: ln.split()[0] for ln in text.splitlines() if len(ln.split()) > 1 and not ln.startswith("-")}
    assert vals["RandSeed1"] == "14001" and vals["NumGrid_Z"] == "9" and vals["NumGrid_Y"] == "9"
    assert float(vals["URef"]) == 14.0 and float(vals["HubHt"]) == 150.0 and float(vals["RefHt"]) == 150.0
    assert float(vals["TimeStep"]) == 0.05 and float(vals["AnalysisTime"]) == 30.0 and vals["UsableTime"] == '"ALL"'
    assert vals["IECturbc"] == '"A"' and vals["IEC_WindType"] == '"1ETM"' and float(vals["PLExp"]) == 0.2
    # grid from the rotor: 1.15 x the IEA-15 rotor diameter, rounded up to 10 m = the reference runs' 280 m
    assert float(vals["GridWidth"]) == float(vals["GridHeight"]) == 280.0
    assert turbsim.grid_width(63.0, 90.0) == 150.0  # a 126 m rotor (NREL 5 MW)
    with pytest.raises(DFSMError, match="too low"):
        turbsim.grid_width(120.97, 100.0)


@pytest.fixture(scope="module")
def field_store(turbsim_exe, tmp_path_factory):
    return turbsim.FieldStore(tmp_path_factory.mktemp("fields"), turbsim_exe)


def test_turbsim_field_is_made_once_and_shared(field_store):
    lc = LoadCase(**CASE)
    assert field_store.version() == "5.0.0"
    paths = []
    threads = [threading.Thread(target=lambda: paths.append(field_store.ensure(lc))) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(paths)) == 1 and paths[0].name == f"{field_store.key(lc)}.bts"
    assert len(list(field_store.root.glob("*.bts"))) == 1 and len(list(field_store.root.glob("*.json"))) == 1
    mtime = paths[0].stat().st_mtime_ns
    assert field_store.ensure(lc).stat().st_mtime_ns == mtime  # reused, not remade
    f = turbsim.read_bts(paths[0])
    assert f.u.shape == (600, 3, 9, 9) and f.hub_height == 150.0 and f.mean_wind == pytest.approx(14.0, abs=1e-3)
    assert np.allclose(f.y, np.linspace(-140, 140, 9)) and np.allclose(f.z, np.linspace(10, 290, 9))
    t, hub, rot = field_store.inputs(lc)
    assert t.size == 601 and hub.size == 601 and hub[-1] == hub[0]  # periodic record of N + 1 samples
    # ScaleIEC = 1: the hub point has the IEC NTM standard deviation exactly, the mean URef
    assert hub[:-1].mean() == pytest.approx(14.0, abs=0.02)
    assert hub[:-1].std() == pytest.approx(ntm_sigma(14.0, "B"), rel=0.01)
    # the rotor average is smoother than the point, with a slightly lower mean (shear below the hub)
    assert rot.std() < 0.7 * hub.std() and 13.0 < rot.mean() < 14.0
    # another seed is another field; the LoadCase reads its inputs from the current store
    with turbsim.use_store(field_store):
        t2, w2, e2 = lc.generate()
        assert np.array_equal(w2, hub) and np.array_equal(lc.rotor_wind(), rot)
        other = LoadCase(**{**CASE, "seed": 14002})
        assert not np.allclose(other.generate()[1], hub)
    assert len(list(field_store.root.glob("*.bts"))) == 2


def test_read_bts_refuses_other_files(tmp_path):
    from dfsm_core._validation import DataError

    p = tmp_path / "x.bts"
    p.write_bytes(b"\x00" * 100)
    with pytest.raises(DataError, match="not a TurbSim"):
        turbsim.read_bts(p)


def test_turbsim_failure_quotes_its_output(tmp_path, turbsim_exe):
    inp = tmp_path / "bad.inp"
    inp.write_text("not a TurbSim input\n")
    with pytest.raises(turbsim.TurbSimError, match="TurbSim failed"):
        turbsim.run_turbsim(inp, turbsim_exe, time_limit_s=60)
    with pytest.raises(turbsim.TurbSimError, match="not found"):
        turbsim.find_turbsim("/nonexistent/turbsim")


def test_openfast_reads_the_field_and_the_dfsm_side_wind_matches(field_store, openfast_exe, openfast_deck, tmp_path):
    """One real 30 s OpenFAST run on the field (WindType 3): OpenFAST's fixed-point Wind1VelX
    is the field's hub series (no time shift: periodic field), and the rotor average the DFSM
    is driven by follows the run's free rotor-averaged wind (RtVAvgxh + hub velocity)."""
    from dfsm_core.identify import free_rotor_wind
    from dfsm_core.hf.openfast import OpenFASTBackend, iea15_initial_conditions

    lc = LoadCase(**CASE)
    be = OpenFASTBackend(openfast_deck, executable=str(openfast_exe), time_limit_s=600,
                         deck_options={"initial_conditions": iea15_initial_conditions})
    with turbsim.use_store(field_store):
        res = be.run_case({"omega_pc": 0.2, "zeta_pc": 1.0, "Fl_Kp": -9.0, "ptfm_freq": 0.2}, lc, tmp_path)
        t, hub, rot = field_store.inputs(lc)
    marker = (tmp_path / res.meta["case_id"] / "dfsm_case.json").read_text()
    assert '"wind_mode": "turbsim"' in marker
    s = res.series
    w = np.interp(t, s.time, s["wind"])
    assert np.max(np.abs(w - hub)) < 1e-3, "Wind1VelX differs from the field's hub series"
    keep = t >= lc.transient
    free = np.interp(t, s.time, free_rotor_wind(s))[keep]
    r = rot[keep]
    assert np.corrcoef(r, free)[0, 1] > 0.85
    assert abs(r.mean() / free.mean() - 1) < 0.03  # rotor tilt and platform pitch: about 1-2 % lower
    assert abs(r.std() / free.std() - 1) < 0.2
