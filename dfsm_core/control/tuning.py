"""ROSCO pitch-controller and floating-feedback tuning from a controller design point.

A design point ``x_c = [omega_pc, zeta_pc, Fl_Kp, ptfm_freq]`` (the paper's controller
design variables) is mapped to the ROSCO parameters it determines, following the tuning
procedure of the ROSCO toolbox (Abbas et al. 2022, WES 7:53; rosco 2.10.6
``Controller.tune_controller``), reimplemented here without the toolbox:

1. Steady operating schedule over ``n_wind`` wind speeds between cut-in and cut-out
   (``n_wind - n_pc - 1`` below rated, rated, ``n_pc`` above rated): tip-speed ratio from
   the TSR set point / rated rotor speed, power coefficient from the fine-pitch Cp at rated
   scaled with ``(TSR / TSR_rated)^3`` above rated, pitch by inverting the Cp surface on its
   high-pitch side (bicubic spline of the table in TSR, linear in pitch), saturated by the
   fine pitch.
2. Sensitivities of the aerodynamic torque to rotor speed, pitch and wind speed at each
   point, from spline-interpolated finite-difference gradients of the Cp table.
3. First-order rotor-speed plant ``d(omega)/dt = A omega + B beta`` with
   ``A = dQ/domega / J`` and ``B = N dQ/dbeta / J``; above rated both are fitted by a
   straight line in wind speed and the PI gains placed for a 2nd-order closed loop:
   ``Kp = (2 zeta_pc omega_pc + A) / B``, ``Ki = omega_pc^2 / B``.
4. ``Fl_Kp`` (if not given) ``= dQ/dv / dQ/dbeta * tower_height`` at ``1.05 v_rated``;
   ``F_FlCornerFreq = [ptfm_freq, damping]``.

With :class:`~dfsm_core.turbine.TurbineParams` defaults and the IEA-15 rotor table this
reproduces the toolbox's files of the reference data set (``rosco-tuning/``, a test fixture) to their printed precision.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.interpolate import RectBivariateSpline

from .._validation import DataError, DFSMError
from ..turbine import RotorPerformance, TurbineParams, read_rotor_performance
from .discon import DisconFile

__all__ = [
    "CONTROLLER_VARIABLES",
    "DesignPointError",
    "OperatingSchedule",
    "TunedController",
    "check_design_point",
    "controller_bounds",
    "floating_feedback_gain",
    "operating_schedule",
    "pitch_gain_schedule",
    "tune_controller",
    "tuned_discon",
]

#: Names (and order) of the controller design variables ``x_c``.
CONTROLLER_VARIABLES: tuple[str, ...] = ("omega_pc", "zeta_pc", "Fl_Kp", "ptfm_freq")
_UNITS = {"omega_pc": "rad/s", "zeta_pc": "-", "Fl_Kp": "s", "ptfm_freq": "rad/s"}
_LOWER = np.array([0.1, 0.6, -40.0, 0.0])
_UPPER = np.array([0.3, 3.0, 0.0, 0.4])


class DesignPointError(DFSMError):
    """A controller design point ``x_c`` has the wrong length, a non-finite or out-of-bounds entry."""


def controller_bounds() -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the controller design variables (paper, "Controller Optimization Study").

    Returns
    -------
    lower, upper : ndarray, shape (4,)
        ``[omega_pc [rad/s], zeta_pc [-], Fl_Kp [s], ptfm_freq [rad/s]]``:
        ``[0.1, 0.6, -40, 0]`` and ``[0.3, 3.0, 0, 0.4]`` (copies).
    """
    return _LOWER.copy(), _UPPER.copy()


def check_design_point(x_c: Sequence | Mapping | np.ndarray, *, check_bounds: bool = True
                       ) -> tuple[float, float, float | None, float]:
    """Validate a controller design point.

    Parameters
    ----------
    x_c : sequence of 4, or mapping
        ``[omega_pc [rad/s], zeta_pc [-], Fl_Kp [s] or None, ptfm_freq [rad/s]]`` or a
        mapping with the keys of :data:`CONTROLLER_VARIABLES` (``Fl_Kp`` may be missing).
        ``Fl_Kp = None`` asks for the automatic floating-feedback gain.
    check_bounds : bool
        Require :func:`controller_bounds` (inclusive). Without it, ``omega_pc`` and
        ``zeta_pc`` must still be positive and ``ptfm_freq`` non-negative.

    Returns
    -------
    tuple
        ``(omega_pc, zeta_pc, Fl_Kp or None, ptfm_freq)`` as floats.

    Raises
    ------
    DesignPointError
        Wrong length or keys, non-numeric or non-finite entry, or an entry out of bounds;
        the message names the variable.
    """
    if isinstance(x_c, Mapping):
        unknown = [k for k in x_c if k not in CONTROLLER_VARIABLES]
        if unknown:
            raise DesignPointError(
                f"x_c: unknown design variable(s) {', '.join(map(repr, unknown))}; "
                f"expected {list(CONTROLLER_VARIABLES)}"
            )
        missing = [k for k in CONTROLLER_VARIABLES if k not in x_c and k != "Fl_Kp"]
        if missing:
            raise DesignPointError(f"x_c: missing design variable(s) {', '.join(map(repr, missing))}")
        items = [x_c.get(k) for k in CONTROLLER_VARIABLES]
    else:
        if isinstance(x_c, (str, bytes)) or not hasattr(x_c, "__len__"):
            raise DesignPointError(
                f"x_c must be a sequence [omega_pc, zeta_pc, Fl_Kp, ptfm_freq]; got {type(x_c).__name__}"
            )
        items = list(np.asarray(x_c, dtype=object).ravel()) if isinstance(x_c, np.ndarray) else list(x_c)
        if len(items) != len(CONTROLLER_VARIABLES):
            raise DesignPointError(
                f"x_c must have {len(CONTROLLER_VARIABLES)} entries [omega_pc, zeta_pc, Fl_Kp, ptfm_freq]; "
                f"got {len(items)}"
            )
    lo, hi = controller_bounds()
    out: list[float | None] = []
    for i, (name, v) in enumerate(zip(CONTROLLER_VARIABLES, items)):
        if v is None and name == "Fl_Kp":
            out.append(None)
            continue
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise DesignPointError(f"x_c[{i}] {name} must be a number; got {v!r}") from None
        if not np.isfinite(f):
            raise DesignPointError(f"x_c[{i}] {name} must be finite; got {f}")
        if check_bounds:
            tol = 1e-12 * max(1.0, abs(hi[i] - lo[i]))
            if not (lo[i] - tol <= f <= hi[i] + tol):
                raise DesignPointError(
                    f"x_c[{i}] {name} = {f:g} [{_UNITS[name]}] is outside its bounds [{lo[i]:g}, {hi[i]:g}]"
                )
        elif (name in ("omega_pc", "zeta_pc") and f <= 0) or (name == "ptfm_freq" and f < 0):
            raise DesignPointError(f"x_c[{i}] {name} = {f:g} [{_UNITS[name]}] must be "
                                   + ("non-negative" if name == "ptfm_freq" else "positive"))
        out.append(f)
    return out[0], out[1], out[2], out[3]  # type: ignore[return-value]


# --------------------------------------------------------------------------- schedule
@dataclass(frozen=True)
class OperatingSchedule:
    """Steady operating points and linearized rotor dynamics over wind speed.

    All arrays have shape ``(n_wind,)``; points ``[:n_below]`` are below rated, point
    ``n_below`` is rated, points ``[n_below + 1:]`` (``n_pc`` of them) are above rated
    and are the breakpoints of the pitch-controller gain schedule.

    Attributes
    ----------
    wind_speed : ndarray
        Hub-height wind speed [m/s].
    tsr : ndarray
        Tip-speed ratio [-].
    pitch : ndarray
        Steady blade pitch [rad].
    cp : ndarray
        Power coefficient [-] (on the Cp surface).
    rotor_speed : ndarray
        Rotor speed [rad/s], saturated to [min speed, rated].
    generator_torque : ndarray
        Generator torque on the HSS [N m].
    dQ_domega : ndarray
        Sensitivity of aerodynamic rotor torque to rotor speed [N m s / rad].
    dQ_dbeta : ndarray
        Sensitivity of aerodynamic rotor torque to blade pitch [N m / rad].
    dQ_dv : ndarray
        Sensitivity of aerodynamic rotor torque to wind speed [N m s / m] (toolbox form,
        with the rated rotor speed).
    A : ndarray
        Rotor-speed plant pole ``dQ_domega / J`` [1/s] (+ constant-power term if chosen).
    B_beta : ndarray
        Pitch input gain ``N dQ_dbeta / J`` on generator speed [1/s^2].
    n_below : int
        Number of below-rated points.
    """

    wind_speed: np.ndarray
    tsr: np.ndarray
    pitch: np.ndarray
    cp: np.ndarray
    rotor_speed: np.ndarray
    generator_torque: np.ndarray
    dQ_domega: np.ndarray
    dQ_dbeta: np.ndarray
    dQ_dv: np.ndarray
    A: np.ndarray
    B_beta: np.ndarray
    n_below: int

    @property
    def above_rated(self) -> slice:
        """Slice of the above-rated points (the pitch gain-schedule breakpoints)."""
        return slice(self.n_below + 1, None)

    @property
    def n_pc(self) -> int:
        """Number of above-rated points."""
        return self.wind_speed.size - self.n_below - 1


class _Surfaces:
    """Bicubic interpolating splines of Cp and of its finite-difference gradients."""

    def __init__(self, rotor: RotorPerformance) -> None:
        tsr = np.asarray(rotor.tsr, dtype=float)
        pitch = np.asarray(rotor.pitch, dtype=float)
        cp = np.asarray(rotor.cp, dtype=float)
        src = getattr(rotor, "source", "<memory>")
        if tsr.size < 4 or pitch.size < 4:
            raise DataError(f"{src}: rotor table needs at least 4 TSR and 4 pitch values; "
                            f"got {tsr.size} x {pitch.size}")
        if np.any(np.diff(tsr) <= 0) or np.any(np.diff(pitch) <= 0):
            raise DataError(f"{src}: rotor table TSR and pitch vectors must be strictly increasing")
        if cp.shape != (tsr.size, pitch.size) or not np.all(np.isfinite(cp)):
            raise DataError(f"{src}: Cp table must be finite with shape {(tsr.size, pitch.size)}; got {cp.shape}")
        self.tsr, self.pitch, self.source = tsr, pitch, src
        self.cp = RectBivariateSpline(tsr, pitch, cp)
        d_tsr, d_pitch = np.gradient(cp, tsr, pitch)  # central differences on the table grid
        self.dcp_dtsr = RectBivariateSpline(tsr, pitch, d_tsr)
        self.dcp_dpitch = RectBivariateSpline(tsr, pitch, d_pitch)


def operating_schedule(rotor: RotorPerformance, turbine: TurbineParams | None = None, *,
                       n_wind: int = 60, n_pc: int = 30, const_power: bool = False) -> OperatingSchedule:
    """Steady operating schedule and linearized rotor dynamics (ROSCO toolbox procedure).

    Parameters
    ----------
    rotor : RotorPerformance
        Cp table over (TSR, pitch).
    turbine : TurbineParams, optional
        Turbine scalars (default: IEA-15 defaults). Uses ``cut_in``, ``rated_wind_speed``,
        ``cut_out``, ``rotor_radius``, ``rated_rotor_speed``, ``min_rotor_speed``,
        ``tsr_operational``, ``min_pitch``, ``air_density``, ``gearbox_ratio``,
        efficiencies, inertias and ``rated_power``.
    n_wind : int
        Total number of wind-speed points (toolbox ``WS_GS_n``, default 60).
    n_pc : int
        Number of above-rated points = gain-schedule entries (toolbox ``PC_GS_n``, 30).
    const_power : bool
        Constant-power torque control above rated (``VS_ConstPower = 1``): adds
        ``P / (omega_rated^2 J)`` to ``A`` above rated.

    Returns
    -------
    OperatingSchedule

    Raises
    ------
    DFSMError
        ``n_pc < 2`` or ``n_wind <= n_pc + 1``.
    DataError
        The operating tip-speed ratios leave the rotor table.
    """
    t = turbine if turbine is not None else TurbineParams()
    n_wind, n_pc = int(n_wind), int(n_pc)
    if n_pc < 2:
        raise DFSMError(f"n_pc must be at least 2; got {n_pc}")
    if n_wind <= n_pc + 1:
        raise DFSMError(f"n_wind must exceed n_pc + 1 = {n_pc + 1}; got {n_wind}")
    if not (0 < t.cut_in < t.rated_wind_speed < t.cut_out):
        raise DFSMError(f"turbine wind speeds must satisfy 0 < cut_in < rated_wind_speed < cut_out; "
                        f"got {t.cut_in}, {t.rated_wind_speed}, {t.cut_out}")
    s = _Surfaces(rotor)
    R, w_rated, ng = t.rotor_radius, t.rated_rotor_speed, t.gearbox_ratio
    area = np.pi * R**2
    J = t.drivetrain_inertia
    v_below = np.linspace(t.cut_in, t.rated_wind_speed, n_wind - n_pc)[:-1]
    v_above = np.linspace(t.rated_wind_speed, t.cut_out, n_pc + 1)
    v = np.concatenate([v_below, v_above])
    nb = v_below.size

    tsr_rated = w_rated * R / t.rated_wind_speed
    tsr = np.concatenate([np.minimum(t.tsr_operational, w_rated * R / v_below), w_rated * R / v_above])
    if tsr.min() < s.tsr[0] or tsr.max() > s.tsr[-1]:
        raise DataError(f"{s.source}: operating tip-speed ratios {tsr.min():.3g}..{tsr.max():.3g} "
                        f"leave the table range {s.tsr[0]:.3g}..{s.tsr[-1]:.3g}")
    cp_rated_fine = float(s.cp(tsr_rated, t.min_pitch)[0, 0])
    cp = np.concatenate([s.cp(tsr[:nb], np.full(nb, t.min_pitch), grid=False),
                         cp_rated_fine * (tsr[nb:] / tsr_rated) ** 3])

    # steady pitch: invert Cp(beta) at each TSR on the high-pitch side of its maximum
    # (n_wind, n_pitch): spline in TSR at the table's pitch values
    tsr_u, inverse = np.unique(tsr, return_inverse=True)
    rows = s.cp(tsr_u, s.pitch)[inverse.ravel()]
    pitch = np.empty_like(v)
    for i, row in enumerate(rows):
        k = int(np.argmax(row))
        side_cp, side_pitch = row[k:], s.pitch[k:]
        cp[i] = np.clip(cp[i], side_cp.min(), side_cp.max())
        order = np.argsort(side_cp, kind="stable")
        b = float(np.interp(cp[i], side_cp[order], side_pitch[order]))
        pitch[i] = min(t.min_pitch, b) if v[i] <= t.rated_wind_speed else max(t.min_pitch, b)

    dcp_db = s.dcp_dpitch(tsr, pitch, grid=False)
    dcp_dl = s.dcp_dtsr(tsr, pitch, grid=False)
    q0 = 0.5 * t.air_density * area * R * v**2            # dynamic torque scale [N m]
    dQ_dbeta = q0 / tsr * dcp_db
    dQ_domega = q0 / tsr**2 * (dcp_dl * tsr - cp) * (R / v)
    dQ_dv = 0.5 * t.air_density * area / w_rated * (dcp_dl * (-tsr / v) * v**3 + 3.0 * cp * v**2)
    A = dQ_domega / J
    if const_power:
        A = A.copy()
        A[nb + 1:] += t.rated_power / (w_rated**2 * J)
    B_beta = ng * dQ_dbeta / J

    vs_minspd = max(t.min_rotor_speed, t.tsr_operational * t.cut_in / R)
    omega = np.maximum(np.minimum(w_rated, tsr * v / R), vs_minspd)
    power = 0.5 * t.air_density * area * cp * v**3 * t.gearbox_efficiency * t.generator_efficiency
    gen_torque = power / (omega * ng) / t.generator_efficiency
    return OperatingSchedule(v, tsr, pitch, cp, omega, gen_torque, dQ_domega, dQ_dbeta, dQ_dv,
                             A, B_beta, nb)


def pitch_gain_schedule(schedule: OperatingSchedule, omega_pc: float, zeta_pc: float
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PI gain schedule of the collective pitch controller by 2nd-order pole placement.

    ``A`` and ``B_beta`` over the above-rated points are replaced by their least-squares
    straight lines in wind speed, then ``Kp = (2 zeta omega + A) / B`` and
    ``Ki = omega^2 / B``. ROSCO's PI acts on the speed error ``omega_ref - omega``, so the
    closed loop of the fitted plant is ``s^2 + 2 zeta omega s + omega^2``.

    Parameters
    ----------
    schedule : OperatingSchedule
    omega_pc : float
        Closed-loop natural frequency [rad/s], > 0.
    zeta_pc : float
        Closed-loop damping ratio [-], > 0.

    Returns
    -------
    angles : ndarray, shape (n_pc,)
        ``PC_GS_angles``: steady pitch at the above-rated points [rad].
    kp : ndarray, shape (n_pc,)
        ``PC_GS_KP`` [s].
    ki : ndarray, shape (n_pc,)
        ``PC_GS_KI`` [-].
    """
    if not (np.isfinite(omega_pc) and omega_pc > 0):
        raise DesignPointError(f"omega_pc must be a positive number [rad/s]; got {omega_pc!r}")
    if not (np.isfinite(zeta_pc) and zeta_pc > 0):
        raise DesignPointError(f"zeta_pc must be a positive number [-]; got {zeta_pc!r}")
    sl = schedule.above_rated
    v = schedule.wind_speed[sl]
    a_lin = np.polyval(np.polyfit(v, schedule.A[sl], 1), v)
    b_lin = np.polyval(np.polyfit(v, schedule.B_beta[sl], 1), v)
    kp = (2.0 * zeta_pc * omega_pc + a_lin) / b_lin
    ki = omega_pc**2 / b_lin
    return schedule.pitch[sl].copy(), kp, ki


def floating_feedback_gain(schedule: OperatingSchedule, turbine: TurbineParams | None = None, *,
                           fl_mode: int = 2, wind_speed: float | None = None) -> float:
    """Automatic floating-feedback gain ``Fl_Kp`` [s] (toolbox ``tune_Fl``).

    ``Fl_Kp = dQ/dv / dQ/dbeta`` (pitch that cancels the torque change of a wind-speed
    change), times the tower height for rotational feedback (``Fl_Mode = 2``), linearly
    interpolated in wind speed.

    Parameters
    ----------
    schedule : OperatingSchedule
    turbine : TurbineParams, optional
        For ``tower_height`` and ``rated_wind_speed``.
    fl_mode : int
        ROSCO ``Fl_Mode``: 0 off (returns 0), 1 translational, 2 rotational feedback.
    wind_speed : float, optional
        Where to evaluate [m/s]; default ``1.05 * rated_wind_speed`` (the toolbox's ``Fl_U``).
    """
    t = turbine if turbine is not None else TurbineParams()
    if fl_mode not in (0, 1, 2):
        raise DFSMError(f"fl_mode must be 0, 1 or 2; got {fl_mode!r}")
    if fl_mode == 0:
        return 0.0
    u = 1.05 * t.rated_wind_speed if wind_speed is None else float(wind_speed)
    v = schedule.wind_speed
    if not (v[0] <= u <= v[-1]):
        raise DFSMError(f"wind_speed = {u:g} m/s is outside the schedule {v[0]:g}..{v[-1]:g} m/s")
    kp = schedule.dQ_dv / schedule.dQ_dbeta
    if fl_mode == 2:
        kp = kp * t.tower_height
    return float(np.interp(u, v, kp))


# --------------------------------------------------------------------------- tuning
@dataclass(frozen=True)
class TunedController:
    """ROSCO parameters determined by a controller design point.

    Attributes
    ----------
    x_c : tuple
        ``(omega_pc, zeta_pc, Fl_Kp or None, ptfm_freq)`` as requested.
    PC_GS_angles, PC_GS_KP, PC_GS_KI : ndarray, shape (n_pc,)
        Pitch gain schedule: pitch [rad], Kp [s], Ki [-].
    Fl_Kp : float
        Floating-feedback gain [s] (given or auto-tuned).
    Fl_U : float
        Wind speed the auto-tuned ``Fl_Kp`` belongs to [m/s] (``1.05 v_rated``).
    F_FlCornerFreq : ndarray, shape (2,)
        ``[ptfm_freq [rad/s], damping [-]]`` of the floating-feedback low-pass filter.
    schedule : OperatingSchedule
        The operating schedule the gains come from.
    """

    x_c: tuple
    PC_GS_angles: np.ndarray
    PC_GS_KP: np.ndarray
    PC_GS_KI: np.ndarray
    Fl_Kp: float
    Fl_U: float
    F_FlCornerFreq: np.ndarray
    schedule: OperatingSchedule = field(repr=False)

    @property
    def fl_kp_auto(self) -> bool:
        """True when ``Fl_Kp`` was auto-tuned (``x_c[2]`` was None)."""
        return self.x_c[2] is None

    def discon_values(self) -> dict[str, Any]:
        """The tuned DISCON parameters: ``PC_GS_angles``, ``PC_GS_KP``, ``PC_GS_KI``,
        ``Fl_Kp`` (length-1 array) and ``F_FlCornerFreq``."""
        return {
            "PC_GS_angles": self.PC_GS_angles.copy(),
            "PC_GS_KP": self.PC_GS_KP.copy(),
            "PC_GS_KI": self.PC_GS_KI.copy(),
            "Fl_Kp": np.array([self.Fl_Kp]),
            "F_FlCornerFreq": self.F_FlCornerFreq.copy(),
        }


def tune_controller(x_c, rotor: RotorPerformance, turbine: TurbineParams | None = None, *,
                    n_wind: int = 60, n_pc: int = 30, fl_mode: int = 2, fl_damping: float = 1.0,
                    const_power: bool = False, check_bounds: bool = True,
                    schedule: OperatingSchedule | None = None) -> TunedController:
    """Map a controller design point to ROSCO pitch and floating-feedback parameters.

    Parameters
    ----------
    x_c : sequence of 4, or mapping
        ``[omega_pc [rad/s], zeta_pc [-], Fl_Kp [s] or None (auto-tune), ptfm_freq [rad/s]]``
        (see :func:`check_design_point`).
    rotor : RotorPerformance
        Rotor performance table.
    turbine : TurbineParams, optional
        Turbine scalars (IEA-15 defaults).
    n_wind, n_pc : int
        Wind-speed points and gain-schedule entries (toolbox defaults 60, 30).
    fl_mode : int
        ROSCO ``Fl_Mode`` used by the automatic ``Fl_Kp`` (2: rotational feedback).
    fl_damping : float
        Damping of the floating-feedback low-pass filter, ``F_FlCornerFreq[1]`` [-].
    const_power : bool
        ``VS_ConstPower`` of the controller.
    check_bounds : bool
        Enforce :func:`controller_bounds` on ``x_c``.
    schedule : OperatingSchedule, optional
        Precomputed :func:`operating_schedule` (same rotor, turbine, ``n_wind``, ``n_pc``,
        ``const_power``) to skip recomputing it in loops.

    Returns
    -------
    TunedController

    Raises
    ------
    DesignPointError
        ``x_c`` malformed or out of bounds.
    """
    omega_pc, zeta_pc, fl_kp, ptfm_freq = check_design_point(x_c, check_bounds=check_bounds)
    t = turbine if turbine is not None else TurbineParams()
    if schedule is None:
        schedule = operating_schedule(rotor, t, n_wind=n_wind, n_pc=n_pc, const_power=const_power)
    angles, kp, ki = pitch_gain_schedule(schedule, omega_pc, zeta_pc)
    u_fl = 1.05 * t.rated_wind_speed
    requested = (omega_pc, zeta_pc, fl_kp, ptfm_freq)
    if fl_kp is None:
        fl_kp = floating_feedback_gain(schedule, t, fl_mode=fl_mode, wind_speed=u_fl)
    return TunedController(
        x_c=requested,
        PC_GS_angles=angles, PC_GS_KP=kp, PC_GS_KI=ki,
        Fl_Kp=float(fl_kp), Fl_U=float(u_fl),
        F_FlCornerFreq=np.array([ptfm_freq, float(fl_damping)]),
        schedule=schedule,
    )


def tuned_discon(template: DisconFile, x_c, rotor: RotorPerformance | None = None,
                 turbine: TurbineParams | None = None, *, n_wind: int = 60,
                 check_bounds: bool = True, precision: str = "template") -> DisconFile:
    """The template DISCON with the parameters set by ``x_c`` replaced, nothing else.

    Replaced: ``PC_GS_angles``, ``PC_GS_KP``, ``PC_GS_KI``, ``Fl_Kp`` and
    ``F_FlCornerFreq`` (platform frequency from ``x_c``, damping kept from the template).
    The number of gain-schedule entries is the template's ``PC_GS_n``; ``Fl_Mode`` and
    ``VS_ConstPower`` are taken from the template. (Only if the template schedules
    ``Fl_Kp`` over several wind speeds are ``Fl_n`` and ``Fl_U`` reset to the single
    tuned gain.)

    Parameters
    ----------
    template : DisconFile
        Controller parameter file to start from (e.g. the OpenFAST deck's DISCON.IN).
    x_c : sequence of 4, or mapping
        ``[omega_pc [rad/s], zeta_pc [-], Fl_Kp [s] or None, ptfm_freq [rad/s]]``.
    rotor : RotorPerformance, optional
        Rotor table; default: the template's ``PerfFileName``.
    turbine : TurbineParams, optional
        Turbine scalars (IEA-15 defaults).
    n_wind : int
        Wind-speed points of the operating schedule (toolbox ``WS_GS_n``).
    check_bounds : bool
        Enforce :func:`controller_bounds`.
    precision : {"template", "full"}
        Number format of the tuned values (see :meth:`DisconFile.updated`): the
        template's (what the ROSCO toolbox writes: 3 decimals for angles, 4 significant
        digits for gains) or the full float precision.

    Returns
    -------
    DisconFile
        Lines other than the tuned parameters are byte-identical to the template's.
    """
    if not isinstance(template, DisconFile):
        raise DFSMError(f"template must be a DisconFile; got {type(template).__name__}")
    if rotor is None:
        rotor = read_rotor_performance(template.perf_file_path)
    n_pc = int(template["PC_GS_n"])
    fl_mode = int(template.get("Fl_Mode", 2))
    const_power = bool(int(template.get("VS_ConstPower", 0)))
    damping = float(np.atleast_1d(template["F_FlCornerFreq"])[-1])
    tuned = tune_controller(x_c, rotor, turbine, n_wind=n_wind, n_pc=n_pc, fl_mode=fl_mode,
                            fl_damping=damping, const_power=const_power, check_bounds=check_bounds)
    values = tuned.discon_values()
    if "Fl_n" in template and int(template["Fl_n"]) != 1:
        values["Fl_n"] = 1
        if "Fl_U" in template:
            values["Fl_U"] = np.array([tuned.Fl_U])
    return template.updated(values, precision=precision)
