"""Load cases: turbulent hub-height wind, irregular waves, seeds and Weibull-weighted sets.

- :func:`kaimal_wind`: longitudinal wind at one point (hub height) from the IEC 61400-1
  ed. 3 Kaimal spectrum with the normal turbulence model (NTM);
- :func:`jonswap_waves`: wave elevation from the JONSWAP spectrum;
- :class:`LoadCase`: one (mean wind, seed, sea state) case with a content hash
  (:meth:`LoadCase.key`) used to cache results;
- :class:`LoadCaseSet` and :func:`dlc16_set`: mean winds x seeds with the probability
  weight of every case (Weibull bins, :func:`dfsm_core.metrics.weibull_weights`).

Both signals are synthesized as a sum of cosines at the FFT frequencies ``k / (N dt)`` with
deterministic amplitudes ``sqrt(2 S(f_k) df)`` (``S`` one-sided) and uniformly random
phases from a seeded :class:`numpy.random.Generator`, by one inverse real FFT. The series is
periodic with period ``N dt``; the returned record holds ``N + 1`` samples on
``[0, N dt]`` (its last sample repeats the first). The wind and the waves of one seed use
different random streams, so they are independent even if ``wave_seed == seed``.

The stream of phases for a given seed is reproducible with a given NumPy version
(:class:`numpy.random.SeedSequence` and PCG64 are stable across NumPy releases).
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, fields
from typing import Iterator, Mapping, Sequence

import numpy as np

from ._validation import DFSMError, DimensionError
from .metrics import _positive_int, _positive_scalar, weibull_weights

__all__ = [
    "rotor_averaged_wind",
    "GENERATOR",
    "TURBULENCE_IREF",
    "ntm_sigma",
    "kaimal_length_scale",
    "kaimal_spectrum",
    "jonswap_spectrum",
    "kaimal_wind",
    "jonswap_waves",
    "LoadCase",
    "LoadCaseSet",
    "dlc16_set",
]

#: Identifier and version of the synthesis written into every load-case dictionary (and so
#: into its content hash): bump it when the generated series change.
GENERATOR: str = "dfsm_core.loadcases/1"

#: Expected turbulence intensity at 15 m/s, I_ref, per IEC 61400-1 ed. 3 turbulence class.
TURBULENCE_IREF: dict[str, float] = {"A": 0.16, "B": 0.14, "C": 0.12}

_NTM_B = 5.6  # m/s, the constant b of the NTM, sigma_1 = I_ref (0.75 V_hub + b)
_WIND_STREAM = 0x57494E44  # "WIND": tag of the wind random stream
_WAVE_STREAM = 0x57415645  # "WAVE": tag of the wave random stream
_WAVE_SEED_OFFSET = 500_000  # derived wave seed = seed + offset (the reference runs' rule)


#: Kinds of wind a load case can have (:attr:`LoadCase.wind_field`).
WIND_FIELDS = ("uniform", "turbsim")
_TURBSIM_FIELDS = ("wind_field", "turbulence_model", "shear_exponent", "grid_points")


# ----------------------------------------------------------------------- validation
def _seed(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < 0:
        raise DFSMError(f"{name} must be a non-negative integer; got {value!r}")
    return int(value)


def _turbulence_class(value) -> str:
    cls = value.strip().upper() if isinstance(value, str) else value
    if cls not in TURBULENCE_IREF:
        raise DFSMError(
            f"turbulence_class must be one of {', '.join(map(repr, TURBULENCE_IREF))} "
            f"(IEC 61400-1 ed. 3); got {value!r}"
        )
    return cls


def _grid(duration, dt) -> tuple[float, float, int]:
    """Validate ``duration``/``dt`` and return them with the period length N (samples)."""
    duration = _positive_scalar(duration, "duration")
    dt = _positive_scalar(dt, "dt")
    if dt >= duration:
        raise DFSMError(f"dt must be smaller than duration ({duration:g} s); got dt = {dt:g} s")
    ratio = duration / dt
    n = int(round(ratio)) if abs(ratio - round(ratio)) <= 1e-9 * ratio else int(math.floor(ratio))
    return duration, dt, n


def _synthesize(s_one_sided: np.ndarray, df: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean periodic series of ``n`` samples with one-sided spectrum ``s`` at k df, k >= 1.

    ``s_one_sided[j]`` is the PSD at ``(j + 1) df``, j < (n - 1) // 2 (no Nyquist term).
    """
    n_half = n // 2
    phases = rng.uniform(0.0, 2.0 * np.pi, size=n_half)
    m = s_one_sided.size
    amp = np.sqrt(2.0 * s_one_sided * df)
    spec = np.zeros(n_half + 1, dtype=complex)
    spec[1:m + 1] = 0.5 * n * amp * np.exp(1j * phases[:m])
    x = np.fft.irfft(spec, n=n)
    return np.append(x, x[0])


def _frequencies(n: int, dt: float) -> tuple[np.ndarray, float]:
    df = 1.0 / (n * dt)
    return df * np.arange(1, (n - 1) // 2 + 1), df


# ------------------------------------------------------------------------- spectra
def ntm_sigma(mean_wind: float, turbulence_class: str = "B") -> float:
    """Standard deviation of the longitudinal wind, IEC 61400-1 ed. 3 NTM [m/s].

    ``sigma_1 = I_ref (0.75 V_hub + 5.6 m/s)`` with ``I_ref`` = 0.16 / 0.14 / 0.12 for
    turbulence classes A / B / C.

    Parameters
    ----------
    mean_wind : float
        Hub-height mean wind ``V_hub`` [m/s], > 0.
    turbulence_class : {"A", "B", "C"}
        IEC turbulence class.
    """
    v = _positive_scalar(mean_wind, "mean_wind")
    return TURBULENCE_IREF[_turbulence_class(turbulence_class)] * (0.75 * v + _NTM_B)


def kaimal_length_scale(hub_height: float = 150.0) -> float:
    """Longitudinal Kaimal integral scale ``L_u = 8.1 Lambda_1`` [m], ``Lambda_1 = 0.7 min(z, 60 m)``.

    Parameters
    ----------
    hub_height : float
        Hub height ``z`` [m], > 0.
    """
    z = _positive_scalar(hub_height, "hub_height")
    return 8.1 * 0.7 * min(z, 60.0)


def kaimal_spectrum(f, mean_wind: float, turbulence_class: str = "B", hub_height: float = 150.0) -> np.ndarray:
    """One-sided IEC Kaimal spectrum of the longitudinal wind [(m/s)²/Hz].

    ``S(f) = 4 sigma² (L/V) / (1 + 6 f L/V) ** (5/3)``, which integrates to ``sigma²`` over
    ``[0, inf)``; ``sigma`` from :func:`ntm_sigma`, ``L`` from :func:`kaimal_length_scale`.

    Parameters
    ----------
    f : array_like, shape (n_f,)
        Frequencies [Hz], >= 0.
    mean_wind : float
        Hub-height mean wind [m/s].
    turbulence_class : {"A", "B", "C"}
        IEC turbulence class.
    hub_height : float
        Hub height [m].

    Returns
    -------
    ndarray, shape (n_f,)
        PSD [(m/s)²/Hz].
    """
    f = np.asarray(f, dtype=float)
    v = _positive_scalar(mean_wind, "mean_wind")
    sigma = ntm_sigma(v, turbulence_class)
    lv = kaimal_length_scale(hub_height) / v
    return 4.0 * sigma**2 * lv / (1.0 + 6.0 * f * lv) ** (5.0 / 3.0)


def jonswap_spectrum(f, hs: float, tp: float, gamma: float = 3.3) -> np.ndarray:
    """One-sided JONSWAP spectrum of the wave elevation [m²/Hz] (IEC 61400-3, DNV-RP-C205).

    ``S(f) = 5/16 Hs² Tp (f Tp)**-5 exp(-5/4 (f Tp)**-4) (1 - 0.287 ln gamma)
    * gamma ** exp(-(f Tp - 1)² / (2 s²))``, ``s = 0.07`` for ``f <= 1/Tp`` and 0.09 above.
    Its zeroth moment is close to, not exactly, ``Hs²/16``; :func:`jonswap_waves` rescales
    the discretized spectrum to ``Hs²/16`` exactly.

    Parameters
    ----------
    f : array_like, shape (n_f,)
        Frequencies [Hz], > 0 (S is 0 at f = 0).
    hs : float
        Significant wave height [m], > 0.
    tp : float
        Peak period [s], > 0.
    gamma : float
        Peak-enhancement factor [-], >= 1 (1 gives Pierson-Moskowitz).

    Returns
    -------
    ndarray, shape (n_f,)
        PSD [m²/Hz].
    """
    hs = _positive_scalar(hs, "hs")
    tp = _positive_scalar(tp, "tp")
    gamma = _gamma(gamma)
    f = np.asarray(f, dtype=float)
    out = np.zeros_like(f)
    pos = f > 0.0
    ft = f[pos] * tp
    s = np.where(ft <= 1.0, 0.07, 0.09)
    out[pos] = (
        0.3125 * hs**2 * tp * ft**-5.0 * np.exp(-1.25 * ft**-4.0)
        * (1.0 - 0.287 * math.log(gamma)) * gamma ** np.exp(-0.5 * ((ft - 1.0) / s) ** 2)
    )
    return out


def _gamma(value) -> float:
    g = _positive_scalar(value, "gamma")
    if g < 1.0:
        raise DFSMError(f"gamma must be >= 1 (JONSWAP peak enhancement); got {g:g}")
    return g


# ----------------------------------------------------------------------- synthesis
def kaimal_wind(
    mean_wind: float,
    duration: float,
    dt: float,
    seed: int,
    turbulence_class: str = "B",
    hub_height: float = 150.0,
    *,
    scale_to_sigma: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Turbulent longitudinal wind at hub height from the IEC Kaimal spectrum (NTM).

    A single-point series: no spatial field and no rotor coherence (not a TurbSim
    full field); suitable as the paper's wind input ``w``.

    Parameters
    ----------
    mean_wind : float
        Hub-height mean wind [m/s], > 0.
    duration : float
        Record length [s], > dt. The period is ``N = round(duration / dt)`` samples
        (floor if ``duration / dt`` is not an integer).
    dt : float
        Sample step [s], > 0.
    seed : int
        Non-negative seed of the random phases; the same seed gives the same series.
    turbulence_class : {"A", "B", "C"}
        IEC 61400-1 ed. 3 turbulence class (``I_ref`` 0.16 / 0.14 / 0.12).
    hub_height : float
        Hub height [m], sets the Kaimal length scale.
    scale_to_sigma : bool
        If True (default), the discretized one-sided spectrum is rescaled so that the
        record's variance is exactly ``sigma_1²`` (like TurbSim's ``ScaleIEC = 1``, used by
        the reference OpenFAST runs). If False, the amplitudes are ``sqrt(2 S(f_k) df)``
        unscaled: the variance is then ``sum_k S(f_k) df``, short of ``sigma_1²`` by the
        spectrum below ``df = 1/(N dt)`` and above the Nyquist frequency (about 13 % for
        400 s at 12 m/s, 2 % for 3600 s).

    Returns
    -------
    t : ndarray, shape (N + 1,)
        Time [s], ``t = dt * arange(N + 1)``.
    w : ndarray, shape (N + 1,)
        Wind speed [m/s]; its mean over the first N samples is ``mean_wind``.
    """
    v = _positive_scalar(mean_wind, "mean_wind")
    duration, dt, n = _grid(duration, dt)
    seed = _seed(seed, "seed")
    cls = _turbulence_class(turbulence_class)
    hub_height = _positive_scalar(hub_height, "hub_height")
    f, df = _frequencies(n, dt)
    s = kaimal_spectrum(f, v, cls, hub_height)
    if scale_to_sigma and s.size:
        s = s * (ntm_sigma(v, cls) ** 2 / (s.sum() * df))
    rng = np.random.default_rng([_WIND_STREAM, seed])
    w = v + _synthesize(s, df, n, rng)
    return dt * np.arange(n + 1), w


def jonswap_waves(
    hs: float, tp: float, gamma: float, duration: float, dt: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Irregular (linear, long-crested) wave elevation from the JONSWAP spectrum.

    The discretized spectrum is rescaled so that ``4 sqrt(m0) = hs`` exactly, so the
    record's ``4 * std`` is ``hs`` (up to the repeated last sample).

    Parameters
    ----------
    hs : float
        Significant wave height [m], > 0.
    tp : float
        Peak period [s], > 2 dt (the peak must lie below the Nyquist frequency).
    gamma : float
        Peak-enhancement factor [-], >= 1.
    duration : float
        Record length [s], > dt (period ``N = round(duration / dt)`` samples).
    dt : float
        Sample step [s], > 0.
    seed : int
        Non-negative seed of the random phases (a stream independent of the wind's).

    Returns
    -------
    t : ndarray, shape (N + 1,)
        Time [s].
    eta : ndarray, shape (N + 1,)
        Wave elevation [m], zero mean.
    """
    hs = _positive_scalar(hs, "hs")
    tp = _positive_scalar(tp, "tp")
    gamma = _gamma(gamma)
    duration, dt, n = _grid(duration, dt)
    seed = _seed(seed, "seed")
    if tp <= 2.0 * dt:
        raise DFSMError(f"tp must be > 2 dt = {2 * dt:g} s (peak below the Nyquist frequency); got {tp:g} s")
    f, df = _frequencies(n, dt)
    s = jonswap_spectrum(f, hs, tp, gamma)
    m0 = s.sum() * df
    if not m0 > 0.0:
        raise DFSMError(
            f"duration {duration:g} s at dt {dt:g} s resolves no energy of a tp = {tp:g} s sea; "
            "use a longer duration"
        )
    s = s * (hs**2 / 16.0 / m0)
    rng = np.random.default_rng([_WAVE_STREAM, seed])
    return dt * np.arange(n + 1), _synthesize(s, df, n, rng)


# ------------------------------------------------------------------------ LoadCase
def _canonical_json(d: Mapping) -> str:
    return json.dumps(d, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


@dataclass(frozen=True)
class LoadCase:
    """One load case: turbulent wind at one mean speed and seed, and an irregular sea.

    Attributes
    ----------
    mean_wind : float
        Hub-height mean wind [m/s], > 0.
    seed : int
        Seed of the wind's random phases, >= 0.
    duration : float
        Simulated length [s] including the transient, > dt (reference runs: 400 s).
    dt : float
        Sample step of the generated inputs [s] (reference TurbSim wind: 0.05 s).
    transient : float
        Initial part [s] to discard before computing metrics, 0 <= transient < duration.
    turbulence_class : {"A", "B", "C"}
        IEC 61400-1 ed. 3 turbulence class (NTM).
    hs : float
        Significant wave height [m] (reference runs: 2.0 m).
    tp : float
        Peak period [s] (reference runs: 9.0 s).
    gamma : float
        JONSWAP peak enhancement [-] (reference runs: 3.3).
    wave_seed : int, optional
        Seed of the wave phases; ``None`` derives ``seed + 500000`` (the rule of the
        reference runs, e.g. 12001 -> 512001). Stored resolved.
    hub_height : float
        Hub height [m] (IEA-15-240-RWT: 150 m).
    wind_field : {"uniform", "turbsim"}
        ``"uniform"`` (default): one hub-height Kaimal series (:func:`kaimal_wind`), given
        to OpenFAST as uniform wind over the rotor. ``"turbsim"``: a TurbSim full field
        (:mod:`dfsm_core.turbsim`; OpenFAST InflowWind ``WindType 3``), made once per load
        case and TurbSim version; :meth:`generate` then returns the field's hub-height
        series and :meth:`rotor_wind` its rotor-disk average (what the DFSM is driven by).
    turbulence_model : str
        TurbSim ``IEC_WindType`` (``"NTM"``, ``"1ETM"``...); ``turbsim`` only.
    shear_exponent : float
        Power-law shear exponent of the field's mean profile [-]; ``turbsim`` only
        (reference runs: 0.14).
    grid_points : int
        TurbSim grid points per side (odd, >= 3; reference runs: 21); ``turbsim`` only.

    The last four enter :meth:`to_dict` (and the key) only for ``wind_field="turbsim"``,
    so the keys of uniform-wind cases are those of earlier versions.
    """

    mean_wind: float
    seed: int
    duration: float = 400.0
    dt: float = 0.05
    transient: float = 100.0
    turbulence_class: str = "B"
    hs: float = 2.0
    tp: float = 9.0
    gamma: float = 3.3
    wave_seed: int | None = None
    hub_height: float = 150.0
    wind_field: str = "uniform"
    turbulence_model: str = "NTM"
    shear_exponent: float = 0.14
    grid_points: int = 21

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "mean_wind", _positive_scalar(self.mean_wind, "mean_wind"))
        set_(self, "seed", _seed(self.seed, "seed"))
        duration, dt, _ = _grid(self.duration, self.dt)
        set_(self, "duration", duration)
        set_(self, "dt", dt)
        transient = _positive_scalar(self.transient, "transient", allow_zero=True)
        if transient >= duration:
            raise DFSMError(f"transient must be < duration ({duration:g} s); got {transient:g} s")
        set_(self, "transient", transient)
        set_(self, "turbulence_class", _turbulence_class(self.turbulence_class))
        set_(self, "hs", _positive_scalar(self.hs, "hs"))
        tp = _positive_scalar(self.tp, "tp")
        if tp <= 2.0 * dt:
            raise DFSMError(f"tp must be > 2 dt = {2 * dt:g} s (peak below the Nyquist frequency); got {tp:g} s")
        set_(self, "tp", tp)
        set_(self, "gamma", _gamma(self.gamma))
        ws = self.seed + _WAVE_SEED_OFFSET if self.wave_seed is None else _seed(self.wave_seed, "wave_seed")
        set_(self, "wave_seed", ws)
        set_(self, "hub_height", _positive_scalar(self.hub_height, "hub_height"))
        if self.wind_field not in WIND_FIELDS:
            raise DFSMError(f"wind_field must be one of {', '.join(map(repr, WIND_FIELDS))}; got {self.wind_field!r}")
        tm = self.turbulence_model.strip().upper() if isinstance(self.turbulence_model, str) else self.turbulence_model
        if tm not in ("NTM", "1ETM", "2ETM", "3ETM"):
            raise DFSMError(f"turbulence_model must be 'NTM' or 'xETM' (x = turbine class 1, 2, 3); got "
                            f"{self.turbulence_model!r}")
        set_(self, "turbulence_model", tm)
        sh = self.shear_exponent
        if isinstance(sh, bool) or not isinstance(sh, (int, float, np.integer, np.floating)) or not \
                (math.isfinite(float(sh)) and -1.0 < float(sh) < 1.0):
            raise DFSMError(f"shear_exponent must be a number in (-1, 1); got {sh!r}")
        set_(self, "shear_exponent", float(sh))
        g = self.grid_points
        if isinstance(g, bool) or not isinstance(g, (int, np.integer)) or not 3 <= int(g) <= 101 or int(g) % 2 == 0:
            raise DFSMError(f"grid_points must be an odd integer in [3, 101] (a grid point at the hub); got {g!r}")
        set_(self, "grid_points", int(g))

    # ------------------------------------------------------------------ series
    def generate(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Wind and wave inputs of the case, transient included.

        Returns
        -------
        t : ndarray, shape (n_t,)
            Time [s], ``dt * arange(n_t)`` with ``n_t = round(duration / dt) + 1``.
        wind : ndarray, shape (n_t,)
            Hub-height longitudinal wind [m/s] (:func:`kaimal_wind`).
        wave : ndarray, shape (n_t,)
            Wave elevation [m] (:func:`jonswap_waves`).
        """
        if self.wind_field == "turbsim":
            from .turbsim import field_inputs

            t, w, _ = field_inputs(self)
        else:
            t, w = kaimal_wind(self.mean_wind, self.duration, self.dt, self.seed,
                               self.turbulence_class, self.hub_height)
        _, eta = jonswap_waves(self.hs, self.tp, self.gamma, self.duration, self.dt, self.wave_seed)
        return t, w, eta

    def rotor_wind(self) -> np.ndarray | None:
        """Free rotor-averaged wind of a ``turbsim`` case (mean of the field over the rotor
        disk, on :meth:`generate`'s time grid) [m/s]; None for uniform wind (the DFSM side
        then filters the hub series, :func:`rotor_averaged_wind`)."""
        if self.wind_field != "turbsim":
            return None
        from .turbsim import field_inputs

        return field_inputs(self)[2]

    @property
    def analysis_duration(self) -> float:
        """Length of the record kept for metrics, ``duration - transient`` [s]."""
        return self.duration - self.transient

    # ----------------------------------------------------------- serialization
    def to_dict(self) -> dict:
        """JSON-safe description: ``generator`` first, then the fields in declaration order."""
        d: dict = {"generator": GENERATOR}
        for fld in fields(self):
            if fld.name in _TURBSIM_FIELDS and self.wind_field != "turbsim":
                continue
            v = getattr(self, fld.name)
            d[fld.name] = v if isinstance(v, (int, str)) else float(v)
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "LoadCase":
        """Inverse of :meth:`to_dict`; missing optional keys take the defaults.

        Raises :class:`~dfsm_core.DFSMError` on unknown keys, missing ``mean_wind``/``seed``
        or a ``generator`` other than :data:`GENERATOR`.
        """
        if not isinstance(d, Mapping):
            raise DFSMError(f"load case must be a mapping; got {type(d).__name__}")
        d = dict(d)
        gen = d.pop("generator", GENERATOR)
        if gen != GENERATOR:
            raise DFSMError(f"load case generator {gen!r} is not this library's {GENERATOR!r}")
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise DFSMError(f"load case has unknown key(s) {', '.join(map(repr, unknown))}; known: {', '.join(names)}")
        missing = [k for k in ("mean_wind", "seed") if k not in d]
        if missing:
            raise DFSMError(f"load case is missing key(s) {', '.join(map(repr, missing))}")
        return cls(**d)

    def key(self) -> str:
        """Content hash: sha256 (hex) of the canonical JSON of :meth:`to_dict`."""
        return hashlib.sha256(_canonical_json(self.to_dict()).encode("ascii")).hexdigest()


# --------------------------------------------------------------------- LoadCaseSet
@dataclass(frozen=True)
class LoadCaseSet:
    """Load cases with the probability weight of each (e.g. mean winds x seeds).

    Attributes
    ----------
    cases : tuple of LoadCase
        The cases, in evaluation order.
    weights : tuple of float
        Probability of each case [-], >= 0, summing to at most 1 (the Weibull mass of the
        covered bins); use with :func:`dfsm_core.metrics.weighted_del` and
        :func:`dfsm_core.metrics.aep` on per-case results.
    weibull_k, weibull_mean : float or None
        Weibull shape [-] and mean [m/s] the weights came from (None if given by hand).
    """

    cases: tuple[LoadCase, ...]
    weights: tuple[float, ...]
    weibull_k: float | None = None
    weibull_mean: float | None = None

    def __post_init__(self) -> None:
        cases = tuple(self.cases)
        for i, c in enumerate(cases):
            if not isinstance(c, LoadCase):
                raise DFSMError(f"cases[{i}] must be a LoadCase; got {type(c).__name__}")
        if not cases:
            raise DFSMError("cases must hold at least one LoadCase; got 0")
        w = np.asarray(self.weights, dtype=float)
        if w.ndim != 1 or w.size != len(cases):
            raise DimensionError(f"weights must have {len(cases)} entries (one per case); got shape {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0.0):
            raise DFSMError(f"weights must be finite and >= 0; got {w.tolist()}")
        if w.sum() > 1.0 + 1e-9:
            raise DFSMError(f"weights must sum to at most 1 (probabilities); got sum {w.sum():.12g}")
        object.__setattr__(self, "cases", cases)
        object.__setattr__(self, "weights", tuple(float(x) for x in w))
        for name in ("weibull_k", "weibull_mean"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, _positive_scalar(v, name))

    def __iter__(self) -> Iterator[LoadCase]:
        return iter(self.cases)

    def __len__(self) -> int:
        return len(self.cases)

    def __getitem__(self, i: int) -> LoadCase:
        return self.cases[i]

    @property
    def mean_winds(self) -> np.ndarray:
        """Distinct mean winds of the cases [m/s], sorted, shape (n_w,)."""
        return np.unique([c.mean_wind for c in self.cases])

    def weights_array(self) -> np.ndarray:
        """Per-case weights as an array, shape (n_cases,)."""
        return np.asarray(self.weights)

    def to_dict(self) -> dict:
        """JSON-safe description (keys: generator, weibull_k, weibull_mean, weights, cases)."""
        return {
            "generator": GENERATOR,
            "weibull_k": self.weibull_k,
            "weibull_mean": self.weibull_mean,
            "weights": list(self.weights),
            "cases": [c.to_dict() for c in self.cases],
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> "LoadCaseSet":
        """Inverse of :meth:`to_dict`."""
        if not isinstance(d, Mapping):
            raise DFSMError(f"load case set must be a mapping; got {type(d).__name__}")
        gen = d.get("generator", GENERATOR)
        if gen != GENERATOR:
            raise DFSMError(f"load case set generator {gen!r} is not this library's {GENERATOR!r}")
        unknown = sorted(set(d) - {"generator", "weibull_k", "weibull_mean", "weights", "cases"})
        if unknown:
            raise DFSMError(f"load case set has unknown key(s) {', '.join(map(repr, unknown))}")
        for k in ("cases", "weights"):
            if k not in d:
                raise DFSMError(f"load case set is missing key {k!r}")
        return cls(
            cases=tuple(LoadCase.from_dict(c) for c in d["cases"]),
            weights=tuple(d["weights"]),
            weibull_k=d.get("weibull_k"),
            weibull_mean=d.get("weibull_mean"),
        )

    def key(self) -> str:
        """Content hash: sha256 (hex) of the canonical JSON of :meth:`to_dict`."""
        return hashlib.sha256(_canonical_json(self.to_dict()).encode("ascii")).hexdigest()


def dlc16_set(
    mean_winds: Sequence[float],
    seeds,
    duration: float,
    dt: float,
    weibull_k: float = 2.0,
    weibull_mean: float = 10.0,
    *,
    edges=None,
    transient: float = 100.0,
    turbulence_class: str = "B",
    hs: float = 2.0,
    tp: float = 9.0,
    gamma: float = 3.3,
    hub_height: float = 150.0,
    **wind: object,
) -> LoadCaseSet:
    """Power-production set (mean winds x seeds, NTM wind, one sea state) with Weibull weights.

    Each case's weight is the Weibull probability of its mean-wind bin
    (:func:`dfsm_core.metrics.weibull_weights`) divided by the number of seeds of that
    mean wind, so the weights sum to the probability mass the bins cover.

    Parameters
    ----------
    mean_winds : sequence of float, shape (n_w,)
        Distinct hub-height mean winds [m/s], e.g. ``[8, 10, ..., 18]`` as in the paper.
    seeds : int or sequence of int or array_like of int, shape (n_w, n_s)
        - an int ``n_s``: ``n_s`` seeds per mean wind, ``round(1000 w) + j`` for
          ``j = 1..n_s`` (the reference runs' naming: 12001, 12002, ... at 12 m/s);
        - a sequence of shape (n_s,): the same seeds at every mean wind (the wind phases
          then repeat from one mean wind to the next);
        - an array of shape (n_w, n_s): the seeds of each mean wind.
    duration, dt : float
        Length including the transient and sample step [s] of every case.
    weibull_k : float
        Weibull shape [-].
    weibull_mean : float
        Weibull mean wind [m/s].
    edges : array_like, shape (n_w + 1,), optional
        Wind bin edges [m/s] of the sorted mean winds (see
        :func:`dfsm_core.metrics.weibull_weights`).
    transient, turbulence_class, hs, tp, gamma, hub_height
        As in :class:`LoadCase`, the same for every case.
    **wind
        ``wind_field``, ``turbulence_model``, ``shear_exponent``, ``grid_points`` of
        :class:`LoadCase` (full-field TurbSim wind), the same for every case.

    Returns
    -------
    LoadCaseSet
        ``n_w * n_s`` cases ordered by mean wind (as given), then seed.
    """
    unknown = sorted(set(wind) - set(_TURBSIM_FIELDS))
    if unknown:
        raise DFSMError(f"dlc16_set: unknown option(s) {unknown}; wind options are {list(_TURBSIM_FIELDS)}")
    winds = np.asarray(mean_winds, dtype=float)
    if winds.ndim != 1 or winds.size == 0:
        raise DimensionError(f"mean_winds must be a non-empty 1-D sequence; got shape {winds.shape}")
    for i, w in enumerate(winds):
        _positive_scalar(w, f"mean_winds[{i}]")
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        n_s = _positive_int(seeds, "seeds")
        table = [[int(round(1000.0 * w)) + j for j in range(1, n_s + 1)] for w in winds]
        flat = [s for row in table for s in row]
        if len(set(flat)) != len(flat):
            raise DFSMError(
                "seeds: the derived seeds round(1000 w) + j collide for these mean winds; "
                "pass explicit seeds of shape (n_w, n_s)"
            )
    else:
        arr = np.asarray(seeds, dtype=object)
        if arr.ndim == 1:
            arr = np.tile(arr, (winds.size, 1))
        if arr.ndim != 2 or arr.shape[0] != winds.size or arr.shape[1] == 0:
            raise DimensionError(
                f"seeds must be an int, shape (n_s,) or shape ({winds.size}, n_s); got shape {np.shape(seeds)}"
            )
        table = [[_seed(s, "seeds") for s in row] for row in arr]
    n_s = len(table[0])
    p_bin = weibull_weights(winds, k=weibull_k, v_mean=weibull_mean, edges=edges)
    cases, weights = [], []
    for w, row, p in zip(winds, table, p_bin):
        for s in row:
            cases.append(LoadCase(
                mean_wind=float(w), seed=s, duration=duration, dt=dt, transient=transient,
                turbulence_class=turbulence_class, hs=hs, tp=tp, gamma=gamma, hub_height=hub_height,
                **wind,
            ))
            weights.append(float(p) / n_s)
    return LoadCaseSet(tuple(cases), tuple(weights), float(weibull_k), float(weibull_mean))


def rotor_averaged_wind(wind, dt: float, radius: float = 120.97, factor: float = 2.0) -> np.ndarray:
    """Rotor-averaged free wind from a hub-height point wind [m/s], time on the last axis.

    The rotor-averaging filter of the reference plant (:mod:`dfsm_core.plants.reference`):
    a first-order low-pass ``V_r' = (V - V_r) / tau`` with ``tau = factor * radius / V_r``
    (``factor = 2`` gives the ratio of disk-averaged to point-wind spread of about 0.5 seen
    in the real TurbSim runs of the IEA-15), started at ``V[0]``. Each step uses the exact
    exponential update with the current ``tau``. This is what a DFSM with the
    ``wind_rotor_free`` input is driven by when only a point wind is known.

    Parameters
    ----------
    wind : array_like, shape (..., n_t)
        Hub-height wind [m/s].
    dt : float
        Sample step [s].
    radius : float
        Rotor radius [m].
    factor : float
        ``tau * V / R`` [-].
    """
    w = np.asarray(wind, dtype=float)
    if not dt > 0:
        raise ValueError(f"dt must be positive; got {dt}")
    out = np.empty_like(w)
    v = w[..., 0].copy()
    out[..., 0] = v
    for k in range(1, w.shape[-1]):
        tau = factor * radius / np.maximum(np.abs(v), 0.1)
        a = np.exp(-dt / tau)
        v = a * v + (1 - a) * w[..., k - 1]
        out[..., k] = v
    return out
