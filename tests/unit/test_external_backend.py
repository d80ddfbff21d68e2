"""The recorded-data HF backend (request bundles, uploads), the reference backend, the registry.

Uploads are checked with real OpenFAST outputs (``openfast_dir``: IEA-15 VolturnUS-S runs,
400 s) renamed to the names the request expects, and with broken copies of them.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from dfsm_core.control.discon import DisconFile, read_discon
from dfsm_core.control.rosco import default_library_path
from dfsm_core.io import read_run, write_openfast_text
from dfsm_core.loadcases import LoadCase
from dfsm_core.hf.external import (
    DEFAULT_SIGNALS,
    MANIFEST_FORMAT,
    UploadError,
    accept_upload,
    expected_files,
    make_request_bundle,
    read_manifest,
)
from dfsm_core.hf.base import AsyncHFBackend, HFBackend, HFBackendError, case_content_key, split_design
from dfsm_core.hf.registry import available_backends, get_backend

pytestmark = pytest.mark.shared_data

FAKE = Path(__file__).resolve().parents[1] / "fixtures" / "fake_openfast.py"
X_C = {"omega_pc": 0.25, "zeta_pc": 0.8, "Fl_Kp": -10.0, "ptfm_freq": 0.25}
# the real runs: 400 s, wind seeds 12001 / 14001 (wave seeds 512001 / 514001)
LC12 = LoadCase(12.0, 12001, duration=400.0, transient=100.0)
LC14 = LoadCase(14.0, 14001, duration=400.0, transient=100.0)


@pytest.fixture(scope="module")
def discon_path(openfast_dir: Path) -> Path:
    return openfast_dir / "DISCON.IN"


@pytest.fixture(scope="module")
def real_request(tmp_path_factory, discon_path):
    out = tmp_path_factory.mktemp("request")
    path = make_request_bundle(X_C, [LC12, LC14], out_dir=out, discon_template=discon_path,
                               backend_version="openfast-5.0.0")
    return path, read_manifest(path)


def _case(manifest, lc: LoadCase) -> dict:
    return next(c for c in manifest["cases"] if c["load_case_key"] == lc.key())


def _upload_name(manifest, lc: LoadCase, ext: str = ".outb") -> str:
    return f"{_case(manifest, lc)['case_id']}{ext}"


# ----------------------------------------------------------------------------- bundles
def test_bundle_holds_the_manifest_controller_and_inputs(real_request, discon_path):
    path, m = real_request
    assert m["format"] == MANIFEST_FORMAT and m["backend"] == {"name": "external", "version": "openfast-5.0.0"}
    assert m["design"] == {"controller": X_C, "plant": {}}
    assert [s["name"] for s in m["signals"]] == list(DEFAULT_SIGNALS)
    assert {s["openfast"][0] for s in m["signals"]} >= {"Wind1VelX", "GenTq", "BldPitch1", "Wave1Elev", "GenSpeed"}
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
        for lc in (LC12, LC14):
            c = _case(m, lc)
            assert c["content_key"] == case_content_key(X_C, lc, "external", "openfast-5.0.0")
            assert c["load_case"] == lc.to_dict() and c["duration"] == 400.0
            assert c["expected_files"] == [f"{c['case_id']}.outb", f"{c['case_id']}.out"]
            assert c["case_id"].startswith(f"U{lc.mean_wind:g}_W{lc.seed}_")  # never a reference run's name
            assert set(c["inputs"].values()) <= names
            t, w, _ = lc.generate()
            uni = np.loadtxt(io.StringIO(zf.read(c["inputs"]["wind"]).decode()), comments="!")
            np.testing.assert_allclose(uni[:, 1], w, rtol=1e-8)
        assert {"manifest.json", "README.txt", "DISCON.IN", "Cp_Ct_Cq.IEA15MW.txt"} <= names
        discon = DisconFile.from_text(zf.read("DISCON.IN").decode())
        readme = zf.read("README.txt").decode()
    assert discon["PerfFileName"] == "Cp_Ct_Cq.IEA15MW.txt"
    assert np.isclose(discon["F_FlCornerFreq"][0], 0.25) and np.isclose(discon["Fl_Kp"][0], -10.0)
    assert set(read_discon(discon_path).differing_parameters(discon)) <= {
        "PC_GS_angles", "PC_GS_KP", "PC_GS_KI", "Fl_Kp", "F_FlCornerFreq", "PerfFileName"}
    assert _upload_name(m, LC14) in readme
    assert expected_files(path)[_upload_name(m, LC12)] == _case(m, LC12)["content_key"]
    # the same request gets the same id
    again = make_request_bundle(X_C, [LC12, LC14], out_dir=path.parent / "again", discon_template=discon_path,
                                backend_version="openfast-5.0.0")
    assert read_manifest(again)["request_id"] == m["request_id"]


def test_bundle_with_a_deck_runs_where_it_is_unpacked(tmp_path, shared_data, monkeypatch):
    deck = shared_data / "openfast-deck" / "IEA-15-240-RWT-UMaineSemi" / "IEA-15-240-RWT-UMaineSemi.fst"
    if not deck.is_file():
        pytest.skip(f"OpenFAST deck not found at {deck}")
    lcs = [LoadCase(12.0, 1, duration=20.0, transient=5.0), LoadCase(16.0, 2, duration=20.0, transient=5.0)]
    path = make_request_bundle(X_C, lcs, deck, out_dir=tmp_path, signals=["wind", "gen_speed", "surge", "wave"])
    m = read_manifest(path)
    assert m["deck"]["included"] and m["deck"]["dll_filename"] == "libdiscon.so"
    assert m["backend"]["version"].startswith("recorded+deck-")
    unpacked = tmp_path / "hpc"
    with zipfile.ZipFile(path) as zf:
        assert all(not (zi.external_attr >> 16) & 0o020000 for zi in zf.infolist())  # no symlinks
        zf.extractall(unpacked)
    fst_dir = unpacked / m["deck"]["fst_dir"]
    assert (unpacked / "deck" / "IEA-15-240-RWT" / "IEA-15-240-RWT_ElastoDyn_blade.dat").is_file()
    from openfast_io.FAST_reader import InputReader_OpenFAST

    for c in m["cases"]:
        fst = unpacked / c["deck"]
        assert fst.parent == fst_dir and fst.name == f"{c['case_id']}.fst"
        reader = InputReader_OpenFAST()
        reader.FAST_InputFile, reader.FAST_directory = fst.name, str(fst.parent)
        with contextlib.redirect_stdout(io.StringIO()):
            reader.execute()
        assert reader.fst_vt["Fst"]["TMax"] == 20.0 and reader.fst_vt["SeaState"]["WaveMod"] == 5
        assert set(c["changes"]["servodyn"]) == {"DLL_InFile"}  # DLL_FileName: the template's placeholder
        assert read_discon(fst_dir / f"{c['case_id']}_DISCON.IN").perf_file_path.is_file()
    # the HPC side: put ROSCO where the README says, run each case deck, upload what OpenFAST wrote
    os.symlink(default_library_path(), fst_dir / "libdiscon.so")
    env = dict(os.environ, FAKE_OPENFAST_MODEL="simple", FAKE_OPENFAST_MODE="ok")
    files = {}
    for c in m["cases"]:
        proc = subprocess.run([sys.executable, str(FAKE), f"{c['case_id']}.fst"], cwd=fst_dir, env=env,
                              capture_output=True, text=True)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        files[c["expected_files"][1]] = fst_dir / c["expected_files"][1]
    results = accept_upload(path, files, require_all=True)
    assert set(results) == {c["content_key"] for c in m["cases"]}
    for c in m["cases"]:
        r = results[c["content_key"]]
        assert set(r.series.data) == {"wind", "gen_speed", "surge", "wave"}
        assert r.series.time[-1] == 20.0 and r.load_case.key() == c["load_case_key"]


def test_bundle_requests_are_validated(tmp_path, discon_path):
    with pytest.raises(ValueError, match="unknown signal 'blade_root_moment'"):
        make_request_bundle(X_C, [LC14], out_dir=tmp_path, discon_template=discon_path,
                            signals=["gen_speed", "blade_root_moment"])
    with pytest.raises(ValueError, match="give discon_template"):
        make_request_bundle(X_C, [LC14], out_dir=tmp_path)
    with pytest.raises(ValueError, match="listed twice"):
        make_request_bundle(X_C, [LC14, LC14], out_dir=tmp_path, discon_template=discon_path)
    with pytest.raises(ValueError, match="zeta_pc"):
        make_request_bundle({**X_C, "zeta_pc": 50.0}, [LC14], out_dir=tmp_path, discon_template=discon_path)
    assert not list(tmp_path.glob("*.zip"))


# ----------------------------------------------------------------------------- uploads
def test_real_openfast_outputs_are_accepted(tmp_path, real_request, openfast_dir):
    path, m = real_request
    files = {}
    for lc, src in ((LC12, "U12_S12001.outb"), (LC14, "U14_S14001.outb")):
        dst = tmp_path / _upload_name(m, lc)
        shutil.copyfile(openfast_dir / src, dst)
        files[dst.name] = dst
    # the recorded runs are not runs of the bundle's inputs (other TurbSim fields, other waves)
    with pytest.raises(UploadError) as exc:
        accept_upload(m, files, require_all=True)
    for lc in (LC12, LC14):
        assert f"{_upload_name(m, lc)} (case {_case(m, lc)['case_id']}): channel Wind1VelX does not match" in str(exc.value)
        assert f"{_upload_name(m, lc)} (case {_case(m, lc)['case_id']}): channel Wave1Elev does not match" in str(exc.value)
    # without the provenance check they are read whole
    results = accept_upload(m, files, require_all=True, provenance=False)
    assert set(results) == {c["content_key"] for c in m["cases"]}
    r14 = results[_case(m, LC14)["content_key"]]
    assert r14.backend == "external" and r14.version == "openfast-5.0.0" and r14.load_case == LC14
    assert set(r14.series.data) == set(DEFAULT_SIGNALS)
    assert r14.series.time[-1] == pytest.approx(400.0)
    np.testing.assert_array_equal(r14.series["gen_speed"], read_run(openfast_dir / "U14_S14001.outb")["gen_speed"])
    assert r14.analysis_series().time[0] == pytest.approx(100.0)
    assert r14.meta["upload_name"] == _upload_name(m, LC14)
    # a partial upload is fine unless every case is required
    one = accept_upload(path, {f"some/dir/{_upload_name(m, LC12)}": files[_upload_name(m, LC12)]}, provenance=False)
    assert list(one) == [_case(m, LC12)["content_key"]]
    with pytest.raises(UploadError, match="missing case"):
        accept_upload(path, {_upload_name(m, LC12): files[_upload_name(m, LC12)]}, require_all=True)


def test_bad_uploads_are_rejected_whole_with_every_reason(tmp_path, real_request, openfast_dir):
    _, m = real_request
    good = tmp_path / _upload_name(m, LC12)
    shutil.copyfile(openfast_dir / "U12_S12001.outb", good)
    data = (openfast_dir / "U14_S14001.outb").read_bytes()
    truncated = tmp_path / "t" / _upload_name(m, LC14)
    truncated.parent.mkdir()
    truncated.write_bytes(data[: len(data) * 6 // 10])
    with pytest.raises(UploadError) as exc:
        accept_upload(m, {good.name: good, truncated.name: truncated}, provenance=False)
    msg = str(exc.value)
    assert "nothing accepted" in msg and f"{truncated.name} (case" in msg and "truncated OpenFAST binary file" in msg
    assert good.name not in msg.split("rejected")[1]  # the good file is not blamed, but not accepted either

    wrong_name = tmp_path / "U14_S14001.outb"
    shutil.copyfile(openfast_dir / "U14_S14001.outb", wrong_name)
    with pytest.raises(UploadError, match=r"U14_S14001.outb: not a file name this request expects"):
        accept_upload(m, {good.name: good, wrong_name.name: wrong_name})

    swapped = tmp_path / "s" / _upload_name(m, LC14)
    swapped.parent.mkdir()
    shutil.copyfile(openfast_dir / "U12_S12001.outb", swapped)
    with pytest.raises(UploadError, match=r"Wind1VelX has mean 11.9 m/s; the case.s mean wind is 14 m/s"):
        accept_upload(m, {swapped.name: swapped})
    with pytest.raises(UploadError, match="already uploaded"):
        accept_upload(m, {good.name: good, good.with_suffix(".out").name: good})


def _short_out(path: Path, lc: LoadCase, drop: str | None = None, nan: bool = False) -> Path:
    t = np.arange(0.0, lc.duration + 1e-9, 0.025)
    chans = {"Wind1VelX": np.full_like(t, lc.mean_wind), "GenTq": np.full_like(t, 1.9e4),
             "BldPitch1": np.full_like(t, 8.0), "Wave1Elev": np.sin(t), "PtfmSurge": np.full_like(t, 15.0),
             "PtfmPitch": np.full_like(t, 2.0), "TTDspFA": np.full_like(t, 0.3), "GenSpeed": np.full_like(t, 7.56),
             "GenPwr": np.full_like(t, 1.5e4), "TwrBsMyt": np.full_like(t, 2e5), "NcIMUTAxs": np.cos(t),
             "NcIMURAys": np.cos(t)}
    if drop:
        chans.pop(drop)
    write_openfast_text(path, t, chans, {})
    if nan:
        lines = path.read_text().splitlines(keepends=True)
        cols = lines[-3].split("\t")
        cols[5] = "NaN"
        lines[-3] = "\t".join(cols)
        path.write_text("".join(lines))
    return path


def test_missing_channel_nan_and_short_runs_name_the_file_and_the_channel(tmp_path, discon_path):
    lc = LoadCase(12.0, 7, duration=20.0, transient=5.0)
    m = read_manifest(make_request_bundle(X_C, [lc], out_dir=tmp_path, discon_template=discon_path))
    name = m["cases"][0]["expected_files"][1]
    (tmp_path / "a").mkdir()
    ok = _short_out(tmp_path / "a" / name, lc)
    assert len(accept_upload(m, {name: ok}, provenance=False)) == 1  # constant channels: no provenance
    no_twr = _short_out(tmp_path / name, lc, drop="TwrBsMyt")
    with pytest.raises(UploadError, match=rf"{name} \(case .*twr_bs_my.*TwrBsMyt"):
        accept_upload(m, {name: no_twr})
    with_nan = _short_out(tmp_path / name, lc, nan=True)
    with pytest.raises(UploadError, match=rf"{name} \(case .*'PtfmSurge' \(signal 'surge'\).*non-finite"):
        accept_upload(m, {name: with_nan})
    short = _short_out(tmp_path / name, LoadCase(12.0, 7, duration=10.0, transient=5.0))
    with pytest.raises(UploadError, match=r"covers t = 0\.\.10 s; the case needs 5\.\.20 s"):
        accept_upload(m, {name: short})


# ----------------------------------------------------------------------------- interface
def test_registry_and_design_split(tmp_path, discon_path):
    assert set(available_backends()) >= {"reference", "openfast", "external"}
    with pytest.raises(ValueError, match="unknown HF backend 'ansys'"):
        get_backend("ansys")
    with pytest.raises(ValueError, match="unexpected keyword argument 'bogus'"):
        get_backend("external", bogus=1)
    assert split_design({**X_C, "column_spacing": 52.0}) == (X_C, {"column_spacing": 52.0})
    assert split_design({"controller": X_C, "plant": {"column_spacing": 52.0}}) == (X_C, {"column_spacing": 52.0})
    with pytest.raises(ValueError, match="unknown variable"):
        split_design({"controller": {"omega": 0.2}})

    ext = get_backend("external", discon_template=discon_path, version="openfast-5.0.0")
    assert isinstance(ext, AsyncHFBackend) and ext.asynchronous
    with pytest.raises(HFBackendError, match="asynchronous"):
        ext.run_case(X_C, LC14, tmp_path)
    lc = LoadCase(12.0, 7, duration=20.0, transient=5.0)
    req = ext.request_case(X_C, lc, tmp_path)
    assert req.path.is_file() and req.content_keys == [case_content_key(X_C, lc, "external", "openfast-5.0.0")]
    f = _short_out(tmp_path / f"{req.case_ids[0]}.out", lc)
    res = ext.accept_upload(req, {f.name: f}, provenance=False)  # a synthetic file
    assert res.content_key == req.content_keys[0] and res.summary()["n_t"] == res.series.n_t
    json.dumps(res.summary())


def test_reference_backend_is_a_labelled_stand_in(tmp_path, discon_path):
    backend = get_backend("reference", discon_template=discon_path)
    assert isinstance(backend, HFBackend) and not backend.asynchronous
    lc = LoadCase(14.0, 3, duration=30.0, transient=5.0)
    res = backend.run_case(X_C, lc, tmp_path)
    assert res.meta["stand_in"] is True and res.series.meta["stand_in"] is True
    assert res.content_key == case_content_key(X_C, lc, "reference", backend.version)
    ts = res.series
    assert ts.time[-1] == pytest.approx(30.0) and 0.7 < ts["gen_speed"][-1] < 0.9
    back = read_run(res.artifacts["output"])
    np.testing.assert_allclose(back["gen_speed"], ts["gen_speed"], rtol=1e-9)
    assert np.isclose(read_discon(res.artifacts["discon"])["F_FlCornerFreq"][0], 0.25)
    wider = backend.run_case({**X_C, "column_spacing": 56.0}, lc, tmp_path)
    assert wider.content_key != res.content_key
    assert not np.allclose(wider.series["ptfm_pitch"], ts["ptfm_pitch"])
    with pytest.raises(ValueError, match="unknown plant parameter"):
        backend.run_case({**X_C, "hull_colour": 1.0}, lc, tmp_path)


def test_uploads_must_show_the_bundle_inputs_of_their_case(tmp_path, real_request):
    """Provenance: a run made from the bundle's inputs passes; the same run under another case, or a
    run of the same mean wind but other wind or waves, is refused naming the file and the channel."""
    from dfsm_core.hf.external import PROVENANCE, check_inputs
    from tests.fixtures.stand_in_runs import stand_in_run

    _, m = real_request
    c12, c14 = _case(m, LC12), _case(m, LC14)
    run14 = stand_in_run(c14, m["design"]["controller"])
    ok = tmp_path / _upload_name(m, LC14, ".out")
    shutil.copyfile(run14, ok)
    res = accept_upload(m, {ok.name: ok})
    assert list(res) == [c14["content_key"]]
    ts = read_run(run14)
    assert check_inputs(ts, LC14, "x") == []
    # the same sea, another wind seed: the wind is refused, the waves pass
    other_seed = LoadCase(14.0, 14002, duration=400.0, transient=100.0, wave_seed=LC14.wave_seed)
    probs = check_inputs(ts, other_seed, "f.out")
    assert len(probs) == 1 and probs[0].startswith("f.out: channel Wind1VelX does not match")
    assert f"needs >= {PROVENANCE['wind_corr']}" in probs[0]
    # another sea: the waves are refused
    other_sea = LoadCase(14.0, 14001, duration=400.0, transient=100.0, wave_seed=1)
    probs = check_inputs(ts, other_sea, "f.out")
    assert len(probs) == 1 and probs[0].startswith("f.out: channel Wave1Elev does not match")
    # only RtVAvgxh: compared with the rotor-averaged wind, looser tolerance
    ts_rot = ts.with_signals({"wind_rotor": ts["wind"]}).select([k for k in ts.data if k != "wind"] + ["wind_rotor"])
    assert check_inputs(ts_rot, LC14, "x") == []
