"""The recorded-data (``external``) HF backend: request bundles out, OpenFAST outputs in.

A team that runs OpenFAST on its own cluster gets a *request bundle* (a ``.zip``) saying
what to simulate, and later uploads the OpenFAST output files; the study waits meanwhile.

Bundle (:func:`make_request_bundle`)::

    manifest.json        what to simulate and what to send back (see below)
    README.txt           the same for people
    DISCON.IN            the tuned controller of the design point (+ its rotor table)
    inputs/<case>_Wind.uni, inputs/<case>_Waves.Elev
                         the load cases' hub-height wind (InflowWind uniform wind file) and
                         wave elevation (SeaState WaveMod 5 file)   [without a template deck]
    deck/...             with a template deck: one self-contained copy of the deck and, per
                         case, the case deck written by
                         :func:`~dfsm_core.hf.openfast_runner.write_case_deck`
                         (``deck/<fst folder>/<case>.fst`` and its files, the wind and wave
                         inputs among them)

``manifest.json`` holds ``format`` (:data:`MANIFEST_FORMAT`), ``request_id``, the design
(``controller``, ``plant``), the backend name and version, the expected output channels
(``signals``: canonical name, OpenFAST channel names, unit), the upload rule, and per case
``case_id``, ``content_key`` (the evaluation's cache key), ``load_case_key``, ``load_case``
(its full description), ``run_name`` (``U<mean wind>_W<wind seed>``, e.g. ``U14_W14001``, or
``_F`` for a TurbSim full field; never the reference runs' ``U14_S14001``), ``expected_files`` (``<case_id>.outb`` or ``<case_id>.out``: the names
OpenFAST itself writes when it runs ``<case_id>.fst``) and where its deck and inputs are in
the bundle.

Upload (:func:`accept_upload`): every file must be named as a case expects, hold every
expected channel, be a complete, finite, readable OpenFAST output covering the case's
duration, have a mean ``Wind1VelX`` close to the case's mean wind, and show the bundle's
inputs of its case (wind and wave elevation correlated, same mean: :func:`check_inputs`). All
files are checked before anything is returned: one bad file rejects the whole upload, with
one message naming every bad file and why.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from .. import __version__, channels
from .._validation import DataError, DFSMError
from ..loadcases import LoadCase, LoadCaseSet
from ..io import read_run
from .base import (
    CaseResult,
    HFBackendError,
    HFRequestBundle,
    _load_discon,
    _package_version,
    _tuned,
    case_content_key,
    case_name,
    split_design,
    wind_letter,
)
from .openfast_runner import (
    _abs,
    _InputFile,
    _mirror,
    _scan_deck,
    _write_case_files,
    deck_fingerprint,
    template_discon,
    validate_case_deck,
    write_uniform_wind,
    write_wave_elevation,
)

__all__ = [
    "MANIFEST_FORMAT",
    "DEFAULT_SIGNALS",
    "UploadError",
    "effective_version",
    "make_request_bundle",
    "read_manifest",
    "expected_files",
    "accept_upload",
    "run_name",
    "ExternalBackend",
]

#: Format tag of ``manifest.json``.
MANIFEST_FORMAT = "dfsm-hf-request/1"

#: Canonical signals every upload must hold by default: the DFSM's inputs and outputs.
DEFAULT_SIGNALS: tuple[str, ...] = tuple(dict.fromkeys(channels.DEFAULT_INPUTS + channels.DEFAULT_OUTPUTS))

_OUTPUT_EXTS = (".outb", ".out")


class UploadError(DFSMError):
    """An upload is rejected; the message names every bad file and the reason (nothing accepted)."""


def effective_version(version: str, template_fst: str | os.PathLike | None = None) -> str:
    """Backend version of external results: ``version`` plus ``+deck-<fingerprint>`` with a deck."""
    if not isinstance(version, str) or not version:
        raise DFSMError(f"backend version must be a non-empty string; got {version!r}")
    if template_fst is None:
        return version
    return f"{version}+deck-{deck_fingerprint(template_fst)[:12]}"


def _as_cases(load_cases) -> list[LoadCase]:
    if isinstance(load_cases, LoadCase):
        cases = [load_cases]
    elif isinstance(load_cases, LoadCaseSet):
        cases = list(load_cases.cases)
    else:
        try:
            cases = list(load_cases)
        except TypeError:
            raise DFSMError(f"load_cases must be LoadCase objects; got {type(load_cases).__name__}") from None
    if not cases:
        raise DFSMError("load_cases: at least one load case is needed")
    for i, c in enumerate(cases):
        if not isinstance(c, LoadCase):
            raise DFSMError(f"load_cases[{i}] must be a LoadCase; got {type(c).__name__}")
    keys = [c.key() for c in cases]
    if len(set(keys)) != len(keys):
        raise DFSMError("load_cases: the same load case is listed twice")
    return cases


def run_name(load_case: LoadCase) -> str:
    """``U<mean wind>_W<wind seed>`` (uniform wind) or ``U<mean wind>_F<wind seed>`` (TurbSim
    full field): the run a load case is. Never ``U14_S14001``, the names of the reference
    OpenFAST runs (TurbSim runs of another input file: a bundle's case is not one of them)."""
    wind = f"{load_case.mean_wind:g}".replace(".", "p")
    return f"U{wind}_{wind_letter(load_case)}{load_case.seed}"


#: Provenance tolerances of :func:`check_inputs`: the uploaded run's wind and waves against
#: the bundle's inputs of its case, over the analysed part (after the transient).
PROVENANCE = {
    "wind_corr": 0.95,        # Wind1VelX (fixed point at hub height) vs the case's hub series
    "wind_mean_rel": 0.02,    # |mean difference| / mean wind
    "rotor_corr": 0.7,        # RtVAvgxh (relative to the moving rotor) vs the free rotor average
    "rotor_mean_rel": 0.05,
    "wave_corr": 0.9,         # Wave1Elev (with SeaState's second-order terms) vs the elevation given
    "wave_mean_std": 0.2,     # |mean difference| / std of the given elevation
}


def check_inputs(ts, load_case: LoadCase, name: str) -> list[str]:
    """Does the run ``ts`` show the bundle's inputs of ``load_case``? Problems (empty: yes).

    The wind: ``Wind1VelX`` (canonical ``wind``) against the case's hub-height series, or,
    without it, ``RtVAvgxh`` (``wind_rotor``) against the wind the rotor sees (uniform wind:
    the hub series; TurbSim: the field's rotor average; RtVAvgxh is relative to the moving
    rotor, hence the looser tolerance); the
    waves: ``Wave1Elev`` (``wave``) against the case's elevation. Each must correlate and
    have the same mean within :data:`PROVENANCE` over ``transient..duration``; a file made
    for another case, seed or sea (or not from these inputs at all) fails.
    """
    t, wind, wave = load_case.generate()
    keep = t >= load_case.transient
    tk = t[keep]
    if tk.size < 10 or ts.time[0] > tk[0] + 1e-6 or ts.time[-1] < tk[-1] - 1e-6:
        return []  # coverage is checked (and reported) elsewhere
    out = []

    def corr(a, b) -> float:
        if np.std(a) == 0 or np.std(b) == 0:
            return 0.0
        return float(np.corrcoef(a, b)[0, 1])

    tol = PROVENANCE
    if "wind" in ts:
        got = np.interp(tk, ts.time, ts["wind"])
        ref = wind[keep]
        c, dm = corr(got, ref), abs(got.mean() - ref.mean()) / ref.mean()
        if c < tol["wind_corr"] or dm > tol["wind_mean_rel"]:
            out.append(f"{name}: channel Wind1VelX does not match the bundle's wind of this case (correlation "
                       f"{c:.3f}, needs >= {tol['wind_corr']}; mean {got.mean():.3f} vs {ref.mean():.3f} m/s, needs "
                       f"within {100 * tol['wind_mean_rel']:g} %): a run of other inputs?")
    elif "wind_rotor" in ts:
        got = np.interp(tk, ts.time, ts["wind_rotor"])
        rot = load_case.rotor_wind()  # uniform wind: the whole rotor sees the hub series
        ref = (rot if rot is not None else wind)[keep]
        c, dm = corr(got, ref), abs(got.mean() - ref.mean()) / ref.mean()
        if c < tol["rotor_corr"] or dm > tol["rotor_mean_rel"]:
            out.append(f"{name}: channel RtVAvgxh does not match the bundle's wind of this case (correlation "
                       f"{c:.3f}, needs >= {tol['rotor_corr']}; mean {got.mean():.3f} vs {ref.mean():.3f} m/s, needs "
                       f"within {100 * tol['rotor_mean_rel']:g} %): a run of other inputs?")
    if "wave" in ts:
        got = np.interp(tk, ts.time, ts["wave"])
        ref = wave[keep]
        c = corr(got, ref)
        dm = abs(got.mean() - ref.mean()) / max(ref.std(), 1e-9)
        if c < tol["wave_corr"] or dm > tol["wave_mean_std"]:
            out.append(f"{name}: channel Wave1Elev does not match the bundle's wave elevation of this case "
                       f"(correlation {c:.3f}, needs >= {tol['wave_corr']}; mean difference {dm:.2f} std, needs "
                       f"<= {tol['wave_mean_std']}): a run of other waves (WaveMod 5 with the bundle's .Elev)?")
    return out


def _signal_entries(signals: Iterable[str] | None) -> list[dict]:
    names = list(DEFAULT_SIGNALS if signals is None else signals)
    if not names:
        raise DFSMError("signals: at least one output signal must be requested")
    out = []
    for n in dict.fromkeys(names):
        sig = channels.signal(n)  # ValueError naming an unknown signal
        if not sig.openfast:
            raise DFSMError(f"signal {n!r} has no OpenFAST channel; it cannot be requested from OpenFAST outputs")
        out.append({"name": sig.name, "openfast": list(sig.openfast), "unit": sig.openfast_unit,
                    "description": sig.description})
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


_README = """HF request {request_id}  ({n} case(s))

Simulate every case below with OpenFAST and upload the output files, one per case, named
<case_id>.outb (or <case_id>.out); each must contain the channels
    {channels}
and cover the case's whole duration (t = 0 .. duration).

{deck_text}
Cases:
{cases}

manifest.json holds the same information for programs.
"""

_DECK_TEXT = """The folder deck/ is a complete OpenFAST deck with one case deck per case:
    deck/{fst_dir}/<case_id>.fst
Before running, point ServoDyn's DLL_FileName (in <case_id>_ServoDyn.dat, now {dll!r}) at your
ROSCO library (ROSCO {rosco}), or put that library at deck/{fst_dir}/{dll}. Run
    cd deck/{fst_dir} && openfast <case_id>.fst
OpenFAST then writes <case_id>.outb (or .out): the names to upload.
"""

_NO_DECK_TEXT = """No deck is included: run your own deck with the controller DISCON.IN and, per case, the
uniform wind file inputs/<case_id>_Wind.uni (InflowWind WindType 2, hub-height series) and the
wave elevation inputs/<case_id>_Waves.Elev (SeaState WaveMod 5: WvKinFile = <case_id>_Waves,
WaveDT = the case's dt, WaveTMax = its duration), with TMax = the case's duration.
"""


def make_request_bundle(design: Mapping[str, Any] | None, load_cases, template_deck: str | os.PathLike | None = None,
                        *, out_dir: str | os.PathLike | None = None, signals: Iterable[str] | None = None,
                        discon_template=None, backend_version: str = "recorded",
                        content_keys: Iterable[str] | None = None, wind_mode: str = "uniform",
                        wave_mode: str = "elevation", rosco_lib: str | os.PathLike | bool = False,
                        request_id: str | None = None, validate: bool = True,
                        vertical_shear: float = 0.0) -> Path:
    """Write a request bundle (``.zip``) for the HF simulations of one design point.

    Parameters
    ----------
    design : mapping or None
        Controller design point and plant parameters (see
        :func:`~dfsm_core.hf.base.split_design`).
    load_cases : LoadCase, LoadCaseSet or iterable of LoadCase
        The cases to simulate.
    template_deck : str or path-like, optional
        OpenFAST deck (``.fst``): the bundle then holds a copy of it and one case deck per
        load case (see :func:`~dfsm_core.hf.openfast_runner.write_case_deck`).
    out_dir : str or path-like, optional
        Folder of the bundle (default: the current folder).
    signals : iterable of str, optional
        Canonical signals each upload must contain (default :data:`DEFAULT_SIGNALS`).
    discon_template : str, path-like or DisconFile, optional
        Controller file the design point is applied to (default: the deck's ``DLL_InFile``;
        required without a deck).
    backend_version : str
        Version label of the results to come (:func:`effective_version` appends the deck
        fingerprint); part of each case's content key.
    content_keys : iterable of str, optional
        The caller's own content key per case (default
        :func:`~dfsm_core.hf.base.case_content_key` with backend ``"external"``).
    wind_mode, wave_mode : str
        Passed to ``write_case_deck`` (with a deck).
    rosco_lib : str, path-like or False
        ``DLL_FileName`` for the case decks; False (default) keeps the template's value
        (the README tells where to put the library).
    request_id : str, optional
        Identifier (default: a hash of the request's content, so the same request gets the
        same id).
    validate : bool
        Parse every case deck with openfast-io.
    vertical_shear : float
        Power-law shear exponent of the uniform wind files.

    Returns
    -------
    Path
        The bundle ``<out_dir>/hf_request_<request_id>.zip``.

    Raises
    ------
    DFSMError
        Bad design, load cases, signals, content keys, or no controller template.
    DeckError
        The template deck cannot be rewritten.
    """
    cases = _as_cases(load_cases)
    ctrl, plant = split_design(design)
    sig_entries = _signal_entries(signals)
    version = effective_version(backend_version, template_deck)
    if content_keys is None:
        keys = [case_content_key(design, c, "external", version) for c in cases]
    else:
        keys = [str(k) for k in content_keys]
        if len(keys) != len(cases) or len(set(keys)) != len(keys) or not all(keys):
            raise DFSMError(f"content_keys: need {len(cases)} distinct non-empty keys (one per load case)")
    base = _load_discon(discon_template)
    if base is None:
        if template_deck is None:
            raise DFSMError("make_request_bundle: give discon_template (no template deck to take the controller from)")
        base = template_discon(template_deck)
    discon = _tuned(base, ctrl)
    ids = [case_name(c, k) for c, k in zip(cases, keys)]
    if len(set(ids)) != len(ids):
        ids = [f"{i}_{k[:16]}" for i, k in zip(ids, keys)]
    if request_id is None:
        payload = json.dumps({"design": {"controller": ctrl, "plant": plant}, "keys": keys, "version": version,
                              "signals": [s["name"] for s in sig_entries], "deck": template_deck is not None},
                             sort_keys=True, default=str)
        request_id = hashlib.sha256(payload.encode()).hexdigest()[:16]
    if not request_id.replace("-", "").replace("_", "").isalnum():
        raise DFSMError(f"request_id {request_id!r} must hold only letters, digits, '-' and '_'")
    out_dir = Path(out_dir) if out_dir is not None else Path.cwd()
    out_dir.mkdir(parents=True, exist_ok=True)
    bundle = out_dir / f"hf_request_{request_id}.zip"

    with tempfile.TemporaryDirectory(prefix="dfsm_hf_request_", dir=out_dir) as tmp:
        stage = Path(tmp) / "bundle"
        stage.mkdir()
        perf = discon.perf_file_path if "PerfFileName" in discon else None
        top = discon
        if perf is not None and perf.is_file():
            shutil.copyfile(perf, stage / perf.name)
            top = discon.with_values(PerfFileName=perf.name)
        top.write(stage / "DISCON.IN")
        case_entries = []
        deck_info = None
        if template_deck is not None:
            deck = _scan_deck(template_deck)
            dest = _abs(stage / "deck")
            dest.mkdir()
            fst_dir = _mirror(deck, dest, link=False)
            for c, k, cid in zip(cases, keys, ids):
                ts_opts = {}
                if getattr(c, "wind_field", "uniform") == "turbsim":  # the case's TurbSim field, copied in
                    from ..turbsim import current_store

                    ts_opts = {"turbsim_file": current_store().ensure(c), "vertical_shear": c.shear_exponent}
                cd = _write_case_files(deck, dest, fst_dir, discon, c, cid, rosco_lib,
                                       "turbsim" if ts_opts else wind_mode, wave_mode, link=False, content_key=k,
                                       **{"vertical_shear": vertical_shear, **ts_opts})
                if validate:
                    validate_case_deck(cd)
                rel = cd.to_dict(relative_to=stage)
                case_entries.append({"deck": rel["fst"], "inputs": {r: rel["files"][r] for r in ("wind", "wave", "turbsim")
                                                                     if r in rel["files"]},
                                     "changes": cd.changes, "notes": cd.notes})
            sd = _InputFile(deck.fst_dir / _InputFile(deck.fst).text("ServoFile"))
            deck_info = {
                "included": True,
                "template": deck.fst.name,
                "fst_dir": Path("deck", fst_dir.relative_to(dest)).as_posix(),
                "fingerprint": deck_fingerprint(template_deck),
                "dll_filename": sd.text("DLL_FileName") if rosco_lib is False else str(rosco_lib),
            }
        else:
            (stage / "inputs").mkdir()
            for c, cid in zip(cases, ids):
                t, w, eta = c.generate()
                desc = f"case {cid}: mean wind {c.mean_wind:g} m/s, seed {c.seed}"
                if getattr(c, "wind_field", "uniform") == "turbsim":  # the field itself (InflowWind WindType 3)
                    from ..turbsim import current_store

                    wf = stage / "inputs" / f"{cid}.bts"
                    shutil.copyfile(current_store().ensure(c), wf)
                else:
                    wf = write_uniform_wind(stage / "inputs" / f"{cid}_Wind.uni", t, w,
                                            vertical_shear=vertical_shear, description=desc)
                ef = write_wave_elevation(stage / "inputs" / f"{cid}_Waves.Elev", t, eta, description=desc)
                case_entries.append({"deck": None, "inputs": {"wind": wf.relative_to(stage).as_posix(),
                                                              "wave": ef.relative_to(stage).as_posix()}})
        manifest = {
            "format": MANIFEST_FORMAT,
            "request_id": request_id,
            "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "dfsm_core_version": __version__,
            "backend": {"name": "external", "version": version},
            "design": {"controller": ctrl, "plant": plant},
            "discon": {"file": "DISCON.IN", "sha256": _sha256(stage / "DISCON.IN"),
                       "perf_file": perf.name if perf is not None and perf.is_file() else None,
                       "rosco_version": _package_version("rosco")},
            "signals": sig_entries,
            "upload": {"formats": list(_OUTPUT_EXTS),
                       "naming": "<case_id>.outb or <case_id>.out (what OpenFAST writes for <case_id>.fst)"},
            "wind_input": {"mode": wind_mode, "format": "InflowWind uniform wind file (WindType 2)",
                           "vertical_shear": vertical_shear},
            "wave_input": {"mode": wave_mode, "format": "SeaState WaveMod 5 elevation file (<WvKinFile>.Elev)"},
            "deck": deck_info or {"included": False},
            "cases": [],
        }
        for c, k, cid, extra in zip(cases, keys, ids, case_entries):
            manifest["cases"].append({
                "case_id": cid,
                "run_name": run_name(c),
                "content_key": k,
                "load_case_key": c.key(),
                "load_case": c.to_dict(),
                "duration": c.duration,
                "transient": c.transient,
                "expected_files": [f"{cid}{ext}" for ext in _OUTPUT_EXTS],
                **extra,
            })
        (stage / "manifest.json").write_text(json.dumps(manifest, indent=1, allow_nan=False))
        if deck_info:
            deck_text = _DECK_TEXT.format(fst_dir=Path(deck_info["fst_dir"]).relative_to("deck").as_posix(),
                                          dll=deck_info["dll_filename"], rosco=manifest["discon"]["rosco_version"])
        else:
            deck_text = _NO_DECK_TEXT
        lines = [f"  {c['case_id']}: run {c['run_name']} (mean wind {c['load_case']['mean_wind']:g} m/s, wind seed "
                 f"{c['load_case']['seed']}, wave seed {c['load_case']['wave_seed']}), duration {c['duration']:g} s "
                 f"-> upload {c['expected_files'][0]}" for c in manifest["cases"]]
        (stage / "README.txt").write_text(_README.format(
            request_id=request_id, n=len(cases), deck_text=deck_text, cases="\n".join(lines),
            channels=", ".join(f"{s['openfast'][0]} ({s['unit']})" for s in sig_entries)))
        part = bundle.with_name(bundle.name + ".part")
        with zipfile.ZipFile(part, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for p in sorted(stage.rglob("*")):
                if p.is_file():
                    zf.write(p, p.relative_to(stage).as_posix())
        os.replace(part, bundle)
    return bundle


def read_manifest(source: Mapping | str | os.PathLike) -> dict:
    """The manifest of a request: from a dict, a ``manifest.json`` or a bundle ``.zip``.

    Raises
    ------
    DFSMError
        Unreadable, or not a manifest of :data:`MANIFEST_FORMAT`.
    """
    if isinstance(source, Mapping):
        m = dict(source)
        where = "manifest"
    else:
        p = Path(source)
        where = str(p)
        try:
            if p.suffix.lower() == ".zip":
                with zipfile.ZipFile(p) as zf:
                    m = json.loads(zf.read("manifest.json"))
            else:
                m = json.loads(p.read_text())
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
            raise DFSMError(f"{where}: cannot read the request manifest ({exc})") from None
    if m.get("format") != MANIFEST_FORMAT or not isinstance(m.get("cases"), list) or not m["cases"]:
        raise DFSMError(f"{where}: not an HF request manifest of format {MANIFEST_FORMAT!r}")
    return m


def expected_files(manifest: Mapping | str | os.PathLike) -> dict[str, str]:
    """Accepted upload file names -> content key of their case."""
    m = read_manifest(manifest)
    return {name: c["content_key"] for c in m["cases"] for name in c["expected_files"]}


def accept_upload(manifest: Mapping | str | os.PathLike, uploaded_files: Mapping[str, str | os.PathLike], *,
                  require_all: bool = False, wind_tolerance: float | None = 0.05,
                  provenance: bool = True) -> dict[str, CaseResult]:
    """Validate uploaded OpenFAST output files and turn them into results (all or nothing).

    Parameters
    ----------
    manifest : mapping, str or path-like
        The request's manifest (dict, ``manifest.json`` or the bundle ``.zip``).
    uploaded_files : mapping of str to path-like
        Upload name (must be an expected file name, e.g. ``<case_id>.outb``; a folder part
        is ignored) -> where the file is now.
    require_all : bool
        Also reject an upload that does not cover every case of the request.
    wind_tolerance : float or None
        Largest relative difference between the file's mean ``Wind1VelX`` and the case's
        mean wind (catches a file uploaded under the wrong case name); None skips it.
    provenance : bool
        Also require the file's wind and wave elevation to match the bundle's inputs of its
        case (:func:`check_inputs`, tolerances :data:`PROVENANCE`).

    Returns
    -------
    dict of str to CaseResult
        Content key -> result (``series`` the whole run, canonical SI signals;
        ``artifacts["output"]`` the uploaded path; ``meta`` ``case_id``, ``request_id``,
        ``upload_name``, ``sha256``).

    Raises
    ------
    UploadError
        Any file misnamed, given twice, unreadable, truncated, with NaN/inf, missing an
        expected channel, too short, or with the wrong mean wind (the message lists every
        problem with the file name and the channel); missing cases with ``require_all``.
        Nothing is accepted then.
    """
    m = read_manifest(manifest)
    by_name = {name: c for c in m["cases"] for name in c["expected_files"]}
    signals = [s["name"] for s in m["signals"]]
    version = m["backend"]["version"]
    if not isinstance(uploaded_files, Mapping) or not uploaded_files:
        raise UploadError("upload: no files given")
    problems: list[str] = []
    results: dict[str, CaseResult] = {}
    seen: dict[str, str] = {}
    for given, path in uploaded_files.items():
        name = Path(str(given)).name
        case = by_name.get(name)
        if case is None:
            sample = ", ".join(sorted(by_name)[:4])
            problems.append(f"{name}: not a file name this request expects (expected <case_id>.outb or "
                            f"<case_id>.out, e.g. {sample})")
            continue
        cid = case["case_id"]
        if cid in seen:
            problems.append(f"{name}: case {cid} is already uploaded as {seen[cid]}")
            continue
        seen[cid] = name
        try:
            ts = read_run(path, signals)
        except (DataError, ValueError, OSError) as exc:
            problems.append(f"{name} (case {cid}): {exc}")
            continue
        lc = LoadCase.from_dict(case["load_case"])
        step = ts.dt
        if ts.time[0] > lc.transient + 0.5 * step or ts.time[-1] < lc.duration - 1.5 * step:
            problems.append(f"{name} (case {cid}): the run covers t = {ts.time[0]:g}..{ts.time[-1]:g} s; "
                            f"the case needs {lc.transient:g}..{lc.duration:g} s at least (truncated, or wrong "
                            "TMax/TStart?)")
            continue
        if wind_tolerance is not None and "wind" in ts:
            mean = float(np.mean(ts["wind"]))
            if abs(mean - lc.mean_wind) > wind_tolerance * lc.mean_wind:
                problems.append(f"{name} (case {cid}): channel Wind1VelX has mean {mean:.3g} m/s; the case's mean "
                                f"wind is {lc.mean_wind:g} m/s (a file of another case?)")
                continue
        if provenance:
            bad = check_inputs(ts, lc, f"{name} (case {cid})")
            if bad:
                problems.extend(bad)
                continue
        ts.meta.update({"case_id": cid, "request_id": m["request_id"], "upload_name": name})
        results[case["content_key"]] = CaseResult(
            ts, "external", version, lc, case["content_key"], {"output": str(path)},
            {"case_id": cid, "request_id": m["request_id"], "upload_name": name, "sha256": ts.meta.get("sha256")})
    if require_all:
        missing = [c["case_id"] for c in m["cases"] if c["case_id"] not in seen]
        if missing:
            problems.append(f"missing case(s) {', '.join(missing)} (upload <case_id>.outb for each)")
    if problems:
        raise UploadError(f"upload for HF request {m['request_id']} rejected, nothing accepted:\n  "
                          + "\n  ".join(problems))
    return results


class ExternalBackend:
    """Recorded data: publish request bundles, accept uploaded OpenFAST outputs later.

    Parameters
    ----------
    template_fst : str or Path, optional
        OpenFAST deck to write case decks from into every bundle (without it the bundle
        holds the controller file and the wind/wave inputs only).
    version : str
        Version label of the results the team will upload (e.g. ``"openfast-5.0.0"``);
        part of the content keys (with the deck fingerprint appended when a deck is given).
    discon_template : str, Path or DisconFile, optional
        Controller file the design point is applied to (default: the deck's own).
    signals : iterable of str, optional
        Canonical signals every upload must hold (default
        :data:`~DEFAULT_SIGNALS`).
    bundle_options : mapping, optional
        Further keyword arguments of :func:`~dfsm_core.plants.make_request_bundle`.
    """

    name = "external"
    asynchronous = True

    def __init__(self, template_fst=None, version: str = "recorded", discon_template=None,
                 signals: Iterable[str] | None = None, bundle_options: Mapping[str, Any] | None = None) -> None:
        self.template_fst = Path(template_fst) if template_fst is not None else None
        self._discon_template = _load_discon(discon_template)
        self.signals = tuple(signals) if signals is not None else None
        self.bundle_options = dict(bundle_options or {})
        self.version = effective_version(version, self.template_fst)

    def run_case(self, design, load_case, workdir) -> CaseResult:
        """Not available: the external backend is asynchronous.

        Raises
        ------
        HFBackendError
            Always; use :meth:`request_case` and :meth:`accept_upload`.
        """
        raise HFBackendError(
            "the external backend is asynchronous: call request_case(...) to publish a bundle, "
            "then accept_upload(request, files) when the OpenFAST outputs arrive"
        )

    def request_cases(self, design: Mapping[str, Any] | None, load_cases: Iterable[LoadCase],
                      workdir: str | os.PathLike) -> HFRequestBundle:
        """Write one bundle for several load cases of one design into ``workdir``."""
        path = make_request_bundle(
            design, load_cases, self.template_fst, out_dir=workdir, signals=self.signals,
            discon_template=self._discon_template, backend_version=self.version, **self.bundle_options)
        return HFRequestBundle(Path(path), read_manifest(path))

    def request_case(self, design: Mapping[str, Any] | None, load_case: LoadCase,
                     workdir: str | os.PathLike) -> HFRequestBundle:
        """Write a bundle for one load case into ``workdir``."""
        return self.request_cases(design, [load_case], workdir)

    def accept_uploads(self, request, files: Mapping[str, str | os.PathLike], *,
                       require_all: bool = False, provenance: bool = True) -> dict[str, CaseResult]:
        """Validate uploaded files of a request: content key -> result (all or nothing)."""
        manifest = request.manifest if isinstance(request, HFRequestBundle) else request
        return accept_upload(manifest, files, require_all=require_all, provenance=provenance)

    def accept_upload(self, request, files: Mapping[str, str | os.PathLike], *,
                      provenance: bool = True) -> CaseResult:
        """Validate the uploaded output of a one-case request and return its result.

        Raises
        ------
        ValueError
            The file is missing, misnamed or invalid (see
            :func:`~accept_upload`).
        """
        out = self.accept_uploads(request, files, require_all=True, provenance=provenance)
        if len(out) != 1:
            raise DFSMError(f"accept_upload: the request holds {len(out)} cases; use accept_uploads()")
        return next(iter(out.values()))
