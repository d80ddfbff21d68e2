"""What the baselines share: channels and sampling of the training data, a discrete-time
plant for the closed-loop engine, and the model file header.

Both baselines see the same signals as the DFSM: the inputs ``u = [w, tau_g, beta, eta]``
(the wind the DFSM is driven with: by default the free rotor-averaged wind when the runs
have ``RtVAvgxh``) and the DFSM's outputs (``dfsm_core.channels.DEFAULT_OUTPUTS``: surge,
platform pitch, tower-top displacement, generator speed and power, tower-base moment,
tower-top and nacelle rotational acceleration). Their models are discrete-time at their
own step ``dt``: every signal is low-passed (zero phase, at 0.4/dt Hz) and resampled to it.
"""
from __future__ import annotations

import io
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import __version__
from .._validation import DataError, DFSMError
from ..channels import DEFAULT_INPUTS, DEFAULT_OUTPUTS, SIGNALS
from ..derivatives import free_rotor_wind, zero_phase_lowpass
from ..timeseries import TimeSeries

__all__ = ["BaselineSpec", "Sequences", "prepare_sequences", "DiscretePlant", "write_model_file",
           "read_model_file", "bin_key"]

#: Inputs after the wind that a baseline plant can be driven by (what the engine supplies).
PLANT_INPUTS = ("gen_torque", "pitch", "wave")


@dataclass
class BaselineSpec:
    """Channels and sampling of a baseline fit.

    Parameters
    ----------
    inputs : sequence of str or None
        ``inputs[0]`` is the wind (``wind``, ``wind_rotor`` or ``wind_rotor_free``), then
        ``gen_torque``, ``pitch``, ``wave``. ``None``: as the DFSM's default (the free
        rotor-averaged wind when every run has RtVAvgxh, surge and platform pitch, else hub wind).
    outputs : sequence of str
        Predicted signals (default: the DFSM's outputs). A closed loop with ROSCO needs
        ``gen_speed``; ``gen_power``, ``tt_acc`` and ``nac_rot_acc`` feed it when present.
    transient : float
        Start-up time dropped from every training run [s].
    dt : float
        The model's step [s]; the data are low-passed and resampled to it.
    bin_width : float
        Runs whose mean winds round to the same multiple share a bin (per-bin models only).
    """

    inputs: Sequence[str] | None = None
    outputs: Sequence[str] = DEFAULT_OUTPUTS
    transient: float = 100.0
    dt: float = 0.1
    bin_width: float = 1.0

    def __post_init__(self) -> None:
        if not (isinstance(self.dt, (int, float)) and self.dt > 0):
            raise DFSMError(f"baseline spec: dt must be a positive number of seconds; got {self.dt!r}")
        if not self.transient >= 0:
            raise DFSMError(f"baseline spec: transient must be >= 0 s; got {self.transient!r}")
        for n in [*(self.inputs or ()), *self.outputs]:
            if n not in SIGNALS:
                raise DFSMError(f"baseline spec: unknown signal {n!r}; known: {', '.join(sorted(SIGNALS))}")
        if self.inputs is not None:
            if self.inputs[0] not in ("wind", "wind_rotor", "wind_rotor_free"):
                raise DFSMError(f"baseline spec: inputs[0] must be a wind; got {self.inputs[0]!r}")
            bad = [n for n in self.inputs[1:] if n not in PLANT_INPUTS]
            if bad:
                raise DFSMError(f"baseline spec: inputs after the wind must be among {list(PLANT_INPUTS)}; got {bad}")
        if "gen_speed" not in self.outputs:
            raise DFSMError("baseline spec: outputs must include gen_speed (the controller's feedback)")

    def resolved(self, runs: Sequence[TimeSeries] = ()) -> "BaselineSpec":
        d = asdict(self)
        if d["inputs"] is None:
            free = bool(runs) and all("wind_rotor" in r and "surge" in r and "ptfm_pitch" in r for r in runs)
            d["inputs"] = ("wind_rotor_free" if free else "wind",) + tuple(DEFAULT_INPUTS[1:])
        d["inputs"], d["outputs"] = tuple(d["inputs"]), tuple(d["outputs"])
        return BaselineSpec(**d)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["inputs"] = None if self.inputs is None else list(self.inputs)
        d["outputs"] = list(self.outputs)
        return d


@dataclass
class Sequences:
    """One run on the model's grid: inputs ``U`` (n_t, n_u), outputs ``Y`` (n_t, n_y)."""

    U: np.ndarray
    Y: np.ndarray
    source: str
    mean_wind: float
    sha256: str | None = None


def with_wind(ts: TimeSeries, name: str) -> TimeSeries:
    """``ts`` with the wind input ``name`` (computes the free rotor-averaged wind if needed)."""
    if name == "wind_rotor_free" and name not in ts:
        return ts.with_signals({name: free_rotor_wind(ts)})
    return ts


def prepare_sequences(ts: TimeSeries, spec: BaselineSpec, *, transient: float | None = None) -> Sequences:
    """Low-pass (zero phase, 0.4/dt Hz), resample to ``spec.dt`` and drop the transient."""
    ts = with_wind(ts, spec.inputs[0])
    names = list(dict.fromkeys([*spec.inputs, *spec.outputs]))
    ts = ts.select(names)  # names the file and channel when one is missing
    if spec.dt < ts.dt - 1e-12:
        raise DataError(f"{ts.source}: sample step {ts.dt:g} s is coarser than the model step {spec.dt:g} s")
    if spec.dt > 1.25 * ts.dt:
        cut = 0.4 / spec.dt
        ts = TimeSeries(ts.time, {k: zero_phase_lowpass(v, ts.dt, cut) for k, v in ts.data.items()}, ts.source, ts.meta)
    ts = ts.resample(spec.dt)
    drop = spec.transient if transient is None else transient
    keep = ts.time >= ts.time[0] + drop - 1e-9
    if keep.sum() < 20:
        raise DataError(f"{ts.source}: too short for a baseline fit: {int(keep.sum())} samples at {spec.dt:g} s "
                        f"after dropping {drop:g} s")
    U = ts.stack(spec.inputs)[:, keep].T
    Y = ts.stack(spec.outputs)[:, keep].T
    nominal = ts.meta.get("nominal_wind")
    mean_wind = float(nominal) if nominal is not None else float(np.mean(U[:, 0]))
    return Sequences(np.ascontiguousarray(U), np.ascontiguousarray(Y), ts.source, mean_wind, ts.meta.get("sha256"))


def bin_key(wind: float, width: float) -> float:
    return round(wind / width) * width


# --------------------------------------------------------------------------- plant
class DiscretePlant:
    """A discrete-time model as a batched :class:`~dfsm_core.plants.base.Plant`.

    The engine steps at the controller's ``dt``; the model steps at ``model_dt`` (a
    multiple of it, or equal). Between model steps the outputs are held and the inputs are
    averaged over the step (the model was fitted on low-passed data). A simulation fails
    when an output is not finite or the generator speed leaves ``[-1, overspeed_factor]``
    times the highest training operating point.

    Subclasses implement ``_start(y_init, u_init, bins) -> state`` and
    ``_step(state, u) -> (state, y)`` on arrays of shape ``(n, ...)``.
    """

    def __init__(self, model, overspeed_factor: float = 3.0, gearbox_ratio: float = 1.0):
        self.model = model
        st = model.spec
        self.wind_input = st.inputs[0]
        self._inputs = tuple(st.inputs)
        self._outputs = tuple(st.outputs)
        self.output_names = tuple(dict.fromkeys([*st.outputs, "gen_torque", "pitch", "wave", "rot_speed"]))
        self.gearbox_ratio = gearbox_ratio
        self._gs = st.outputs.index("gen_speed")
        self._gs_limit = overspeed_factor * float(model.gen_speed_max)
        self.x = None

    def model_step(self, dt: float) -> float:
        """The model's step when the engine steps at ``dt`` (default: the model's own)."""
        return float(self.model.dt)

    def reset(self, wind, wave, *, gen_torque=None, pitch=None, y_init=None, schedule=None) -> None:
        """Start ``n`` simulations; ``y_init`` (n, n_y) the recorded initial outputs (else the
        operating point of the nearest bin), ``schedule`` [m/s] picks the bin (default: wind)."""
        wind = np.atleast_1d(np.asarray(wind, dtype=float))
        n = wind.size
        wave = np.broadcast_to(np.asarray(wave, dtype=float), (n,)).copy()
        sched = wind if schedule is None else np.broadcast_to(np.asarray(schedule, dtype=float), (n,))
        self.bins = self.model.bin_index(sched)
        tq = np.broadcast_to(np.asarray(self.model.u_op_of(self.bins, "gen_torque") if gen_torque is None
                                        else gen_torque, dtype=float), (n,)).copy()
        pt = np.broadcast_to(np.asarray(self.model.u_op_of(self.bins, "pitch") if pitch is None
                                        else pitch, dtype=float), (n,)).copy()
        self._wind, self._wave, self._cmd = wind.copy(), wave, (tq, pt)
        u0 = self._u(wind, wave, tq, pt)
        y_init = None if y_init is None else np.asarray(y_init, dtype=float).reshape(n, len(self._outputs))
        self.x, self.y = self._start(y_init, u0, self.bins)
        self._acc = np.zeros_like(u0)
        self._elapsed = 0.0
        self._failed = np.zeros(n, dtype=bool)
        self.reasons = [""] * n
        self._check()

    def _u(self, wind, wave, tq, pt) -> np.ndarray:
        src = {"gen_torque": tq, "pitch": pt, "wave": wave}
        cols = [wind] + [src[name] for name in self._inputs[1:]]
        return np.column_stack([np.broadcast_to(np.asarray(c, dtype=float), wind.shape) for c in cols])

    def advance(self, dt, wind, wave, gen_torque, pitch) -> None:
        n = self.y.shape[0]
        vec = lambda a: np.broadcast_to(np.asarray(a, dtype=float), (n,))  # noqa: E731
        wind, wave, tq, pt = vec(wind), vec(wave), vec(gen_torque), vec(pitch)
        h = self.model_step(dt)
        self._acc += dt * self._u(wind, wave, tq, pt)
        self._elapsed += dt
        if self._elapsed >= h - 1e-9 * h:
            u = self._acc / self._elapsed
            live = ~self._failed
            x, y = self._step(self.x, u, self.bins, self._elapsed)
            self.x = _where_rows(live, x, self.x)
            self.y = np.where(live[:, None], y, self.y)
            self._acc[:] = 0.0
            self._elapsed = 0.0
            self._check()
        self._wind, self._wave, self._cmd = wind.copy(), wave.copy(), (tq.copy(), pt.copy())

    def _check(self) -> None:
        gs = self.y[:, self._gs]
        bad_num = ~np.all(np.isfinite(self.y), axis=1)
        bad_gs = ~bad_num & ((gs > self._gs_limit) | (gs < -self._gs_limit / 3.0))
        for j in np.flatnonzero((bad_num | bad_gs) & ~self._failed):
            self.reasons[j] = ("outputs not finite" if bad_num[j] else
                               f"generator speed {gs[j]:.3g} rad/s outside [{-self._gs_limit / 3:.3g}, "
                               f"{self._gs_limit:.3g}] rad/s")
        self._failed |= bad_num | bad_gs

    def outputs(self) -> dict[str, np.ndarray]:
        out = {name: self.y[:, i].copy() for i, name in enumerate(self._outputs)}
        out[self.wind_input] = self._wind
        out["wave"], out["gen_torque"], out["pitch"] = self._wave, self._cmd[0], self._cmd[1]
        out["rot_speed"] = out["gen_speed"] / self.gearbox_ratio
        return out

    def failed(self) -> np.ndarray:
        return self._failed.copy()


def _where_rows(mask, new, old):
    if isinstance(new, tuple):
        return tuple(_where_rows(mask, a, b) for a, b in zip(new, old))
    m = mask.reshape((-1,) + (1,) * (np.ndim(new) - 1))
    return np.where(m, new, old)


# --------------------------------------------------------------------------- files
def write_model_file(path: str | Path, header: dict, arrays: dict[str, np.ndarray]) -> Path:
    """One self-describing ``.npz``: a JSON header plus arrays (no pickles), written atomically."""
    path = Path(path)
    header = {"library": "dfsm_core", "version": __version__, **header}
    buf = io.BytesIO()
    np.savez(buf, header=np.array(json.dumps(header, default=_json_default)), **arrays)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(path)
    return path


def read_model_file(path: str | Path, fmt: str) -> tuple[dict, dict[str, np.ndarray]]:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(str(z["header"]))
            arrays = {k: z[k] for k in z.files if k != "header"}
    except (OSError, KeyError, ValueError) as exc:
        raise DFSMError(f"{path}: not a model file ({exc})") from None
    if header.get("format") != fmt:
        raise DFSMError(f"{path}: unsupported model format {header.get('format')!r}; expected {fmt!r}")
    return header, arrays


def file_format(path: str | Path) -> str | None:
    """The ``format`` tag of a model file written by any of the models (None if unreadable)."""
    try:
        with np.load(Path(path), allow_pickle=False) as z:
            return json.loads(str(z["header"])).get("format")
    except (OSError, KeyError, ValueError):
        return None


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def training_meta(seqs: list[Sequences]) -> list[dict]:
    return [{"source": s.source, "sha256": s.sha256, "mean_wind": s.mean_wind, "n_samples": int(s.U.shape[0])}
            for s in seqs]

