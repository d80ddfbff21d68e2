"""OpenFAST case decks (written from the real IEA-15 VolturnUS-S deck) and the OpenFAST runner.

The real OpenFAST (``../shared/bin``) runs here for a case that diverges (OpenFAST's own abort
message must reach the caller), and in ``tests/unit/test_turbsim.py``,
``tests/integration/test_openfast_worker.py`` and ``tests/e2e/test_hf_agent.py``; otherwise
``tests/fixtures/fake_openfast.py`` stands in for it, for what it serves better (fast checks of
the case deck as OpenFAST reads it, and fault paths: crashes, garbage output, hangs). It is
copied as ``openfast`` into a folder put first on PATH; it reads the case deck the way
OpenFAST needs it (TMax, DT, the uniform wind file, the SeaState WaveMod 5 elevation file, the
ROSCO library and DISCON named by ServoDyn) and writes an OpenFAST text output from the
reference plant with the compiled ROSCO (or a simple algebraic response).
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from dfsm_core.control.discon import read_discon
from dfsm_core.control.rosco import default_library_path
from dfsm_core.control.tuning import tuned_discon
from dfsm_core.loadcases import LoadCase
from dfsm_core.hf.base import case_content_key
from dfsm_core.hf.registry import get_backend
from dfsm_core.hf.openfast_runner import (
    CASE_MARKER,
    DeckError,
    OpenFASTError,
    OpenFASTTimeout,
    deck_fingerprint,
    run_openfast,
    template_discon,
    write_case_deck,
)

pytestmark = pytest.mark.shared_data

FAKE = Path(__file__).resolve().parents[1] / "fixtures" / "fake_openfast.py"
X_C = {"omega_pc": 0.25, "zeta_pc": 0.8, "Fl_Kp": -10.0, "ptfm_freq": 0.25}
TUNED = {"PC_GS_angles", "PC_GS_KP", "PC_GS_KI", "Fl_Kp", "F_FlCornerFreq"}


@pytest.fixture(scope="module")
def deck_fst(shared_data: Path) -> Path:
    p = shared_data / "openfast-deck" / "IEA-15-240-RWT-UMaineSemi" / "IEA-15-240-RWT-UMaineSemi.fst"
    if not p.is_file():
        pytest.skip(f"OpenFAST deck not found at {p}")
    return p


@pytest.fixture(scope="module")
def tuned(deck_fst):
    return tuned_discon(template_discon(deck_fst), X_C)


@pytest.fixture(scope="module")
def fake_bin(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("fakebin")
    exe = d / "openfast"
    shutil.copyfile(FAKE, exe)
    exe.chmod(0o755)
    return d


@pytest.fixture
def fake_openfast(fake_bin, monkeypatch):
    """The stand-in first on PATH (reference model, no failure) for this test."""
    monkeypatch.setenv("PATH", f"{fake_bin}{os.pathsep}{os.environ.get('PATH', '')}")
    monkeypatch.delenv("DFSM_OPENFAST", raising=False)
    monkeypatch.setenv("FAKE_OPENFAST_MODE", "ok")
    monkeypatch.setenv("FAKE_OPENFAST_MODEL", "reference")
    return monkeypatch


LC = LoadCase(14.0, 14001, duration=20.0, transient=5.0)


def _label(line: str) -> str:
    s = line.strip()
    tok = s[: s.find('"', 1) + 1] if s.startswith('"') else s.split()[0]
    return s[len(tok):].split()[0]


def _differing_labels(template: Path, written: Path) -> set[str]:
    a = template.read_bytes().splitlines(keepends=True)
    b = written.read_bytes().splitlines(keepends=True)
    assert len(a) == len(b), f"{written.name}: {len(b)} lines, template {len(a)}"
    return {_label(y.decode(errors="replace")) for x, y in zip(a, b) if x != y}


def _sha_tree(d: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(d.rglob("*")):
        if p.is_file():
            h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------- decks
def test_case_deck_differs_from_the_template_only_on_the_intended_lines(tmp_path, deck_fst, tuned):
    before = _sha_tree(deck_fst.parents[1])
    case = write_case_deck(deck_fst, tmp_path / "case", tuned, LC)
    expected = {
        "fst": {"TMax", "InflowFile", "ServoFile", "SeaStFile"},
        "servodyn": {"DLL_FileName", "DLL_InFile"},
        "inflowwind": {"WindType", "Filename_Uni"},  # RefHt_Uni is already the hub height, 150 m
        "seastate": {"WaveMod", "WaveTMax", "WaveDT", "WvKinFile"},
    }
    for role, names in expected.items():
        assert set(case.changes[role]) == names, role
        assert _differing_labels(case.templates[role], case.files[role]) == names, role
        assert not case.files[role].is_symlink()
    # the controller file differs exactly on the tuned parameters' lines
    tmpl = read_discon(case.templates["discon"])
    written = read_discon(case.files["discon"])
    diff = set(tmpl.differing_parameters(written))
    assert diff and diff <= TUNED
    assert set(case.changes["discon"]) == diff
    lines_a, lines_b = tmpl.lines, written.lines
    changed = {i for i, (x, y) in enumerate(zip(lines_a, lines_b)) if x != y}
    assert changed == {written.line_of(n) for n in diff}
    # the rest of the deck is linked, the template untouched
    fst_dir = case.fst.parent
    assert (fst_dir / "HydroData").is_symlink()
    assert (tmp_path / "case" / "IEA-15-240-RWT" / "IEA-15-240-RWT_ElastoDyn_blade.dat").is_symlink()
    assert json.loads((tmp_path / "case" / CASE_MARKER).read_text())["status"] == "written"
    assert _sha_tree(deck_fst.parents[1]) == before


def test_written_deck_parses_with_openfast_io_and_carries_the_load_case(tmp_path, deck_fst, tuned):
    from openfast_io.FAST_reader import InputReader_OpenFAST

    case = write_case_deck(deck_fst, tmp_path / "case", tuned, LC, validate=False)
    reader = InputReader_OpenFAST()
    reader.FAST_InputFile = case.fst.name
    reader.FAST_directory = str(case.fst.parent)
    with contextlib.redirect_stdout(io.StringIO()):
        reader.execute()
    vt = reader.fst_vt
    assert vt["Fst"]["TMax"] == LC.duration
    assert vt["InflowWind"]["WindType"] == 2 and Path(vt["InflowWind"]["FileName_Uni"]).is_file()
    assert vt["SeaState"]["WaveMod"] == 5 and vt["SeaState"]["WaveDT"] == LC.dt
    assert vt["SeaState"]["WaveTMax"] == LC.duration
    assert vt["ServoDyn"]["DLL_FileName"] == str(default_library_path().resolve())
    assert Path(vt["ServoDyn"]["DLL_InFile"]).is_file()
    assert vt["ElastoDyn"]["NumBl"] == 3 and vt["HydroDyn"]  # the linked module files read too
    d = read_discon(case.files["discon"])
    assert d.perf_file_path.is_file()
    np.testing.assert_allclose(d["F_FlCornerFreq"][0], X_C["ptfm_freq"])

    t, w, eta = LC.generate()
    uni = np.loadtxt(case.files["wind"], comments="!")
    assert uni.shape == (t.size, 8)
    np.testing.assert_allclose(uni[:, 0], t, atol=1e-9)
    np.testing.assert_allclose(uni[:, 1], w, rtol=1e-8)
    assert np.all(uni[:, 2:] == 0.0)
    elev_lines = case.files["wave"].read_text().splitlines()
    head = [ln for ln in elev_lines if not ln.strip()[0].isdigit() and not ln.strip()[0] == "-"]
    assert len(head) == 4  # header lines: none starts with a number (SeaState skips them)
    elev = np.loadtxt(elev_lines[len(head):])
    assert elev.shape == (t.size, 2)
    np.testing.assert_allclose(np.diff(elev[:, 0]), LC.dt, atol=1e-9)
    assert elev[0, 0] == 0.0 and elev[-1, 0] == pytest.approx(vt["SeaState"]["WaveTMax"])
    np.testing.assert_allclose(elev[:, 1], eta, rtol=1e-7, atol=1e-9)


def test_copied_deck_is_self_contained_with_spectral_waves_and_initial_conditions(tmp_path, deck_fst, tuned):
    ic = {"BlPitch(1)": 9.8, "BlPitch(2)": 9.8, "BlPitch(3)": 9.8, "RotSpeed": 7.56, "PtfmSurge": 15.4,
          "PtfmPitch": 2.5}
    case = write_case_deck(deck_fst, tmp_path / "case", tuned, LC, wave_mode="spectrum", link=False,
                           initial_conditions=ic, root_name="mycase")
    assert not [p for p in (tmp_path / "case").rglob("*") if p.is_symlink()]
    assert case.fst.name == "mycase.fst"
    # the template is already WaveMod 2 (JONSWAP): its line stays; WaveTMax 850 s >= TMax stays
    assert set(case.changes["seastate"]) == {"WaveHs", "WaveTp", "WavePkShp", "WaveSeed(1)"}
    assert case.changes["seastate"]["WavePkShp"] == ["DEFAULT", "3.3"]
    assert _differing_labels(case.templates["seastate"], case.files["seastate"]) == set(case.changes["seastate"])
    assert set(case.changes["elastodyn"]) == {"BlPitch(1)", "BlPitch(2)", "BlPitch(3)", "RotSpeed", "PtfmSurge",
                                              "PtfmPitch"}
    assert set(case.changes["fst"]) == {"TMax", "InflowFile", "ServoFile", "SeaStFile", "EDFile"}
    assert "wave" not in case.files


def test_a_module_file_moved_next_to_the_fst_keeps_its_file_names_resolving(tmp_path, deck_fst, tuned):
    # a copy of the deck whose InflowWind file (in ../IEA-15-240-RWT/) names a file beside it
    src = tmp_path / "deck"
    shutil.copytree(deck_fst.parents[1], src)
    for p in src.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    ifw = src / "IEA-15-240-RWT" / "IEA-15-240-RWT_InflowFile.dat"
    (ifw.parent / "turb.bts").write_bytes(b"not used with WindType 2")
    ifw.write_text(ifw.read_text().replace('"none"                 FileName_BTS', '"turb.bts"             FileName_BTS'))
    case = write_case_deck(src / deck_fst.parent.name / deck_fst.name, tmp_path / "case", tuned, LC)
    assert case.changes["inflowwind"]["FileName_BTS"] == ["turb.bts", "../IEA-15-240-RWT/turb.bts"]
    assert _differing_labels(ifw, case.files["inflowwind"]) == {"WindType", "Filename_Uni", "FileName_BTS"}
    assert (case.fst.parent / "../IEA-15-240-RWT/turb.bts").is_file()


def test_bad_requests_are_refused_with_the_reason(tmp_path, deck_fst, tuned):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    with pytest.raises(DeckError, match="not empty"):
        write_case_deck(deck_fst, tmp_path / "busy", tuned, LC)
    with pytest.raises(DeckError, match="wind_mode"):
        write_case_deck(deck_fst, tmp_path / "a", tuned, LC, wind_mode="gusty")
    with pytest.raises(DeckError, match="tmax"):
        write_case_deck(deck_fst, tmp_path / "b", tuned, LC, tmax=LC.duration + 10.0)
    with pytest.raises(DeckError, match="turbsim_file"):
        write_case_deck(deck_fst, tmp_path / "c", tuned, LC, wind_mode="turbsim")
    with pytest.raises(DeckError, match="rosco_lib"):
        write_case_deck(deck_fst, tmp_path / "d", tuned, LC, rosco_lib=tmp_path / "nolib.so")


# ----------------------------------------------------------------------------- running
def test_run_openfast_reads_the_output_and_keeps_only_it(tmp_path, deck_fst, tuned, fake_openfast):
    case = write_case_deck(deck_fst, tmp_path / "case", tuned, LC)
    res = run_openfast(case.fst, time_limit_s=120)
    out = Path(res.artifacts["output"])
    assert sorted(p.name for p in (tmp_path / "case").iterdir()) == sorted(
        [out.name, f"{case.root_name}.log", CASE_MARKER])
    assert json.loads((tmp_path / "case" / CASE_MARKER).read_text())["status"] == "done"
    ts = res.series
    assert ts.time[0] == 0.0 and ts.time[-1] == pytest.approx(LC.duration)
    assert {"wind", "wave", "gen_speed", "pitch", "ptfm_pitch", "twr_bs_my"} <= set(ts.data)
    assert res.load_case == LC and res.backend == "openfast"
    # OpenFAST (the stand-in) saw the load case's wind and waves through the deck
    t, w, eta = LC.generate()
    np.testing.assert_allclose(ts["wind"], np.interp(ts.time, t, w), rtol=1e-6)
    np.testing.assert_allclose(ts["wave"], np.interp(ts.time, t, eta), atol=1e-6)
    assert 0.7 < ts["gen_speed"][-1] < 0.9  # rated 0.79 rad/s above rated wind, under ROSCO
    assert deck_fst.is_file() and not (deck_fst.parent / f"{case.root_name}.fst").exists()


def test_timeout_kills_openfast_and_keeps_the_case(tmp_path, deck_fst, tuned, fake_openfast):
    fake_openfast.setenv("FAKE_OPENFAST_MODE", "hang")
    case = write_case_deck(deck_fst, tmp_path / "case", tuned, LC, validate=False)
    with pytest.raises(OpenFASTTimeout, match="did not finish within 1 s") as exc:
        run_openfast(case.fst, time_limit_s=1.0)
    assert "Running OpenFAST (fake)" in exc.value.log_tail
    assert case.fst.is_file() and case.files["wind"].is_file()
    assert json.loads((tmp_path / "case" / CASE_MARKER).read_text())["status"] == "failed"


@pytest.mark.parametrize("mode, message", [
    ("fail", r"exited with status 1(.|\n)*Aborting OpenFAST"),
    ("no_output", "wrote no output file"),
    ("nan", r"cannot be read(.|\n)*non-finite"),
    ("truncated", r"ends at t = 9.975 s, before TMax = 20 s"),
])
def test_failures_raise_with_the_log_tail_and_keep_the_files(tmp_path, deck_fst, tuned, fake_openfast, mode, message):
    fake_openfast.setenv("FAKE_OPENFAST_MODE", mode)
    fake_openfast.setenv("FAKE_OPENFAST_MODEL", "simple")
    case = write_case_deck(deck_fst, tmp_path / "case", tuned, LC, validate=False)
    with pytest.raises(OpenFASTError, match=message) as exc:
        run_openfast(case.fst, time_limit_s=60)
    assert str(case.fst) in str(exc.value) and "last lines of" in str(exc.value)
    assert case.fst.is_file() and case.files["discon"].is_file()


def test_the_stand_in_checks_the_wave_file_like_seastate(tmp_path, deck_fst, tuned, fake_openfast):
    case = write_case_deck(deck_fst, tmp_path / "case", tuned, LC, validate=False)
    ss = case.files["seastate"]
    ss.write_text(ss.read_text().replace("0.05  WaveDT", "0.1   WaveDT"))
    with pytest.raises(OpenFASTError, match="do not match"):
        run_openfast(case.fst, time_limit_s=60)


def test_missing_executable_is_a_clear_error(tmp_path, deck_fst, tuned, monkeypatch):
    case = write_case_deck(deck_fst, tmp_path / "case", tuned, LC, validate=False)
    with pytest.raises(OpenFASTError, match="not found"):
        run_openfast(case.fst, executable=tmp_path / "bin" / "openfast")
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("DFSM_OPENFAST", raising=False)
    with pytest.raises(OpenFASTError, match="not found on PATH"):
        run_openfast(case.fst)


def test_openfast_backend_runs_a_design_point(tmp_path, deck_fst, fake_openfast):
    fake_openfast.setenv("FAKE_OPENFAST_MODEL", "simple")
    backend = get_backend("openfast", template_fst=deck_fst, time_limit_s=60)
    assert backend.version.startswith("openfast-5.0.0-fake+deck-")
    assert backend.version.endswith(deck_fingerprint(deck_fst)[:12])
    res = backend.run_case(X_C, LC, tmp_path)
    assert res.content_key == case_content_key(X_C, LC, "openfast", backend.version)
    assert Path(res.artifacts["output"]).parent == tmp_path / res.meta["case_id"]
    assert res.series["wind"].mean() == pytest.approx(LC.mean_wind, rel=0.05)
    again = backend.run_case(X_C, LC, tmp_path)  # a retry of the same case starts afresh
    np.testing.assert_array_equal(again.series["surge"], res.series["surge"])
    with pytest.raises(ValueError, match="plant parameter"):
        backend.run_case({**X_C, "column_spacing": 55.0}, LC, tmp_path)


def test_a_diverging_real_openfast_case_fails_with_openfast_s_own_message(tmp_path, openfast_deck, openfast_exe):
    """The rotor starts at 60 rpm (8 x rated): the blade tips pass Mach 1 and OpenFAST aborts in
    its time integration; the backend raises with OpenFAST's words and keeps the case files."""
    backend = get_backend("openfast", template_fst=openfast_deck, executable=str(openfast_exe), time_limit_s=300,
                          deck_options={"initial_conditions": {"RotSpeed": 60.0}})
    with pytest.raises(OpenFASTError) as exc:
        backend.run_case(X_C, LC, tmp_path)
    msg = str(exc.value)
    assert "exited with status" in msg and "case files kept" in msg, msg
    assert "Mach number exceeds 1.0" in msg, msg
    assert "OpenFAST encountered an error at simulation time" in msg and "Aborting OpenFAST" in msg, msg
    assert exc.value.fst and Path(exc.value.fst).is_file()
