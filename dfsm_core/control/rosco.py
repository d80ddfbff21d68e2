"""The real compiled ROSCO controller, driven through its Bladed-style DISCON interface.

ROSCO (NREL's Reference Open-Source Controller) is a Fortran library exporting::

    SUBROUTINE DISCON(avrSWAP, aviFAIL, accINFILE, avcOUTNAME, avcMSG) BIND(C, NAME='DISCON')
        REAL(C_FLOAT)          avrSWAP(*)    ! swap array, in and out
        INTEGER(C_INT)         aviFAIL       ! out: 0 ok, > 0 warning, < 0 error
        CHARACTER(KIND=C_CHAR) accINFILE(*)  ! parameter file (DISCON.IN) path, NUL-terminated
        CHARACTER(KIND=C_CHAR) avcOUTNAME(*) ! simulation root name (debug files go there)
        CHARACTER(KIND=C_CHAR) avcMSG(*)     ! out: message

:class:`RoscoController` calls it with :mod:`ctypes` for a batch of ``n`` simulations, one
controller per simulation.

Isolation. ROSCO keeps its state in Fortran ``SAVE`` variables of the library, so two
controllers loaded from the same file in one process share (and corrupt) each other's
state, and a library refuses a second initialisation (``status 0``). Every batch member
therefore gets its own copy of the library file, loaded ``RTLD_LOCAL`` and unlinked right
after loading; :meth:`RoscoController.reset` on a used controller loads fresh copies. The
copies lose the wheel's ``$ORIGIN`` run path, so the gfortran runtime bundled in
``site-packages/rosco.libs/`` is preloaded ``RTLD_GLOBAL`` first.

Files. Each controller runs in a private directory (``run_dir``): the parameter file is
copied there (with ``LoggingLevel`` and ``Echo`` set to 0 unless logging is wanted), the
files it names (rotor performance table, open-loop input) are linked beside the copy under
short names so that they still resolve, and the simulation root name points there, so
ROSCO's ``.dbg`` files never land in the caller's working directory. The directory is
removed by :meth:`~RoscoController.close` (unless logging is on: then the debug files are
kept there).

avrSWAP records used (1-based, as in the Bladed/OpenFAST/ROSCO documentation; confirmed in
ROSCO 2.10 ``ReadSetParameters.f90:ReadAvrSWAP``, ``Controllers.f90`` and OpenFAST
``BladedInterface.f90:Fill_avrSWAP``):

========= ===== ========================================================================
record    dir   meaning
========= ===== ========================================================================
1         in    status: 0 first call, 1 subsequent calls, -1 final call
2         in    time [s]
3         in    communication interval ``dt`` [s]
4, 33, 34 in    blade 1, 2, 3 pitch [rad] (read at the first call only; later ROSCO feeds back its command)
14        in    measured shaft power [W] (gen_torque * gen_speed)
15        in    measured electrical power [W]
20        in    generator speed [rad/s]
21        in    rotor speed [rad/s]
23        in    measured generator torque [N·m]
27        in    hub wind speed [m/s]
49        in    size of the ``avcMSG`` buffer (characters, incl. NUL)
50        in    length of ``accINFILE`` + 1 (NUL)
51        in    length of ``avcOUTNAME`` + 1 (NUL)
53        in    tower-top fore-aft acceleration [m/s²]
60        in    rotor azimuth [rad] (integrated here from the rotor speed)
61        in    number of blades (3)
64        in    size of the ``avcOUTNAME`` buffer
66        in    start record of the extended (platform) block: 1001
83        in    nacelle IMU rotational acceleration about y [rad/s²] (``Fl_Mode = 2``)
129       in    size of avrSWAP
1001-1018 in    platform motions, read when ``Ext_Interface = 1`` (sent as 0 here)
42-44     out   blade 1-3 pitch demands [rad]
45        out   collective pitch demand [rad] (= blade 1)
47        out   generator torque demand [N·m]
========= ===== ========================================================================
"""
from __future__ import annotations

import contextlib
import ctypes
import errno
import importlib.util
import logging as _logging
import math
import os
import re
import shutil
import sys
import tempfile
import weakref
from pathlib import Path

import numpy as np

from .._validation import DataError, DimensionError
from .base import Commands, Measurements
from .limits import OperatingLimits

__all__ = [
    "RoscoController",
    "RoscoError",
    "AVRSWAP_SIZE",
    "default_library_path",
    "read_discon_value",
    "forward_stdout",
]

log = _logging.getLogger(__name__)

#: Length of the swap array passed to ROSCO (ROSCO reads records 1001-1018 when
#: ``Ext_Interface = 1``; OpenFAST's extended interface is about 3000 long).
AVRSWAP_SIZE = 3000
_MSG_SIZE = 1024          # characters of avcMSG, NUL included
_N_BLADES = 3

# 0-based avrSWAP indices (record - 1)
_I_STATUS, _I_TIME, _I_DT = 0, 1, 2
_I_PITCH1, _I_PITCH2, _I_PITCH3 = 3, 32, 33
_I_MECH_PWR, _I_ELEC_PWR = 13, 14
_I_GEN_SPEED, _I_ROT_SPEED, _I_GEN_TQ_MEAS = 19, 20, 22
_I_WIND = 26
_I_MSG_LEN, _I_INFILE_LEN, _I_OUTNAME_LEN = 48, 49, 50
_I_TT_ACC = 52
_I_AZIMUTH, _I_NUM_BL = 59, 60
_I_OUTNAME_MAX = 63
_I_EXT_START = 65
_I_NAC_RACC_Y = 82
_I_SWAP_SIZE = 128
_O_BLADE_PITCH = slice(41, 44)
_O_PITCH = 44
_O_GEN_TQ = 46

# inputs written every call, in this order (see _fill)
_INPUT_COLS = np.array([
    _I_TIME, _I_PITCH1, _I_PITCH2, _I_PITCH3, _I_MECH_PWR, _I_ELEC_PWR, _I_GEN_SPEED,
    _I_ROT_SPEED, _I_GEN_TQ_MEAS, _I_WIND, _I_TT_ACC, _I_AZIMUTH, _I_NAC_RACC_Y,
])

# DISCON string parameters that ROSCO resolves relative to the parameter file's folder
_PATH_PARAMS = ("PerfFileName", "OL_Filename", "DLL_FileName", "DLL_InFile")


class RoscoError(RuntimeError):
    """The ROSCO library reported an error (``aviFAIL < 0``); the message is ROSCO's."""


# --------------------------------------------------------------------------- library lookup

def _rosco_package_dir() -> Path | None:
    spec = importlib.util.find_spec("rosco")
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0])


def default_library_path() -> Path:
    """Path of the compiled ROSCO library of the installed ``rosco`` wheel.

    Uses ``rosco.discon_lib_path`` when the package provides it, else
    ``<rosco package>/lib/libdiscon.so``. Raises :class:`FileNotFoundError` naming the
    path looked at when there is none.
    """
    try:  # rosco/__init__.py only searches a few folders (os, sysconfig); it raises if none has the lib
        import rosco  # noqa: PLC0415

        p = getattr(rosco, "discon_lib_path", None)
        if p and Path(p).is_file():
            return Path(p)
    except Exception:  # noqa: BLE001 - a broken/absent package is reported below
        pass
    pkg = _rosco_package_dir()
    if pkg is None:
        raise FileNotFoundError(
            errno.ENOENT,
            "ROSCO library: the 'rosco' package is not installed (pip install rosco --no-deps), "
            "or pass lib_path", "rosco/lib/libdiscon.so",
        )
    ext = {"darwin": ".dylib", "win32": ".dll"}.get(sys.platform, ".so")
    cand = pkg / "lib" / f"libdiscon{ext}"
    if not cand.is_file():
        raise FileNotFoundError(errno.ENOENT, "ROSCO library not found in the rosco package", str(cand))
    return cand


_PRELOADED: dict[str, list[ctypes.CDLL]] = {}


def _runtime_dirs(lib_path: Path) -> list[Path]:
    """Folders that may hold the gfortran runtime bundled with the wheel (``rosco.libs``)."""
    dirs = [lib_path.resolve().parent.parent.parent / "rosco.libs"]  # the wheel's RPATH $ORIGIN/../../rosco.libs
    pkg = _rosco_package_dir()
    if pkg is not None:
        dirs.append(pkg.parent / "rosco.libs")
    out: list[Path] = []
    for d in dirs:
        if d.is_dir() and d not in out:
            out.append(d)
    return out


def _preload_runtime(lib_path: Path) -> None:
    """Load the bundled runtime libraries ``RTLD_GLOBAL`` (once per folder and process).

    Dependency order among them is not known up front, so failed loads are retried after
    the others until no further progress is made.
    """
    for d in _runtime_dirs(lib_path):
        key = str(d)
        if key in _PRELOADED:
            continue
        pending = sorted(p for p in d.iterdir() if ".so" in p.name or p.suffix in (".dylib", ".dll"))
        loaded: list[ctypes.CDLL] = []
        last_err: dict[Path, OSError] = {}
        while pending:
            progress = []
            for p in pending:
                try:
                    loaded.append(ctypes.CDLL(str(p), mode=ctypes.RTLD_GLOBAL))
                    progress.append(p)
                except OSError as exc:
                    last_err[p] = exc
            if not progress:
                break
            pending = [p for p in pending if p not in progress]
        for p in pending:
            log.debug("could not preload %s: %s", p, last_err.get(p))
        _PRELOADED[key] = loaded


def _flush_fortran_units() -> None:
    """Flush every open Fortran unit (ROSCO's debug files) via the gfortran runtime."""
    for libs in _PRELOADED.values():
        for lib in libs:
            fn = getattr(lib, "_gfortran_flush_i4", None)
            if fn is not None:
                fn.argtypes = [ctypes.c_void_p]
                fn.restype = None
                fn(None)  # FLUSH with no unit: all units
                return


@contextlib.contextmanager
def forward_stdout(target: int = 2):
    """Send what is written to file descriptor 1 to ``target`` (default 2, stderr) meanwhile.

    ROSCO (Fortran) prints its banner and warnings straight to the process's stdout, below
    Python's ``sys.stdout``; a command whose stdout must be one JSON document runs the
    controller inside this. Python's and the Fortran runtime's buffers are flushed at both
    ends, so nothing written inside lands on stdout later.
    """
    try:
        sys.stdout.flush()
    except Exception:  # noqa: BLE001 - a closed or replaced stream
        pass
    try:
        saved = os.dup(1)
    except OSError:  # no fd 1 (embedded interpreter): nothing to forward
        yield
        return
    try:
        os.dup2(target, 1)
        yield
    finally:
        try:
            sys.stdout.flush()
        except Exception:  # noqa: BLE001
            pass
        try:
            _flush_fortran_units()
        except Exception:  # noqa: BLE001 - flushing is best effort
            pass
        os.dup2(saved, 1)
        os.close(saved)


def _dlclose(lib: ctypes.CDLL) -> None:
    try:
        import _ctypes  # noqa: PLC0415

        if hasattr(_ctypes, "dlclose"):
            _ctypes.dlclose(lib._handle)
        elif hasattr(_ctypes, "FreeLibrary"):
            _ctypes.FreeLibrary(lib._handle)
    except Exception as exc:  # noqa: BLE001 - unloading is best effort
        log.debug("could not unload ROSCO library copy: %s", exc)


# --------------------------------------------------------------------------- DISCON files

_VALUE_RE = re.compile(r"""^(\s*)("[^"]*"|'[^']*'|\S+)(.*)$""")


def _find_param(lines: list[str], name: str) -> tuple[int, str] | None:
    """Index and raw value token of parameter ``name`` (``value  ! name - text`` lines)."""
    lname = name.lower()
    for i, line in enumerate(lines):
        m = _VALUE_RE.match(line)
        if not m or m.group(2).startswith("!"):
            continue
        words = m.group(3).replace("!", " ! ").split()
        if words and words[0] == "!":
            words = words[1:]
        if words and words[0].lower() == lname:
            return i, m.group(2)
    return None


def read_discon_value(path: str | Path, name: str) -> str | None:
    """Raw value of parameter ``name`` in ROSCO parameter file ``path`` (quotes stripped).

    Returns ``None`` when the file has no such parameter. Only single-valued parameters
    are meaningful (for arrays the first entry is returned).
    """
    lines = Path(path).read_text(errors="replace").splitlines()
    hit = _find_param(lines, name)
    return None if hit is None else hit[1].strip("\"'")


def _int_param(lines: list[str], name: str, default: int = 0) -> int:
    hit = _find_param(lines, name)
    if hit is None:
        return default
    try:
        return int(float(hit[1]))
    except ValueError:
        return default


def _set_param(lines: list[str], name: str, value: str) -> None:
    hit = _find_param(lines, name)
    if hit is None:
        return
    i = hit[0]
    m = _VALUE_RE.match(lines[i])
    lines[i] = f"{m.group(1)}{value}{m.group(3)}"


def _link_or_copy(target: Path, link: Path) -> None:
    try:
        link.symlink_to(target)
    except OSError:
        shutil.copyfile(target, link)


def _prepare_discon(src: Path, dst: Path, level: int | None) -> dict[str, int]:
    """Write the parameter file ROSCO will read; return the modes that matter here.

    ``level`` None keeps the file's LoggingLevel (``Echo`` is switched off with level 0).
    Files the parameter file names (``PerfFileName`` etc.) are resolved as ROSCO resolves
    them (relative to ``src``'s folder) and linked into ``dst``'s folder under a short
    name, which the copy then names: ROSCO truncates string parameters at 200 characters,
    so an absolute path could be cut. Required files are checked here because ROSCO aborts
    the whole process on a missing file instead of reporting an error.
    """
    try:
        lines = src.read_text(errors="replace").splitlines()
    except OSError as exc:
        raise OSError(exc.errno, f"discon_path: cannot read ROSCO parameter file ({exc.strerror})", str(src)) from None
    modes = {k: _int_param(lines, k) for k in ("LoggingLevel", "Echo", "WE_Mode", "OL_Mode", "Ext_Mode",
                                                "Ext_Interface")}
    if level is not None:
        _set_param(lines, "LoggingLevel", str(level))
        if level == 0:
            _set_param(lines, "Echo", "0")
        modes["LoggingLevel"] = level
    required = {"PerfFileName": modes["WE_Mode"] > 0, "OL_Filename": modes["OL_Mode"] > 0,
                "DLL_FileName": modes["Ext_Mode"] > 0}
    for name in _PATH_PARAMS:
        hit = _find_param(lines, name)
        if hit is None:
            continue
        value = hit[1].strip("\"'")
        if value.lower() == "unused" and not required.get(name, False):
            continue
        full = Path(value) if Path(value).is_absolute() else (src.parent / value)
        if not full.is_file():
            if required.get(name, False):
                raise FileNotFoundError(
                    errno.ENOENT,
                    f"{src}: {name} names a file that does not exist (ROSCO would abort the process)",
                    str(full),
                )
            continue
        short = f"{name}{full.suffix}"
        _link_or_copy(full.resolve(), dst.parent / short)
        _set_param(lines, name, f'"{short}"')
    dst.write_text("\n".join(lines) + "\n")
    return modes


# --------------------------------------------------------------------------- controller

class _Member:
    """One loaded private copy of the library."""

    __slots__ = ("lib", "fn", "outname")

    def __init__(self, lib: ctypes.CDLL, outname: ctypes.Array):
        self.lib = lib
        self.fn = lib.DISCON
        self.fn.argtypes = [ctypes.c_void_p] * 5
        self.fn.restype = None
        self.outname = outname


class RoscoController:
    """A batch of ``n`` real ROSCO controllers (compiled library, DISCON interface).

    Implements :class:`dfsm_core.control.base.Controller`. Each batch member runs its own
    copy of the library, so instances (and members) never share state.

    Parameters
    ----------
    discon_path : str or Path
        ROSCO parameter file (``DISCON.IN``). Relative file names inside it (the rotor
        performance table ``PerfFileName``) are resolved against its folder, as ROSCO does.
    dt : float
        Controller sampling period [s] (sent as avrSWAP record 3).
    n : int, default 1
        Number of simulations in the batch.
    lib_path : str or Path, optional
        Compiled ROSCO library; default :func:`default_library_path` (the ``rosco`` wheel).
    logging : bool or int, default False
        ``False``: ROSCO writes no debug files (``LoggingLevel`` and ``Echo`` forced to 0).
        ``True``: keep the file's ``LoggingLevel`` (at least 1). An int 0-3 sets
        ``LoggingLevel``. Debug files ``rosco_<i>.RO.dbg*`` are written into ``run_dir``,
        which :meth:`close` then keeps. Logging costs about 30x per call.
    workdir : str or Path, optional
        Folder in which the private run directory is created (default: the system
        temporary folder).

    Attributes
    ----------
    run_dir : Path
        The private run directory (parameter file copy, debug files).
    parameter_file : Path
        The parameter file ROSCO actually reads (the copy in ``run_dir``).
    calls : int
        Number of DISCON calls made so far (all members), for timing.

    Notes
    -----
    Commands are ROSCO's outputs of the call at time ``t_k``; the plant holds them over
    ``[t_k, t_k + dt)``. ROSCO 2.10 reads the measured pitch only at the first call and
    feeds back its own (actuator-filtered) command afterwards. An instance is not
    thread-safe, but different instances may run in different threads (ctypes releases
    the GIL during the call). ROSCO prints a banner to the process's stdout at every
    initialisation.
    """

    def __init__(self, discon_path, dt: float, n: int = 1, lib_path=None, logging: bool | int = False,
                 workdir=None):
        self._state = "closed"  # so that __del__ works whatever fails below
        self._members: list[_Member] = []
        self._keep_dir = False
        self.logging_level = 0
        self.run_dir: Path | None = None
        try:
            dt = float(dt)
        except (TypeError, ValueError):
            raise ValueError(f"dt must be a number of seconds; got {dt!r}") from None
        if not math.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be a positive, finite step in seconds; got {dt!r}")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n must be a positive integer (batch size); got {n!r}")
        if isinstance(logging, bool):
            level = None if logging else 0
        elif isinstance(logging, (int, np.integer)) and 0 <= int(logging) <= 3:
            level = int(logging)
        else:
            raise ValueError(f"logging must be a bool or a ROSCO LoggingLevel 0-3; got {logging!r}")
        self.dt = dt
        self.n = int(n)

        self.discon_path = Path(discon_path).expanduser().resolve()
        if not self.discon_path.is_file():
            raise FileNotFoundError(errno.ENOENT, "discon_path: ROSCO parameter file not found",
                                    str(self.discon_path))
        try:  # failure band of a closed loop with this controller (overspeed, pitch, power)
            self.limits = OperatingLimits.from_path(self.discon_path)
        except (DataError, ValueError, OSError):
            self.limits = None  # ROSCO itself reports what is wrong with the file
        if lib_path is None:
            self.lib_path = default_library_path().resolve()
        else:
            self.lib_path = Path(lib_path).expanduser().resolve()
            if not self.lib_path.is_file():
                raise FileNotFoundError(errno.ENOENT, "lib_path: ROSCO library not found", str(self.lib_path))
        if workdir is not None:
            workdir = Path(workdir).expanduser()
            if not workdir.is_dir():
                raise FileNotFoundError(errno.ENOENT, "workdir: folder not found", str(workdir))

        self.run_dir = Path(tempfile.mkdtemp(prefix="dfsm_rosco_", dir=workdir)).resolve()
        # backstop for controllers never closed (still alive at interpreter exit, or leaked)
        self._dir_finalizer = weakref.finalize(self, shutil.rmtree, str(self.run_dir), True)
        try:
            self.parameter_file = self.run_dir / "DISCON.IN"
            if len(str(self.parameter_file)) > 900:  # ROSCO keeps the folder in a CHARACTER(1024)
                raise ValueError(f"workdir: path too long for ROSCO ({len(str(self.run_dir))} characters)")
            if level is None:  # logging=True: at least level 1
                lines = self.discon_path.read_text(errors="replace").splitlines()
                level = max(1, _int_param(lines, "LoggingLevel"))
            self._modes = _prepare_discon(self.discon_path, self.parameter_file, level)
            self.logging_level = self._modes["LoggingLevel"]
            self._keep_dir = self.logging_level > 0
            if self._keep_dir:
                self._dir_finalizer.detach()
            self._infile = str(self.parameter_file).encode() + b"\0"
            self._infile_buf = ctypes.create_string_buffer(self._infile, len(self._infile))
            _preload_runtime(self.lib_path)

            self._swap = np.zeros((self.n, AVRSWAP_SIZE), dtype=np.float32)
            self._fail = np.zeros(self.n, dtype=np.int32)
            self._msg = ctypes.create_string_buffer(_MSG_SIZE * self.n)
            self._azimuth = np.zeros(self.n)
            self._block = np.empty((self.n, _INPUT_COLS.size))
            self.calls = 0
            self._load()
        except BaseException:
            self._unload()
            self._cleanup_dir(force=True)
            raise
        self._state = "ready"

    # ------------------------------------------------------------------ loading

    def _load(self) -> None:
        """Load one private copy of the library per member and set the static records."""
        self._unload()
        for i in range(self.n):
            copy = self.run_dir / f"libdiscon_{i:04d}{self.lib_path.suffix}"
            try:
                shutil.copyfile(self.lib_path, copy)
            except OSError as exc:
                raise OSError(exc.errno, f"cannot copy the ROSCO library into {self.run_dir} ({exc.strerror})",
                              str(self.lib_path)) from None
            try:
                lib = ctypes.CDLL(str(copy), mode=ctypes.RTLD_LOCAL)
            except OSError as exc:
                raise OSError(errno.ELIBACC, f"cannot load the ROSCO library ({exc})", str(self.lib_path)) from None
            finally:
                copy.unlink(missing_ok=True)  # the mapping stays valid; nothing left to clean up
            if not hasattr(lib, "DISCON"):
                _dlclose(lib)
                raise OSError(errno.ELIBBAD, "lib_path: library has no DISCON entry point", str(self.lib_path))
            outname = str(self.run_dir / f"rosco_{i:04d}.SrvD").encode()
            buf = ctypes.create_string_buffer(outname, len(outname) + 256)
            self._members.append(_Member(lib, buf))
        s = self._swap
        s[:] = 0.0
        s[:, _I_DT] = self.dt
        s[:, _I_MSG_LEN] = _MSG_SIZE
        s[:, _I_INFILE_LEN] = len(self._infile)  # includes the NUL, as OpenFAST sends it
        s[:, _I_NUM_BL] = _N_BLADES
        s[:, _I_EXT_START] = 1001
        s[:, _I_SWAP_SIZE] = AVRSWAP_SIZE
        for i, m in enumerate(self._members):
            s[i, _I_OUTNAME_LEN] = len(m.outname.value) + 1
            s[i, _I_OUTNAME_MAX] = len(m.outname)
        self._azimuth[:] = 0.0
        base_swap = self._swap.ctypes.data
        base_fail = self._fail.ctypes.data
        base_msg = ctypes.addressof(self._msg)
        row = AVRSWAP_SIZE * self._swap.itemsize
        self._args = [
            (m.fn, base_swap + i * row, base_fail + 4 * i, ctypes.addressof(self._infile_buf),
             ctypes.addressof(m.outname), base_msg + i * _MSG_SIZE)
            for i, m in enumerate(self._members)
        ]

    def _unload(self) -> None:
        if self.logging_level > 0 and self._members:
            _flush_fortran_units()
        for m in self._members:
            _dlclose(m.lib)
        self._members = []
        self._args = []

    # ------------------------------------------------------------------ calls

    def _fill(self, meas: Measurements, status: int) -> None:
        if not isinstance(meas, Measurements):
            raise TypeError(f"meas must be a dfsm_core.control.Measurements; got {type(meas).__name__}")
        if meas.n != self.n:
            raise DimensionError(f"meas holds {meas.n} simulation(s); this controller has n = {self.n}")
        b = self._block  # columns in the order of _INPUT_COLS
        b[:, 0] = meas.time
        b[:, 1] = meas.pitch
        b[:, 2] = meas.pitch
        b[:, 3] = meas.pitch
        np.multiply(meas.gen_torque, meas.gen_speed, out=b[:, 4])
        b[:, 5] = meas.gen_power
        b[:, 6] = meas.gen_speed
        b[:, 7] = meas.rot_speed
        b[:, 8] = meas.gen_torque
        b[:, 9] = meas.wind
        b[:, 10] = meas.tt_acc
        if status == 1:  # azimuth integrated from the rotor speed (ROSCO uses it for IPC/AWC)
            np.multiply(meas.rot_speed, self.dt, out=b[:, 11])
            b[:, 11] += self._azimuth
            np.mod(b[:, 11], 2.0 * np.pi, out=b[:, 11])
        else:
            b[:, 11] = 0.0
        b[:, 12] = meas.nac_rot_acc
        if not np.isfinite(b).all():
            meas.check_finite()
            raise DataError(f"measurements are not finite: {b!r}")
        self._azimuth[:] = b[:, 11]
        self._swap[:, _INPUT_COLS] = b
        self._swap[:, _I_STATUS] = status

    def _call(self, status: int) -> None:
        fail = self._fail
        fail[:] = 0
        for fn, a, b, c, d, e in self._args:
            fn(a, b, c, d, e)
        self.calls += self.n
        if not fail.any():
            return
        if status != -1 and fail.min() < 0:
            self._raise_failure(int(np.flatnonzero(self._fail < 0)[0]), status)
        if fail.max() > 0:
            for i in np.flatnonzero(fail > 0):
                log.debug("ROSCO warning for simulation %d: %s", i, self._message(int(i)))

    def _raise_failure(self, i: int, status: int) -> None:
        """Mark the controller failed and raise ROSCO's error of member ``i``."""
        self._state = "failed"
        raise RoscoError(
            f"ROSCO failed (aviFAIL {int(self._fail[i])}) for simulation {i} of {self.n} at "
            f"t = {float(self._swap[i, _I_TIME]):.6g} s, status {status}: {self._message(i)} "
            f"[parameter file {self.discon_path}]"
        )

    # ------------------------------------------------------------------ compiled loops

    def _entry_points(self) -> list[tuple[int, np.ndarray]]:
        """Per member: the address of its ``DISCON`` and its five arguments (``uint64``).

        For :func:`dfsm_core.simulate.simulate`, which calls the library from compiled code
        on the swap row and buffers of this controller (status 1 calls only; the first and
        the final call stay here). The controller must be running.
        """
        if self._state != "running":
            raise RuntimeError(f"RoscoController is not running (state {self._state!r}); call reset() first")
        return [(int(ctypes.cast(fn, ctypes.c_void_p).value), np.array([a, b, c, d, e], dtype=np.uint64))
                for fn, a, b, c, d, e in self._args]

    def _log_warnings(self, counts) -> None:
        """Log (debug) the warnings members reported in a compiled loop (``counts`` per member)."""
        for i in np.flatnonzero(np.asarray(counts) > 0):
            log.debug("ROSCO warnings for simulation %d in %d call(s), the last: %s", i, int(counts[i]),
                      self._message(int(i)))

    def _message(self, i: int) -> str:
        raw = self._msg.raw[i * _MSG_SIZE:(i + 1) * _MSG_SIZE]
        text = raw.split(b"\0", 1)[0].decode("latin-1").strip()
        return text or "(no message)"

    def _commands(self) -> Commands:
        s = self._swap
        return Commands(
            gen_torque=s[:, _O_GEN_TQ].astype(float),
            pitch=s[:, _O_PITCH].astype(float),
            blade_pitch=s[:, _O_BLADE_PITCH].astype(float),
        )

    # ------------------------------------------------------------------ protocol

    def reset(self, meas: Measurements) -> Commands:
        """Initialise every member at the first sample (ROSCO status 0); return its commands.

        On a controller that has already run, the previous run is ended and fresh library
        copies are loaded (ROSCO cannot be initialised twice).
        """
        if self._state == "closed":
            raise RuntimeError("RoscoController is closed; create a new one")
        if self._state != "ready":
            self._finish()
            self._load()
            self._state = "ready"
        self._fill(meas, 0)
        self._state = "running"
        self._call(0)
        return self._commands()

    def step(self, meas: Measurements) -> Commands:
        """Advance every member to the sample ``meas`` (ROSCO status 1); return the commands."""
        if self._state != "running":
            raise RuntimeError(
                f"RoscoController.step() needs a running controller (state {self._state!r}); call reset() first"
            )
        self._fill(meas, 1)
        self._call(1)
        return self._commands()

    def _finish(self) -> None:
        """Send the final call (status -1) if a run is in progress."""
        if self._state == "running" and self._members:
            self._swap[:, _I_STATUS] = -1
            try:
                self._call(-1)
            except Exception as exc:  # noqa: BLE001 - the run is over anyway
                log.debug("ROSCO final call failed: %s", exc)
        self._state = "finished"

    def close(self) -> None:
        """Send ROSCO's final call, unload the library copies and remove ``run_dir``.

        With logging on, ``run_dir`` (debug files, parameter file copy) is kept. Idempotent.
        """
        if self._state == "closed":
            return
        try:
            self._finish()
            self._unload()
        finally:
            self._state = "closed"
            self._cleanup_dir()

    def _cleanup_dir(self, force: bool = False) -> None:
        if self.run_dir is not None and (force or not self._keep_dir):
            shutil.rmtree(self.run_dir, ignore_errors=True)
        fin = getattr(self, "_dir_finalizer", None)
        if fin is not None:
            fin.detach()

    def __enter__(self) -> "RoscoController":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - never raise from a finalizer
            pass

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has been called."""
        return self._state == "closed"

    def __repr__(self) -> str:
        return (f"RoscoController(discon_path={str(self.discon_path)!r}, dt={self.dt}, n={self.n}, "
                f"state={self._state!r})")
