"""Batched closed-loop simulation: any :class:`~dfsm_core.plants.base.Plant` with any
:class:`~dfsm_core.control.base.Controller`.

The engine runs ``n`` simulations in lock-step at the controller's fixed step ``dt``: per
step it reads the plant outputs, hands them to the controller as measurements, holds the
commands over the next step (zero-order hold) and advances the plant. A simulation whose
state is no longer finite or physical is marked failed with a reason and frozen; the rest
of the batch goes on. Outputs carry the same canonical channels the fit reads, so metrics
run on either fidelity.

:class:`DFSMPlant` makes a fitted :class:`~dfsm_core.dfsm.DFSM` a plant: exact
discretization (matrix exponential, zero-order hold of the inputs) on a fine grid of the
scheduling wind (each simulation uses the grid point nearest its scheduling wind), so it
stays stable at any step.

Two loops, same results: the generic loop calls the plant and the controller once per
step (any plant, any controller); a :class:`DFSMPlant` with a
:class:`~dfsm_core.control.fast.FastRosco` or a
:class:`~dfsm_core.control.rosco.RoscoController` runs in a compiled loop instead
(:mod:`dfsm_core._kernels`), which computes the same numbers (the DFSM step, the outputs
and FastRosco's law are the same compiled functions in both loops) without Python per step.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np
from scipy.linalg import expm

from . import _kernels as K
from ._validation import DataError, DFSMError, DimensionError
from .cancel import CHUNK_STEPS, checkpoint, current_check
from .control.base import Commands, Controller, Measurements
from .dfsm import DFSM
from .timeseries import TimeSeries

__all__ = ["DFSMPlant", "SimResult", "simulate", "recorded_state", "check_band", "STATE_RANGE_FACTOR", "ENGINES",
           "RESET_STARTS"]

#: How :meth:`DFSMPlant.reset` picks the initial state when none is given (``init={"start": ...}``
#: of :func:`simulate`): the training operating point (default) or the open-loop equilibrium.
RESET_STARTS: tuple[str, ...] = ("operating_point", "steady")


class DFSMPlant:
    """A fitted DFSM as a batched plant.

    Parameters
    ----------
    model : DFSM
        The fitted model. Its first input is the wind it is driven with (``wind`` or
        ``wind_rotor``, see :attr:`wind_input`); the others must be ``gen_torque``,
        ``pitch`` and ``wave``.
    grid_step : float
        Spacing of the scheduling-wind grid on which the discrete matrices are computed [m/s];
        each simulation uses the grid point nearest its scheduling wind (the matrices vary
        linearly over metres per second, so 0.01 m/s leaves no visible difference).
    overspeed_factor : float
        A simulation fails when its generator speed exceeds this multiple of the highest
        training operating point (or becomes negative by as much).
    gearbox_ratio : float
        Generator / rotor speed (1 for the direct-drive IEA-15), for the ``rot_speed`` output.

    Notes
    -----
    The step, the outputs and the failure check are compiled
    (:func:`dfsm_core._kernels.dfsm_advance`, :func:`~dfsm_core._kernels.dfsm_outputs`);
    :func:`simulate` runs the same functions inside its compiled loops when the controller
    allows it.
    """

    def __init__(self, model: DFSM, grid_step: float = 0.01, overspeed_factor: float = 3.0,
                 gearbox_ratio: float = 1.0):
        st = model.structure
        allowed = {"gen_torque", "pitch", "wave"}
        extra = [u for u in st.inputs[1:] if u not in allowed]
        if extra:
            raise DFSMError(f"DFSMPlant: unsupported model input(s) {extra}; inputs after the wind must be among {sorted(allowed)}")
        self.model = model
        self.wind_input = st.inputs[0]
        self.output_names = tuple(dict.fromkeys([*st.outputs, "gen_torque", "pitch", "wave", "rot_speed"]))
        self._idx = {name: i for i, name in enumerate(st.inputs)}
        w = model.winds
        n_grid = max(2, int(np.ceil((w[-1] - w[0]) / grid_step)) + 1) if len(w) > 1 else 1
        self._grid = np.linspace(w[0], w[-1], n_grid) if len(w) > 1 else w.copy()
        self._mats = [model.matrices(s) for s in self._grid]
        # outputs y = [C | D | y0] @ [x; u; 1] on the grid
        CDy = np.array([np.hstack([m["C"], m["D"], m["y0"][:, None]]) for m in self._mats])
        self._CDyT = np.ascontiguousarray(CDy.transpose(0, 2, 1))  # the kernels' layout: [C | D | y0]^T
        self._disc: dict[float, np.ndarray] = {}
        self._discT: dict[float, np.ndarray] = {}
        self._gs_row = st.states.index("gen_speed") if "gen_speed" in st.states else None
        op_speed = float(np.max(np.abs(model.x_op[:, self._gs_row]))) if self._gs_row is not None else 0.0
        self._gs_limit = overspeed_factor * op_speed if op_speed > 0 else np.inf
        self._overspeed_factor = overspeed_factor
        self.gearbox_ratio = gearbox_ratio
        _src = {"gen_torque": 0, "pitch": 1, "wave": 2}
        self._usrc = np.array([_src[name] for name in st.inputs[1:]], dtype=np.int64)
        self._table = self._signal_table()
        self.x = None

    # ------------------------------------------------------------ helpers
    def _discrete(self, dt: float) -> np.ndarray:
        """``[Ad | Bd | cd]`` on the grid for step ``dt``: x+ = M @ [x; u; 1] (exact, ZOH)."""
        key = round(dt, 12)
        if key not in self._disc:
            st = self.model.structure
            n, nu = st.n_x, st.n_u
            M = np.empty((len(self._grid), n, n + nu + 1))
            for g, m in enumerate(self._mats):
                Z = np.zeros((n + nu + 1, n + nu + 1))
                Z[:n, :n], Z[:n, n:n + nu], Z[:n, -1] = m["A"], m["B"], m["c"]
                M[g] = expm(Z * dt)[:n]
            self._disc[key] = M
            self._discT[key] = np.ascontiguousarray(M.transpose(0, 2, 1))
        return self._disc[key]

    def _kernel_matrices(self, dt: float) -> np.ndarray:
        """The discrete matrices transposed, ``(n_grid, n_x + n_u + 1, n_x)`` (kernel layout)."""
        self._discrete(dt)
        return self._discT[round(dt, 12)]

    def _grid_spec(self) -> tuple[float, float]:
        """``(first grid wind, grid step)`` of the nearest-point lookup."""
        g = self._grid
        return float(g[0]), float(g[1] - g[0]) if len(g) > 1 else 1.0

    def _signal_table(self) -> dict[str, tuple[int, int]]:
        """Every output signal -> (kind, index) (``dfsm_core._kernels.K_*``), in output order."""
        st = self.model.structure
        table: dict[str, tuple[int, int]] = {name: (K.K_Y, i) for i, name in enumerate(st.outputs)}
        for i, name in enumerate(st.states):
            table.setdefault(name, (K.K_X, i))
        table[self.wind_input] = (K.K_WIND, 0)
        table["wave"] = (K.K_WAVE, 0)
        table["gen_torque"] = (K.K_TQ, 0)
        table["pitch"] = (K.K_PT, 0)
        if "gen_speed" in table:
            table["rot_speed"] = (K.K_ROT, 0)
        return table

    @staticmethod
    def _vec(a, n: int) -> np.ndarray:
        return np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=float), (n,)))

    # ------------------------------------------------------------ protocol
    def reset(self, wind, wave, *, gen_torque=None, pitch=None, x0=None, schedule=None,
              start: str = "operating_point") -> None:
        """Start each simulation at the model's operating point, or at a given state.

        ``start="operating_point"`` (default): the training operating point at the scheduling
        wind, ``x_op`` and ``u_op`` interpolated between the bins (the mean state and inputs of
        the closed-loop training data, so a state the plant was seen in). ``start="steady"``:
        the open-loop equilibrium ``x = -A^-1 (B u + c)`` at the first wind sample with the
        commands held, which for a model fitted on little data can lie far from anything it
        was trained on (a DFSM fitted on one short OpenFAST run started there above its
        overspeed band). The commands are the given ones or the operating point's. A model
        without an operating point (``x_op`` all zero) starts at the steady state.

        ``x0`` (shape ``(n, n_x)``, the model's state layout) starts from a given state
        instead, e.g. a recorded one (:func:`recorded_state`); ``schedule`` [m/s] sets the
        initial scheduling wind (default: the first wind sample).
        """
        if start not in RESET_STARTS:
            raise ValueError(f"start must be one of {RESET_STARTS}; got {start!r}")
        wind = np.atleast_1d(np.asarray(wind, dtype=float))
        n = wind.size
        wave = np.broadcast_to(np.asarray(wave, dtype=float), (n,))
        self.s = wind.copy() if schedule is None else np.broadcast_to(np.asarray(schedule, dtype=float), (n,)).copy()
        self._wind, self._wave = wind.copy(), wave.copy()
        st = self.model.structure
        x = np.empty((n, st.n_x))
        tq = np.empty(n)
        pt = np.empty(n)
        at_op = start == "operating_point" and bool(np.any(self.model.x_op))
        for j in range(n):
            m = self.model.matrices(self.s[j] if at_op else wind[j])
            u = m["u_op"].copy()
            u[0] = wind[j]
            if gen_torque is not None and "gen_torque" in self._idx:
                u[self._idx["gen_torque"]] = np.broadcast_to(gen_torque, (n,))[j]
            if pitch is not None and "pitch" in self._idx:
                u[self._idx["pitch"]] = np.broadcast_to(pitch, (n,))[j]
            if "wave" in self._idx:
                u[self._idx["wave"]] = wave[j]
            x[j] = m["x_op"] if at_op else np.linalg.solve(m["A"], -(m["B"] @ u + m["c"]))
            tq[j] = u[self._idx["gen_torque"]] if "gen_torque" in self._idx else 0.0
            pt[j] = u[self._idx["pitch"]] if "pitch" in self._idx else 0.0
        if x0 is not None:
            x0 = np.asarray(x0, dtype=float)
            if x0.shape != x.shape:
                raise DimensionError(f"x0 has shape {x0.shape}; expected {x.shape} (n, n_x)")
            x = x0.copy()
        self.x = np.ascontiguousarray(x)
        self._cmd = (tq, pt)
        self._failed = np.zeros(n, dtype=bool)
        self.reasons = [""] * n

    def advance(self, dt, wind, wave, gen_torque, pitch) -> None:
        """Advance every simulation by ``dt`` [s] with inputs held (exact discretization)."""
        n = self.x.shape[0]
        wind, wave = self._vec(wind, n), self._vec(wave, n)
        tq, pt = self._vec(gen_torque, n), self._vec(pitch, n)
        x_new = np.empty_like(self.x)
        s_new = np.empty(n)
        codes = np.zeros(n, dtype=np.int64)
        g0, h = self._grid_spec()
        a = float(np.exp(-dt / self.model.schedule_tau))
        gs_row = -1 if self._gs_row is None else self._gs_row
        newly = K.dfsm_advance(self.x, x_new, self._vec(self.s, n), s_new, wind, wave, tq, pt,
                               self._kernel_matrices(dt), g0, h, a, self._usrc, self._failed, gs_row,
                               float(self._gs_limit), codes, np.empty(self._CDyT.shape[1]))
        self.x, self.s = x_new, s_new
        self._wind, self._wave = wind, wave
        self._cmd = (tq, pt)
        if newly:
            for j in np.flatnonzero(codes):
                self.reasons[j] = self._reason(int(codes[j]), j)

    def _reason(self, code: int, j: int) -> str:
        if code == K.NOT_FINITE:
            return "state not finite"
        rpm = 30.0 / np.pi
        return (f"generator speed {self.x[j, self._gs_row] * rpm:.3g} rpm beyond {self._gs_limit * rpm:.3g} rpm "
                f"({self._overspeed_factor:g} x the highest training operating point)")

    def outputs(self) -> dict[str, np.ndarray]:
        n = self.x.shape[0]
        y = np.empty((n, self._CDyT.shape[2]))
        g0, h = self._grid_spec()
        tq, pt = self._vec(self._cmd[0], n), self._vec(self._cmd[1], n)
        K.dfsm_outputs(self.x, y, self._vec(self.s, n), self._vec(self._wind, n), self._vec(self._wave, n),
                       tq, pt, self._CDyT, g0, h, self._usrc, np.empty(self._CDyT.shape[1]))
        values = {K.K_WIND: self._wind, K.K_WAVE: self._wave, K.K_TQ: self._cmd[0], K.K_PT: self._cmd[1]}
        out: dict[str, np.ndarray] = {}
        for name, (kind, i) in self._table.items():
            if kind == K.K_Y:
                out[name] = y[:, i]
            elif kind == K.K_X:
                out[name] = self.x[:, i]
            elif kind == K.K_ROT:
                out[name] = out["gen_speed"] / self.gearbox_ratio
            else:
                out[name] = values[kind]
        return out

    def failed(self) -> np.ndarray:
        return self._failed.copy()


@dataclass
class SimResult:
    """Outputs of a batched simulation.

    Attributes
    ----------
    time : ndarray, shape (n_t,)
    outputs : dict of str to ndarray, shape (n, n_t)
        Canonical signals (SI) recorded at every step, commands included.
    failed : ndarray of bool, shape (n,)
    reasons : list of str
        Why each failed simulation failed (empty for the others).
    failed_at : ndarray, shape (n,)
        Time of failure [s] (NaN for the others).
    wall_s : float
        Wall-clock time of the loop [s].
    engine : str
        Which loop ran: ``"generic"``, or the compiled ``"fast"`` (DFSM plant + FastRosco)
        or ``"discon"`` (DFSM plant + compiled ROSCO).
    """

    time: np.ndarray
    outputs: dict[str, np.ndarray]
    failed: np.ndarray
    reasons: list[str]
    failed_at: np.ndarray
    wall_s: float
    meta: dict = field(default_factory=dict)
    engine: str = "generic"

    @property
    def n(self) -> int:
        return int(self.failed.size)

    def series(self, i: int, t_start: float | None = None) -> TimeSeries:
        """Case ``i`` as a :class:`TimeSeries` (from ``t_start`` on, if given)."""
        if self.failed[i]:
            raise DFSMError(f"simulation {i} failed at {self.failed_at[i]:.2f} s: {self.reasons[i]}")
        ts = TimeSeries(self.time, {k: v[i] for k, v in self.outputs.items()}, f"simulation[{i}]", dict(self.meta))
        return ts.trim(t_start) if t_start is not None else ts


def _as_batch(name: str, a, n: int | None, n_t: int | None) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2:
        raise DimensionError(f"environment signal {name!r} must have shape (n, n_t) or (n_t,); got {a.shape}")
    if n is not None and a.shape[0] not in (1, n):
        raise DimensionError(f"environment signal {name!r} has {a.shape[0]} rows; expected {n}")
    if n_t is not None and a.shape[1] != n_t:
        raise DimensionError(f"environment signal {name!r} has {a.shape[1]} samples; expected {n_t}")
    return a


#: Values of ``simulate(engine=...)``.
ENGINES: tuple[str, ...] = ("auto", "generic")


def simulate(plant, controller: Controller, env: Mapping[str, np.ndarray], dt: float, *,
             t0: float = 0.0, init: Mapping[str, np.ndarray] | None = None,
             record: tuple[str, ...] | None = None,
             progress: Callable[[float], None] | None = None,
             engine: str = "auto", limits="auto",
             should_stop: Callable[[], bool] | None = None) -> SimResult:
    """Simulate ``n`` closed loops over the environment time series.

    Parameters
    ----------
    plant : Plant
        Batched plant (e.g. :class:`DFSMPlant` or the reference plant). If it has a
        ``wind_input`` attribute, that environment signal drives it (e.g. ``wind_rotor``);
        otherwise ``wind``.
    controller : Controller
        Batched controller with ``controller.n == n`` and ``controller.dt == dt``.
    env : mapping
        ``wind`` [m/s] (hub height: what the controller measures), ``wave`` [m], and any
        signal the plant is driven with, each shape ``(n, n_t)`` or ``(n_t,)`` sampled at ``dt``.
    dt : float
        Controller step [s].
    init : mapping, optional
        Keyword arguments of the plant's ``reset``: initial ``gen_torque`` [N·m] and
        ``pitch`` [rad]; for :class:`DFSMPlant` also ``x0`` and ``schedule``.
    record : tuple of str, optional
        Signals to record (default: every plant output).
    progress : callable, optional
        Called with the fraction done every ~5 %.
    engine : {"auto", "generic"}
        ``"auto"``: a :class:`DFSMPlant` with a :class:`~dfsm_core.control.fast.FastRosco`
        or a :class:`~dfsm_core.control.rosco.RoscoController` runs in a compiled loop
        (:mod:`dfsm_core._kernels`: no Python per step; the same arithmetic, so the same
        results as the generic loop); every other combination runs the generic loop, which
        calls ``plant.advance``, ``plant.outputs`` and ``controller.step`` per step.
        ``"generic"`` always runs the generic loop.
    limits : "auto", OperatingLimits or None
        The physical band outside which a simulation fails (see :func:`check_band`):
        ``"auto"`` (default), when the plant is a :class:`DFSMPlant` (a surrogate can
        diverge while its numbers stay finite), the controller's band
        (:func:`~dfsm_core.control.limits.controller_limits`) and the model's training range
        widened by :data:`STATE_RANGE_FACTOR`; an
        :class:`~dfsm_core.control.limits.OperatingLimits` applies that band to any plant;
        ``None`` checks nothing beyond the plant's own checks.
    should_stop : callable, optional
        Cancel check (:mod:`dfsm_core.cancel`), combined with the one of an enclosing
        :func:`~dfsm_core.cancel.cancel_scope`: asked every 256 steps of the generic loop and at
        each chunk boundary (at most :data:`~dfsm_core.cancel.CHUNK_STEPS` steps) of the
        compiled loops; ``True`` raises :class:`~dfsm_core.cancel.Cancelled`.

    Returns
    -------
    SimResult
    """
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}; got {engine!r}")
    band = _band(plant, controller, limits)
    if "wind" not in env:
        raise DFSMError("environment: missing signal 'wind'")
    n_t = np.asarray(env["wind"]).shape[-1]
    wind = _as_batch("wind", env["wind"], None, n_t)
    n = max(wind.shape[0], getattr(controller, "n", 1))
    rows = {k: _as_batch(k, v, n, n_t) for k, v in env.items()}  # (1 or n, n_t)
    rows["wind"] = wind
    rows.setdefault("wave", np.zeros((1, n_t)))
    sig = {k: np.broadcast_to(v, (n, n_t)) for k, v in rows.items()}
    plant_wind_name = getattr(plant, "wind_input", "wind")
    if plant_wind_name not in sig:
        raise DFSMError(f"environment: the plant is driven by {plant_wind_name!r}, which is missing")
    pw, wave, hw = sig[plant_wind_name], sig["wave"], sig["wind"]
    init = dict(init or {})
    plant.reset(pw[:, 0], wave[:, 0], **init)
    out = dict(plant.outputs())
    names = record or tuple(out)
    kept = names
    if band:  # the band's signals are recorded whatever is asked for, then dropped
        names = tuple(dict.fromkeys([*names, *(b[0] for b in band if b[0] in out)]))
    rec_block = np.empty((len(names), n, n_t))
    rec = {k: rec_block[j] for j, k in enumerate(names)}
    time = t0 + dt * np.arange(n_t)
    failed_at = np.full(n, np.nan)

    def measurements(k: int, o: Mapping[str, np.ndarray]) -> Measurements:
        m = dict(o)
        m["wind"] = hw[:, k]
        return Measurements.from_mapping(time[k], m)

    def store(k: int, o):
        for name in names:
            rec[name][:, k] = o[name]

    store(0, out)
    cmd: Commands = controller.reset(measurements(0, out))
    t_wall = _time.perf_counter()
    every = max(1, n_t // 20)
    fused = _fused_kind(plant, controller, engine, n)
    stop = current_check(should_stop)
    checkpoint(stop, "the simulation")
    if fused is not None:
        _run_fused(fused, plant, controller, out, names, rec_block, time, cmd,
                   tuple(rows[k] for k in (plant_wind_name, "wave", "wind")), dt, failed_at, progress, every,
                   stop)
    else:
        last_good = {k: np.array(v, dtype=float, copy=True) for k, v in out.items()}
        for k in range(n_t - 1):
            if stop is not None and k % 256 == 255:
                checkpoint(stop, "the simulation")
            plant.advance(dt, pw[:, k], wave[:, k], cmd.gen_torque, cmd.pitch)
            out = plant.outputs()
            failed = plant.failed()
            newly = failed & np.isnan(failed_at)
            if newly.any():
                failed_at[newly] = time[k + 1]
            if failed.any():  # the controller sees the failed ones' last good values
                out = {name: np.where(failed, last_good[name], v) if name in last_good else v
                       for name, v in out.items()}
            for name in last_good:
                last_good[name] = np.asarray(out[name], dtype=float)
            store(k + 1, out)
            cmd = controller.step(measurements(k + 1, out))
            if progress and (k + 1) % every == 0:
                progress((k + 1) / (n_t - 1))
    wall = _time.perf_counter() - t_wall
    failed = plant.failed()
    reasons = list(getattr(plant, "reasons", [""] * n))
    if band:
        check_band(rec, time, band, failed, failed_at, reasons)
    for i in np.flatnonzero(failed):
        for name in names:
            rec[name][i, np.searchsorted(time, failed_at[i]):] = np.nan
    rec = {k: rec[k] for k in kept}
    return SimResult(time, rec, failed, reasons, failed_at, wall, engine=fused or "generic")


# --------------------------------------------------------------------------- physical band

#: Signal -> (label, factor to user units, unit) of failure reasons.
_USER_UNITS = {
    "gen_speed": ("generator speed", 30.0 / np.pi, "rpm"),
    "gen_power": ("power", 1e-6, "MW"),
    "pitch": ("pitch", 180.0 / np.pi, "deg"),
    "ptfm_pitch": ("platform pitch", 180.0 / np.pi, "deg"),
    "surge": ("platform surge", 1.0, "m"),
    "heave": ("platform heave", 1.0, "m"),
    "tt_disp": ("tower-top displacement", 1.0, "m"),
}

#: A state may leave its training range [lo, hi] by this many times its width before the
#: run counts as diverged (far beyond what a change of controller does to a platform; 4 was
#: too tight: the steady state a generated load case starts from, at its first gust, put the
#: IEA-15 DFSM's surge 4.1 widths above its training range at t = 0).
STATE_RANGE_FACTOR = 10.0


def _band(plant, controller, limits) -> list[tuple[str, float, float, str]]:
    """The checks of :func:`check_band`: ``(signal, lower, upper, what the bound is)``."""
    from .control.limits import OperatingLimits, controller_limits

    if limits is None:
        return []
    if isinstance(limits, str):
        if limits != "auto":
            raise ValueError(f"limits must be 'auto', an OperatingLimits or None; got {limits!r}")
        if not isinstance(plant, DFSMPlant):
            return []
        lim = controller_limits(controller)
    elif isinstance(limits, OperatingLimits):
        lim = limits
    else:
        raise TypeError(f"limits must be 'auto', an OperatingLimits or None; got {type(limits).__name__}")
    band = []
    if lim is not None:
        band += [("gen_speed", lim.gen_speed_min, lim.gen_speed_max, f"the overspeed bound, {lim.basis}"),
                 ("gen_power", lim.power_min, np.inf, "the negative-power tolerance"),
                 ("pitch", lim.pitch_min, lim.pitch_max, "the actuator limits")]
    else:
        band.append(("gen_speed", 0.0, np.inf, ""))
    if isinstance(plant, DFSMPlant):
        for name, (lo, hi) in plant.model.meta.get("state_range", {}).items():
            if name == "gen_speed" or not (np.isfinite(lo) and np.isfinite(hi)):
                continue
            w = max(hi - lo, 1e-9)
            band.append((name, lo - STATE_RANGE_FACTOR * w, hi + STATE_RANGE_FACTOR * w,
                         f"{STATE_RANGE_FACTOR:g} x the width of the training range beyond it", w))
    return band


def check_band(rec: Mapping[str, np.ndarray], time: np.ndarray, band, failed: np.ndarray,
               failed_at: np.ndarray, reasons: list[str]) -> None:
    """Mark members whose recorded signals leave the band failed (in place).

    ``rec`` maps signal -> ``(n, n_t)``; ``band`` lists ``(signal, lower, upper, what)``, or
    ``(signal, lower, upper, what, width)`` for a training-range check, whose band is widened
    to contain ``STATE_RANGE_FACTOR * width`` around the member's first value (divergence is
    growth: a DFSM's steady start can lie outside a short training range).
    A member already failed keeps its failure unless the band was left earlier. The reason
    is in user units, e.g. ``"generator speed -20.7 rpm below 0 rpm at t = 312 s"``.
    """
    for i in range(failed.size):
        end = time.size if not failed[i] else int(np.searchsorted(time, failed_at[i]))
        first, why = end, None
        for name, lo, hi, what, *width in band:
            if name not in rec:
                continue
            v = rec[name][i, :first]
            if width and v.size:  # a training-range check: growth, so a start outside the range is allowed
                lo = min(lo, float(v[0]) - STATE_RANGE_FACTOR * width[0])
                hi = max(hi, float(v[0]) + STATE_RANGE_FACTOR * width[0])
            bad = np.flatnonzero((v < lo) | (v > hi))
            if not bad.size:
                continue
            k = int(bad[0])
            label, f, unit = _USER_UNITS.get(name, (name, 1.0, ""))
            val = float(v[k])
            if val < lo:
                why = f"{label} {val * f:.3g} {unit} below {'0' if lo == 0 else f'{lo * f:.3g}'} {unit}"
                if what and lo != 0:
                    why += f" ({what})"
            else:
                why = f"{label} {val * f:.3g} {unit} above {hi * f:.3g} {unit}" + (f" ({what})" if what else "")
            why += f" at t = {time[k]:.4g} s"
            first = k
        if why is not None:
            failed[i] = True
            failed_at[i] = time[first]
            reasons[i] = why


# --------------------------------------------------------------------------- compiled loops

def _fused_kind(plant, controller, engine: str, n: int) -> str | None:
    """Which compiled loop runs ``plant`` with ``controller`` (``None``: the generic loop)."""
    if engine != "auto" or not isinstance(plant, DFSMPlant) or plant.x is None or plant.x.shape[0] != n:
        return None
    if any(getattr(type(plant), m) is not getattr(DFSMPlant, m) for m in ("advance", "outputs", "reset")):
        return None  # a subclass that changes the plant's arithmetic
    if "gen_speed" not in plant._table:
        return None  # no measurements: the generic loop reports it
    from .control.fast import FastRosco
    from .control.rosco import RoscoController

    if isinstance(controller, FastRosco) and controller.n == n and controller._kd is not None \
            and all(getattr(type(controller), m) is getattr(FastRosco, m) for m in ("step", "_update", "_inputs")):
        return "fast"
    if isinstance(controller, RoscoController) and controller.n == n \
            and all(getattr(type(controller), m) is getattr(RoscoController, m) for m in ("step", "_fill", "_call")):
        return "discon"
    return None


def _run_fused(kind: str, plant: DFSMPlant, controller, out: Mapping[str, np.ndarray], names, rec_block,
               time: np.ndarray, cmd: Commands, env_rows, dt: float, failed_at: np.ndarray,
               progress, every: int, stop: Callable[[], bool] | None = None) -> None:
    """Steps 1 .. n_t - 1 of :func:`simulate` in a compiled loop (after the resets and step 0).

    Same order and arithmetic as the generic loop: advance with the held commands, check,
    outputs, record, measure (a failed member's last good values), control. The state of
    plant and controller afterwards is what the generic loop leaves.
    """
    n, n_t = plant.x.shape[0], time.size
    table = plant._table
    order = list(table)
    kinds = np.array([table[k][0] for k in order], dtype=np.int64)
    idxs = np.array([table[k][1] for k in order], dtype=np.int64)
    gs_kind, gs_idx = table["gen_speed"]
    rec_sig = np.array([order.index(name) for name in names], dtype=np.int64)
    meas_sig = np.array([order.index(name) if name in table else -1 for name in K.MEAS_SIGNALS], dtype=np.int64)
    msig = np.zeros((n, len(K.MEAS_SIGNALS)))
    for j, name in enumerate(K.MEAS_SIGNALS):
        if name in out:
            msig[:, j] = out[name]
    X = np.array(plant.x, dtype=float, order="C")
    S_plant = np.array(np.broadcast_to(plant.s, (n,)), dtype=float)
    CMD = np.empty((n, 4))
    CMD[:, 0], CMD[:, 1] = cmd.gen_torque, cmd.pitch
    CMD[:, 2], CMD[:, 3] = plant._cmd
    failed = plant._failed.copy()
    fail_k = np.full(n, -1, dtype=np.int64)
    codes = np.zeros(n, dtype=np.int64)
    err = np.full(n, -1, dtype=np.int64)
    pw, wave, hw = (np.ascontiguousarray(r, dtype=float) for r in env_rows)
    g0, h = plant._grid_spec()
    a = float(np.exp(-dt / plant.model.schedule_tau))
    gs_row = -1 if plant._gs_row is None else plant._gs_row
    plant_args = (plant._kernel_matrices(dt), plant._CDyT, g0, h, a, plant._usrc, gs_row, float(plant._gs_limit),
                  kinds, idxs, gs_kind, gs_idx, float(plant.gearbox_ratio), rec_sig, meas_sig, rec_block,
                  np.empty(plant._CDyT.shape[1]), np.empty((1, plant._CDyT.shape[2])))
    state = (X, S_plant, CMD, msig, failed, fail_k, codes, err)
    bounds = _chunk_bounds(n_t, every if progress else None, CHUNK_STEPS if stop is not None else None)
    k0 = 0
    if kind == "fast":
        kd = controller._kd
        for k1 in bounds:
            checkpoint(stop, "the simulation")
            K.run_dfsm_fast(k0, k1, time, pw, wave, hw, *state, *plant_args, *kd)
            if (err >= 0).any():
                break
            if progress and k1 % every == 0:
                progress(k1 / (n_t - 1))
            k0 = k1
        controller._has_sig = True
    else:
        targets = [(K.DisconFunction(fn), args) for fn, args in controller._entry_points()]
        counts = np.zeros((n, 3), dtype=np.int64)
        counts[:, 2] = -1
        try:
            for k1 in bounds:
                checkpoint(stop, "the simulation")
                for i, (fn, args) in enumerate(targets):
                    K.run_dfsm_discon(fn, args, i, k0, k1, time, float(controller.dt), pw, wave, hw, *state,
                                      controller._azimuth, controller._swap, controller._fail, counts[i],
                                      *plant_args)
                    if counts[i, 2] >= 0:
                        controller._raise_failure(i, 1)
                    if err[i] >= 0:
                        break
                if (err >= 0).any():
                    break
                if progress and k1 % every == 0:
                    progress(k1 / (n_t - 1))
                k0 = k1
        finally:
            controller.calls += int(counts[:, 0].sum())
            controller._log_warnings(counts[:, 1])
    bad = np.flatnonzero(err >= 0)
    if bad.size:
        i = int(bad[0])
        raise DataError(f"measurements are not finite for simulation {i} of {n} at t = {time[err[i]]:.6g} s")
    # the plant as the generic loop leaves it
    last = n_t - 2
    if last >= 0:
        plant.x, plant.s = X, S_plant
        plant._wind = np.ascontiguousarray(np.broadcast_to(pw[:, last], (n,)))
        plant._wave = np.ascontiguousarray(np.broadcast_to(wave[:, last], (n,)))
        plant._cmd = (CMD[:, 2].copy(), CMD[:, 3].copy())
    for i in np.flatnonzero(failed & ~plant._failed):
        failed_at[i] = time[fail_k[i]]
        plant.reasons[i] = plant._reason(int(codes[i]), int(i))
    plant._failed = failed


def _chunk_bounds(n_t: int, every: int | None, chunk: int | None) -> list[int]:
    """End steps of the compiled loop's chunks: the progress points (every ``every`` steps)
    and, with a cancel check, at least every ``chunk`` steps; always ending at ``n_t - 1``."""
    ends = set()
    if every:
        ends.update(range(every, n_t - 1, every))
    if chunk:
        ends.update(range(chunk, n_t - 1, chunk))
    return sorted(ends) + [n_t - 1]


def recorded_state(model: DFSM, ts: TimeSeries, k: int = 0) -> np.ndarray:
    """The DFSM state ``xi`` of a recorded run at sample ``k``, shape (n_x,).

    Positions are the recorded signals, rates their spline derivatives (after the fit's
    zero-phase smoothing when the model was fitted with it), lag states the lagged inputs'
    values (started at rest, as in the fit).
    """
    from .derivatives import spline_derivatives, zero_phase_lowpass

    st = model.structure
    pos = ts.stack(st.states)
    smooth = model.meta.get("fit_spec", {}).get("smooth_hz")
    if smooth and smooth < 0.5 / ts.dt:
        pos = zero_phase_lowpass(pos, ts.dt, smooth)
    (rates,) = spline_derivatives(ts.time, pos)
    x = [pos[:, k]]
    x.append(np.array([rates[st.states.index(s), k] for s in st.second_order]))
    for name, tau in st.lag_states:
        if name == "wind_rotor_free" and name not in ts:
            from .derivatives import free_rotor_wind
            u = free_rotor_wind(ts)
        else:
            u = ts[name]
        a = np.exp(-ts.dt / tau)
        z = u[0]
        for j in range(k):
            z = a * z + (1 - a) * u[j]
        x.append(np.array([z]))
    return np.concatenate(x)
