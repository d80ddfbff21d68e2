"""OpenFAST case decks for one design point and one load case; running OpenFAST; its outputs.

:func:`write_case_deck` turns the user's deck (the *template*, never modified) into a case
deck in its own folder; :func:`run_openfast` runs the ``openfast`` executable on it with a
time limit and reads the output with :func:`dfsm_core.io.read_run`.

Case folder layout
------------------
The template deck may refer to files outside its own folder (the IEA-15 deck reads
``../IEA-15-240-RWT/...``). The case folder mirrors the *deck root* (the common ancestor of
the ``.fst`` folder and every file the deck refers to, found by following the file names
in the input files): every entry of the ``.fst`` folder, and every referenced file outside
it, is linked (``link=True``, for local runs) or copied (``link=False``, for bundles) at the
same relative place. The case's own files are then written *beside* the template's, into
the mirrored ``.fst`` folder, under the case's root name ``<root>``::

    <root>.fst               template .fst, lines changed: TMax, InflowFile, ServoFile,
                             SeaStFile (+ EDFile, OutFileFmt, DT_Out when asked)
    <root>_ServoDyn.dat      DLL_FileName (ROSCO library), DLL_InFile
    <root>_DISCON.IN         the tuned controller (PerfFileName re-pointed if needed)
    <root>_InflowWind.dat    WindType 2 + Filename_Uni (+ RefHt_Uni), or 3 + FileName_BTS
    <root>_Wind.uni          uniform wind: hub-height time series of the load case
    <root>_SeaState.dat      WaveMod 5, WaveTMax, WaveDT, WvKinFile
    <root>_Waves.Elev        wave elevation of the load case (externally generated waves)
    <root>_ElastoDyn.dat     only with ``initial_conditions``
    <root>.outb / .out       what OpenFAST writes (root name = .fst name)

Each rewritten file has exactly the template's lines except the parameter lines that must
change (a value equal to the template's leaves its line byte-identical; the column of the
parameter name is kept). A module file moved from another folder into the ``.fst`` folder
(the IEA deck's InflowWind file) has its relative file names re-pointed, so they still
resolve (none are in use for the IEA deck).

Waves given to OpenFAST
-----------------------
``wave_mode="elevation"`` (default): SeaState ``WaveMod = 5``, externally generated
wave-elevation time series. SeaState reads ``<WvKinFile>.Elev`` (``WvKinFile`` is the root
name without extension, relative to the SeaState file): header lines that do not begin with
a number, then two whitespace-separated columns, time [s] starting at 0 and elevation [m] at
(0, 0); the time step must equal ``WaveDT`` (to 0.001 s) and the record must cover
``WaveTMax``, which must not be less than ``TMax`` (OpenFAST SeaState documentation,
"Waves"; ``UserWaves.f90``). The case sets ``WaveDT`` to the load case's step and
``WaveTMax`` to its record length, so SeaState's FFT of the record is the same periodic
first-order sea the surrogate sees. Differences that remain: SeaState zeroes components
outside ``WvLowCOff..WvHiCOff`` of the template (0.11-3.2 rad/s for the IEA deck; 0.2 % of
the variance of a Hs 2 m, Tp 9 s JONSWAP sea lies above 3.2 rad/s), and with
``WvDiffQTF``/``WvSumQTF`` on (IEA deck) OpenFAST adds second-order terms to the kinematics
and to its ``Wave1Elev`` output, so ``Wave1Elev`` is not exactly the given elevation. The
HydroDyn potential-flow (WAMIT) forces, first and second order, are computed from this
elevation as for internally generated waves.

``wave_mode="spectrum"``: ``WaveMod = 2`` with the load case's ``WaveHs``, ``WaveTp``,
``WavePkShp`` (gamma) and ``WaveSeed(1)``: the same sea state but OpenFAST's own random
phases, i.e. a different realization than the surrogate's. ``wave_mode="keep"`` leaves
SeaState as it is.

Wind given to OpenFAST
----------------------
``wind_mode="uniform"`` (default): InflowWind ``WindType = 2``, a uniform wind file of the
load case's hub-height series (8 columns: time, speed, direction 0, vertical speed 0,
horizontal shear 0, power-law exponent ``vertical_shear``, linear vertical shear 0, gust 0;
comment lines start with ``!``): the whole rotor sees the hub-height wind, without rotor
coherence (the surrogate's wind input is that same series). ``wind_mode="turbsim"``:
``WindType = 3`` with a given TurbSim ``.bts`` file. ``wind_mode="keep"`` leaves InflowWind
alone.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from .._validation import DataError, DFSMError
from .._process import run_process
from ..cancel import Cancelled
from ..io import read_run
from ..loadcases import LoadCase
from .base import CaseResult, case_name

__all__ = [
    "CASE_MARKER",
    "DeckError",
    "OpenFASTError",
    "OpenFASTTimeout",
    "CaseDeck",
    "deck_fingerprint",
    "template_discon",
    "write_uniform_wind",
    "write_wave_elevation",
    "write_case_deck",
    "validate_case_deck",
    "find_openfast",
    "openfast_version",
    "run_openfast",
    "run_process",
]

log = logging.getLogger(__name__)

#: File written into every case folder by :func:`write_case_deck`; :func:`run_openfast`
#: cleans up only folders that hold it.
CASE_MARKER = "dfsm_case.json"

WIND_MODES = ("uniform", "turbsim", "keep")
WAVE_MODES = ("elevation", "spectrum", "keep")

_ENC = ("utf-8", "surrogateescape")
_NULL = {"", "none", "unused", "default", "true", "false"}
_LIB_EXTS = {".so", ".dll", ".dylib"}
_FILE_EXTS = {".dat", ".txt", ".in", ".ipt", ".inp", ".csv", ".bts", ".wnd", ".hh", ".uni", ".elev",
              ".fst", ".sum", ".bin", ".1", ".3", ".hst", ".12d", ".12s", ".ss", ".ssexctn", ".yaml"}
_SCAN_MAX_BYTES = 5_000_000
_SCAN_DEPTH = 4


class DeckError(DFSMError):
    """A template deck cannot be turned into a case deck; the message names file and parameter."""


class OpenFASTError(RuntimeError):
    """OpenFAST is missing, failed, or left no readable output.

    Attributes
    ----------
    fst : str or None
        The input file run.
    log_tail : str
        Last lines of the captured console output.
    returncode : int or None
        Exit status (None when it did not exit by itself).
    """

    def __init__(self, message: str, *, fst: str | None = None, log_tail: str = "",
                 returncode: int | None = None) -> None:
        super().__init__(message)
        self.fst = fst
        self.log_tail = log_tail
        self.returncode = returncode


class OpenFASTTimeout(OpenFASTError):
    """OpenFAST ran longer than its time limit and was killed."""


# ----------------------------------------------------------------------------- input files
def _first_token(line: str) -> str | None:
    s = line.lstrip()
    if not s:
        return None
    if s[0] in "\"'":
        end = s.find(s[0], 1)
        return s[: end + 1] if end > 0 else s.split()[0]
    if s.startswith('@"'):
        end = s.find('"', 2)
        return s[: end + 1] if end > 0 else s.split()[0]
    return s.split()[0]


def _unquote(tok: str) -> str:
    tok = tok.strip()
    if tok.startswith("@"):
        tok = tok[1:]
    if len(tok) >= 2 and tok[0] == tok[-1] and tok[0] in "\"'":
        return tok[1:-1]
    return tok


def _num(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        try:
            return float(text.replace("D", "e").replace("d", "e"))
        except ValueError:
            return None


def _format_value(value: Any) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "True" if value else "False"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if not np.isfinite(v):
            raise DeckError(f"value {value!r} is not finite")
        return repr(v)
    return f'"{os.fspath(value) if isinstance(value, os.PathLike) else str(value)}"'


def _same_value(old_tok: str, value: Any) -> bool:
    old = _unquote(old_tok)
    if isinstance(value, (bool, np.bool_)):
        return old.lower() in (("true", "t") if value else ("false", "f"))
    if isinstance(value, (int, float, np.integer, np.floating)):
        x = _num(old)
        v = float(value)
        return x is not None and (x == v or abs(x - v) <= 1e-12 * max(1.0, abs(v)))
    return old == (os.fspath(value) if isinstance(value, os.PathLike) else str(value))


class _InputFile:
    """An OpenFAST input file as lines; values replaced line by line (layout kept)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        try:
            data = self.path.read_bytes()
        except OSError as exc:
            raise DeckError(f"{self.path}: cannot read the input file ({exc.strerror})") from None
        self.lines = data.decode(*_ENC).splitlines(keepends=True)
        self.changes: dict[str, list[str]] = {}

    def _label(self, line: str) -> str | None:
        first = _first_token(line)
        if first is None:
            return None
        rest = line.lstrip()[len(first):].split()
        return rest[0] if rest else None

    def index(self, name: str) -> int:
        hits = [i for i, ln in enumerate(self.lines) if self._label(ln) == name]
        if not hits:
            low = name.lower()
            hits = [i for i, ln in enumerate(self.lines) if (self._label(ln) or "").lower() == low]
        if not hits:
            raise DeckError(f"{self.path}: no parameter line {name!r} (value followed by its name)")
        if len(hits) > 1:
            raise DeckError(f"{self.path}: parameter {name!r} appears on several lines "
                            f"({', '.join(str(i + 1) for i in hits)})")
        return hits[0]

    def has(self, name: str) -> bool:
        try:
            self.index(name)
        except DeckError:
            return False
        return True

    def raw(self, name: str) -> str:
        return _first_token(self.lines[self.index(name)]) or ""

    def text(self, name: str) -> str:
        return _unquote(self.raw(name))

    def number(self, name: str) -> float:
        tok = self.text(name)
        v = _num(tok)
        if v is None:
            raise DeckError(f"{self.path}: parameter {name!r} = {tok!r} is not a number")
        return v

    def integer(self, name: str) -> int:
        v = self.number(name)
        if v != int(v):
            raise DeckError(f"{self.path}: parameter {name!r} = {v!r} is not an integer")
        return int(v)

    def _replace_first(self, i: int, new_tok: str) -> None:
        line = self.lines[i]
        body = line.rstrip("\r\n")
        ending = line[len(body):]
        start = len(body) - len(body.lstrip())
        old = _first_token(body) or ""
        rest = body[start + len(old):]
        gap = len(rest) - len(rest.lstrip())
        label_col = start + len(old) + gap
        new = body[:start] + new_tok
        new = new.ljust(label_col) if len(new) < label_col else new + "   "
        self.lines[i] = new + rest.lstrip() + ending

    def set(self, name: str, value: Any) -> bool:
        """Set parameter ``name``; True if its line changed."""
        i = self.index(name)
        old = _first_token(self.lines[i]) or ""
        if _same_value(old, value):
            return False
        new = _format_value(value)
        self._replace_first(i, new)
        self.changes[name] = [_unquote(old), _unquote(new)]
        return True

    def write(self, path: Path) -> Path:
        _write_new(path, "".join(self.lines).encode(*_ENC))
        return path


def _write_new(path: Path, data: bytes) -> None:
    """Write a new regular file (a symlink in its place is removed, never written through)."""
    if path.is_symlink() or path.exists():
        path.unlink()
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- deck scan
def _abs(p: str | os.PathLike) -> Path:
    return Path(os.path.normpath(os.path.abspath(os.fspath(p))))


def _within(p: Path, d: Path) -> bool:
    try:
        p.relative_to(d)
    except ValueError:
        return False
    return True


def _path_string(tok: str | None) -> str | None:
    """The file name a first token holds, or None when it does not look like one."""
    if tok is None:
        return None
    s = _unquote(tok).replace("\\", "/")
    if s.lower() in _NULL or _num(s) is not None:
        return None
    if "/" in s or Path(s).suffix.lower() in _FILE_EXTS | _LIB_EXTS:
        return s
    return None


def _is_text(p: Path) -> bool:
    try:
        if p.stat().st_size > _SCAN_MAX_BYTES:
            return False
        with open(p, "rb") as fh:
            return b"\x00" not in fh.read(4096)
    except OSError:
        return False


def _targets(base: Path, s: str) -> list[Path]:
    """Existing files/dirs a relative name refers to (a WAMIT-style root: every ``root.*``)."""
    q = _abs(base / s)
    if q.exists():
        return [q]
    if q.parent.is_dir():
        return sorted(m for m in q.parent.glob(_glob_escape(q.name) + ".*") if m.is_file())
    return []


def _glob_escape(name: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", name)


@dataclass(frozen=True)
class _Deck:
    fst: Path
    fst_dir: Path
    root: Path
    refs: tuple[Path, ...]       # referenced files/dirs (absolute), outside and inside fst_dir
    scanned: tuple[Path, ...]    # text files read while following references


@lru_cache(maxsize=32)
def _scan_cached(fst: str, mtime_ns: int) -> _Deck:
    fst_p = Path(fst)
    refs: set[Path] = set()
    scanned: list[Path] = []
    seen: set[Path] = set()
    queue = [(fst_p, 0)]
    while queue:
        f, depth = queue.pop(0)
        if f in seen:
            continue
        seen.add(f)
        scanned.append(f)
        try:
            text = f.read_bytes().decode(*_ENC)
        except OSError:
            continue
        for line in text.splitlines():
            s = _path_string(_first_token(line))
            if s is None or Path(s).is_absolute() or Path(s).suffix.lower() in _LIB_EXTS:
                continue
            for q in _targets(f.parent, s):
                refs.add(q)
                if q.is_file() and depth < _SCAN_DEPTH and q not in seen and _is_text(q):
                    queue.append((q, depth + 1))
    fst_dir = fst_p.parent
    anchors = [str(fst_dir)] + [str(r if r.is_dir() else r.parent) for r in refs]
    root = Path(os.path.commonpath(anchors))
    return _Deck(fst_p, fst_dir, root, tuple(sorted(refs)), tuple(scanned))


def _scan_deck(template_fst: str | os.PathLike) -> _Deck:
    fst = _abs(template_fst)
    if not fst.is_file():
        raise DeckError(f"{fst}: template OpenFAST input file not found")
    return _scan_cached(str(fst), fst.stat().st_mtime_ns)


def deck_fingerprint(template_fst: str | os.PathLike) -> str:
    """SHA-256 over the files of a deck (every entry of the ``.fst`` folder and every
    referenced file), by path relative to the deck root: changes when the deck does."""
    deck = _scan_deck(template_fst)
    files: set[Path] = set()
    for entry in [deck.fst_dir, *deck.refs]:
        if entry.is_dir():
            files.update(p for p in entry.rglob("*") if p.is_file())
        elif entry.is_file():
            files.add(entry)
    h = hashlib.sha256()
    for p in sorted(files):
        try:
            rel = p.relative_to(deck.root).as_posix()
        except ValueError:
            rel = p.as_posix()
        h.update(rel.encode() + b"\0")
        with open(p, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        h.update(b"\0")
    return h.hexdigest()


def template_discon(template_fst: str | os.PathLike):
    """The controller file the template deck's ServoDyn names (``DLL_InFile``), parsed.

    Raises
    ------
    DeckError
        No ServoDyn, or its ``DLL_InFile`` does not exist.
    """
    from ..control.discon import read_discon

    fst = _InputFile(_abs(template_fst))
    if fst.integer("CompServo") != 1:
        raise DeckError(f"{fst.path}: CompServo is not 1: the deck has no ServoDyn controller")
    sd_path = _abs(fst.path.parent / fst.text("ServoFile"))
    sd = _InputFile(sd_path)
    p = _abs(sd_path.parent / sd.text("DLL_InFile"))
    if not p.is_file():
        raise DeckError(f"{sd_path}: DLL_InFile {sd.text('DLL_InFile')!r} not found ({p})")
    return read_discon(p)


# ----------------------------------------------------------------------------- mirroring
def _copy_tree(src: Path, dst: Path) -> None:
    dst.mkdir(parents=True, exist_ok=True)
    for dirpath, dirnames, filenames in os.walk(src):
        rel = Path(dirpath).relative_to(src)
        for d in dirnames:
            (dst / rel / d).mkdir(exist_ok=True)
        for f in filenames:
            shutil.copyfile(Path(dirpath) / f, dst / rel / f)


def _place(src: Path, dst: Path, link: bool) -> None:
    if dst.exists() or dst.is_symlink():
        return
    if link:
        os.symlink(src, dst, target_is_directory=src.is_dir())
    elif src.is_dir():
        _copy_tree(src, dst)
    else:
        shutil.copyfile(src, dst)


def _mirror(deck: _Deck, dest: Path, link: bool) -> Path:
    """Mirror the deck below ``dest``; returns the mirrored ``.fst`` folder (a real folder)."""
    fst_dir = dest / deck.fst_dir.relative_to(deck.root)
    fst_dir.mkdir(parents=True, exist_ok=True)
    for entry in sorted(deck.fst_dir.iterdir()):
        _place(entry, fst_dir / entry.name, link)
    for ref in deck.refs:
        if _within(ref, deck.fst_dir):
            continue
        target = dest / ref.relative_to(deck.root)
        if target.exists() or target.is_symlink():
            continue
        if any(p.is_symlink() for p in target.parents if _within(p, dest)):
            continue  # inside a folder already mirrored whole
        target.parent.mkdir(parents=True, exist_ok=True)
        _place(ref, target, link)
    return fst_dir


def _mirror_path(deck: _Deck, dest: Path, p: Path) -> Path | None:
    """Where template file ``p`` is in the mirror (None when it is not mirrored)."""
    if not _within(p, deck.root):
        return None
    m = dest / p.relative_to(deck.root)
    return m if (m.exists() or m.is_symlink()) else None


# ----------------------------------------------------------------------------- inputs
def write_uniform_wind(path: str | os.PathLike, time, wind, *, vertical_shear: float = 0.0,
                       description: str = "") -> Path:
    """Write an InflowWind uniform wind file (``WindType = 2``).

    Parameters
    ----------
    path : str or path-like
        Output file.
    time : array_like, shape (n_t,)
        Time [s], strictly increasing.
    wind : array_like, shape (n_t,)
        Horizontal wind speed at the reference height ``RefHt_Uni`` [m/s].
    vertical_shear : float
        Power-law vertical shear exponent (column 6) [-].
    description : str
        Comment line.

    Returns
    -------
    Path
        ``path``.
    """
    t = np.asarray(time, dtype=float)
    w = np.asarray(wind, dtype=float)
    if t.ndim != 1 or w.shape != t.shape or t.size < 2:
        raise DeckError(f"{path}: time and wind must be 1-D of the same length >= 2; got {t.shape}, {w.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(w))) or np.any(np.diff(t) <= 0):
        raise DeckError(f"{path}: time must be finite and strictly increasing and wind finite")
    data = np.column_stack([t, w] + [np.zeros_like(t)] * 3 + [np.full_like(t, float(vertical_shear))]
                           + [np.zeros_like(t)] * 2)
    buf = io.StringIO()
    buf.write("! OpenFAST InflowWind uniform wind file (WindType = 2), written by dfsm_core\n")
    buf.write(f"! {' '.join(str(description).split())}\n")
    buf.write("! Time      Wind       Wind   Vert.   Horiz.  Pwr.Law   Lin.Vert.  Gust\n")
    buf.write("!           Speed      Dir    Speed   Shear   Vert.Shr  Shear      Speed\n")
    buf.write("! (s)       (m/s)      (deg)  (m/s)   (-)     (-)       (-)        (m/s)\n")
    np.savetxt(buf, data, fmt=["%.10g", "%.8f", "%g", "%g", "%g", "%.6g", "%g", "%g"], delimiter="  ")
    p = Path(path)
    _write_new(p, buf.getvalue().encode())
    return p


def write_wave_elevation(path: str | os.PathLike, time, elevation, *, description: str = "") -> Path:
    """Write a SeaState wave-elevation file (``WaveMod = 5``, ``<WvKinFile>.Elev``).

    Parameters
    ----------
    path : str or path-like
        Output file; its name must be ``<WvKinFile>.Elev``.
    time : array_like, shape (n_t,)
        Time [s] from 0, uniform step (SeaState's ``WaveDT``).
    elevation : array_like, shape (n_t,)
        Wave elevation at (0, 0) [m].
    description : str
        Comment line.

    Returns
    -------
    Path
        ``path``.
    """
    t = np.asarray(time, dtype=float)
    e = np.asarray(elevation, dtype=float)
    if t.ndim != 1 or e.shape != t.shape or t.size < 2:
        raise DeckError(f"{path}: time and elevation must be 1-D of the same length >= 2")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(e))):
        raise DeckError(f"{path}: time and elevation must be finite")
    d = np.diff(t)
    if abs(t[0]) > 1e-9 or np.any(d <= 0) or np.ptp(d) > 1e-6 * d.mean():
        raise DeckError(f"{path}: SeaState needs time from 0 s with a uniform step")
    buf = io.StringIO()
    buf.write("! SeaState wave elevation at (0, 0) (WaveMod = 5), written by dfsm_core\n")
    buf.write(f"! {' '.join(str(description).split())}\n")
    buf.write("Time    Elevation\n")
    buf.write("(s)     (m)\n")
    np.savetxt(buf, np.column_stack([t, e]), fmt=["%.10g", "%.9g"], delimiter="  ")
    p = Path(path)
    _write_new(p, buf.getvalue().encode())
    return p


# ----------------------------------------------------------------------------- case deck
@dataclass
class CaseDeck:
    """A written case deck.

    Attributes
    ----------
    case_dir : Path
        The case folder (mirror of the deck root).
    fst : Path
        The case's OpenFAST input file (run this).
    root_name : str
        Root name of every case file (and of OpenFAST's outputs).
    files : dict of str to Path
        Role (``"fst"``, ``"servodyn"``, ``"inflowwind"``, ``"seastate"``, ``"elastodyn"``,
        ``"discon"``, ``"wind"``, ``"wave"``, ``"turbsim"``) -> written file.
    templates : dict of str to Path
        Role -> template file it was made from (for the rewritten input files and DISCON).
    changes : dict of str to dict
        Role -> ``{parameter: [template value, new value]}``: exactly the lines that differ
        from the template.
    load_case : LoadCase
    tmax : float
        Simulated time [s].
    wind_mode, wave_mode : str
    notes : list of str
        What was not applied and why (e.g. a deck without SeaState).
    content_key : str or None
        Content key of the evaluation, when the caller gave one.
    """

    case_dir: Path
    fst: Path
    root_name: str
    files: dict[str, Path]
    templates: dict[str, Path]
    changes: dict[str, dict[str, list]]
    load_case: LoadCase
    tmax: float
    wind_mode: str
    wave_mode: str
    notes: list[str] = field(default_factory=list)
    content_key: str | None = None

    def to_dict(self, relative_to: Path | None = None) -> dict:
        """JSON-safe description (paths relative to ``relative_to``, default the case folder)."""
        base = self.case_dir if relative_to is None else Path(relative_to)

        def rel(p: Path) -> str:
            try:
                return Path(p).relative_to(base).as_posix()
            except ValueError:
                return str(p)

        return {
            "format": "dfsm-openfast-case/1",
            "root_name": self.root_name,
            "fst": rel(self.fst),
            "files": {k: rel(v) for k, v in self.files.items()},
            "templates": {k: str(v) for k, v in self.templates.items()},
            "changes": self.changes,
            "load_case": self.load_case.to_dict(),
            "load_case_key": self.load_case.key(),
            "content_key": self.content_key,
            "tmax": self.tmax,
            "wind_mode": self.wind_mode,
            "wave_mode": self.wave_mode,
            "notes": list(self.notes),
        }


def _rebase(f: _InputFile, old_dir: Path, new_dir: Path, deck: _Deck, dest: Path, skip: Iterable[str]) -> None:
    """Re-point relative file names of a module file moved from ``old_dir`` to ``new_dir``."""
    if old_dir == _abs(new_dir) or _mirror_path(deck, dest, old_dir) == new_dir:
        return
    skip = {s.lower() for s in skip}
    for i, line in enumerate(f.lines):
        tok = _first_token(line)
        s = _path_string(tok)
        label = f._label(line) or f"line {i + 1}"
        if s is None or Path(s).is_absolute() or label.lower() in skip:
            continue
        targets = _targets(old_dir, s)
        if not targets:
            continue  # names nothing that exists (unused option): leave it
        old_t = _abs(old_dir / s)
        mp = _mirror_path(deck, dest, targets[0]) if old_t.exists() else None
        if old_t.exists():
            new_target = mp if mp is not None else old_t
        else:  # a root name (WAMIT style): re-point the root, not a file
            parent = _mirror_path(deck, dest, old_t.parent)
            new_target = (parent / old_t.name) if parent is not None else old_t
        new_s = Path(os.path.relpath(new_target, new_dir)).as_posix() if _within(new_target, dest) else str(new_target)
        if new_s != s:
            f._replace_first(i, f'"{new_s}"')
            f.changes[label] = [s, new_s]


def _relocate_discon(discon, deck: _Deck, dest: Path, fst_dir: Path, root: str, link: bool):
    """The DISCON with PerfFileName (and OL_Filename) resolving from ``fst_dir``."""
    updates = {}
    for name in ("PerfFileName", "OL_Filename"):
        if name not in discon:
            continue
        val = str(discon[name]).strip()
        if val.lower() in _NULL:
            continue
        src = Path(val)
        if not src.is_absolute():
            base = discon.path.parent if discon.path is not None else Path.cwd()
            src = _abs(base / src)
        if not src.is_file():
            if name == "PerfFileName":
                raise DeckError(f"{discon.source}: PerfFileName {val!r} not found ({src})")
            continue
        target = _mirror_path(deck, dest, src)
        if target is None:
            target = fst_dir / src.name
            if (target.exists() or target.is_symlink()) and target.resolve() != src.resolve():
                if target.read_bytes() != src.read_bytes():
                    target = fst_dir / f"{root}_{src.name}"
            _place(src, target, link)
        rel = Path(os.path.relpath(target, fst_dir)).as_posix()
        if rel != val:
            updates[name] = rel
    return discon.updated(updates) if updates else discon, updates


def _discon_value(v) -> Any:
    return v.tolist() if isinstance(v, np.ndarray) else v


def _discon_changes(given, written) -> dict[str, list]:
    """Parameters of the written DISCON that differ from its template file (or from ``given``)."""
    from ..control.discon import read_discon

    base = given
    if given.path is not None and Path(given.path).is_file():
        try:
            base = read_discon(given.path)
        except DataError:
            base = given
    return {n: [_discon_value(base.get(n)), _discon_value(written.get(n))]
            for n in base.differing_parameters(written)}


def _write_case_files(deck: _Deck, dest: Path, fst_dir: Path, discon, load_case: LoadCase, root: str,
                      rosco_lib, wind_mode: str, wave_mode: str, *, turbsim_file=None,
                      vertical_shear: float = 0.0, initial_conditions: Mapping[str, float] | None = None,
                      tmax: float | None = None, out_file_fmt: int | None = None, dt_out: float | None = None,
                      link: bool = True, content_key: str | None = None) -> CaseDeck:
    from ..control.discon import DisconFile

    if wind_mode not in WIND_MODES:
        raise DeckError(f"wind_mode must be one of {WIND_MODES}; got {wind_mode!r}")
    if wave_mode not in WAVE_MODES:
        raise DeckError(f"wave_mode must be one of {WAVE_MODES}; got {wave_mode!r}")
    if not isinstance(load_case, LoadCase):
        raise DeckError(f"load_case must be a LoadCase; got {type(load_case).__name__}")
    if not isinstance(discon, DisconFile):
        raise DeckError(f"discon must be a DisconFile; got {type(discon).__name__}")
    if not re.match(r"^[A-Za-z0-9_.\-]+$", root):
        raise DeckError(f"root_name {root!r} must hold only letters, digits, '_', '-' and '.'")

    t, wind, wave = load_case.generate()
    tmax = float(load_case.duration if tmax is None else tmax)
    if not (0 < tmax <= t[-1] + 1e-9):
        raise DeckError(f"tmax = {tmax:g} s must be in (0, {t[-1]:g}] s (the load case's record)")
    files: dict[str, Path] = {}
    templates: dict[str, Path] = {}
    changes: dict[str, dict[str, list]] = {}
    notes: list[str] = []
    desc = f"load case {load_case.key()[:12]}: mean wind {load_case.mean_wind:g} m/s, seed {load_case.seed}"

    fst = _InputFile(deck.fst)
    fst.set("TMax", tmax)
    if out_file_fmt is not None:
        fst.set("OutFileFmt", int(out_file_fmt))
    if dt_out is not None:
        fst.set("DT_Out", float(dt_out))

    def module(param: str) -> Path:
        return _abs(deck.fst_dir / fst.text(param))

    def finish(role: str, f: _InputFile, template: Path, fst_param: str, skip: Iterable[str]) -> None:
        _rebase(f, template.parent, fst_dir, deck, dest, skip)
        out = fst_dir / f"{root}_{role_names[role]}.dat"
        f.write(out)
        files[role], templates[role], changes[role] = out, template, dict(f.changes)
        fst.set(fst_param, out.name)

    role_names = {"servodyn": "ServoDyn", "inflowwind": "InflowWind", "seastate": "SeaState",
                  "elastodyn": "ElastoDyn"}

    # ---- controller: ServoDyn + DISCON
    if fst.integer("CompServo") != 1:
        raise DeckError(f"{deck.fst}: CompServo is not 1: the deck has no ServoDyn to run the controller")
    sd_t = module("ServoFile")
    sd = _InputFile(sd_t)
    for sw in ("PCMode", "VSContrl"):
        if sd.has(sw) and sd.integer(sw) != 5:
            notes.append(f"ServoDyn {sw} = {sd.integer(sw)}: not the Bladed-DLL controller (5)")
    discon_out = fst_dir / f"{root}_DISCON.IN"
    sd.set("DLL_InFile", Path(os.path.relpath(discon_out, fst_dir)).as_posix())
    if rosco_lib is not False:
        sd.set("DLL_FileName", str(rosco_lib))
    new_discon, dupd = _relocate_discon(discon, deck, dest, fst_dir, root, link)
    if discon_out.exists() or discon_out.is_symlink():
        discon_out.unlink()
    new_discon.write(discon_out)
    files["discon"] = discon_out
    if discon.path is not None:
        templates["discon"] = Path(discon.path)
    changes["discon"] = _discon_changes(discon, new_discon)
    finish("servodyn", sd, sd_t, "ServoFile", ("DLL_InFile", "DLL_FileName"))

    # ---- wind: InflowWind
    if wind_mode != "keep":
        if fst.integer("CompInflow") != 1:
            raise DeckError(f"{deck.fst}: CompInflow is not 1: no InflowWind to give the load case's wind to")
        ifw_t = module("InflowFile")
        ifw = _InputFile(ifw_t)
        if wind_mode == "uniform":
            wfile = write_uniform_wind(fst_dir / f"{root}_Wind.uni", t, wind, vertical_shear=vertical_shear,
                                       description=desc)
            files["wind"] = wfile
            ifw.set("WindType", 2)
            ifw.set("Filename_Uni", wfile.name)
            ifw.set("RefHt_Uni", float(load_case.hub_height))
            skip = ("Filename_Uni",)
        else:
            if turbsim_file is None:
                raise DeckError("wind_mode 'turbsim' needs turbsim_file (a TurbSim .bts)")
            src = _abs(turbsim_file)
            if not src.is_file():
                raise DeckError(f"turbsim_file {src} not found")
            bts = fst_dir / f"{root}{src.suffix or '.bts'}"
            _place(src, bts, link)
            files["turbsim"] = bts
            ifw.set("WindType", 3)
            ifw.set("FileName_BTS", bts.name)
            skip = ("FileName_BTS",)
        finish("inflowwind", ifw, ifw_t, "InflowFile", skip)

    # ---- waves: SeaState
    if wave_mode != "keep":
        if fst.has("CompSeaSt") and fst.integer("CompSeaSt") == 1:
            ss_t = module("SeaStFile")
            ss = _InputFile(ss_t)
            if wave_mode == "elevation":
                stem = f"{root}_Waves"
                efile = write_wave_elevation(fst_dir / f"{stem}.Elev", t, wave, description=desc)
                files["wave"] = efile
                ss.set("WaveMod", 5)
                ss.set("WaveTMax", float(t[-1]))
                ss.set("WaveDT", float(load_case.dt))
                ss.set("WvKinFile", stem)
                skip = ("WvKinFile",)
            else:
                seed = int(load_case.wave_seed)
                if not -2**31 <= seed < 2**31:
                    raise DeckError(f"wave_seed {seed} does not fit SeaState's WaveSeed(1) (32-bit integer)")
                ss.set("WaveMod", 2)
                ss.set("WaveHs", float(load_case.hs))
                ss.set("WaveTp", float(load_case.tp))
                ss.set("WavePkShp", float(load_case.gamma))
                ss.set("WaveSeed(1)", seed)
                if ss.number("WaveTMax") < tmax:
                    ss.set("WaveTMax", tmax)
                skip = ()
            finish("seastate", ss, ss_t, "SeaStFile", skip)
        else:
            notes.append("the deck has no SeaState (CompSeaSt != 1): the load case's waves are not applied")

    # ---- initial conditions: ElastoDyn
    if initial_conditions:
        ed_t = module("EDFile")
        ed = _InputFile(ed_t)
        for name, value in initial_conditions.items():
            ed.set(name, float(value))
        finish("elastodyn", ed, ed_t, "EDFile", tuple(initial_conditions))

    fst_out = fst_dir / f"{root}.fst"
    fst.write(fst_out)
    files = {"fst": fst_out, **files}
    templates = {"fst": deck.fst, **templates}
    changes = {"fst": dict(fst.changes), **changes}
    return CaseDeck(dest, fst_out, root, files, templates, changes, load_case, tmax, wind_mode, wave_mode,
                    notes, content_key)


def write_case_deck(template_fst: str | os.PathLike, out_dir: str | os.PathLike, discon, load_case: LoadCase,
                    rosco_lib: str | os.PathLike | None | bool = None, wind_mode: str = "uniform", *,
                    wave_mode: str = "elevation", root_name: str | None = None, link: bool = True,
                    turbsim_file: str | os.PathLike | None = None, vertical_shear: float = 0.0,
                    initial_conditions: Mapping[str, float] | None = None, tmax: float | None = None,
                    out_file_fmt: int | None = None, dt_out: float | None = None,
                    content_key: str | None = None, validate: bool = True) -> CaseDeck:
    """Write the OpenFAST case deck of one design point and one load case.

    The template deck is never modified: its files are linked (or copied) into ``out_dir``
    and the case's files are written beside them (see the module docstring for the layout
    and for which lines change).

    Parameters
    ----------
    template_fst : str or path-like
        The user's deck (``.fst``).
    out_dir : str or path-like
        Case folder; created, must be empty if it exists.
    discon : DisconFile
        Controller parameters of the design point (e.g. from
        :func:`~dfsm_core.control.tuning.tuned_discon`); its ``PerfFileName`` is resolved
        against its own file and re-pointed so that it resolves from the case.
    load_case : LoadCase
        Wind, waves and duration (``TMax`` = ``load_case.duration`` unless ``tmax``).
    rosco_lib : str, path-like, None or False
        ROSCO library for ServoDyn's ``DLL_FileName``: a path, None for the ``rosco``
        wheel's (:func:`~dfsm_core.control.rosco.default_library_path`), or False to keep
        the template's value (for decks run elsewhere).
    wind_mode : {"uniform", "turbsim", "keep"}
        How the wind is given (InflowWind ``WindType`` 2 / 3 / unchanged).
    wave_mode : {"elevation", "spectrum", "keep"}
        How the waves are given (SeaState ``WaveMod`` 5 / 2 / unchanged).
    root_name : str, optional
        Root name of the case files and of OpenFAST's outputs (default
        :func:`~dfsm_core.hf.base.case_name`).
    link : bool
        Link the template's files (True) or copy them (False, a self-contained folder).
    turbsim_file : str or path-like, optional
        TurbSim ``.bts`` file, for ``wind_mode="turbsim"``.
    vertical_shear : float
        Power-law shear exponent written into the uniform wind file [-].
    initial_conditions : mapping, optional
        ElastoDyn initial conditions in ElastoDyn units, e.g.
        ``{"BlPitch(1)": 9.8, "BlPitch(2)": 9.8, "BlPitch(3)": 9.8, "RotSpeed": 7.56,
        "PtfmSurge": 15.4, "PtfmPitch": 2.5}`` (deg, rpm, m).
    tmax : float, optional
        Simulated time [s] (default: the load case's duration; at most its record).
    out_file_fmt : int, optional
        ``OutFileFmt`` (1 text, 2 compressed binary, 3 both, 4 float64 binary); default: the
        template's.
    dt_out : float, optional
        ``DT_Out`` [s]; default: the template's.
    content_key : str, optional
        Content key of the evaluation, recorded in the case marker.
    validate : bool
        Parse the written deck with openfast-io (when installed) and check the values set.

    Returns
    -------
    CaseDeck

    Raises
    ------
    DeckError
        A template file or parameter line is missing, a file the case needs is missing, an
        option is invalid, or (``validate``) the written deck does not parse.
    """

    out = Path(out_dir)
    if out.is_symlink() or (out.exists() and (not out.is_dir() or any(out.iterdir()))):
        raise DeckError(f"{out}: the case folder exists and is not empty")
    deck = _scan_deck(template_fst)
    if rosco_lib is None:
        from ..control.rosco import default_library_path

        try:
            rosco_lib = default_library_path()
        except FileNotFoundError as exc:
            raise DeckError(f"no ROSCO library for DLL_FileName: {exc}") from None
    if rosco_lib is not False:
        rosco_lib = _abs(rosco_lib)
        if not rosco_lib.is_file():
            raise DeckError(f"rosco_lib {rosco_lib} not found")
    root = root_name or case_name(load_case, content_key)
    out.mkdir(parents=True, exist_ok=True)
    dest = _abs(out)
    fst_dir = _mirror(deck, dest, link)
    case = _write_case_files(deck, dest, fst_dir, discon, load_case, root, rosco_lib, wind_mode, wave_mode,
                             turbsim_file=turbsim_file, vertical_shear=vertical_shear,
                             initial_conditions=initial_conditions, tmax=tmax, out_file_fmt=out_file_fmt,
                             dt_out=dt_out, link=link, content_key=content_key)
    marker = dict(case.to_dict(), status="written", template=str(deck.fst))
    (dest / CASE_MARKER).write_text(json.dumps(marker, indent=1))
    if validate:
        validate_case_deck(case)
    return case


def validate_case_deck(case: CaseDeck) -> dict | None:
    """Parse a written case deck with openfast-io and check the values the case set.

    Returns
    -------
    dict or None
        openfast-io's ``fst_vt`` (None when openfast-io is not installed).

    Raises
    ------
    DeckError
        openfast-io cannot read the deck, or a value read back differs from the one set,
        or a file the case names does not exist.
    """
    try:
        from openfast_io.FAST_reader import InputReader_OpenFAST
    except ImportError:  # optional: the check needs openfast-io
        log.debug("openfast-io not installed: case deck %s not parsed", case.fst)
        return None
    reader = InputReader_OpenFAST()
    reader.FAST_InputFile = case.fst.name
    reader.FAST_directory = str(case.fst.parent)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            reader.execute()
    except Exception as exc:  # noqa: BLE001 - any parser failure is reported the same way
        raise DeckError(f"{case.fst}: openfast-io cannot read the written deck: {type(exc).__name__}: {exc}") from None
    vt = reader.fst_vt
    problems = []
    if abs(float(vt["Fst"]["TMax"]) - case.tmax) > 1e-9 * max(1.0, case.tmax):
        problems.append(f"TMax reads back as {vt['Fst']['TMax']!r}, set {case.tmax!r}")
    if "wind" in case.files:
        ifw = vt["InflowWind"]
        if ifw.get("WindType") != 2:
            problems.append(f"InflowWind WindType reads back as {ifw.get('WindType')!r}, set 2")
        if not Path(ifw.get("FileName_Uni", "")).is_file():
            problems.append(f"uniform wind file {ifw.get('FileName_Uni')!r} not found")
    if "wave" in case.files:
        ss = vt["SeaState"]
        if ss.get("WaveMod") != 5:
            problems.append(f"SeaState WaveMod reads back as {ss.get('WaveMod')!r}, set 5")
        elev = Path(case.files["seastate"]).parent / (str(ss.get("WvKinFile")) + ".Elev")
        if not elev.is_file():
            problems.append(f"wave elevation file {elev} (WvKinFile + .Elev) not found")
    dll_in = Path(vt["ServoDyn"].get("DLL_InFile", ""))
    if not dll_in.is_file():
        problems.append(f"ServoDyn DLL_InFile {str(dll_in)!r} not found")
    if problems:
        raise DeckError(f"{case.fst}: " + "; ".join(problems))
    return vt


# ----------------------------------------------------------------------------- running
def find_openfast(executable: str | os.PathLike | None = None) -> Path:
    """Locate the OpenFAST executable.

    Parameters
    ----------
    executable : str or path-like, optional
        A path, or a name looked up on PATH. Default: ``$DFSM_OPENFAST``, else ``openfast``
        on PATH.

    Raises
    ------
    OpenFASTError
        Not found or not executable.
    """
    exe = os.fspath(executable) if executable is not None else os.environ.get("DFSM_OPENFAST") or "openfast"
    if os.sep in exe or (os.altsep and os.altsep in exe):
        p = Path(exe).expanduser()
        if p.is_file() and os.access(p, os.X_OK):
            return p.resolve()
        raise OpenFASTError(f"OpenFAST executable {exe} not found or not executable")
    found = shutil.which(exe)
    if found is None:
        raise OpenFASTError(
            f"OpenFAST executable {exe!r} not found on PATH; install OpenFAST (v5) or pass executable= "
            "(or set DFSM_OPENFAST)"
        )
    return Path(found)


_VERSION = re.compile(r"OpenFAST[-_ ]?v?(\d+\.\d+\.\d+[\w.+\-]*)", re.IGNORECASE)


def openfast_version(executable: str | os.PathLike | None = None, timeout_s: float = 30.0) -> str:
    """Version the executable reports (``openfast -v``), e.g. ``"5.0.0"``; ``"unknown"`` if none.

    Raises
    ------
    OpenFASTError
        The executable is not found.
    """
    exe = find_openfast(executable)
    try:
        proc = subprocess.run([str(exe), "-v"], capture_output=True, timeout=timeout_s, stdin=subprocess.DEVNULL)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    m = _VERSION.search((proc.stdout + proc.stderr).decode("latin-1"))
    return m.group(1) if m else "unknown"


def _tail(path: Path, n: int) -> str:
    try:
        data = path.read_bytes()
    except OSError:
        return "(no log)"
    text = _CONTROL.sub("", data.decode("latin-1"))  # NUL, bell...: OpenFAST's console output has them
    lines = [_SPACES.sub("   ", ln.rstrip()) for ln in text.splitlines()]
    lines = [ln for ln in lines if ln.strip()] or lines
    return "\n".join(lines[-n:]) if lines else "(empty log)"


_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")
_SPACES = re.compile(r" {4,}")


def _find_case_dir(fst: Path) -> Path | None:
    for d in [fst.parent, *list(fst.parents)[1:6]]:
        if (d / CASE_MARKER).is_file():
            return d
    return None


def _update_marker(case_dir: Path | None, **values) -> None:
    if case_dir is None:
        return
    p = case_dir / CASE_MARKER
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError):
        d = {}
    d.update(values)
    p.write_text(json.dumps(d, indent=1))


def _read_settings(fst: Path) -> dict:
    out = {"TMax": None, "DT": None, "DT_Out": None}
    try:
        f = _InputFile(fst)
    except DeckError:
        return out
    for name in out:
        try:
            out[name] = f.number(name)
        except DeckError:
            pass
    return out



def run_openfast(fst_path: str | os.PathLike, executable: str | os.PathLike | None = None,
                 time_limit_s: float = 7200.0, *, signals: Iterable[str] | None = None,
                 cleanup: bool = True, version: str | None = None, env: Mapping[str, str] | None = None,
                 log_lines: int = 40, should_stop: Callable[[], bool] | None = None):
    """Run OpenFAST on one input file and read its output.

    OpenFAST runs in the folder of ``fst_path`` (its console output goes to
    ``<root>.log`` there; an output of an earlier run with the same root name is removed
    first, so a stale file is never read). On success the output (``<root>.outb``, else ``<root>.out``) is
    read with :func:`dfsm_core.io.read_run`; if the file's folder belongs to a case folder
    written by :func:`write_case_deck` (it holds :data:`CASE_MARKER`) and ``cleanup`` is on,
    the case folder is emptied except the output, the log and the marker (moved to its top).
    On any failure everything is kept for debugging.

    Parameters
    ----------
    fst_path : str or path-like
        OpenFAST input file.
    executable : str or path-like, optional
        See :func:`find_openfast`.
    time_limit_s : float
        Wall-clock limit [s]; beyond it the process (and its process group) is killed.
    signals : iterable of str, optional
        Canonical signals to read (default: every known signal in the file).
    cleanup : bool
        Empty a successful case folder except its outputs.
    version : str, optional
        Backend version recorded in the result (default: ``"unknown"``).
    env : mapping, optional
        Environment of the process (default: this process's).
    log_lines : int
        Lines of the log quoted in error messages.
    should_stop : callable, optional
        Cancel check (:mod:`dfsm_core.cancel`; combined with an enclosing
        :func:`~dfsm_core.cancel.cancel_scope`'s), asked about every 0.5 s while OpenFAST runs:
        ``True`` kills the process group and raises :class:`~dfsm_core.cancel.Cancelled`
        (the case files are kept).

    Returns
    -------
    CaseResult
        ``series`` (canonical SI signals), ``artifacts`` ``"output"``, ``"log"`` (and
        ``"case_dir"``), ``meta`` ``wall_s``, ``executable``, ``returncode``.

    Raises
    ------
    OpenFASTError
        Executable not found, input file missing, non-zero exit, no output file, an output
        that cannot be read (corrupt, NaN, missing channel) or that stops before ``TMax``.
        The message names the input file and quotes the log tail.
    OpenFASTTimeout
        The time limit was reached (the process was killed).
    """

    fst = _abs(fst_path)
    if not fst.is_file():
        raise OpenFASTError(f"{fst}: OpenFAST input file not found", fst=str(fst))
    exe = find_openfast(executable)
    if not time_limit_s > 0:
        raise DFSMError(f"time_limit_s must be > 0; got {time_limit_s!r}")
    case_dir = _find_case_dir(fst)
    settings = _read_settings(fst)
    outputs = [fst.with_suffix(".outb"), fst.with_suffix(".out")]
    for p in outputs:  # never read a previous attempt's output
        if p.exists():
            p.unlink()
    log_path = fst.with_suffix(".log")
    try:
        rc, wall, timed_out = run_process([str(exe), fst.name], fst.parent, log_path, time_limit_s, env=env,
                                          should_stop=should_stop)
    except OSError as exc:
        raise OpenFASTError(f"{fst}: cannot start OpenFAST {exe} ({exc.strerror})", fst=str(fst)) from None
    except Cancelled:
        _update_marker(case_dir, status="failed", error="cancelled")
        raise
    if timed_out:
        tail = _tail(log_path, log_lines)
        _update_marker(case_dir, status="failed", error=f"time limit {time_limit_s:g} s")
        raise OpenFASTTimeout(
            f"{fst}: OpenFAST did not finish within {time_limit_s:g} s and was killed; "
            f"case files kept; last lines of {log_path.name}:\n{tail}",
            fst=str(fst), log_tail=tail, returncode=None)

    def fail(msg: str, rc_: int | None = rc) -> OpenFASTError:
        tail = _tail(log_path, log_lines)
        _update_marker(case_dir, status="failed", error=msg)
        return OpenFASTError(f"{fst}: {msg}; case files kept; last lines of {log_path.name}:\n{tail}",
                             fst=str(fst), log_tail=tail, returncode=rc_)

    if rc != 0:
        raise fail(f"OpenFAST exited with status {rc}")
    out = next((p for p in outputs if p.is_file()), None)
    if out is None:
        raise fail(f"OpenFAST exited normally but wrote no output file ({outputs[0].name} or {outputs[1].name})")
    try:
        series = read_run(out, signals)
    except (DataError, ValueError) as exc:
        raise fail(f"the output {out.name} cannot be read: {exc}") from None
    tmax = settings["TMax"]
    step = max(v for v in (settings["DT"], settings["DT_Out"], series.dt) if v)
    if tmax is not None and series.time[-1] < tmax - 1.5 * step:
        raise fail(f"the output {out.name} ends at t = {series.time[-1]:g} s, before TMax = {tmax:g} s")

    artifacts = {"output": str(out), "log": str(log_path)}
    if case_dir is not None:
        artifacts["case_dir"] = str(case_dir)
        if cleanup:
            keep = {}
            for role, p in (("output", out), ("log", log_path)):
                target = case_dir / p.name
                if p != target:
                    if target.exists() or target.is_symlink():
                        target.unlink()
                    shutil.move(str(p), target)
                keep[role] = target
            for entry in list(case_dir.iterdir()):
                if entry.name == CASE_MARKER or entry in keep.values():
                    continue
                if entry.is_symlink() or not entry.is_dir():
                    entry.unlink()
                else:
                    shutil.rmtree(entry)  # never follows the links inside
            artifacts.update({k: str(v) for k, v in keep.items()})
            series.source = str(keep["output"])
        _update_marker(case_dir, status="done", output=Path(artifacts["output"]).name, wall_s=wall)

    load_case = None
    content_key = None
    if case_dir is not None:
        try:
            marker = json.loads((case_dir / CASE_MARKER).read_text())
            load_case = LoadCase.from_dict(marker["load_case"])
            content_key = marker.get("content_key")
        except (OSError, ValueError, KeyError):
            pass
    return CaseResult(series, "openfast", version or "unknown", load_case, content_key, artifacts,
                      {"wall_s": wall, "executable": str(exe), "returncode": rc, "fst": str(fst)})
