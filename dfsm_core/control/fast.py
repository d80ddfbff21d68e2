"""A compiled, batched re-implementation of the ROSCO controller (collective pitch and torque).

:class:`FastRosco` reads the same ``DISCON.IN`` as the compiled library
(:class:`~dfsm_core.control.rosco.RoscoController`) and reproduces, for ``n`` simulations at
once, the signal chain ROSCO 2.10 runs at every call
(``DISCON.F90``): ``ReadAvrSWAP`` -> ``SetParameters`` (first call) ->
``PreFilterMeasuredSignals`` -> ``WindSpeedEstimator`` -> ``PowerControlSetpoints`` ->
``ComputeVariablesSetpoints`` -> ``StateMachine`` -> ``SetpointSmoother`` ->
``VariableSpeedControl`` -> ``PitchControl``. The order matters: several blocks use values
of the previous call (setpoint-smoother shift, minimum pitch, filtered wind speed), and
these one-step delays are kept.

The per-call arithmetic is one numba-compiled function,
:func:`dfsm_core._kernels.rosco_member` (one member; :func:`~dfsm_core._kernels.rosco_step`
loops over the batch). This module parses and checks the parameters, discretizes the
blocks (their coefficients) and packs both into the arrays the kernel reads; the
closed-loop engine (:func:`dfsm_core.simulate.simulate`) calls the same kernel inside its
compiled loop for a :class:`~dfsm_core.simulate.DFSMPlant`.

Discretizations (all Tustin/bilinear, as in ROSCO's ``Filters.f90``; ``T = dt``, ``K = 2/T``):

- 1st-order low-pass ``w/(s + w)``: ``y = (w T (u + u1) - (w T - 2) y1) / (2 + w T)``.
- 2nd-order low-pass ``w^2/(s^2 + 2 z w s + w^2)`` with the bilinear coefficients of
  ``SecLPFilter``.
- 1st-order high-pass ``s/(s + w)``: ``y = K/(w+K) (u - u1) - (w-K)/(w+K) y1``.
- notch ``(s^2 + 2 w bn s + w^2)/(s^2 + 2 w bd s + w^2)``.
- PI: ``I += T ki e`` clamped to the output limits (anti-windup), output ``kp e + I``
  clamped; on the first call it returns its initial value ``I0``.
- rate limit: ``y = y1 + clamp((u - y1)/T, r_min, r_max) T``.

Every filter, integrator and rate limiter is initialised at the first call (``reset``) to
its input, like ROSCO's ``iStatus = 0`` call: the first commands are the measured pitch and
the initial torque ``min(VS_RtTq, VS_Rgn2K w^2)`` (or ``VS_RtTq`` above 98 % of
``PC_RefSpd``).

Agreement with the compiled ROSCO 2.10.6 (``tests/unit/test_fast_controller.py``, rigid
rotor on a pitching platform, turbulent wind at 8/12/16 m/s, 120 s at ``dt = 0.01 s``):
RMS differences of about 1e-7 deg pitch, 1e-6 % of rated torque and 1e-8 rpm, i.e. the
32-bit round-off of the swap array through which the library exchanges its signals; the
same holds for every other mode listed in :class:`FastRosco`. One deliberate difference:
where a rate limit is not active FastRosco passes the input exactly, whereas ROSCO's
``y1 + ((u - y1)/dt) dt`` occasionally lands ~1e-21 rad below ``PC_MinPit``; ROSCO's wind
speed estimator then restarts for one call (``WE_Op = 0``), which below rated moves its
torque by up to ~2 % of rated for some seconds. FastRosco has no such round-off events.
"""
from __future__ import annotations

import math
import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np

from .. import _kernels as K
from .._validation import DataError, DFSMError, DimensionError
from ..turbine import RotorPerformance, read_rotor_performance
from .base import Commands, Measurements
from .discon import DisconFile, read_discon
from .limits import OperatingLimits

__all__ = ["FastRosco", "FastRoscoError", "WIND_ESTIMATORS"]

#: Accepted values of ``FastRosco(wind_estimator=...)``.
WIND_ESTIMATORS: tuple[str, ...] = ("discon", "measured")

# modes that change pitch or torque and are not implemented: (parameter, allowed values)
_UNSUPPORTED: tuple[tuple[str, tuple[int, ...], str], ...] = (
    ("IPC_ControlMode", (0,), "individual pitch control"),
    ("Y_ControlMode", (0, 1), "yaw-by-IPC"),
    ("VS_FBP", (0,), "fixed-blade-pitch region-3 torque control"),
    ("TRA_Mode", (0,), "tower resonance avoidance"),
    ("SU_Mode", (0,), "start-up"),
    ("SD_Mode", (0,), "shut-down"),
    ("OL_Mode", (0,), "open-loop control"),
    ("PF_Mode", (0,), "pitch actuator faults"),
    ("AWC_Mode", (0,), "active wake control"),
    ("Ext_Mode", (0,), "external controller"),
    ("ZMQ_Mode", (0,), "ZeroMQ set points"),
)


class FastRoscoError(DFSMError):
    """A DISCON parameter is missing or invalid, or selects a mode FastRosco does not implement.

    Subclasses :class:`ValueError`; the message names the parameter and the file.
    """


# --------------------------------------------------------------------------- blocks
# The blocks only hold their discretized coefficients; the arithmetic (and every state) is
# in the compiled control law, dfsm_core._kernels.rosco_member.

def _coefficient_rows(values, n: int) -> np.ndarray:
    """Coefficients as rows of 6: one row if they are scalars, one per member if any is an array."""
    arrs = [np.asarray(v, dtype=float) for v in values]
    rows = 1 if all(a.size == 1 for a in arrs) else n
    out = np.zeros((rows, 6))
    for j, a in enumerate(arrs):
        out[:, j] = np.broadcast_to(a.ravel() if a.size > 1 else a.reshape(()), (rows,))
    return out


class _LPF1:
    """1st-order low-pass ``w/(s + w)`` (ROSCO ``LPFilter``): ``(1/(2 + wT), wT - 2, wT)``."""

    __slots__ = ("_c", "_a0", "_b")

    def __init__(self, dt: float, wc, n=None) -> None:
        self._c = 1.0 / (2.0 + wc * dt)
        self._a0 = wc * dt - 2.0
        self._b = wc * dt

    def coefficients(self, n: int = 1) -> np.ndarray:
        return _coefficient_rows((self._c, self._a0, self._b), n)


class _LPF2:
    """2nd-order low-pass ``w^2/(s^2 + 2 z w s + w^2)`` (ROSCO ``SecLPFilter``).

    ``wc`` and ``zeta`` may be arrays of shape ``(n,)`` (one filter per member).
    """

    __slots__ = ("_c", "_a1", "_a0", "_b2", "_b1", "_b0")

    def __init__(self, dt: float, wc, zeta, n=None) -> None:
        d2w2 = dt**2 * wc**2
        a2 = d2w2 + 4.0 + 4.0 * zeta * wc * dt
        self._c = 1.0 / a2
        self._a1 = 2.0 * d2w2 - 8.0
        self._a0 = d2w2 + 4.0 - 4.0 * zeta * wc * dt
        self._b2 = d2w2
        self._b1 = 2.0 * d2w2
        self._b0 = d2w2

    def coefficients(self, n: int = 1) -> np.ndarray:
        return _coefficient_rows((self._c, self._a1, self._a0, self._b2, self._b1, self._b0), n)


class _HPF:
    """1st-order high-pass ``s/(s + w)`` (ROSCO ``HPFilter``): ``(K/(w + K), (w - K)/(w + K))``."""

    __slots__ = ("_k", "_c")

    def __init__(self, dt: float, wc: float, n=None) -> None:
        k = 2.0 / dt
        self._k = k / (wc + k)
        self._c = (wc - k) / (wc + k)

    def coefficients(self, n: int = 1) -> np.ndarray:
        return _coefficient_rows((self._k, self._c), n)


class _Notch:
    """Notch ``(s^2 + 2 w bn s + w^2)/(s^2 + 2 w bd s + w^2)`` (ROSCO ``NotchFilter``)."""

    __slots__ = ("_b2", "_b1", "_b0", "_a1", "_a0")

    def __init__(self, dt: float, w: float, beta_num: float, beta_den: float, n=None) -> None:
        k = 2.0 / dt
        den = k**2 + 2.0 * w * beta_den * k + w**2
        self._b2 = (k**2 + 2.0 * w * beta_num * k + w**2) / den
        self._b1 = (2.0 * w**2 - 2.0 * k**2) / den
        self._b0 = (k**2 - 2.0 * w * beta_num * k + w**2) / den
        self._a1 = (2.0 * w**2 - 2.0 * k**2) / den
        self._a0 = (k**2 - 2.0 * w * beta_den * k + w**2) / den

    def coefficients(self, n: int = 1) -> np.ndarray:
        return _coefficient_rows((self._b2, self._b1, self._b0, self._a1, self._a0), n)


class _PitchSchedule:
    """The pitch PI's gain schedule: ``angles`` (n_gs,), ``kp`` and ``ki`` (1 or n, n_gs).

    The packing reads these three attributes of ``FastRosco._pi_pc``, so a subclass may put
    an object with per-member tables (``kp``, ``ki`` of shape ``(n, n_gs)``) there.
    """

    __slots__ = ("angles", "kp", "ki")

    def __init__(self, angles, kp, ki) -> None:
        self.angles = np.asarray(angles, dtype=float)
        self.kp = np.atleast_2d(np.asarray(kp, dtype=float))
        self.ki = np.atleast_2d(np.asarray(ki, dtype=float))


class _CpTable:
    """The rotor's ``Cp(tsr, pitch)`` table in the layout of the compiled clamped bilinear lookup."""

    __slots__ = ("pitch", "tsr", "_flat", "_dflat", "max_pitch")

    def __init__(self, rotor: RotorPerformance) -> None:
        self.pitch = np.ascontiguousarray(rotor.pitch, dtype=float)
        self.tsr = np.ascontiguousarray(rotor.tsr, dtype=float)
        cp = np.asarray(rotor.cp, dtype=float)          # (n_tsr, n_pitch)
        if self.pitch.size < 2 or self.tsr.size < 2 or np.any(np.diff(self.pitch) <= 0) \
                or np.any(np.diff(self.tsr) <= 0):
            raise DataError(f"{rotor.source}: rotor table axes must be strictly increasing, >= 2 points")
        self._flat = np.ascontiguousarray(cp.ravel())
        # Cp rows interpolated along pitch need T[i, j] and T[i, j+1] - T[i, j]
        self._dflat = np.ascontiguousarray(
            np.concatenate([np.diff(cp, axis=1), np.zeros((cp.shape[0], 1))], axis=1).ravel())
        self.max_pitch = float(self.pitch[-1])

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Pitch axis, TSR axis, values (flattened (n_tsr, n_pitch)) and differences along pitch."""
        return self.pitch, self.tsr, self._flat, self._dflat


class _KernelData(NamedTuple):
    """Everything the compiled control law reads and updates (layout in dfsm_core._kernels)."""

    P: np.ndarray      # float parameters (P_*)
    MI: np.ndarray     # modes and layout (M_*)
    FC: np.ndarray     # coefficients, rows of 6: filters (F_*), notches, floating low-pass (1 or n)
    TB: np.ndarray     # tables, one per row (zero-padded; lengths in MI)
    S: np.ndarray      # state of each member, then its notch states and internal signals


# --------------------------------------------------------------------------- parameters

_MISSING = object()


class _Params:
    """Typed access to a DisconFile with errors naming the parameter and the file."""

    def __init__(self, d: DisconFile) -> None:
        self.d = d
        self.src = d.source

    def err(self, name: str, msg: str) -> FastRoscoError:
        return FastRoscoError(f"{self.src}: parameter {name!r} {msg}")

    def _get(self, name: str, default: Any):
        if name in self.d:
            return self.d[name]
        if default is _MISSING:
            raise self.err(name, "is missing (FastRosco needs it with the modes this file selects)")
        return default

    def int(self, name: str, default: Any = _MISSING) -> int:
        v = self._get(name, default)
        if isinstance(v, np.ndarray):
            v = v.ravel()[0] if v.size else default
        if isinstance(v, str) or not float(v).is_integer():
            raise self.err(name, f"must be an integer; got {v!r}")
        return int(v)

    def float(self, name: str, default: Any = _MISSING) -> float:
        v = self._get(name, default)
        if isinstance(v, np.ndarray):
            if v.size != 1:
                raise self.err(name, f"must be a single number; got {v.size} values")
            v = v.ravel()[0]
        if isinstance(v, str):
            raise self.err(name, f"must be a number; got text {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.err(name, f"must be finite; got {v!r}")
        return v

    def array(self, name: str, size: int | None = None, default: Any = _MISSING) -> np.ndarray:
        v = self._get(name, default)
        if isinstance(v, str):
            raise self.err(name, f"must hold numbers; got text {v!r}")
        a = np.atleast_1d(np.asarray(v, dtype=float)).ravel()
        if size is not None and a.size < size:
            raise self.err(name, f"has {a.size} value(s); expected {size}")
        a = a[:size] if size is not None else a
        if not np.all(np.isfinite(a)):
            raise self.err(name, "holds NaN or inf")
        return a.copy()

    def increasing(self, name: str, a: np.ndarray) -> np.ndarray:
        if a.size > 1 and np.any(np.diff(a) <= 0):
            raise self.err(name, "must be strictly increasing (ROSCO interp1d)")
        return a


def _load_params(d: DisconFile, strict: bool) -> SimpleNamespace:
    p = _Params(d)
    c = SimpleNamespace(source=p.src)
    # ---- modes
    for name, allowed, what in _UNSUPPORTED:
        v = p.int(name, 0)
        if v not in allowed:
            msg = (f"{p.src}: parameter {name!r} = {v} selects {what}, which FastRosco does not "
                   f"implement (allowed: {', '.join(map(str, allowed))})")
            if strict:
                raise FastRoscoError(msg + "; pass strict=False to ignore it")
            warnings.warn(msg + "; ignored (treated as off)", RuntimeWarning, stacklevel=3)
    c.F_LPFType = p.int("F_LPFType")
    c.VS_ControlMode = p.int("VS_ControlMode")
    c.VS_ConstPower = p.int("VS_ConstPower", 0)
    c.PC_ControlMode = p.int("PC_ControlMode")
    c.SS_Mode = p.int("SS_Mode", 0)
    c.PRC_Mode = p.int("PRC_Mode", 0)
    c.WE_Mode = p.int("WE_Mode", 0)
    c.PS_Mode = p.int("PS_Mode", 0)
    c.Fl_Mode = p.int("Fl_Mode", 0) if "Fl_Mode" in d else p.int("FL_Mode", 0)
    c.TD_Mode = p.int("TD_Mode", 0)
    c.PA_Mode = p.int("PA_Mode", 0)
    for name, lo, hi in (("F_LPFType", 1, 2), ("VS_ControlMode", 0, 4), ("VS_ConstPower", 0, 1),
                         ("PC_ControlMode", 0, 1), ("SS_Mode", 0, 1), ("PRC_Mode", 0, 2),
                         ("WE_Mode", 0, 2), ("PS_Mode", 0, 3), ("Fl_Mode", 0, 2), ("TD_Mode", 0, 1),
                         ("PA_Mode", 0, 2)):
        v = getattr(c, name)
        if not lo <= v <= hi:
            raise p.err(name, f"must be between {lo} and {hi}; got {v}")
    # ---- filters
    c.F_LPFCornerFreq = p.float("F_LPFCornerFreq")
    if c.F_LPFCornerFreq <= 0:
        raise p.err("F_LPFCornerFreq", f"must be > 0; got {c.F_LPFCornerFreq}")
    c.F_LPFDamping = p.float("F_LPFDamping") if c.F_LPFType == 2 else 0.0
    if c.F_LPFType == 2 and c.F_LPFDamping <= 0:
        raise p.err("F_LPFDamping", f"must be > 0; got {c.F_LPFDamping}")
    n_notch = p.int("F_NumNotchFilts", 0)
    if n_notch > 0:
        freqs = p.array("F_NotchFreqs", n_notch)
        bnum = p.array("F_NotchBetaNum", n_notch)
        bden = p.array("F_NotchBetaDen", n_notch)
        if np.any(freqs <= 0):
            raise p.err("F_NotchFreqs", "must be > 0")
        if np.any(bden <= 0):
            raise p.err("F_NotchBetaDen", "must be > 0")
    c.gen_notches = []
    c.twr_notches = []
    for count, ind, out in (("F_GenSpdNotch_N", "F_GenSpdNotch_Ind", c.gen_notches),
                            ("F_TwrTopNotch_N", "F_TwrTopNotch_Ind", c.twr_notches)):
        k = p.int(count, 0) if n_notch > 0 else 0
        if k > 0:
            idx = p.array(ind, k)
            for i in idx:
                if not (float(i).is_integer() and 1 <= i <= n_notch):
                    raise p.err(ind, f"index {i:g} is not in 1..F_NumNotchFilts = {n_notch}")
                j = int(i) - 1
                out.append((float(freqs[j]), float(bnum[j]), float(bden[j])))
    c.F_SSCornerFreq = p.float("F_SSCornerFreq") if c.SS_Mode == 1 else 0.0
    if c.SS_Mode == 1 and c.F_SSCornerFreq <= 0:
        raise p.err("F_SSCornerFreq", f"must be > 0; got {c.F_SSCornerFreq}")
    c.F_WECornerFreq = p.float("F_WECornerFreq")
    if c.F_WECornerFreq <= 0:
        raise p.err("F_WECornerFreq", f"must be > 0; got {c.F_WECornerFreq}")
    if c.Fl_Mode > 0:
        c.F_FlCornerFreq = p.array("F_FlCornerFreq", 2)
        c.F_FlHighPassFreq = p.float("F_FlHighPassFreq")
        if np.any(c.F_FlCornerFreq <= 0):
            raise p.err("F_FlCornerFreq", f"must be > 0; got {c.F_FlCornerFreq.tolist()}")
        if c.F_FlHighPassFreq <= 0:
            raise p.err("F_FlHighPassFreq", f"must be > 0; got {c.F_FlHighPassFreq}")
    c.F_VSRefSpdCornerFreq = p.float("F_VSRefSpdCornerFreq") if c.VS_ControlMode >= 2 else 0.0
    # ---- pitch
    if c.PC_ControlMode > 0:
        ng = p.int("PC_GS_n")
        if ng < 1:
            raise p.err("PC_GS_n", f"must be >= 1; got {ng}")
        c.PC_GS_angles = p.increasing("PC_GS_angles", p.array("PC_GS_angles", ng))
        c.PC_GS_KP = p.array("PC_GS_KP", ng)
        c.PC_GS_KI = p.array("PC_GS_KI", ng)
        c.PC_MaxPit = p.float("PC_MaxPit")
        c.PC_MinPit = p.float("PC_MinPit")
        c.PC_MaxRat = p.float("PC_MaxRat")
        c.PC_MinRat = p.float("PC_MinRat")
        c.PC_RefSpd = p.float("PC_RefSpd")
        c.PC_FinePit = p.float("PC_FinePit")
        c.PC_Switch = p.float("PC_Switch")
        if c.PC_MinPit >= c.PC_MaxPit:
            raise p.err("PC_MinPit", f"({c.PC_MinPit}) must be less than PC_MaxPit ({c.PC_MaxPit})")
        if c.PC_MaxRat <= 0:
            raise p.err("PC_MaxRat", f"must be > 0; got {c.PC_MaxRat}")
        if c.PC_MinRat >= 0:
            raise p.err("PC_MinRat", f"must be < 0; got {c.PC_MinRat}")
        if c.PC_RefSpd <= 0:
            raise p.err("PC_RefSpd", f"must be > 0; got {c.PC_RefSpd}")
    else:  # ROSCO reads them optionally; defaults keep the arithmetic defined
        c.PC_GS_angles = np.zeros(1)
        c.PC_GS_KP = np.zeros(1)
        c.PC_GS_KI = np.zeros(1)
        c.PC_MaxPit = p.float("PC_MaxPit", 1.5708)
        c.PC_MinPit = p.float("PC_MinPit", 0.0)
        c.PC_MaxRat = p.float("PC_MaxRat", 1.0)
        c.PC_MinRat = p.float("PC_MinRat", -1.0)
        c.PC_RefSpd = p.float("PC_RefSpd", p.float("VS_RefSpd"))
        c.PC_FinePit = p.float("PC_FinePit", 0.0)
        c.PC_Switch = p.float("PC_Switch", 0.0)
    # ---- torque
    c.VS_GenEff = p.float("VS_GenEff") / 100.0
    if not 0 < c.VS_GenEff <= 1.0:
        raise p.err("VS_GenEff", f"must be in (0, 100] %; got {c.VS_GenEff * 100}")
    c.VS_ArSatTq = p.float("VS_ArSatTq") if c.VS_ControlMode == 1 else p.float("VS_ArSatTq", 0.0)
    c.VS_MaxRat = p.float("VS_MaxRat")
    c.VS_MaxTq = p.float("VS_MaxTq")
    c.VS_MinTq = p.float("VS_MinTq")
    c.VS_MinOMSpd = p.float("VS_MinOMSpd", 0.0)
    c.VS_Rgn2K = p.float("VS_Rgn2K") if c.VS_ControlMode != 2 else p.float("VS_Rgn2K", 0.0)
    c.VS_RtPwr = p.float("VS_RtPwr")
    c.VS_RtTq = p.float("VS_RtTq")
    c.VS_RefSpd = p.float("VS_RefSpd")
    vs_n = p.int("VS_n", 1)
    c.VS_KP = float(p.array("VS_KP", max(vs_n, 1))[0])
    c.VS_KI = float(p.array("VS_KI", max(vs_n, 1))[0])
    c.VS_TSRopt = p.float("VS_TSRopt") if c.VS_ControlMode >= 2 else 0.0
    if c.VS_MaxRat <= 0:
        raise p.err("VS_MaxRat", f"must be > 0; got {c.VS_MaxRat}")
    if c.VS_MaxTq < c.VS_RtTq:
        raise p.err("VS_MaxTq", f"({c.VS_MaxTq}) must not be less than VS_RtTq ({c.VS_RtTq})")
    if c.VS_Rgn2K < 0:
        raise p.err("VS_Rgn2K", f"must not be negative; got {c.VS_Rgn2K}")
    if c.VS_KP > 0 or c.VS_KI > 0:
        raise p.err("VS_KP" if c.VS_KP > 0 else "VS_KI", "must not be positive (ROSCO sign convention)")
    if c.VS_ControlMode in (3, 4) and c.VS_Rgn2K <= 0:
        raise p.err("VS_Rgn2K", f"must be > 0 with VS_ControlMode = {c.VS_ControlMode}")
    c.VS_MinOMTq = c.VS_Rgn2K * c.VS_MinOMSpd**2
    c.VS_MaxOMTq = c.VS_Rgn2K * c.VS_RefSpd**2
    # ---- setpoint smoother
    c.SS_VSGain = p.float("SS_VSGain") if c.SS_Mode == 1 else 0.0
    c.SS_PCGain = p.float("SS_PCGain") if c.SS_Mode == 1 else 0.0
    # ---- power reference
    c.PRC_R_Speed = c.PRC_R_Torque = c.PRC_R_Pitch = 1.0
    c.PRC_Min_Pitch = c.PC_FinePit
    if c.PRC_Mode == 2:
        comm = p.int("PRC_Comm", 0)
        if comm != 0:
            msg = f"{p.src}: parameter 'PRC_Comm' = {comm} (open-loop/ZeroMQ power reference) is not implemented"
            if strict:
                raise FastRoscoError(msg + "; pass strict=False to use the constant PRC_R_* values")
            warnings.warn(msg + "; the constant PRC_R_* values are used", RuntimeWarning, stacklevel=3)
        c.PRC_R_Speed = p.float("PRC_R_Speed", 1.0)
        c.PRC_R_Torque = p.float("PRC_R_Torque", 1.0)
        c.PRC_R_Pitch = p.float("PRC_R_Pitch", 1.0)
        if c.PRC_R_Pitch != 1.0:
            nt = p.int("PRC_Table_n")
            r_tab = p.increasing("PRC_R_Table", p.array("PRC_R_Table", nt))
            c.PRC_Min_Pitch = float(np.interp(c.PRC_R_Pitch, r_tab, p.array("PRC_Pitch_Table", nt)))
        else:
            c.PRC_Min_Pitch = c.PC_FinePit  # interp of an unread table: ROSCO gives the fine pitch here
            if "PRC_R_Table" in d and "PRC_Pitch_Table" in d and p.int("PRC_Table_n", 0) > 0:
                nt = p.int("PRC_Table_n")
                c.PRC_Min_Pitch = float(np.interp(1.0, p.array("PRC_R_Table", nt), p.array("PRC_Pitch_Table", nt)))
    if c.PRC_Mode == 1:
        nprc = p.int("PRC_n")
        c.PRC_LPF_Freq = p.float("PRC_LPF_Freq")
        c.PRC_WindSpeeds = p.increasing("PRC_WindSpeeds", p.array("PRC_WindSpeeds", nprc))
        c.PRC_GenSpeeds = p.array("PRC_GenSpeeds", nprc)
    # ---- wind speed estimator
    c.WE_BladeRadius = p.float("WE_BladeRadius")
    c.WE_GearboxRatio = p.float("WE_GearboxRatio", 1.0)
    c.WE_Gamma = p.float("WE_Gamma") if c.WE_Mode == 1 else p.float("WE_Gamma", 0.0)
    c.WE_Jtot = p.float("WE_Jtot") if c.WE_Mode > 0 else 0.0
    c.WE_RhoAir = p.float("WE_RhoAir") if c.WE_Mode == 2 else p.float("WE_RhoAir", 1.225)
    if c.WE_Mode == 2:
        nfo = p.int("WE_FOPoles_N")
        c.WE_FOPoles_v = p.increasing("WE_FOPoles_v", p.array("WE_FOPoles_v", nfo))
        c.WE_FOPoles = p.array("WE_FOPoles", nfo)
    # ---- tower damper
    if c.TD_Mode > 0:
        c.FA_KI = p.float("FA_KI")
        c.FA_HPFCornerFreq = p.float("FA_HPFCornerFreq")
        c.FA_IntSat = p.float("FA_IntSat")
    # ---- peak shaving
    if c.PS_Mode > 0:
        nps = p.int("PS_BldPitchMin_N")
        c.PS_WindSpeeds = p.increasing("PS_WindSpeeds", p.array("PS_WindSpeeds", nps))
        c.PS_BldPitchMin = p.array("PS_BldPitchMin", nps)
    # ---- floating
    fl_n = p.int("Fl_n", 1) or 1
    if c.Fl_Mode > 0:
        c.Fl_Kp = p.array("Fl_Kp", fl_n)
        c.Fl_U = p.increasing("Fl_U", p.array("Fl_U", fl_n)) if fl_n > 1 else np.zeros(1)
    else:
        c.Fl_Kp = np.zeros(1)
        c.Fl_U = np.zeros(1)
    # ---- pitch actuator
    if c.PA_Mode > 0:
        c.PA_CornerFreq = p.float("PA_CornerFreq")
        c.PA_Damping = p.float("PA_Damping") if c.PA_Mode == 2 else 0.0
        if c.PA_CornerFreq <= 0:
            raise p.err("PA_CornerFreq", f"must be > 0; got {c.PA_CornerFreq}")
    return c


# --------------------------------------------------------------------------- controller

class FastRosco:
    """Batched ROSCO-compatible collective-pitch and torque controller for ``n`` simulations.

    Implements :class:`dfsm_core.control.base.Controller`: one :meth:`step` advances all
    ``n`` controllers in one call of the compiled control law (a loop over the batch in
    machine code, see the module docstring). Member ``i`` of a batch computes exactly what a controller
    with ``n = 1`` computes on the same measurements. It reads the ROSCO 2.10 ``DISCON.IN``
    and follows the compiled library's call sequence and one-step delays (see the module
    docstring), so on the IEA-15 UMaineSemi file it reproduces
    :class:`~dfsm_core.control.rosco.RoscoController` to about single-precision round-off
    (the library exchanges 32-bit floats).

    Implemented (DISCON parameters in brackets):

    - generator/rotor speed low-pass filter, 1st or 2nd order [``F_LPFType``,
      ``F_LPFCornerFreq``, ``F_LPFDamping``], generator-speed notch filters
      [``F_NumNotchFilts``, ``F_NotchFreqs``, ``F_NotchBetaNum/Den``, ``F_GenSpdNotch_N/Ind``];
    - wind speed estimate [``WE_Mode``]: 0 low-pass filtered hub wind (``F_WECornerFreq/10``),
      1 immersion & invariance estimator, 2 ROSCO's 3-state extended Kalman filter on the
      rotor performance table [``PerfFileName``, ``WE_FOPoles*``, ``WE_Jtot``, ...]; the
      estimate is low-pass filtered [``F_WECornerFreq``] for peak shaving and the ``Fl_Kp``
      schedule, like ROSCO;
    - torque control [``VS_ControlMode``]: 0 off; 1 ``VS_Rgn2K w^2`` with PI transitions
      (regions 1.5/2.5) and ROSCO's state machine [``VS_ArSatTq``, ``VS_MinOMSpd``,
      ``PC_Switch``]; 2 tip-speed-ratio tracking PI on the estimated wind [``VS_TSRopt``,
      ``F_VSRefSpdCornerFreq``]; 3 power-based and 4 torque-based TSR tracking; constant
      torque or constant power above rated [``VS_ConstPower``]; limits [``VS_MinTq``,
      ``VS_MaxTq``, ``VS_RtTq``, ``VS_MaxRat``]; generator efficiency [``VS_GenEff``] in the
      constant-power torque;
    - setpoint smoothing between the torque and pitch loops [``SS_Mode``, ``SS_VSGain``,
      ``SS_PCGain``, ``F_SSCornerFreq``];
    - gain-scheduled PI pitch control on the filtered generator-speed error [``PC_GS_*``,
      ``PC_RefSpd``], scheduled on the previous pitch command low-pass filtered at
      ``F_LPFCornerFreq/4`` (ROSCO 2.10 ``BlPitchCMeasF``), anti-windup between the minimum
      pitch and ``PC_MaxPit``;
    - minimum pitch / peak shaving [``PS_Mode``, ``PS_WindSpeeds``, ``PS_BldPitchMin``] on the
      filtered wind estimate; power reference [``PRC_Mode`` 1 (speed table) and 2 with
      constant ``PRC_R_*``];
    - floating feedback [``Fl_Mode``]: 1 tower-top fore-aft acceleration ``tt_acc``, 2
      nacelle rotational acceleration ``nac_rot_acc``; 2nd-order low-pass
      [``F_FlCornerFreq``], high-pass [``F_FlHighPassFreq``], tower-top notches
      [``F_TwrTopNotch_*``], integrated to a velocity and fed back with ``Fl_Kp`` (scheduled
      on ``Fl_U`` when ``Fl_n > 1``); tower damper [``TD_Mode``];
    - pitch saturation and rate limits [``PC_MinPit``, ``PC_MaxPit``, ``PC_MinRat``,
      ``PC_MaxRat``] and the pitch actuator model [``PA_Mode`` 1/2, ``PA_CornerFreq``,
      ``PA_Damping``].

    Simplifications with respect to the compiled ROSCO:

    - collective pitch only: no IPC / yaw-by-IPC, no fixed-blade-pitch torque modes
      (``VS_FBP``), no start-up or shut-down sequences, no open-loop inputs, no pitch
      faults, active wake control, tower resonance avoidance, external/ZeroMQ
      controllers (such files are refused unless ``strict=False``); yaw, flap, cable and
      structural control are ignored (they do not act on pitch or torque);
    - the nacelle vane and heading are taken as 0 (as :class:`RoscoController` sends them);
    - ``wind_estimator="measured"`` replaces ROSCO's estimate (``WE_Mode``) by the measured
      hub wind ``Measurements.wind`` (instantaneous): TSR tracking and peak shaving then use
      the measured wind, and no rotor performance table is needed;
    - ``PC_ControlMode = 0`` commands ``PC_FinePit`` (the compiled ROSCO then writes no pitch
      command at all);
    - the derivative gains ``PC_GS_KD``/``PC_GS_TF`` are read but unused, as in ROSCO 2.10.

    Like ROSCO 2.10, the controller ignores ``Measurements.pitch`` after the first call and
    feeds back its own (actuator-filtered) command; it reads ``Measurements.gen_power`` as
    the electrical power (setpoint smoother, ``VS_ControlMode = 3``). ``gen_torque`` and
    ``rot_speed`` enter as in ROSCO (``rot_speed`` only through the wind speed estimator).

    Cost (one core): about 6 us per :meth:`step` for ``n = 1`` (mostly Python: the
    measurements, the call) and 0.15-0.25 us per member at ``n = 100``; inside the engine's
    compiled loop (:func:`dfsm_core.simulate.simulate` with a
    :class:`~dfsm_core.simulate.DFSMPlant`) about 0.15 us per member and step. The compiled
    library costs about 5 us per call. The first use compiles the law (numba, cached on
    disk; see :mod:`dfsm_core._kernels`).

    Parameters
    ----------
    discon : str, Path or DisconFile
        ROSCO parameter file (or a parsed one, e.g. from
        :meth:`DisconFile.with_values`). ``PerfFileName`` is resolved against the file's
        folder, as ROSCO does.
    dt : float
        Sampling period [s].
    n : int, default 1
        Number of simulations in the batch.
    rotor : RotorPerformance, optional
        Rotor performance table for the wind speed estimator (``WE_Mode`` 1, 2); default
        the file ``PerfFileName`` names. Not needed with ``wind_estimator="measured"``.
    wind_estimator : {"discon", "measured"}, default "discon"
        ``"discon"``: the estimator the file selects (``WE_Mode``); ``"measured"``: the
        measured hub wind (see above).
    strict : bool, default True
        Refuse files that enable modes acting on pitch/torque that are not implemented;
        ``False`` ignores them with a :class:`RuntimeWarning`.

    Attributes
    ----------
    n : int
        Batch size.
    dt : float
        Sampling period [s].
    params : types.SimpleNamespace
        The parameters in use (SI; ``VS_GenEff`` as a fraction).
    source : str
        The DISCON file the parameters came from.

    Raises
    ------
    FastRoscoError
        A parameter is missing, invalid, or selects an unsupported mode (named with the file).
    DataError
        The DISCON file or the rotor performance table cannot be read.
    ValueError
        ``dt``, ``n`` or ``wind_estimator`` is invalid.

    Examples
    --------
    >>> ctrl = FastRosco("DISCON.IN", dt=0.01, n=100)          # doctest: +SKIP
    >>> cmd = ctrl.reset(meas0)                                  # doctest: +SKIP
    >>> cmd = ctrl.step(meas1)  # cmd.pitch [rad], cmd.gen_torque [N m], shape (100,)  # doctest: +SKIP
    """

    def __init__(self, discon: str | Path | DisconFile, dt: float, n: int = 1, *,
                 rotor: RotorPerformance | None = None, wind_estimator: str = "discon",
                 strict: bool = True) -> None:
        try:
            dt = float(dt)
        except (TypeError, ValueError):
            raise ValueError(f"dt must be a number of seconds; got {dt!r}") from None
        if not math.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be a positive, finite step in seconds; got {dt!r}")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n must be a positive integer (batch size); got {n!r}")
        if wind_estimator not in WIND_ESTIMATORS:
            raise ValueError(f"wind_estimator must be one of {WIND_ESTIMATORS}; got {wind_estimator!r}")
        if isinstance(discon, DisconFile):
            d = discon
        elif isinstance(discon, (str, Path)):
            d = read_discon(Path(discon).expanduser())
        else:
            raise TypeError(f"discon must be a path or a DisconFile; got {type(discon).__name__}")
        self.dt = dt
        self.n = int(n)
        self.wind_estimator = wind_estimator
        self.params = c = _load_params(d, strict)
        self.source = d.source
        #: failure band of a closed loop with this controller (overspeed, pitch, power)
        self.limits = OperatingLimits.from_discon(d)
        self._measured_wind = wind_estimator == "measured"
        self._rotor = None
        if c.WE_Mode > 0 and not self._measured_wind:
            if rotor is None:
                try:
                    perf_path = d.perf_file_path
                except KeyError:
                    raise FastRoscoError(
                        f"{d.source}: parameter 'PerfFileName' is missing; WE_Mode = {c.WE_Mode} needs the "
                        "rotor performance table (or pass rotor=, or wind_estimator='measured')") from None
                if not perf_path.is_file():
                    raise FastRoscoError(
                        f"{d.source}: parameter 'PerfFileName' names {perf_path}, which does not exist "
                        "(pass rotor= or wind_estimator='measured')")
                rotor = read_rotor_performance(perf_path)
            if not isinstance(rotor, RotorPerformance):
                raise TypeError(f"rotor must be a RotorPerformance; got {type(rotor).__name__}")
            self._rotor = rotor
            self._cp = _CpTable(rotor)
            self._max_op_pitch = self._cp.max_pitch
        else:
            self._max_op_pitch = 0.0
        self._build()
        self._running = False

    # ------------------------------------------------------------------ construction
    def _build(self) -> None:
        """Blocks (coefficients) and a fresh state: what :meth:`reset` starts from."""
        c, dt, n = self.params, self.dt, self.n
        if c.F_LPFType == 1:
            self._f_speed = _LPF1(dt, c.F_LPFCornerFreq, n)
        else:
            self._f_speed = _LPF2(dt, c.F_LPFCornerFreq, c.F_LPFDamping, n)
        self._f_gen_notch = [_Notch(dt, w, bn, bd, n) for w, bn, bd in c.gen_notches]
        self._f_fl_notch = []
        if c.Fl_Mode > 0:
            wl, zl = float(c.F_FlCornerFreq[0]), float(c.F_FlCornerFreq[1])
            self._f_fl_lp = _LPF2(dt, wl, zl, n)
            self._f_fl_hp = _HPF(dt, c.F_FlHighPassFreq, n)
            self._f_fl_notch = [_Notch(dt, w, bn, bd, n) for w, bn, bd in c.twr_notches]
        if c.TD_Mode > 0:
            self._f_fa_hp = _HPF(dt, c.FA_HPFCornerFreq, n)
        self._f_we = _LPF1(dt, c.F_WECornerFreq, n)                 # WE_Vw_F
        self._f_hub = _LPF1(dt, c.F_WECornerFreq / 10.0, n)         # HorWindV_F
        self._f_tq = _LPF2(dt, c.F_LPFCornerFreq, 0.7, n)           # VS_LastGenTrqF
        self._f_pit = _LPF2(dt, c.F_LPFCornerFreq * 0.25, 0.7, n)   # BlPitchCMeasF
        if c.VS_ControlMode >= 2:
            self._f_vsref = _LPF1(dt, c.F_VSRefSpdCornerFreq, n)
        if c.PRC_Mode == 1:
            self._f_prc = _LPF1(dt, c.PRC_LPF_Freq, n)
        if c.SS_Mode == 1:
            self._f_ss = _LPF1(dt, c.F_SSCornerFreq, n)
        if c.PA_Mode == 1:
            self._f_pa = _LPF1(dt, c.PA_CornerFreq, n)
        elif c.PA_Mode == 2:
            self._f_pa = _LPF2(dt, c.PA_CornerFreq, c.PA_Damping, n)
        self._pi_pc = _PitchSchedule(c.PC_GS_angles, c.PC_GS_KP, c.PC_GS_KI)
        self._kd: _KernelData | None = None
        self._has_sig = False

    def _pack(self) -> _KernelData:
        """The arrays of the compiled control law, from the parameters and the blocks."""
        c, n = self.params, self.n
        P = np.zeros(K.N_PARAMS)
        for idx, value in (
            (K.P_DT, self.dt), (K.P_PC_REFSPD, c.PC_RefSpd), (K.P_PRC_R_SPEED, c.PRC_R_Speed),
            (K.P_PRC_R_TORQUE, c.PRC_R_Torque), (K.P_PRC_R_PITCH, c.PRC_R_Pitch),
            (K.P_PRC_MIN_PITCH, c.PRC_Min_Pitch), (K.P_VS_TSROPT, c.VS_TSRopt), (K.P_WE_R, c.WE_BladeRadius),
            (K.P_WE_G, c.WE_GearboxRatio), (K.P_VS_GENEFF, c.VS_GenEff), (K.P_VS_RGN2K, c.VS_Rgn2K),
            (K.P_VS_REFSPD, c.VS_RefSpd), (K.P_VS_MINOMSPD, c.VS_MinOMSpd), (K.P_PC_SWITCH, c.PC_Switch),
            (K.P_VS_MAXOMTQ, c.VS_MaxOMTq), (K.P_VS_MINOMTQ, c.VS_MinOMTq), (K.P_SS_VSGAIN, c.SS_VSGain),
            (K.P_SS_PCGAIN, c.SS_PCGain), (K.P_VS_RTPWR, c.VS_RtPwr), (K.P_VS_MAXTQ, c.VS_MaxTq),
            (K.P_VS_RTTQ, c.VS_RtTq), (K.P_VS_KP, c.VS_KP), (K.P_VS_KI, c.VS_KI), (K.P_VS_MINTQ, c.VS_MinTq),
            (K.P_VS_ARSATTQ, c.VS_ArSatTq), (K.P_VS_MAXRAT, c.VS_MaxRat), (K.P_PC_MAXPIT, c.PC_MaxPit),
            (K.P_PC_MINPIT, c.PC_MinPit), (K.P_PC_MINRAT, c.PC_MinRat), (K.P_PC_MAXRAT, c.PC_MaxRat),
            (K.P_PC_FINEPIT, c.PC_FinePit), (K.P_FA_KI, getattr(c, "FA_KI", 0.0)),
            (K.P_FA_INTSAT, getattr(c, "FA_IntSat", 0.0)), (K.P_WE_GAMMA, c.WE_Gamma), (K.P_WE_JTOT, c.WE_Jtot),
            (K.P_WE_RHO, c.WE_RhoAir), (K.P_MAX_OP_PITCH, self._max_op_pitch),
        ):
            P[idx] = value
        fl_u = np.atleast_1d(np.asarray(c.Fl_U, dtype=float))
        MI = np.zeros(K.N_MODES, dtype=np.int64)
        for idx, value in (
            (K.M_LPF_TYPE, c.F_LPFType), (K.M_VS, c.VS_ControlMode), (K.M_VS_CONSTPWR, c.VS_ConstPower),
            (K.M_PC, c.PC_ControlMode), (K.M_SS, c.SS_Mode), (K.M_PRC, c.PRC_Mode), (K.M_WE, c.WE_Mode),
            (K.M_PS, c.PS_Mode), (K.M_FL, c.Fl_Mode), (K.M_TD, c.TD_Mode), (K.M_PA, c.PA_Mode),
            (K.M_MEASURED, int(self._measured_wind)), (K.M_NGEN, len(self._f_gen_notch)),
            (K.M_NTWR, len(self._f_fl_notch)), (K.M_FL_SCHED, int(fl_u.size > 1)),
        ):
            MI[idx] = value
        notches = [*self._f_gen_notch, *self._f_fl_notch]
        flc = self._f_fl_lp.coefficients(n) if c.Fl_Mode > 0 else np.zeros((1, 6))
        FC = np.zeros((K.N_FILTERS + len(notches) + flc.shape[0], 6))
        for idx, name in ((K.F_GEN, "_f_speed"), (K.F_FL_HP, "_f_fl_hp"), (K.F_FA_HP, "_f_fa_hp"),
                          (K.F_WE, "_f_we"), (K.F_HUB, "_f_hub"), (K.F_TQ, "_f_tq"), (K.F_PIT, "_f_pit"),
                          (K.F_VSREF, "_f_vsref"), (K.F_PRC, "_f_prc"), (K.F_SS, "_f_ss"), (K.F_PA, "_f_pa")):
            block = getattr(self, name, None)
            if block is not None:  # blocks of modes that are off are never read
                FC[idx] = block.coefficients()[0]
        for j, f in enumerate(notches):
            FC[K.N_FILTERS + j] = f.coefficients()[0]
        FC[K.N_FILTERS + len(notches):] = flc
        MI[K.M_NOTCH0], MI[K.M_FLC0], MI[K.M_FLC_ROWS] = K.N_FILTERS, K.N_FILTERS + len(notches), flc.shape[0]
        # tables, one per row of TB
        rows: list[np.ndarray] = []

        def table(*arrays) -> tuple[int, int]:
            rows.extend(np.ravel(np.asarray(a, dtype=float)) for a in arrays)
            return len(rows) - len(arrays), int(np.size(arrays[0]))

        sched = self._pi_pc  # pitch gain schedule: one for all members or one per member
        kp, ki = np.atleast_2d(sched.kp), np.atleast_2d(sched.ki)
        n_gs = max(kp.shape[0], ki.shape[0])
        kp, ki = np.broadcast_to(kp, (n_gs, kp.shape[1])), np.broadcast_to(ki, (n_gs, ki.shape[1]))
        MI[K.M_GS0], MI[K.M_GS_N] = table(sched.angles, kp[0], ki[0])
        for r in range(1, n_gs):
            table(sched.angles, kp[r], ki[r])
        MI[K.M_GS_ROWS] = n_gs
        fl_kp = np.asarray(c.Fl_Kp, dtype=float)
        if fl_u.size > 1:
            gains = fl_kp.reshape(1, -1)
        else:  # Fl_Kp[0]: one gain, or one per member
            first = np.atleast_1d(fl_kp[0]) if fl_kp.ndim > 1 else np.atleast_1d(fl_kp.ravel()[0])
            gains = np.broadcast_to(first, (n if first.size > 1 else 1,))[:, None]
        MI[K.M_FL0], MI[K.M_FL_N] = table(fl_u, *gains)
        MI[K.M_FL_ROWS] = gains.shape[0]
        for name_x, name_y, row, length in (("PS_WindSpeeds", "PS_BldPitchMin", K.M_PS0, K.M_PS_N),
                                            ("PRC_WindSpeeds", "PRC_GenSpeeds", K.M_PRC0, K.M_PRC_N),
                                            ("WE_FOPoles_v", "WE_FOPoles", K.M_FOP0, K.M_FOP_N)):
            xy = (getattr(c, name_x), getattr(c, name_y)) if hasattr(c, name_x) else (np.zeros(1), np.zeros(1))
            MI[row], MI[length] = table(*xy)
        cpp, cpt, cpf, cpd = self._cp.arrays() if self._rotor is not None else (np.zeros(2), np.zeros(2),
                                                                                 np.zeros(4), np.zeros(4))
        MI[K.M_CPP], MI[K.M_CPP_N] = table(cpp)
        MI[K.M_CPT], MI[K.M_CPT_N] = table(cpt)
        MI[K.M_CPF], _ = table(cpf)
        MI[K.M_CPD], _ = table(cpd)
        TB = np.zeros((len(rows), max(r.size for r in rows)))
        for r, a in enumerate(rows):
            TB[r, :a.size] = a
        MI[K.M_NS0] = K.N_STATE
        MI[K.M_SIG0] = K.N_STATE + 4 * len(notches)
        S = np.zeros((n, MI[K.M_SIG0] + K.N_SIG))
        return _KernelData(P=P, MI=MI, FC=FC, TB=TB, S=S)

    # ------------------------------------------------------------------ public helpers
    def gain_schedule(self, pitch) -> tuple[np.ndarray, np.ndarray]:
        """Pitch PI gains at (filtered, previously commanded) pitch ``pitch`` [rad].

        Linear interpolation in ``PC_GS_angles``, held constant outside the table (ROSCO
        ``interp1d``).

        Returns
        -------
        kp : ndarray
            Proportional gain [s] (same shape as ``pitch``).
        ki : ndarray
            Integral gain [-].
        """
        c = self.params
        x = np.asarray(pitch, dtype=float)
        flat = np.ascontiguousarray(x.ravel())
        out = []
        for table in (c.PC_GS_KP, c.PC_GS_KI):
            y = np.empty_like(flat)
            K.interp_array(flat, np.ascontiguousarray(np.vstack([c.PC_GS_angles, table]), dtype=float), y)
            out.append(y.reshape(x.shape) if x.ndim else y[0])
        return out[0], out[1]

    @property
    def _sig(self) -> dict[str, np.ndarray]:
        """Internal signals of the last call (copies), empty before :meth:`reset`."""
        if not self._has_sig or self._kd is None:
            return {}
        s0 = int(self._kd.MI[K.M_SIG0])
        sig = self._kd.S[:, s0:s0 + K.N_SIG]
        out = {name: sig[:, j].copy() for j, name in enumerate(K.SIGNALS)}
        out["vs_state"] = out["vs_state"].astype(np.int64)
        return out

    def internals(self) -> dict[str, np.ndarray]:
        """Copies of internal signals of the last call, each shape ``(n,)``.

        Keys: ``gen_speed_f`` filtered generator speed [rad/s]; ``pitch_f`` filtered pitch
        feedback the gains are scheduled on [rad]; ``pc_kp`` [s], ``pc_ki`` [-] the
        scheduled gains; ``pc_ref_speed``, ``vs_ref_speed`` speed set points [rad/s];
        ``ss_del_omega`` setpoint-smoother shift [rad/s]; ``wind_estimate`` ``WE_Vw``, and
        ``wind_estimate_f`` its filtered value [m/s]; ``min_pitch`` minimum pitch
        (peak shaving) [rad]; ``fl_pitch`` floating-feedback pitch [rad]; ``pitch_pi`` PI
        pitch output [rad]; ``gen_torque`` torque before the ``>= 0`` clip [N m];
        ``vs_state`` torque-controller region (ROSCO ``VS_State``, ``VS_ControlMode = 1``).
        Empty before :meth:`reset`.
        """
        return self._sig

    # ------------------------------------------------------------------ protocol
    def reset(self, meas: Measurements) -> Commands:
        """Initialise every filter, integrator and rate limiter at the first sample.

        Mirrors ROSCO's first call (``iStatus = 0``); a used controller starts over.

        Parameters
        ----------
        meas : Measurements
            First sample, arrays of shape ``(n,)``.

        Returns
        -------
        Commands
            ``pitch`` [rad] (the measured pitch) and ``gen_torque`` [N m], shape ``(n,)``.
        """
        vals = self._inputs(meas)
        self._build()
        self._kd = self._pack()
        cmd = self._update(vals, True)
        self._running = True
        return cmd

    def step(self, meas: Measurements) -> Commands:
        """Advance every controller by ``dt`` to the sample ``meas`` and return the commands.

        Parameters
        ----------
        meas : Measurements
            Sample at ``t_k``, arrays of shape ``(n,)``.

        Returns
        -------
        Commands
            ``pitch`` [rad] and ``gen_torque`` [N m], shape ``(n,)``.
        """
        if not self._running:
            raise RuntimeError("FastRosco.step() needs a running controller; call reset() first")
        return self._update(self._inputs(meas), False)

    def close(self) -> None:
        """End the run (nothing to release). Idempotent; :meth:`reset` may start a new run."""
        self._running = False

    def __enter__(self) -> "FastRosco":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        c = self.params
        return (f"FastRosco({self.source!r}, dt={self.dt}, n={self.n}, VS_ControlMode={c.VS_ControlMode}, "
                f"WE_Mode={c.WE_Mode}, Fl_Mode={c.Fl_Mode}, wind_estimator={self.wind_estimator!r})")

    # ------------------------------------------------------------------ the call
    def _inputs(self, meas: Measurements) -> np.ndarray:
        """The measurement block ``(8, n)``, rows ``dfsm_core._kernels.MEAS_ROWS`` (a copy)."""
        if not isinstance(meas, Measurements):
            raise TypeError(f"meas must be a dfsm_core.control.Measurements; got {type(meas).__name__}")
        if meas.n != self.n:
            raise DimensionError(f"meas holds {meas.n} simulation(s); this controller has n = {self.n}")
        vals = np.empty((8, self.n))
        vals[0] = meas.time
        vals[1] = meas.gen_speed
        vals[2] = meas.rot_speed
        vals[3] = meas.pitch
        vals[4] = meas.wind
        vals[5] = meas.gen_power
        vals[6] = meas.tt_acc
        vals[7] = meas.nac_rot_acc
        if not np.isfinite(vals).all():
            meas.check_finite()
            raise DataError("measurements are not finite")
        return vals

    def _update(self, vals: np.ndarray, first: bool) -> Commands:
        kd = self._kd
        out = np.empty((2, self.n))
        K.rosco_step(first, vals, *kd, out)
        self._has_sig = True
        return Commands(gen_torque=out[0], pitch=out[1])
