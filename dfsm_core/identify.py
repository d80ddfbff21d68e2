"""Identification of the LPV DFSM from time series (paper: "Model Construction").

Per operating point (bin of mean wind) the unknown rows of ``[A | B | c]`` (accelerations
of the second-order states, rates of the first-order states) are fitted so that
``xi_dot ~ A xi + B u + c``; the structural rows (``d(q)/dt = q_dot``, input lags) are
known and not fitted. The procedure per bin:

1. **Least squares** on the equation error (closed form, scaled regressors).
2. **Stability projection**, only where needed: if any eigenvalue of ``A`` has real part
   above ``-margin`` (or, for a bin next to one already fitted, if the linear interpolation
   between them does), the closest parameters in the least-squares metric that satisfy the
   constraints are found by SLSQP with analytic eigenvalue gradients. This replaces the
   paper's genetic algorithm + interior point (460 s for the first bin) by a problem that
   starts feasible-or-near and takes milliseconds.
3. **Simulation-error refinement**: least-squares equation error on closed-loop data is
   biased (the controller correlates pitch and torque with the states), so the model is
   judged and refined by its multi-step prediction error: windows of ``horizon`` seconds
   simulated from the recorded state with the recorded inputs (controls included). The
   refinement is a nonlinear least-squares problem (batched forward-difference Jacobian),
   started from the better of this bin's stable fit and the already-fitted neighbour
   (warm start along wind speed, as in the paper), with the stability constraints as a
   penalty and a final projection if still needed.

``C, D, y0`` follow by linear least squares.
"""
from __future__ import annotations

import functools
import time as _time
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Iterable, Sequence

import numpy as np
from scipy.linalg import eig, expm
from scipy.optimize import minimize
from scipy.signal import butter, lfilter, sosfiltfilt

from . import __version__
from ._validation import DataError, DFSMError
from .channels import DEFAULT_INPUTS, DEFAULT_OUTPUTS, DEFAULT_STATES
from .derivatives import free_rotor_wind, spline_derivatives, zero_phase_lowpass
from .dfsm import DFSM, ModelStructure, modal_summary
from .timeseries import TimeSeries

__all__ = ["FitSpec", "RunData", "prepare_run", "fit_dfsm", "update_dfsm"]


@dataclass
class FitSpec:
    """How to build a DFSM from time series.

    Parameters
    ----------
    states, inputs, outputs : sequence of str
        Canonical signals (see :mod:`dfsm_core.channels`). ``inputs[0]`` is the wind and the
        scheduling variable: ``"wind"`` (hub height, OpenFAST Wind1VelX), ``"wind_rotor"``
        (rotor-averaged relative wind, RtVAvgxh) or ``"wind_rotor_free"`` (RtVAvgxh plus the
        hub's velocity: exogenous, see :func:`dfsm_core.derivatives.free_rotor_wind`).
        ``inputs=None`` (default) takes ``wind_rotor_free`` when every run has RtVAvgxh,
        else ``wind``, then generator torque, pitch and wave elevation.
    first_order : sequence of str
        States modelled as first order (default generator speed: as a second-order state it
        produces a spurious mode).
    input_lags : dict
        Inputs passed through first-order lags with these time constants [s]; default wave
        elevation with 1 s and 4 s (radiation memory).
    row_regressors : dict or None
        Restrict the row of a state (its acceleration, or its rate if first order) to the
        listed regressors (state names, ``d_<state>`` rates, inputs; ``"wind"`` means the
        wind input). ``None`` (default): the rotor's torque balance, generator speed driven
        by itself, the wind, generator torque, pitch and the rates of the second-order states
        (the hub's motion changes the rotor's relative wind). On closed-loop data the full
        regression attributes the rotor's response to correlated platform positions and
        gets the pitch sensitivity's sign wrong; the torque balance recovers the physics
        (measured on the IEA-15 runs: dQ/domega and dQ/dbeta within 10-20 % of the values
        the ROSCO tuning computes from the rotor table). ``{}``: every row uses everything.
    transient : float
        Start-up time dropped from every run [s] (the paper drops 100 s).
    dt : float or None
        Common sample step [s] the runs are resampled to (None: keep).
    smooth_hz : float or None
        Cut-off of a zero-phase low-pass applied to the states before differentiating [Hz].
    smooth_inputs : bool
        Apply the same low-pass to the inputs of the derivative regression. A linear filter
        applied to both sides of ``xi' = A xi + B u`` leaves the relation exact; filtering
        only the states (the default) does not, and step-to-step changes of the commands
        then bias the fit (measured: reference plant driven open loop by white pitch steps,
        tower mode 0.463 Hz at 0.1 % damping unfiltered, 0.469 Hz at 2.2 % filtered, plant
        0.478 Hz; ``benchmarks.openfast_fidelity --smooth-inputs``: closed-loop pitch RMS
        0.46 -> 0.42 deg). Off by default all the same: in ``benchmarks.multifidelity
        --smooth-inputs`` (reference-plant runs, 5 winds, 0.05 s) the model fitted with it,
        stable on its own, goes unstable in closed loop with the controller at 18 m/s. The outputs are
        never filtered (filtering them worsened the closed loop).
    emphasis : (float, float) or None
        ``(f_hz, gain)``: weigh the derivative regression towards content above ``f_hz``
        (regressors and targets ``v + gain * highpass(v)``, 2nd-order zero-phase
        Butterworth). On closed-loop data the plain fit trades the lightly damped tower
        mode for the quasi-static balance at low frequency; measured on reference-plant runs
        at 10-18 m/s: plain fit 0.34-0.45 Hz with zero damping (the plant: 0.478 Hz),
        ``(0.3, 3)`` 0.46-0.48 Hz at 1.4-2.1 % with no repair needed, and in closed loop
        (``benchmarks.validation``) tower-base DEL error 19 % -> 7 %. But on the real
        OpenFAST runs it made all 3 validation runs fail (``benchmarks.openfast_fidelity
        --emphasis 0.3 3``), and in
        ``benchmarks.multifidelity`` (shorter runs at 0.05 s) the DFSM's DEL_t at the initial
        point was 23 % high and the multi-fidelity optimum 15 % worse than without it, so it
        is off by default: an option to try and validate, not a setting to trust.
    emphasis_rows : sequence of str or None
        Apply ``emphasis`` to these states' rows only, and of them take only the row's own
        stiffness and damping (the coefficients on the state and its rate) from the weighted
        fit; the rest of the row (couplings, input gains, offset) is then fitted on the plain
        data with those held, and every other row is the plain fit. With ``notch_harmonics``
        the notch then shapes only that weighted (mode) stage: the forcing gains keep every
        band. ``None`` (default): ``emphasis`` weighs every row as a whole. On the real
        OpenFAST runs ``emphasis: [0.4, 10], emphasis_rows: [tt_disp], notch_harmonics: [3],
        notch_inputs: true`` puts the fitted tower mode at 0.53-0.55 Hz (OpenFAST's tower
        fore-aft mode; the plain fit: 0.36-0.40 Hz, on 3P) and the closed loops stay up
        (``benchmarks.controller_ranking --judge loo``: 1 failed of 14 as without, DEL rank
        correlation 0.89 / 0.71 against 0.71 / 0.54, mean |DEL error| 25 % / 64 % against
        30 % / 66 %); judged on seed 3 the DEL is under-predicted by 15-30 % on most designs
        (mean |DEL error| 18 % / 27 % against 12 % / 20 %, rank correlation 0.89 / 0.93 against
        0.96 / 0.79, tower-band peak within 5 % of OpenFAST's, mostly 3P there, in 4 of 14 runs
        against 5), and ``benchmarks.openfast_fidelity`` worsens (pitch RMS error 0.56 deg, DEL
        23 %, against 0.46 deg, 7.8 %): the rotor's 3P forcing, which the plain fit's mode on 3P
        stood in for, is not among the inputs. Off by default.
    notch_inputs : bool
        Apply the ``notch_harmonics`` band-stops to the inputs as well (the same linear filter
        on both sides of ``xi' = A xi + B u`` keeps the relation exact; a notch on the states
        only leaves the inputs' 3P content, e.g. the rotor-averaged wind's, unexplained).
    margin : float
        Every eigenvalue of every ``A`` (and of the interpolated ``A(s)``, checked on 100
        points per interval) has real part ``<= -margin`` [1/s]. Guaranteed: where the
        least-squares bin misses it, the closest parameters that meet it are sought (SLSQP
        on the eigenvalue constraints); where that stalls, the bin moves towards a model that
        meets it by construction (its neighbour, or decoupled damped modes for the first
        bin) only as far as needed. The report says how far (``towards_neighbour``).
    bin_width : float
        Runs whose mean winds round to the same multiple of ``bin_width`` [m/s] share a bin.
    start_wind : float or None
        Bin to fit first (default: the middle bin); the others warm-start outward from it.
    refine : bool
        Refine each bin by open-loop simulation error (recorded controls). Off by default:
        measured on the real OpenFAST runs, it lowers the open-loop prediction error but
        worsens the closed-loop response with the controller (the quantity that matters);
        the simulation error is reported for every bin either way.
    horizon : float
        Length of the multi-step prediction windows [s].
    refine_dt : float
        Step of the refinement simulation [s].
    max_windows : int
        At most this many windows per bin enter the refinement (evenly chosen).
    max_nfev : int
        Iteration cap of the refinement (Jacobian evaluations).
    eq_weight : float
        Weight of the equation error (derivative fit) beside the simulation error in the
        refinement; keeps the model tied to the derivative data where windows are blind.
    notch_harmonics : sequence of int
        Rotor harmonics (multiples of the run's mean rotor speed, e.g. ``(3,)`` for 3P) removed
        from the states by a zero-phase band-stop (``notch_width``: relative half-width) before
        differentiating. The blade-passing forcing is not among the DFSM's inputs; left in, the
        equation-error fit explains the 3P tower response by moving the tower mode onto 3P
        (measured on the IEA-15 OpenFAST runs: fitted tower mode 0.36-0.40 Hz, 3P 0.38 Hz, the
        tower-base moment's structural peak 0.53-0.55 Hz). Empty (default): no notch.
    notch_width : float
        Relative half-width of each notch band (``f (1 -+ notch_width)``).
    thrust_path : bool
        The wind and the blade pitch act on the platform's and tower's accelerations only
        through the rotor thrust: the thrust (``rot_thrust``, OpenFAST RotThrust, needed in
        every run) is fitted first on the wind, pitch, generator speed and the rates (the
        hub's motion), then each second-order row on the states, that thrust, the wave
        input and its lags; the composition is the row. A structural prior like the torque
        balance of the generator-speed row: on closed-loop data the free regression splits
        the rotor's force between correlated wind, pitch and states. Off by default: measured
        (``benchmarks.controller_ranking --judge loo``, seed-1 OpenFAST runs of seven
        controllers, each DOE controller replayed by a model fitted without it) mean |DEL
        error| 30 % / 35 % at 14 / 16 m/s against 30 % / 66 % without, but the DEL rank
        correlation at 14 m/s 0.03 against 0.71: not a better ranking.
    schedule_tau : float
        Low-pass time constant of the scheduling wind in simulation [s].
    min_duration : float
        Minimum usable length of a run after the transient is dropped [s].
    """

    states: Sequence[str] = DEFAULT_STATES
    inputs: Sequence[str] | None = None
    outputs: Sequence[str] = DEFAULT_OUTPUTS
    first_order: Sequence[str] = ("gen_speed",)
    input_lags: dict = field(default_factory=lambda: {"wave": (1.0, 4.0)})
    row_regressors: dict | None = None
    transient: float = 100.0
    dt: float | None = 0.05
    smooth_hz: float | None = 1.0
    smooth_inputs: bool = False
    emphasis: Sequence[float] | None = None
    emphasis_rows: Sequence[str] | None = None
    margin: float = 1e-3
    bin_width: float = 1.0
    start_wind: float | None = None
    refine: bool = False
    horizon: float = 30.0
    refine_dt: float = 0.2
    max_windows: int = 30
    max_nfev: int = 30
    eq_weight: float = 0.05
    schedule_tau: float = 30.0
    min_duration: float = 60.0
    notch_harmonics: Sequence[int] = ()
    notch_width: float = 0.12
    notch_inputs: bool = False
    thrust_path: bool = False

    def __post_init__(self) -> None:
        if self.emphasis is not None:
            e = self.emphasis
            ok = isinstance(e, (list, tuple)) and len(e) == 2 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v > 0 for v in e)
            if not ok:
                raise DFSMError(f"fit spec: emphasis must be [f_hz, gain], two positive numbers; got {e!r}")
            self.emphasis = (float(e[0]), float(e[1]))
        if self.emphasis_rows is not None:
            rows = self.emphasis_rows
            if isinstance(rows, str) or not all(isinstance(n, str) for n in rows):
                raise DFSMError(f"fit spec: emphasis_rows must be a list of state names; got {rows!r}")
            bad = [n for n in rows if n not in self.states]
            if bad:
                raise DFSMError(f"fit spec: emphasis_rows: {bad} not among the states {list(self.states)}")
            if self.emphasis is None:
                raise DFSMError("fit spec: emphasis_rows needs emphasis ([f_hz, gain]) to weigh those rows by")
            self.emphasis_rows = tuple(rows)

    def resolved(self, runs: Sequence[TimeSeries] = ()) -> "FitSpec":
        """A copy with the data-dependent defaults (``inputs``, ``row_regressors``) filled in."""
        d = dict(self.__dict__)
        if d["inputs"] is None:
            free = bool(runs) and all("wind_rotor" in r and "surge" in r and "ptfm_pitch" in r for r in runs)
            d["inputs"] = ("wind_rotor_free" if free else "wind",) + tuple(DEFAULT_INPUTS[1:])
        if d["row_regressors"] is None:
            d["row_regressors"] = (
                {"gen_speed": ("gen_speed", "wind", "gen_torque", "pitch",
                               *(f"d_{s}" for s in self.states if s not in self.first_order))}
                if "gen_speed" in self.states else {})
        return FitSpec(**d)

    def structure(self) -> ModelStructure:
        spec = self.resolved() if self.inputs is None or self.row_regressors is None else self
        return ModelStructure.create(spec.states, spec.inputs, spec.outputs, spec.first_order, spec.input_lags,
                                     spec.row_regressors)

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("states", "inputs", "outputs", "first_order", "notch_harmonics", "emphasis_rows"):
            d[k] = None if d[k] is None else list(d[k])
        d["input_lags"] = {k: list(v) for k, v in self.input_lags.items()}
        if self.row_regressors is not None:
            d["row_regressors"] = {k: list(v) for k, v in self.row_regressors.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FitSpec":
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise DFSMError(f"fit spec: unknown field(s) {', '.join(sorted(unknown))}")
        return cls(**d)


@dataclass
class RunData:
    """One run prepared for identification (time on the last axis).

    Attributes
    ----------
    t : ndarray, shape (n_t,)
    X : ndarray, shape (n_x, n_t)        states ``xi``
    Xdot : ndarray, shape (n_x, n_t)     their derivatives
    U : ndarray, shape (n_u, n_t)        inputs
    Y : ndarray, shape (n_y, n_t)        outputs
    source : str
    mean_wind : float                    the run's operating point [m/s]: ``meta["nominal_wind"]``
                                         when the run states it (a load case's mean), else the
                                         mean of the scheduling wind after the transient
    sha256 : str or None
    """

    t: np.ndarray
    X: np.ndarray
    Xdot: np.ndarray
    U: np.ndarray
    Y: np.ndarray
    source: str
    mean_wind: float
    sha256: str | None = None
    controller: str | None = None  # label of the controller the run was made with (meta["controller"])
    thrust: np.ndarray | None = None  # rotor thrust [N] (FitSpec.thrust_path)
    mode: "RunData | None" = None  # the notched data the emphasized rows' modes are fitted on (emphasis_rows)

    def decimate(self, k: int) -> "RunData":
        s = slice(None, None, k)
        return RunData(self.t[s], self.X[:, s], self.Xdot[:, s], self.U[:, s], self.Y[:, s], self.source,
                       self.mean_wind, self.sha256, self.controller,
                       None if self.thrust is None else self.thrust[s],
                       None if self.mode is None else self.mode.decimate(k))


def _lag_filter(u: np.ndarray, dt: float, tau: float) -> np.ndarray:
    """Exact zero-order-hold discretization of ``z' = (u - z)/tau`` started at ``u[0]``.

    ``z[k] = a z[k-1] + (1 - a) u[k-1]`` with ``a = exp(-dt/tau)``.
    """
    a = np.exp(-dt / tau)
    z = np.empty_like(u)
    z[0] = u[0]
    if u.size > 1:
        z[1:], _ = lfilter([1 - a], [1, -a], u[:-1], zi=[a * u[0]])
    return z


def prepare_run(ts: TimeSeries, structure: ModelStructure, spec: FitSpec) -> RunData:
    """Turn one run into regression data: states, derivatives, inputs, outputs.

    Derivatives are taken on the whole (resampled, optionally smoothed) record by cubic
    splines, then the first ``spec.transient`` seconds are dropped. With ``emphasis_rows``
    the rotor-harmonic notch shapes only :attr:`RunData.mode` (the data the emphasized rows'
    stiffness and damping are fitted on); the returned data keep every band.
    """
    if spec.notch_harmonics and spec.emphasis_rows is not None:
        plain = prepare_run(ts, structure, replace(spec, notch_harmonics=()))
        plain.mode = prepare_run(ts, structure, replace(spec, emphasis_rows=None))
        return plain
    needed = list(dict.fromkeys([*structure.states, *structure.inputs, *structure.outputs,
                                 *(["rot_thrust"] if spec.thrust_path else [])]))
    if "wind_rotor_free" in needed and "wind_rotor_free" not in ts:
        ts = ts.with_signals({"wind_rotor_free": free_rotor_wind(ts)})
    ts = ts.select(needed)  # raises DataError naming the file and channel
    if spec.dt is not None and abs(ts.dt - spec.dt) > 1e-9:
        ts = ts.resample(spec.dt)
    dt = ts.dt
    usable = ts.time[-1] - (ts.time[0] + spec.transient)
    if usable < spec.min_duration:
        raise DataError(
            f"{ts.source}: too short to fit: {ts.duration:.1f} s record, {max(usable, 0):.1f} s after dropping "
            f"the {spec.transient:g} s transient; need at least {spec.min_duration:g} s"
        )
    t = ts.time
    pos = ts.stack(structure.states)
    if spec.smooth_hz:
        pos = zero_phase_lowpass(pos, dt, spec.smooth_hz)
    if spec.notch_harmonics:
        pos = _notch_rotor_harmonics(pos, ts, dt, spec)
    d1, d2 = spline_derivatives(t, pos, order=2)
    so = [structure.states.index(s) for s in structure.second_order]
    U = ts.stack(structure.inputs)
    if spec.smooth_hz and spec.smooth_inputs:
        # the same filter on both sides of xi' = A xi + B u keeps the relation exact
        U = zero_phase_lowpass(U, dt, spec.smooth_hz)
    if spec.notch_harmonics and spec.notch_inputs:
        U = _notch_rotor_harmonics(U, ts, dt, spec)
    lags = [_lag_filter(U[structure.inputs.index(n)], dt, tau) for n, tau in structure.lag_states]
    lag_dot = [(U[structure.inputs.index(n)] - z) / tau for (n, tau), z in zip(structure.lag_states, lags)]
    X = np.vstack([pos, d1[so], *lags]) if lags else np.vstack([pos, d1[so]])
    Xdot = np.vstack([d1, d2[so], *lag_dot]) if lags else np.vstack([d1, d2[so]])
    keep = t >= t[0] + spec.transient - 1e-9
    Y = ts.stack(structure.outputs)
    nominal = ts.meta.get("nominal_wind")
    mean_wind = float(nominal) if nominal is not None else float(np.mean(U[0, keep]))
    ctrl = ts.meta.get("controller")
    thrust = ts["rot_thrust"][keep] if spec.thrust_path else None
    return RunData(t[keep], X[:, keep], Xdot[:, keep], U[:, keep], Y[:, keep], ts.source,
                   mean_wind, ts.meta.get("sha256"), None if ctrl is None else str(ctrl), thrust)


def _notch_rotor_harmonics(pos: np.ndarray, ts: TimeSeries, dt: float, spec: FitSpec) -> np.ndarray:
    """Zero-phase band-stops at multiples of the run's mean rotor speed (after the transient)."""
    name = "rot_speed" if "rot_speed" in ts else "gen_speed" if "gen_speed" in ts else None
    if name is None:
        raise DataError(f"{ts.source}: FitSpec.notch_harmonics needs rot_speed or gen_speed")
    keep = ts.time >= ts.time[0] + spec.transient
    f_rot = float(np.mean(ts[name][keep])) / (2 * np.pi)
    nyq = 0.5 / dt
    for h in spec.notch_harmonics:
        lo, hi = h * f_rot * (1 - spec.notch_width), h * f_rot * (1 + spec.notch_width)
        if not 0 < lo < hi < nyq:
            continue
        sos = butter(2, [lo / nyq, hi / nyq], btype="bandstop", output="sos")
        pos = sosfiltfilt(sos, pos, axis=-1)
    return pos


# --------------------------------------------------------------------------- per-bin math
class _BinProblem:
    """Scaled regression data and structure of one bin."""

    def __init__(self, runs: list[RunData], st: ModelStructure, emphasis: Sequence[float] | None = None,
                 thrust_path: bool = False, emphasis_rows: Sequence[str] | None = None):
        self.st = st
        self.runs = runs
        self.thrust_path = thrust_path and all(r.thrust is not None for r in runs)
        self.rows = st.unknown_rows
        X = np.hstack([r.X for r in runs])
        U = np.hstack([r.U for r in runs])
        self.Phi = np.vstack([X, U, np.ones((1, X.shape[1]))])  # (n_reg, N)
        self.T = np.hstack([r.Xdot[self.rows] for r in runs])      # (n_unk, N)
        # what the derivative regression weighs (FitSpec.emphasis): v + g * highpass(v), run
        # by run; the same linear filter on regressors and targets keeps the relation exact
        # and only reweighs it. Reports (equation error) and the output fit use the raw data.
        self.Phi_w, self.T_w = self.Phi, self.T
        # emphasis_rows: the states whose rows get it (None: every row); the others keep the
        # plain data (each row is its own regression)
        n_s = len(st.states)
        row_state = [st.states[r] if r < n_s else st.second_order[r - n_s] for r in self.rows]
        self.emph = np.array([bool(emphasis) and (emphasis_rows is None or s in emphasis_rows) for s in row_state])
        if self.emph.any():
            f_hz, gain = float(emphasis[0]), float(emphasis[1])
            pw, tw = [], []
            for r in runs:
                sos = butter(2, f_hz, "highpass", fs=1.0 / float(np.median(np.diff(r.t))), output="sos")
                m = r.mode if r.mode is not None else r
                phi = np.vstack([m.X, m.U])
                pw.append(phi + gain * sosfiltfilt(sos, phi, axis=1))
                tw.append(m.Xdot[self.rows] + gain * sosfiltfilt(sos, m.Xdot[self.rows], axis=1))
            self.Phi_w = np.vstack([np.hstack(pw), np.ones((1, X.shape[1]))])
            self.T_w = np.where(self.emph[:, None], np.hstack(tw), self.T)
        self.Y = np.hstack([r.Y for r in runs])
        # scaling: regressors by their std (constant column by 1), targets by their std
        sp = self.Phi.std(axis=1)
        sp[-1] = 1.0
        sp[sp == 0] = 1.0
        self.sp = sp
        stt = self.T.std(axis=1)
        stt[stt == 0] = 1.0
        self.st_t = stt
        Ps = self.Phi_w / sp[:, None]
        self.G = Ps @ Ps.T / Ps.shape[1]
        # emphasis_rows: those rows take only their own stiffness and damping (coefficients on
        # their position and rate) from the weighted fit; the rest of the row is fitted on the
        # plain data with those held, so the weighting moves the mode, not the low-frequency balance
        self.own = np.zeros((self.rows.size, len(st.regressor_names)), dtype=bool)
        if emphasis_rows is not None and self.emph.any():
            names = st.regressor_names
            for i, s in enumerate(row_state):
                if self.emph[i]:
                    self.own[i] = [n in (s, f"d_{s}") for n in names]
            P0 = self.Phi / sp[:, None]
            self.G = P0 @ P0.T / P0.shape[1]
        self.A0, self.B0 = st.known_part()
        self.n_x, self.n_u = st.n_x, st.n_u
        self.mask = st.free_mask()                                  # (n_unk, n_reg)

    def pack(self, Ts) -> np.ndarray:
        """Free entries of scaled parameters (leading batch axes kept)."""
        Ts = np.asarray(Ts)
        return Ts[..., self.mask]

    def unpack(self, p) -> np.ndarray:
        p = np.asarray(p)
        out = np.zeros(p.shape[:-1] + self.mask.shape)
        out[..., self.mask] = p
        return out

    # Theta (n_unk, n_reg) in physical units <-> scaled
    def to_scaled(self, Theta):
        return Theta * self.sp[None, :] / self.st_t[:, None]

    def from_scaled(self, Ts):
        return Ts * self.st_t[:, None] / self.sp[None, :]

    def least_squares(self, prior: tuple[np.ndarray, float] | None = None) -> np.ndarray:
        """Equation-error fit of the free entries, row by row on its own regressors.

        With ``prior = (Theta_prior, lam)`` the fit is pulled towards ``Theta_prior`` by a
        ridge term ``lam * |Theta_s - Theta_prior_s|^2`` in scaled coordinates (the scaled
        Gram matrix has unit diagonal, so ``lam`` is relative to the data's weight).
        """
        if prior is None and getattr(self, "_ls", None) is not None:
            return self._ls
        Pw = self.Phi_w / self.sp[:, None]
        P0 = self.Phi / self.sp[:, None]
        Tw = self.T_w / self.st_t[:, None]
        T0 = self.T / self.st_t[:, None]
        N = Pw.shape[1]
        out = np.zeros(self.mask.shape)
        ref = None if prior is None else self.to_scaled(prior[0])

        def solve(P, T, cols, r):
            if prior is None:
                return np.linalg.lstsq(P[cols].T, T, rcond=None)[0]
            lam = prior[1]
            G = P[cols] @ P[cols].T / N + lam * np.eye(int(cols.sum()))
            return np.linalg.solve(G, P[cols] @ T / N + lam * r[cols])

        for i in range(self.mask.shape[0]):  # each row on its own regressors
            cols = self.mask[i]
            r = None if ref is None else ref[i]
            if self.emph[i]:
                out[i, cols] = solve(Pw, Tw[i], cols, r)
            else:
                out[i, cols] = solve(P0, T0[i], cols, r)
            own = self.own[i] & cols
            if own.any():  # held own stiffness/damping, the rest on the plain data
                rest = cols & ~own
                out[i, rest] = solve(P0, T0[i] - out[i, own] @ P0[own], rest, r)
        result = self.from_scaled(out)
        if prior is None and self.thrust_path:
            result = self._thrust_rows(result)
        if prior is None:
            self._ls = result
        return result

    def _thrust_rows(self, Theta: np.ndarray) -> np.ndarray:
        """Second-order rows through the rotor thrust (:attr:`FitSpec.thrust_path`), physical units."""
        st = self.st
        names = st.regressor_names
        n_s = len(st.states)
        w_in = st.inputs[0]
        t_cols = [names.index(n) for n in (w_in, "pitch", "gen_speed", *(f"d_{s}" for s in st.second_order), "1")
                  if n in names]
        T = np.hstack([r.thrust for r in self.runs])
        P = self.Phi[t_cols]
        sc = P.std(axis=1)
        sc[sc == 0] = 1.0
        th, *_ = np.linalg.lstsq((P / sc[:, None]).T, T, rcond=None)
        theta_T = np.zeros(len(names))
        theta_T[t_cols] = th / sc                          # T ~ theta_T @ Phi
        T_hat = theta_T @ self.Phi
        wave_cols = [j for j, n in enumerate(names) if n == "wave" or n.startswith("lag_wave")]
        x_cols = list(range(st.n_x))
        out = Theta.copy()
        for i, r in enumerate(self.rows):
            if r < n_s:  # first-order rows (generator speed) keep their own regression
                continue
            own = np.flatnonzero(self.own[i])  # held stiffness/damping (emphasis_rows)
            cols = sorted((set(x_cols) | set(wave_cols)) - set(own.tolist()))
            target = self.T[i] - Theta[i, own] @ self.Phi[own] if own.size else self.T[i]
            R = np.vstack([self.Phi[cols], T_hat[None], np.ones((1, T_hat.size))])
            rs = R.std(axis=1)
            rs[rs == 0] = 1.0
            coef, *_ = np.linalg.lstsq((R / rs[:, None]).T, target, rcond=None)
            coef = coef / rs
            row = np.zeros(len(names))
            row[cols] = coef[:len(cols)]
            row[own] = Theta[i, own]
            row += coef[len(cols)] * theta_T
            row[-1] += coef[-1]
            out[i] = row * self.mask[i]
        return out

    def assemble(self, Theta):
        """Full ``A, B, c`` (batched over leading axes of Theta)."""
        Theta = np.asarray(Theta)
        lead = Theta.shape[:-2]
        A = np.broadcast_to(self.A0, lead + self.A0.shape).copy()
        B = np.broadcast_to(self.B0, lead + self.B0.shape).copy()
        c = np.zeros(lead + (self.n_x,))
        A[..., self.rows, :] = Theta[..., :, : self.n_x]
        B[..., self.rows, :] = Theta[..., :, self.n_x: self.n_x + self.n_u]
        c[..., self.rows] = Theta[..., :, -1]
        return A, B, c

    def eq_nrmse(self, Theta) -> np.ndarray:
        pred = Theta @ self.Phi
        return np.sqrt(np.mean((pred - self.T) ** 2, axis=1)) / self.st_t


def _abscissa_and_grad(A: np.ndarray, rows: np.ndarray, n_x: int):
    """Real parts of all eigenvalues of A and their gradients w.r.t. A[rows, :]."""
    lam, wl, vr = eig(A, left=True, right=True)
    re = lam.real
    grads = np.empty((lam.size, rows.size, n_x))
    for k in range(lam.size):
        w, v = wl[:, k], vr[:, k]
        denom = np.vdot(w, v)  # w^H v
        g = np.outer(np.conj(w), v) / denom  # d lambda / d A_ij = conj(w_i) v_j / (w^H v)
        grads[k] = g.real[rows, :]
    return re, grads


def _constraint_points(bp: _BinProblem, neighbour_A: np.ndarray | None, s_points: Sequence[float]):
    """List of (weight_on_this_bin, fixed_part) so that A(s) = w*A_this + fixed."""
    pts = [(1.0, np.zeros((bp.n_x, bp.n_x)))]
    if neighbour_A is not None:
        for s in s_points:
            pts.append((s, (1 - s) * neighbour_A))
    return pts


def _max_real(bp, Theta, pts) -> float:
    A, _, _ = bp.assemble(Theta)
    return max(float(np.max(np.linalg.eigvals(w * A + F).real)) for w, F in pts)


def _project_stable(bp: _BinProblem, Theta_ref: np.ndarray, margin: float, pts,
                    safe: Callable[[], np.ndarray], maxiter: int = 200):
    """Closest parameters to ``Theta_ref`` (metric: scaled Gram matrix) meeting the margin.

    SLSQP on the eigenvalue constraints first; where it stalls (the spectral abscissa is not
    smooth), :func:`_homotopy_repair` moves the result towards ``safe()``, which meets the
    margin by construction, so the repair cannot fail.
    """
    n_unk, n_reg = Theta_ref.shape
    Ts_ref = bp.to_scaled(Theta_ref)
    G = bp.G
    target = margin * 2.0  # aim inside the constraint: the refinement needs room to move

    def obj(p):
        D = bp.unpack(p) - Ts_ref
        DG = D @ G
        return float(np.sum(DG * D)), (2 * DG)[bp.mask]

    scale_A = (bp.st_t[:, None] / bp.sp[None, : bp.n_x])  # dA/dTs for the A block

    def cons(p):
        Theta = bp.from_scaled(bp.unpack(p))
        A, _, _ = bp.assemble(Theta)
        vals = []
        for w, F in pts:
            re, _ = _abscissa_and_grad(w * A + F, bp.rows, bp.n_x)
            vals.append(-target - re)
        return np.concatenate(vals)

    def cons_jac(p):
        Theta = bp.from_scaled(bp.unpack(p))
        A, _, _ = bp.assemble(Theta)
        jacs = []
        for w, F in pts:
            _, g = _abscissa_and_grad(w * A + F, bp.rows, bp.n_x)
            J = np.zeros((g.shape[0], n_unk, n_reg))
            J[:, :, : bp.n_x] = -w * g * scale_A[None]
            jacs.append(J[:, bp.mask])
        return np.vstack(jacs)

    res = minimize(obj, bp.pack(Ts_ref), jac=True, method="SLSQP",
                   constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
                   options={"maxiter": maxiter, "ftol": 1e-12})
    Theta = bp.from_scaled(bp.unpack(res.x))
    if not np.all(np.isfinite(Theta)) or _max_real(bp, Theta, pts) > -margin:
        # from the stalled SLSQP point and from the unconstrained fit; keep the closer one
        target = safe()
        cands = [_homotopy_repair(bp, T0, target, margin, pts)
                 for T0 in (Theta, Theta_ref) if np.all(np.isfinite(T0))]
        Theta = min(cands, key=lambda T: obj(bp.pack(bp.to_scaled(T)))[0])
    return Theta, int(res.nit)


def _safe_theta(bp: _BinProblem, Theta: np.ndarray, margin: float) -> np.ndarray:
    """Parameters that meet the margin by construction, as close to ``Theta`` as is simple.

    The couplings between the mechanical states are dropped (their columns zeroed in the
    unknown rows; inputs, lag states and offsets kept): ``A`` is then block triangular, each
    second-order state a damped oscillator ``q'' = k q + c q'`` with ``k < 0`` and ``c`` chosen
    so both roots have real part ``<= -2 margin``, each first-order state ``x' = a x`` with
    ``a <= -2 margin``, and the lag states keep their known poles ``-1/tau``.
    """
    st = bp.st
    n_s, n_so = len(st.states), len(st.second_order)
    mech = n_s + n_so  # columns 0..mech-1: positions and rates; then the lag states
    lag_poles = [-1.0 / tau for _, tau in st.lag_states]
    if lag_poles and max(lag_poles) > -margin:
        raise DFSMError(f"stability margin {margin:g} 1/s is larger than the pole of an input lag "
                        f"({max(lag_poles):g} 1/s): lower FitSpec.margin or the lag time constants")
    m2 = 2.0 * margin
    S = np.array(Theta, dtype=float, copy=True)
    S[:, :mech] = 0.0
    names = st.state_names
    for i, r in enumerate(bp.rows):
        if r >= n_s:  # acceleration row of a second-order state
            p, v = st.states.index(st.second_order[r - n_s]), r
            b = max(-float(Theta[i, p]), m2 * m2)            # stiffness  -k > 0
            a = min(max(-float(Theta[i, v]), 2.0 * m2), 2.0 * np.sqrt(b))  # damping -c in [4m, 2 sqrt(b)]
            need = {p: -b, v: -a}
        else:  # first-order state
            need = {r: min(float(Theta[i, r]), -m2)}
        for col, val in need.items():
            if not bp.mask[i, col] and Theta[i, col] != val:
                raise DFSMError(f"stability repair impossible: the row of {names[r]!r} may not depend on "
                                f"{names[col]!r} (FitSpec.row_regressors), so its mode cannot be damped")
            S[i, col] = val
    return S


def _homotopy_repair(bp: _BinProblem, Theta: np.ndarray, safe: np.ndarray, margin: float, pts,
                     iters: int = 40) -> np.ndarray:
    """``Theta + t (safe - Theta)`` with the smallest ``t`` in [0, 1] (bisection) that meets the
    margin at every constraint point; ``safe`` meets it (``t = 1``), so this always succeeds."""
    inner = -1.05 * margin  # a little inside, so points between the checked ones pass too

    def ok(t):
        return _max_real(bp, Theta + t * (safe - Theta), pts) <= inner
    if not ok(1.0):
        raise DFSMError("stability repair failed: the fallback model does not meet the eigenvalue margin")
    lo, hi = 0.0, 1.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return Theta + hi * (safe - Theta)


class _Windows:
    """Multi-step prediction windows of one bin (batched simulation)."""

    def __init__(self, bp: _BinProblem, spec: FitSpec, dt_data: float):
        k = max(1, int(round(spec.refine_dt / dt_data)))
        self.dt = dt_data * k
        H = max(2, int(round(spec.horizon / self.dt)))
        x0, Uw, Xw = [], [], []
        for r in bp.runs:
            rd = r.decimate(k)
            n = rd.t.size
            for start in range(0, n - H, H):
                x0.append(rd.X[:, start])
                Uw.append(rd.U[:, start: start + H + 1].T)
                Xw.append(rd.X[:, start + 1: start + H + 1].T)
        if not x0:
            raise DFSMError("runs too short for one refinement window; lower FitSpec.horizon")
        idx = np.unique(np.linspace(0, len(x0) - 1, min(spec.max_windows, len(x0))).round().astype(int))
        self.x0 = np.array(x0)[idx]                     # (K, n_x)
        self.U = np.array(Uw)[idx]                      # (K, H + 1, n_u)
        self.X = np.array(Xw)[idx]                      # (K, H, n_x)
        n_phys = len(bp.st.states) + len(bp.st.second_order)
        self.cols = np.arange(n_phys)
        sc = np.hstack([r.X[: n_phys] for r in bp.runs]).std(axis=1)
        sc[sc == 0] = 1.0
        self.scale = sc
        self.H = H

    def simulate(self, A, B, c):
        """Batched over leading axis P of A (P, n, n): predicted states (P, K, H, n_x).

        Exact first-order-hold discretization: inputs linear between samples.
        """
        P, n = A.shape[0], A.shape[1]
        nu = B.shape[2]
        m = n + 2 * nu + 1
        M = np.zeros((P, m, m))
        M[:, :n, :n] = A
        M[:, :n, n: n + nu] = B
        M[:, :n, -1] = c
        M[:, n: n + nu, n + nu: n + 2 * nu] = np.eye(nu) / self.dt
        E = expm(M * self.dt)
        Ad, G0, G1, cd = E[:, :n, :n], E[:, :n, n: n + nu], E[:, :n, n + nu: n + 2 * nu], E[:, :n, -1]
        G0T = np.transpose(G0 - G1, (0, 2, 1))[:, None]
        G1T = np.transpose(G1, (0, 2, 1))[:, None]
        # forcing for every window and step: (P, K, H, n)
        F = np.matmul(self.U[None, :, :-1], G0T) + np.matmul(self.U[None, :, 1:], G1T) + cd[:, None, None, :]
        x = np.broadcast_to(self.x0, (P,) + self.x0.shape).copy()
        AdT = np.transpose(Ad, (0, 2, 1))
        out = np.empty((P, self.x0.shape[0], self.H, n))
        for h in range(self.H):
            x = np.matmul(x, AdT) + F[:, :, h]
            out[:, :, h] = x
        return out

    def residuals(self, pred):
        """Normalized residuals, (P, R)."""
        e = (pred[..., self.cols] - self.X[None][..., self.cols]) / self.scale
        return e.reshape(pred.shape[0], -1) / np.sqrt(e[0].size)

    def nrmse(self, A, B, c) -> np.ndarray:
        pred = self.simulate(A[None], B[None], c[None])[0]
        e = pred[..., self.cols] - self.X[..., self.cols]
        return np.sqrt(np.mean(e**2, axis=(0, 1))) / self.scale


def _refine(bp: _BinProblem, win: _Windows, Theta0: np.ndarray, margin: float, pts, max_nfev: int,
            prior: tuple[np.ndarray, float] | None = None, eq_weight: float = 0.05):
    """Minimize simulation error over the windows, stability as a penalty."""
    n_unk, n_reg = Theta0.shape
    penalty_w = 50.0
    # equation-error term (quadratic form of the least-squares problem, G = L L^T) keeps the
    # refined model close to the data's derivative information where the windows are blind
    Ts_ls = bp.to_scaled(bp.least_squares())
    L = np.linalg.cholesky(bp.G + 1e-12 * np.eye(n_reg))
    eq_w = np.sqrt(eq_weight / n_unk)

    def stab_pen(Theta):
        return penalty_w * max(0.0, _max_real(bp, Theta, pts) + margin * 1.05) / max(margin, 1e-6)

    def fun_batch(Ps):  # Ps: (P, n_free) scaled free parameters
        Full = bp.unpack(Ps)
        Th = bp.from_scaled(Full)
        A, B, c = bp.assemble(Th)
        r = win.residuals(win.simulate(A, B, c))
        pen = np.array([[stab_pen(t)] for t in Th])
        D = Full - Ts_ls[None]
        parts = [r, pen, eq_w * np.matmul(D, L).reshape(Ps.shape[0], -1)]
        if prior is not None:
            ref, lam = prior
            parts.append(np.sqrt(lam) * (Ps - bp.pack(bp.to_scaled(ref))[None]) / np.sqrt(Ps.shape[1]))
        return np.hstack(parts)

    def jac_and_res(p):
        h = 1e-6 * (1.0 + np.abs(p))
        R = fun_batch(np.vstack([p[None], p[None] + np.diag(h)]))
        return ((R[1:] - R[0][None]) / h[:, None]).T, R[0]

    x, n_jac = _levenberg_marquardt(lambda p: fun_batch(p[None])[0], jac_and_res,
                                    bp.pack(bp.to_scaled(Theta0)), max_nfev)
    Theta = bp.from_scaled(bp.unpack(x))
    return Theta, n_jac, 0.0


def _levenberg_marquardt(fun, jac_and_res, x0, max_jac: int, ftol: float = 1e-3):
    """Small dense Levenberg-Marquardt on the normal equations (n_params is tens).

    Returns the solution and the number of Jacobian evaluations (the iteration count).
    """
    x = x0.copy()
    J, r = jac_and_res(x)
    cost = 0.5 * float(r @ r)
    lam = 1e-3
    n_jac = 1
    while n_jac <= max_jac:
        g = J.T @ r
        H = J.T @ J
        d = np.diag(H).copy()
        d[d <= 0] = 1e-12
        improved = False
        for _ in range(12):
            try:
                step = -np.linalg.solve(H + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            r_new = fun(x + step)
            c_new = 0.5 * float(r_new @ r_new)
            if c_new < cost:
                improved = True
                break
            lam *= 4.0
        if not improved:
            break
        gain = cost - c_new
        x = x + step
        cost = c_new
        lam = max(lam / 3.0, 1e-9)
        # residuals are normalized (cost ~ half the mean squared relative error), so an
        # absolute floor of 1e-8 means "nothing left to gain"
        if gain < ftol * cost or gain < 1e-8:
            break
        J, r = jac_and_res(x)
        n_jac += 1
    return x, n_jac



def _sim_cost(win, bp, Theta) -> float:
    A, B, c = bp.assemble(Theta)
    r = win.residuals(win.simulate(A[None], B[None], c[None]))
    return float(0.5 * np.sum(r**2))


def _fit_bin(bp: _BinProblem, spec: FitSpec, neighbour: dict | None, s_points: Sequence[float],
             dt_data: float, prior: tuple[np.ndarray, float] | None = None, warm: np.ndarray | None = None,
             guarantee: bool = False) -> dict:
    """Fit one bin. With ``guarantee`` the result meets the margin on a dense set of points
    of the interval to the neighbour (100 per interval, like :meth:`DFSM.max_real_eig`),
    moving towards the neighbour where it must (see :func:`_homotopy_repair`)."""
    t0 = _time.perf_counter()
    nb_A = None if neighbour is None else neighbour["A"]
    pts = _constraint_points(bp, nb_A, s_points)
    Theta_ls = bp.least_squares(prior)  # a prior (model being updated) regularizes short data
    A_ls, _, _ = bp.assemble(Theta_ls)
    ls_max_real = float(np.max(np.linalg.eigvals(A_ls).real))
    # meets every constraint by construction: the neighbour itself (A(s) is then the
    # neighbour's A all along the interval), or decoupled damped modes for the first bin
    # (made only when a repair needs it: the first bin's may be impossible for its structure)
    safe = functools.cache(lambda: neighbour["Theta"] if neighbour is not None
                           else _safe_theta(bp, Theta_ls, spec.margin))
    proj_iters = 0
    if _max_real(bp, Theta_ls, pts) > -spec.margin:
        Theta_stable, proj_iters = _project_stable(bp, Theta_ls, spec.margin, pts, safe)
        repaired = True
    else:
        Theta_stable, repaired = Theta_ls, False
    Theta = Theta_stable
    nfev = 0
    win = _Windows(bp, spec, dt_data)  # the model is judged by its simulation error either way
    sim_before = float(_sim_cost(win, bp, Theta_stable))
    if spec.refine:
        # start from the best (by simulation error) of: this bin's stable fit, the fitted
        # neighbour (warm start along wind speed), and the model being updated
        starts = [Theta_stable] + ([np.where(bp.mask, neighbour["Theta"], 0.0)] if neighbour is not None else [])
        if warm is not None:
            starts.append(np.where(bp.mask, warm, 0.0))
        feasible = [s for s in starts if _max_real(bp, s, pts) <= -spec.margin]
        costs = [_sim_cost(win, bp, s) for s in feasible]
        start = feasible[int(np.argmin(costs))]
        Theta_r, nfev, _ = _refine(bp, win, start, spec.margin, pts, spec.max_nfev, prior, spec.eq_weight)
        if _max_real(bp, Theta_r, pts) > -spec.margin:
            Theta_r, it = _project_stable(bp, Theta_r, spec.margin, pts, safe)
            proj_iters += it
        if _sim_cost(win, bp, Theta_r) < min(costs):
            Theta = Theta_r
        else:
            Theta = start
    homotopy = 0.0
    if guarantee and nb_A is not None:
        dense = _constraint_points(bp, nb_A, np.linspace(0.0, 1.0, 101)[1:-1])
        if _max_real(bp, Theta, dense) > -spec.margin:
            fixed = _homotopy_repair(bp, Theta, safe(), spec.margin, dense)
            d = safe() - Theta
            homotopy = float(np.sum((fixed - Theta) * d) / max(np.sum(d * d), 1e-300))
            Theta, repaired = fixed, True
    A, B, c = bp.assemble(Theta)
    # outputs by linear least squares on the same regressors
    sol, *_ = np.linalg.lstsq((bp.Phi / bp.sp[:, None]).T, bp.Y.T, rcond=None)
    CDy = (sol / bp.sp[:, None]).T
    C, D, y0 = CDy[:, : bp.n_x], CDy[:, bp.n_x: bp.n_x + bp.n_u], CDy[:, -1]
    y_pred = CDy @ bp.Phi
    ys = bp.Y.std(axis=1)
    ys[ys == 0] = 1.0
    nrmse_y = np.sqrt(np.mean((y_pred - bp.Y) ** 2, axis=1)) / ys
    st = bp.st
    unk_names = [st.state_names[r] for r in bp.rows]
    rep = {
        "n_runs": len(bp.runs),
        "runs": [r.source for r in bp.runs],
        "n_samples": int(bp.Phi.shape[1]),
        "ls_max_real": ls_max_real,
        "repaired": repaired,
        "projection_iterations": proj_iters,
        # fraction of the way to the neighbour's parameters the interval guarantee had to go
        "towards_neighbour": homotopy,
        "refine_nfev": nfev,
        "nrmse_xdot": dict(zip([f"d({n})" for n in unk_names], map(float, bp.eq_nrmse(Theta)))),
        "nrmse_y": dict(zip(st.outputs, map(float, nrmse_y))),
    }
    if win is not None:
        sim = win.nrmse(A, B, c)
        rep["sim_nrmse"] = dict(zip([st.state_names[i] for i in win.cols], map(float, sim)))
        rep["sim_horizon_s"] = spec.horizon
        rep["sim_cost_before_refine"] = sim_before
        rep["sim_cost"] = _sim_cost(win, bp, Theta)
    rep["modes"] = modal_summary(A)
    rep["controllers"] = _controller_split(bp, Theta, CDy)
    rep["solve_s"] = _time.perf_counter() - t0
    X = np.hstack([r.X for r in bp.runs])
    U = np.hstack([r.U for r in bp.runs])
    return {"Theta": Theta, "A": A, "B": B, "c": c, "C": C, "D": D, "y0": y0, "report": rep,
            "u_op": U.mean(axis=1), "x_op": X.mean(axis=1)}


def _controller_split(bp: _BinProblem, Theta: np.ndarray, CDy: np.ndarray) -> dict:
    """Per controller label: runs, samples and the fitted model's equation and output errors on
    that controller's samples alone (normalized by the bin's spread, as ``nrmse_xdot``)."""
    labels = [r.controller or "(unlabelled)" for r in bp.runs]
    edges = np.cumsum([0] + [r.t.size for r in bp.runs])
    ys = bp.Y.std(axis=1)
    ys[ys == 0] = 1.0
    out = {}
    for lab in dict.fromkeys(labels):
        cols = np.concatenate([np.arange(edges[j], edges[j + 1]) for j, l in enumerate(labels) if l == lab])
        Phi, T, Y = bp.Phi[:, cols], bp.T[:, cols], bp.Y[:, cols]
        e_x = np.sqrt(np.mean((Theta @ Phi - T) ** 2, axis=1)) / bp.st_t
        e_y = np.sqrt(np.mean((CDy @ Phi - Y) ** 2, axis=1)) / ys
        out[lab] = {"n_runs": labels.count(lab), "n_samples": int(cols.size),
                    "nrmse_xdot": float(np.mean(e_x)), "nrmse_y": float(np.mean(e_y))}
    return out


def _group(runs: list[RunData], width: float) -> dict[float, list[RunData]]:
    groups: dict[float, list[RunData]] = {}
    for r in runs:
        groups.setdefault(round(r.mean_wind / width) * width, []).append(r)
    return dict(sorted(groups.items()))


def _walk_order(n: int, start: int) -> list[tuple[int, int | None]]:
    """(bin, neighbour already fitted) walking outward from ``start``."""
    order = [(start, None)]
    for d in range(1, n):
        if start + d < n:
            order.append((start + d, start + d - 1))
        if start - d >= 0:
            order.append((start - d, start - d + 1))
    return order


def fit_dfsm(runs: Iterable[TimeSeries], spec: FitSpec | None = None,
             progress: Callable[[str, float, dict], None] | None = None,
             prior: DFSM | None = None, prior_weight: float = 0.0) -> DFSM:
    """Fit an LPV DFSM to time series.

    Parameters
    ----------
    runs : iterable of TimeSeries
        Training runs (SI, canonical names), e.g. from :func:`dfsm_core.io.read_run`.
    spec : FitSpec, optional
        Signals and options; defaults follow the paper with the refinements documented in
        :class:`FitSpec`.
    progress : callable, optional
        Called as ``progress(stage, wind, bin_report)`` after each bin.
    prior : DFSM, optional
        Existing model to warm-start from (see :func:`update_dfsm`).
    prior_weight : float
        Weight of a pull towards ``prior`` in the refinement (0: start only).

    Returns
    -------
    DFSM
        Stable at every bin and on a fine grid between bins (``report["max_real_eig_grid"]``).
    """
    runs = list(runs)
    spec = (spec or FitSpec()).resolved(runs)
    st = spec.structure()
    t_start = _time.perf_counter()
    data = [prepare_run(ts, st, spec) for ts in runs]
    if not data:
        raise DFSMError("no training runs given")
    dt_data = float(np.median(np.diff(data[0].t)))
    groups = _group(data, spec.bin_width)
    keys = list(groups)
    winds = np.array([np.mean([r.mean_wind for r in groups[k]]) for k in keys])
    start = int(np.argmin(np.abs(winds - (spec.start_wind if spec.start_wind is not None else np.median(winds)))))
    results: dict[int, dict] = {}
    s_points = [0.25, 0.5, 0.75]
    for i, nb in _walk_order(len(keys), start):
        bp = _BinProblem(groups[keys[i]], st, spec.emphasis, spec.thrust_path, spec.emphasis_rows)
        warm = pri = None
        if prior is not None:
            pm = prior.matrices(winds[i])
            warm = _theta_from_matrices(st, pm["A"], pm["B"], pm["c"])
            if prior_weight > 0:
                pri = (warm, prior_weight)
        n_attempts = 4
        for attempt in range(n_attempts):
            # more interpolation points each attempt; the last one guarantees the interval
            res = _fit_bin(bp, spec, None if nb is None else results[nb], s_points, dt_data, pri, warm,
                           guarantee=attempt == n_attempts - 1)
            if nb is None:
                break
            worst = _interval_worst(results[nb]["A"], res["A"], 101)
            if worst <= -spec.margin:
                break
            s_points = sorted(set(s_points) | set(np.linspace(0.05, 0.95, 10 * (attempt + 2)).round(3)))
        res["report"]["wind"] = float(winds[i])
        results[i] = res
        if progress:
            progress("bin", float(winds[i]), res["report"])
    order = sorted(results)
    model = DFSM(
        st, winds,
        np.array([results[i]["A"] for i in order]), np.array([results[i]["B"] for i in order]),
        np.array([results[i]["c"] for i in order]), np.array([results[i]["C"] for i in order]),
        np.array([results[i]["D"] for i in order]), np.array([results[i]["y0"] for i in order]),
        np.array([results[i]["u_op"] for i in order]), np.array([results[i]["x_op"] for i in order]),
        dt=dt_data, schedule_tau=spec.schedule_tau,
    )
    worst, at = model.max_real_eig()
    if not worst <= -spec.margin:  # cannot happen: every bin and interval was checked densely
        raise DFSMError(f"internal: fitted model has an eigenvalue with real part {worst:.3g} 1/s at "
                        f"wind {at:.2f} m/s (margin {spec.margin:g})")
    split: dict = {}
    for i in order:
        for lab, v in results[i]["report"]["controllers"].items():
            d = split.setdefault(lab, {"n_runs": 0, "n_samples": 0, "winds": [], "_x": 0.0, "_y": 0.0})
            d["n_runs"] += v["n_runs"]
            d["n_samples"] += v["n_samples"]
            d["winds"].append(float(winds[i]))
            d["_x"] += v["nrmse_xdot"] * v["n_samples"]
            d["_y"] += v["nrmse_y"] * v["n_samples"]
    controllers = {lab: {"n_runs": d["n_runs"], "n_samples": d["n_samples"], "winds": d["winds"],
                         "nrmse_xdot": d["_x"] / d["n_samples"], "nrmse_y": d["_y"] / d["n_samples"]}
                   for lab, d in split.items()}
    model.report = {
        "controllers": controllers,
        "bins": [results[i]["report"] for i in order],
        "max_real_eig_grid": worst,
        "max_real_eig_at": at,
        "margin": spec.margin,
        "construction_s": _time.perf_counter() - t_start,
    }
    model.meta = {
        "fit_spec": spec.to_dict(),
        "training": [{"source": r.source, "sha256": r.sha256, "mean_wind": r.mean_wind,
                      "duration_s": float(r.t[-1] - r.t[0]), "controller": r.controller} for r in data],
        "library_version": __version__,
        "warm_started_from": prior.fingerprint() if prior is not None else None,
        # range of each physical state over the training data (SI): closed-loop runs that leave
        # it by far are failed as diverged (dfsm_core.simulate)
        "state_range": {name: [float(np.min(np.hstack([r.X[j] for r in data]))),
                               float(np.max(np.hstack([r.X[j] for r in data])))]
                        for j, name in enumerate(st.states)},
    }
    return model


def _interval_worst(A0: np.ndarray, A1: np.ndarray, n: int) -> float:
    return max(float(np.max(np.linalg.eigvals((1 - s) * A0 + s * A1).real)) for s in np.linspace(0, 1, n))


def _theta_from_matrices(st: ModelStructure, A, B, c) -> np.ndarray:
    rows = st.unknown_rows
    return np.hstack([A[rows], B[rows], c[rows, None]])


def update_dfsm(model: DFSM, runs: Iterable[TimeSeries], spec: FitSpec | None = None,
                prior_weight: float = 1e-2, progress=None) -> DFSM:
    """Re-identify a DFSM for a changed plant (e.g. column spacing) from fewer, shorter runs.

    Each bin is fitted with a ridge pull (weight ``prior_weight``, relative to the data)
    towards ``model`` interpolated at the new bin's wind, which regularizes the fit when the
    new data are short; with refinement on, the refinement also starts from it. The
    structure is taken from ``model``.
    """
    base = FitSpec.from_dict(model.meta["fit_spec"]) if "fit_spec" in model.meta else FitSpec()
    if spec is None:
        spec = base
    st = model.structure
    spec.states, spec.inputs, spec.outputs = st.states, st.inputs, st.outputs
    spec.first_order = st.first_order
    spec.input_lags = {k: v for k, v in st.input_lags}
    spec.row_regressors = {k: v for k, v in st.row_regressors}
    return fit_dfsm(runs, spec, progress=progress, prior=model, prior_weight=prior_weight)
