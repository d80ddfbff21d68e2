"""Full-field turbulent wind from TurbSim: input files, a content-addressed field store, .bts I/O.

A load case with ``wind_field="turbsim"`` (:class:`~dfsm_core.loadcases.LoadCase`) is the
paper's DLC 1.6 wind: a TurbSim full field (IEC Kaimal, the load case's turbulence class and
model, power-law shear, seed ``RandSeed1 = seed``) on a square grid that covers the rotor.
OpenFAST reads the field (InflowWind ``WindType 3``); the DFSM side is driven by signals of
**the same field**:

- ``wind`` (hub height): the field's hub-height point (the grid centre) at the rotor plane;
- ``wind_rotor_free`` (the DFSM's default wind input, see :mod:`dfsm_core.identify`): the
  longitudinal component averaged over the rotor disk with the blade nodes' weighting
  (:meth:`BTSField.rotor_average`; free stream, not relative to the moving rotor), i.e.
  what OpenFAST's ``RtVAvgxh`` is plus the hub's fore-aft velocity.

Why from the field and not from the first OpenFAST run's ``RtVAvgxh``: the field exists
before any OpenFAST run (the LF side of a study needs it at once, also when HF runs
elsewhere), it is the same for every design point (``RtVAvgxh`` is relative to the rotor's
motion, which the controller changes), and it costs no HF run. The test
``tests/unit/test_turbsim.py`` checks it against OpenFAST's own ``Wind1VelX`` (fixed point
at hub height) and ``RtVAvgxh`` on a real run.

Time alignment: the field is periodic (``UsableTime = "ALL"``), so InflowWind does not shift
it; the series at the rotor plane (x = 0) at time t is the field's slice t (frozen
turbulence advected at the mean hub wind).

The store
---------
A field is made once per (TurbSim input, TurbSim version): :class:`FieldStore` keeps
``<root>/<sha256>.bts`` (+ ``.inp``, ``.sum``, ``.json``) where the hash covers the input
file's text and the TurbSim version; a lock file makes concurrent workers build a field
once. The service gives every team its own store under its artifact folder, so all studies
of a team share their fields. :func:`use_store` sets the store for the current context (a
worker task), :func:`default_store` is ``$DFSM_TURBSIM_STORE`` or ``~/.cache/dfsm/turbsim``.
The TurbSim executable: ``$DFSM_TURBSIM``, else ``turbsim`` on PATH.
"""
from __future__ import annotations

import contextlib
import contextvars
import fcntl
import hashlib
import json
import math
import os
import re
import shutil
import subprocess
import tempfile
import time as _time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ._process import run_process
from ._validation import DataError, DFSMError

__all__ = [
    "TurbSimError",
    "TURBULENCE_MODELS",
    "grid_width",
    "turbsim_input",
    "find_turbsim",
    "turbsim_version",
    "run_turbsim",
    "read_bts",
    "BTSField",
    "FieldStore",
    "use_store",
    "current_store",
    "default_store",
    "field_inputs",
]

#: IEC turbulence types TurbSim takes (``IEC_WindType``) that a load case may name.
TURBULENCE_MODELS = ("NTM", "1ETM", "2ETM", "3ETM")
#: Default rotor radius the grid is sized from [m] (IEA-15-240-RWT ``TipRad``).
ROTOR_RADIUS = 120.97


class TurbSimError(DFSMError):
    """TurbSim is missing, failed, or wrote no readable field; the message quotes its output."""


# ----------------------------------------------------------------------------- input
def grid_width(rotor_radius: float = ROTOR_RADIUS, hub_height: float = 150.0) -> float:
    """Side of the square TurbSim grid [m]: 1.15 x the rotor diameter rounded up to 10 m
    (room for blade deflection and yaw/tilt), at most ``2 hub_height - 10 m`` (the grid
    must stay above the sea). IEA-15: 280 m (the reference runs' grid)."""
    w = 10.0 * math.ceil(1.15 * 2.0 * float(rotor_radius) / 10.0)
    top = 2.0 * float(hub_height) - 10.0
    if w > top:
        w = math.floor(top / 2.0) * 2.0
    if w < 2.0 * rotor_radius:
        raise DFSMError(f"TurbSim grid: hub height {hub_height:g} m is too low for a rotor of radius "
                        f"{rotor_radius:g} m (the grid would reach below the sea)")
    return float(w)


def turbsim_input(load_case, rotor_radius: float = ROTOR_RADIUS, *, description: str = "") -> str:
    """Text of the TurbSim (v2) input file of a ``wind_field="turbsim"`` load case.

    IEC Kaimal (``IECKAI``), IEC 61400-1 ed. 3, turbulence class and ``IEC_WindType`` of the
    load case (``turbulence_class``, ``turbulence_model``), power-law profile with
    ``shear_exponent`` at ``hub_height``, ``URef = mean_wind``, ``RandSeed1 = seed``
    (``RanLux`` second generator), ``grid_points`` x ``grid_points`` grid of side
    :func:`grid_width`, ``TimeStep = dt``, ``AnalysisTime = duration``, ``UsableTime = "ALL"``
    (a periodic field), ``ScaleIEC = 1`` (the hub point scaled to the exact target standard
    deviation, as the reference runs).
    """
    lc = load_case
    seed = int(lc.seed)
    if not -2**31 <= seed < 2**31:
        raise DFSMError(f"seed {seed} does not fit TurbSim's RandSeed1 (32-bit integer)")
    n = int(lc.grid_points)
    w = grid_width(rotor_radius, lc.hub_height)
    desc = " ".join(str(description or f"load case {lc.key()[:12]}").split())
    lines = [
        "---------TurbSim v2.00.* Input File------------------------",
        f"dfsm_core: {desc}",
        "---------Runtime Options-----------------------------------",
        "False         Echo            - Echo input data to <RootName>.ech (flag)",
        f"{seed:<13d} RandSeed1       - First random seed  (-2147483648 to 2147483647)",
        '"RanLux"      RandSeed2       - Second random seed or an alternative pRNG: "RanLux" or "RNSNLW"',
        "False         WrBHHTP         - Output hub-height turbulence parameters in binary form?",
        "False         WrFHHTP         - Output hub-height turbulence parameters in formatted form?",
        "False         WrADHH          - Output hub-height time-series data in AeroDyn form?",
        "True          WrADFF          - Output full-field time-series data in TurbSim/AeroDyn form? (RootName.bts)",
        "False         WrBLFF          - Output full-field time-series data in BLADED/AeroDyn form?",
        "False         WrADTWR         - Output tower time-series data?",
        "False         WrFMTFF         - Output full-field time-series data in formatted (readable) form?",
        "False         WrACT           - Output coherent turbulence time steps in AeroDyn form?",
        "True          Clockwise       - Clockwise rotation looking downwind?",
        "1             ScaleIEC        - Scale IEC turbulence models to exact target standard deviation? [0/1/2]",
        "",
        "--------Turbine/Model Specifications-----------------------",
        f"{n:<13d} NumGrid_Z       - Vertical grid-point matrix dimension",
        f"{n:<13d} NumGrid_Y       - Horizontal grid-point matrix dimension",
        f"{lc.dt!r:<13} TimeStep        - Time step [seconds]",
        f"{lc.duration!r:<13} AnalysisTime    - Length of analysis time series [seconds]",
        '"ALL"         UsableTime      - Usable length of output time series [seconds] ("ALL": periodic)',
        f"{lc.hub_height!r:<13} HubHt           - Hub height [m] (should be > 0.5*GridHeight)",
        f"{w!r:<13} GridHeight      - Grid height [m]",
        f"{w!r:<13} GridWidth       - Grid width [m] (should be >= 2*(RotorRadius+ShaftLength))",
        "0             VFlowAng        - Vertical mean flow (uptilt) angle [degrees]",
        "0             HFlowAng        - Horizontal mean flow (skew) angle [degrees]",
        "",
        "--------Meteorological Boundary Conditions-------------------",
        '"IECKAI"      TurbModel       - Turbulence model',
        '"unused"      UserFile        - Name of the file that contains inputs for user-defined spectra or time series',
        '"1-ED3"       IECstandard     - Number of IEC 61400-x standard',
        f'"{lc.turbulence_class}"{" " * (11 - len(lc.turbulence_class))} IECturbc        - IEC turbulence characteristic',
        f'"{lc.turbulence_model}"{" " * (11 - len(lc.turbulence_model))} IEC_WindType    - IEC turbulence type',
        '"default"     ETMc            - IEC Extreme Turbulence Model "c" parameter [m/s]',
        '"PL"          WindProfileType - Velocity profile type',
        '"unused"      ProfileFile     - Name of the file that contains input profiles',
        f"{lc.hub_height!r:<13} RefHt           - Height of the reference velocity (URef) [m]",
        f"{lc.mean_wind!r:<13} URef            - Mean (total) velocity at the reference height [m/s]",
        '"default"     ZJetMax         - Jet height [m]',
        f"{lc.shear_exponent!r:<13} PLExp           - Power law exponent [-]",
        '"default"     Z0              - Surface roughness length [m]',
        "",
        "--------Non-IEC Meteorological Boundary Conditions------------",
        '"default"     Latitude        - Site latitude [degrees]',
        "0.05          RICH_NO         - Gradient Richardson number [-]",
        '"default"     UStar           - Friction or shear velocity [m/s]',
        '"default"     ZI              - Mixing layer depth [m]',
        '"default"     PC_UW           - Hub mean u\'w\' Reynolds stress [m^2/s^2]',
        '"default"     PC_UV           - Hub mean u\'v\' Reynolds stress [m^2/s^2]',
        '"default"     PC_VW           - Hub mean v\'w\' Reynolds stress [m^2/s^2]',
        "",
        "--------Spatial Coherence Parameters----------------------------",
        '"default"     SCMod1          - u-component coherence model',
        '"default"     SCMod2          - v-component coherence model',
        '"default"     SCMod3          - w-component coherence model',
        '"default"     InCDec1         - u-component coherence parameters',
        '"default"     InCDec2         - v-component coherence parameters',
        '"default"     InCDec3         - w-component coherence parameters',
        '"default"     CohExp          - Coherence exponent for general model [-]',
        "",
        "--------Coherent Turbulence Scaling Parameters-------------------",
        '"unused"      CTEventPath     - Name of the path where event data files are located',
        '"random"      CTEventFile     - Type of event files ("LES", "DNS", or "RANDOM")',
        "true          Randomize       - Randomize the disturbance scale and locations? (true/false)",
        "1             DistScl         - Disturbance scale [-]",
        "0.5           CTLy            - Fractional location of tower centerline from right [-]",
        "0.5           CTLz            - Fractional location of hub height from the bottom of the dataset. [-]",
        "30            CTStartTime     - Minimum start time for coherent structures in RootName.cts [seconds]",
        "",
        "====================================================",
        "! NOTE: Do not add or remove any lines in this file!",
        "====================================================",
        "",
    ]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- executable
def find_turbsim(executable: str | os.PathLike | None = None) -> Path:
    """The TurbSim executable: ``executable``, else ``$DFSM_TURBSIM``, else ``turbsim`` on PATH.

    Raises
    ------
    TurbSimError
        Not found or not executable.
    """
    exe = os.fspath(executable) if executable is not None else os.environ.get("DFSM_TURBSIM") or "turbsim"
    if os.sep in exe:
        p = Path(exe).expanduser()
        if p.is_file() and os.access(p, os.X_OK):
            return p.resolve()
        raise TurbSimError(f"TurbSim executable {exe} not found or not executable")
    found = shutil.which(exe)
    if found is None:
        raise TurbSimError(f"TurbSim executable {exe!r} not found on PATH; install TurbSim (OpenFAST v5) "
                           "or set DFSM_TURBSIM")
    return Path(found)


_VERSION = re.compile(r"TurbSim[-_ ]?\(?v?(\d+\.\d+\.\d+[\w.+\-]*)|OpenFAST[-_ ]?v?(\d+\.\d+\.\d+[\w.+\-]*)",
                      re.IGNORECASE)
_versions: dict[str, str] = {}


def turbsim_version(executable: str | os.PathLike | None = None, timeout_s: float = 30.0) -> str:
    """Version TurbSim reports (``turbsim -v``), e.g. ``"5.0.0"``; ``"unknown"`` when it prints none.

    Raises
    ------
    TurbSimError
        The executable is not found.
    """
    exe = str(find_turbsim(executable))
    if exe not in _versions:
        try:
            proc = subprocess.run([exe, "-v"], capture_output=True, timeout=timeout_s, stdin=subprocess.DEVNULL)
            text = (proc.stdout + proc.stderr).decode("latin-1")
        except (OSError, subprocess.TimeoutExpired):
            text = ""
        m = _VERSION.search(text)
        _versions[exe] = next((g for g in m.groups() if g), "unknown") if m else "unknown"
    return _versions[exe]


def run_turbsim(inp: str | os.PathLike, executable: str | os.PathLike | None = None,
                time_limit_s: float = 3600.0) -> Path:
    """Run TurbSim on ``inp`` (in its folder); returns the ``.bts`` it wrote.

    Raises
    ------
    TurbSimError
        TurbSim failed, timed out or wrote no field; the message quotes the end of its output.
    """
    inp = Path(inp).resolve()
    exe = find_turbsim(executable)
    log_path = inp.with_suffix(".log")
    bts = inp.with_suffix(".bts")
    if bts.exists():
        bts.unlink()
    rc, wall, timed_out = run_process([str(exe), inp.name], inp.parent, log_path, time_limit_s)
    tail = _tail(log_path)
    if timed_out:
        raise TurbSimError(f"{inp}: TurbSim did not finish within {time_limit_s:g} s and was killed; last lines:\n{tail}")
    if rc != 0 or not bts.is_file():
        raise TurbSimError(f"{inp}: TurbSim failed (exit status {rc}); last lines:\n{tail}")
    return bts


def _tail(p: Path, n: int = 25) -> str:
    try:
        lines = p.read_bytes().decode("latin-1").splitlines()
    except OSError:
        return "(no log)"
    return "\n".join(lines[-n:])


# ----------------------------------------------------------------------------- .bts
@dataclass
class BTSField:
    """A TurbSim full field (``.bts``): ``u[t, c, iy, iz]`` [m/s], c = 0, 1, 2 (u, v, w).

    ``y`` (lateral, from -width/2) and ``z`` (height above the sea) are the grid coordinates
    [m]; ``hub_height`` and ``mean_wind`` (``u_hub``) as written by TurbSim.
    """

    time: np.ndarray
    y: np.ndarray
    z: np.ndarray
    u: np.ndarray
    hub_height: float
    mean_wind: float

    @property
    def dt(self) -> float:
        return float(self.time[1] - self.time[0])

    def hub_series(self) -> np.ndarray:
        """Longitudinal wind at the grid point nearest to (0, hub height) [m/s]."""
        iy = int(np.argmin(np.abs(self.y)))
        iz = int(np.argmin(np.abs(self.z - self.hub_height)))
        return self.u[:, 0, iy, iz].copy()

    def rotor_average(self, rotor_radius: float = ROTOR_RADIUS) -> np.ndarray:
        """Rotor-averaged longitudinal wind over the rotor disk [m/s], weighted as blade nodes.

        Each grid point inside the disk is weighted by ``1 / r`` (``r`` its distance from the
        hub, floored at half the grid spacing): a uniform density along the radius, like the
        blade nodes OpenFAST's ``RtVAvgxh`` averages over (an area-weighted mean gives the
        outer ring too much weight: on a real run its correlation with the free ``RtVAvgxh``
        was 0.87 against 0.92, its standard deviation 8 % low against 0.1 %).
        """
        yy, zz = np.meshgrid(self.y, self.z - self.hub_height, indexing="ij")
        r = np.hypot(yy, zz)
        inside = r <= float(rotor_radius)
        if not inside.any():
            raise DataError("the TurbSim grid has no point inside the rotor disk")
        h = 0.5 * min(np.diff(self.y).min() if self.y.size > 1 else 1.0, np.diff(self.z).min() if self.z.size > 1 else 1.0)
        wgt = np.where(inside, 1.0 / np.maximum(r, h), 0.0)
        return np.tensordot(self.u[:, 0], wgt, axes=([1, 2], [0, 1])) / wgt.sum()


def read_bts(path: str | os.PathLike) -> BTSField:
    """Read a TurbSim binary full-field file (``.bts``, ``WrADFF``), periodic or not.

    Raises
    ------
    DataError
        Not a TurbSim ``.bts`` file, or truncated.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise DataError(f"{p}: cannot read ({exc.strerror})") from None
    head = "<hiiiiffffff"
    import struct

    size = struct.calcsize(head)
    if len(data) < size + 24 + 4:
        raise DataError(f"{p}: too short for a TurbSim .bts file")
    ident, nz, ny, ntwr, nt, dz, dy, dt, uhub, zhub, z0 = struct.unpack_from(head, data, 0)
    if ident not in (7, 8) or min(nz, ny, nt) <= 0 or ntwr < 0:
        raise DataError(f"{p}: not a TurbSim .bts file (identifier {ident}, grid {ny}x{nz}, {nt} steps)")
    off = size
    scl = np.frombuffer(data, "<f4", 6, off)
    off += 24
    (nchar,) = struct.unpack_from("<i", data, off)
    off += 4 + nchar
    n_grid = nt * (nz * ny + ntwr) * 3
    if len(data) < off + 2 * n_grid:
        raise DataError(f"{p}: truncated ({len(data)} bytes, expected {off + 2 * n_grid})")
    raw = np.frombuffer(data, "<i2", n_grid, off).astype(float).reshape(nt, nz * ny + ntwr, 3)
    slope = scl[0::2].astype(float)
    icpt = scl[1::2].astype(float)
    vals = (raw - icpt) / slope
    grid = vals[:, : nz * ny, :].reshape(nt, nz, ny, 3)  # z outer, y inner in the file
    u = np.transpose(grid, (0, 3, 2, 1))  # -> (t, c, y, z)
    y = dy * np.arange(ny) - 0.5 * dy * (ny - 1)
    z = z0 + dz * np.arange(nz)
    t = dt * np.arange(nt)
    return BTSField(t, y, z, np.ascontiguousarray(u), float(zhub), float(uhub))


# ----------------------------------------------------------------------------- store
class FieldStore:
    """Content-addressed TurbSim fields under ``root``: ``<sha256>.bts`` per (input, version).

    Parameters
    ----------
    root : path-like
        Folder of the fields (created).
    executable : str, optional
        TurbSim executable (see :func:`find_turbsim`).
    rotor_radius : float
        Rotor radius the grid is sized from [m].
    time_limit_s : float
        Wall-clock limit of one TurbSim run [s].
    """

    def __init__(self, root: str | os.PathLike, executable: str | os.PathLike | None = None,
                 rotor_radius: float = ROTOR_RADIUS, time_limit_s: float = 3600.0) -> None:
        self.root = Path(root).expanduser()
        self.executable = executable
        self.rotor_radius = float(rotor_radius)
        self.time_limit_s = float(time_limit_s)
        self._inputs: dict[str, tuple] = {}

    def version(self) -> str:
        return turbsim_version(self.executable)

    def key(self, load_case) -> str:
        """sha256 of the TurbSim input text and the TurbSim version."""
        text = turbsim_input(load_case, self.rotor_radius, description="dfsm_core field")
        return hashlib.sha256(f"turbsim-{self.version()}\n{text}".encode()).hexdigest()

    def path(self, load_case) -> Path:
        return self.root / f"{self.key(load_case)}.bts"

    def ensure(self, load_case) -> Path:
        """The field of ``load_case``: made with TurbSim on first use, then reused.

        Concurrent callers (workers on the same folder) wait on a lock file; the field is
        written under a temporary name and renamed, so a reader never sees a partial file.
        """
        _check_turbsim_case(load_case)
        key = self.key(load_case)
        target = self.root / f"{key}.bts"
        if target.is_file():
            return target
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / f"{key}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if target.is_file():
                return target
            work = Path(tempfile.mkdtemp(prefix=f".{key[:12]}-", dir=self.root))
            try:
                inp = work / "field.inp"
                inp.write_text(turbsim_input(load_case, self.rotor_radius, description="dfsm_core field"))
                t0 = _time.perf_counter()
                bts = run_turbsim(inp, self.executable, self.time_limit_s)
                wall = _time.perf_counter() - t0
                read_bts(bts)  # readable, else TurbSim wrote garbage
                for ext in (".inp", ".sum"):
                    src = work / f"field{ext}"
                    if src.is_file():
                        os.replace(src, self.root / f"{key}{ext}")
                meta = {"load_case": load_case.to_dict(), "turbsim_version": self.version(),
                        "rotor_radius": self.rotor_radius, "wall_s": wall}
                (self.root / f"{key}.json").write_text(json.dumps(meta, indent=1))
                os.replace(bts, target)
            finally:
                shutil.rmtree(work, ignore_errors=True)
        return target

    def inputs(self, load_case) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(t, wind_hub, wind_rotor_free)`` of the load case's field on its own time grid."""
        key = self.key(load_case)
        hit = self._inputs.get(key)
        if hit is None:
            f = read_bts(self.ensure(load_case))
            t = f.time
            hub = f.hub_series()
            rot = f.rotor_average(self.rotor_radius)
            n = int(round(load_case.duration / load_case.dt)) + 1
            if t.size < n:  # periodic field: the last sample repeats the first
                reps = int(math.ceil(n / t.size))
                hub, rot = np.tile(hub, reps)[:n], np.tile(rot, reps)[:n]
            else:
                hub, rot = hub[:n], rot[:n]
            t = load_case.dt * np.arange(n)
            hit = (t, hub, rot)
            if len(self._inputs) > 32:
                self._inputs.pop(next(iter(self._inputs)))
            self._inputs[key] = hit
        return hit[0].copy(), hit[1].copy(), hit[2].copy()


def _check_turbsim_case(load_case) -> None:
    if getattr(load_case, "wind_field", "uniform") != "turbsim":
        raise DFSMError("this load case has uniform wind (wind_field 'uniform'): no TurbSim field")


_STORE: contextvars.ContextVar[FieldStore | None] = contextvars.ContextVar("dfsm_turbsim_store", default=None)
_DEFAULTS: dict[tuple, FieldStore] = {}


def default_store() -> FieldStore:
    """``$DFSM_TURBSIM_STORE`` (default ``~/.cache/dfsm/turbsim``) with ``$DFSM_TURBSIM``."""
    root = os.environ.get("DFSM_TURBSIM_STORE") or str(Path.home() / ".cache" / "dfsm" / "turbsim")
    k = (root, os.environ.get("DFSM_TURBSIM"))
    if k not in _DEFAULTS:
        _DEFAULTS[k] = FieldStore(root)
    return _DEFAULTS[k]


def current_store() -> FieldStore:
    """The store of this context (:func:`use_store`), else :func:`default_store`."""
    return _STORE.get() or default_store()


@contextlib.contextmanager
def use_store(store: FieldStore | str | os.PathLike) -> Iterator[FieldStore]:
    """Use ``store`` for the TurbSim fields inside the block (a team's folder in a worker)."""
    if not isinstance(store, FieldStore):
        store = FieldStore(store)
    token = _STORE.set(store)
    try:
        yield store
    finally:
        _STORE.reset(token)


def field_inputs(load_case) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t, wind_hub, wind_rotor_free)`` of a TurbSim load case from :func:`current_store`."""
    return current_store().inputs(load_case)
