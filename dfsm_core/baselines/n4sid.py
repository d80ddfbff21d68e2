"""Subspace identification baseline (paper: "Subspace State-Space System Identification").

A discrete-time linear shift-invariant model per wind bin, as in the paper (one model at
the operating point it was identified at; the paper notes that the identified states have
no physical meaning and the best order differs between winds, so the bins' models are not
interpolated: a simulation uses the bin nearest its mean wind)::

    x[k+1] = A x[k] + B u[k]
      y[k] = C x[k] + D u[k]

on deviations from the bin's mean inputs and outputs, scaled by their standard deviations.

The algorithm is SSARX (Jansson 2003), the one the paper uses because its data are closed
loop (the controller correlates pitch and torque with the outputs, which biases open-loop
subspace methods such as N4SID/MOESP): a high-order ARX model is fitted by least squares,
its predictor removes the effect of the future inputs and outputs from the future outputs,
the state sequence is the rank-``n`` part of their regression on the past data (SVD,
weighted by the past data's covariance), and ``A, B, C, D`` follow by least squares on the
state sequence. Several experiments (runs) enter by stacking their samples; memory is
O(N p (n_y + n_u)) (cross products are accumulated run by run), not O(N^2).

The order ``n`` is chosen per bin, as the paper does by a sensitivity study: each order up
to ``max_order`` is identified, unstable models are discarded, and the one with the lowest
open-loop simulation error on the training runs is kept (``order=`` fixes it instead; the
paper's was 6). For the closed-loop engine the discrete model is converted to continuous
time (matrix logarithm of the zero-order-hold map) and re-discretized exactly at the
controller's step; where that is not possible the model steps at its own ``dt`` with the
inputs averaged over the step.

Why not the ``nfoursid`` package: it implements PO-MOESP for a single experiment and takes
a full SVD of an ``(n_y p) x N`` matrix (an ``N x N`` factor: 3.5 GB for 7 runs of 300 s at
0.1 s), and MOESP is biased on closed-loop data; SSARX is a few dozen lines of numpy.
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy.linalg import expm, logm

from .._validation import DFSMError
from ..timeseries import TimeSeries
from ._common import (BaselineSpec, DiscretePlant, Sequences, bin_key, prepare_sequences, read_model_file,
                      training_meta, write_model_file)

__all__ = ["N4SIDOptions", "N4SIDModel", "N4SIDPlant", "fit_n4sid", "ssarx"]

FORMAT = "n4sid-ss/1"


@dataclass
class N4SIDOptions:
    """Options of :func:`fit_n4sid`.

    Parameters
    ----------
    order : int or None
        State dimension of every bin's model; ``None`` (default): per bin, the stable order
        up to ``max_order`` with the lowest open-loop simulation error on the training runs.
    max_order : int
        Highest order tried by the automatic choice.
    past, future : int
        ARX order / past horizon ``p`` and future horizon ``f`` [samples] (``f <= p + 1``).
    ridge : float
        Relative Tikhonov regularization of the least-squares problems.
    stability_margin : float
        A model is stable when its spectral radius is below ``1 - stability_margin``.
    feedthrough : bool
        Identify a direct term ``D`` (default True; False: ``y = C x``, the paper's
        structure). Measured on the real OpenFAST runs: without it no stable model above
        order 2 at 14-16 m/s and a worse open-loop fit (generator speed RMS 0.43 vs 0.30 rpm),
        since generator power and the tower-base moment respond instantly to torque and wind.
    """

    order: int | None = None
    max_order: int = 16
    past: int = 20
    future: int = 20
    ridge: float = 1e-8
    stability_margin: float = 1e-6
    feedthrough: bool = True

    def __post_init__(self) -> None:
        for name in ("max_order", "past", "future"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise DFSMError(f"n4sid options: {name} must be a positive integer; got {v!r}")
        if self.order is not None and not (isinstance(self.order, int) and self.order >= 1):
            raise DFSMError(f"n4sid options: order must be a positive integer or null; got {self.order!r}")
        if self.future > self.past + 1:
            raise DFSMError(f"n4sid options: future ({self.future}) must be <= past + 1 ({self.past + 1})")


# --------------------------------------------------------------------------- SSARX core
def _lag_block(X: np.ndarray, lags: Sequence[int], k0: int, k1: int) -> np.ndarray:
    """Rows ``k0..k1-1``: ``[X[k - l] for l in lags]`` side by side, shape (k1 - k0, len(lags) * d)."""
    return np.hstack([X[k0 - l:k1 - l] for l in lags])


def ssarx(data: Sequence[tuple[np.ndarray, np.ndarray]], orders: Sequence[int], past: int = 20, future: int = 20,
          ridge: float = 1e-8, feedthrough: bool = False) -> dict[int, dict]:
    """SSARX identification from several experiments.

    Parameters
    ----------
    data : sequence of (U, Y)
        Per experiment inputs (N, n_u) and outputs (N, n_y), zero mean and scaled.
    orders : sequence of int
        State dimensions to return models for.
    feedthrough : bool
        Whether ``y[k]`` depends on ``u[k]`` (a ``D`` term); False: ``D = 0``.

    Returns
    -------
    dict
        ``order -> {"A", "B", "C", "D", "K", "x0": [first state of each experiment],
        "k0": index of that sample, "sv": singular values}``.
    """
    p, f = past, future
    n_u, n_y = data[0][0].shape[1], data[0][1].shape[1]
    # 1. high-order ARX y_k = sum_i Phi_i y_{k-i} + sum_{i>=0} Psi_i u_{k-i}: normal equations run by run
    u0 = 0 if feedthrough else 1  # first input lag in the ARX model
    n_r = p * n_y + (p + 1 - u0) * n_u
    G = np.zeros((n_r, n_r))
    H = np.zeros((n_r, n_y))
    for U, Y in data:
        N = U.shape[0]
        if N <= p + f + 2:
            raise DFSMError(f"n4sid: an experiment of {N} samples is too short for past={p}, future={f}")
        R = np.hstack([_lag_block(Y, range(1, p + 1), p, N), _lag_block(U, range(u0, p + 1), p, N)])
        G += R.T @ R
        H += R.T @ Y[p:N]
    G[np.diag_indices_from(G)] += ridge * np.trace(G) / n_r
    Theta = np.linalg.solve(G, H).T  # (n_y, n_r)
    Phi = [Theta[:, (i - 1) * n_y:i * n_y] for i in range(1, p + 1)]
    Psi = [np.zeros((n_y, n_u))] * u0 + [Theta[:, p * n_y + (i - u0) * n_u:p * n_y + (i - u0 + 1) * n_u]
                                         for i in range(u0, p + 1)]

    # 2. future outputs without the effect of future inputs/outputs; past data
    def corrected(U, Y):
        N = U.shape[0]
        k0, k1 = p, N - f + 1
        rows = []
        for j in range(f):
            v = Y[k0 + j:k1 + j].copy()
            for i in range(1, j + 1):
                v -= Y[k0 + j - i:k1 + j - i] @ Phi[i - 1].T
            for i in range(0, j + 1):
                v -= U[k0 + j - i:k1 + j - i] @ Psi[i].T
            rows.append(v)
        Yf = np.hstack(rows)                          # (M, f n_y)
        Zp = np.hstack([_lag_block(Y, range(1, p + 1), k0, k1), _lag_block(U, range(1, p + 1), k0, k1)])
        return Yf, Zp, k0

    n_z = p * (n_y + n_u)
    ZZ = np.zeros((n_z, n_z))
    YZ = np.zeros((f * n_y, n_z))
    M_tot = 0
    for U, Y in data:
        Yf, Zp, _ = corrected(U, Y)
        ZZ += Zp.T @ Zp
        YZ += Yf.T @ Zp
        M_tot += Zp.shape[0]
    ZZr = ZZ + ridge * np.trace(ZZ) / n_z * np.eye(n_z)
    beta = np.linalg.solve(ZZr, YZ.T).T              # (f n_y, n_z)
    W = np.linalg.cholesky(ZZr / M_tot)
    Us, S, _ = np.linalg.svd(beta @ W, full_matrices=False)
    out: dict[int, dict] = {}
    # 3. state sequences per experiment, 4. system matrices by least squares
    Zs = []
    for U, Y in data:
        _, Zp, k0 = corrected(U, Y)
        Zs.append((Zp @ beta.T, k0))                 # (M, f n_y): beta z_k
    for n in orders:
        n = int(min(n, S.size))
        T = (Us[:, :n] / np.sqrt(np.maximum(S[:n], 1e-300))).T  # (n, f n_y)
        Xs = [(bz @ T.T, k0) for bz, k0 in Zs]
        # C, D (D = 0 without feedthrough)
        def regressors(X, k0, U):
            Uk = U[k0:k0 + X.shape[0]]
            return np.hstack([X, Uk]) if feedthrough else X
        A1 = sum(regressors(X, k0, U).T @ regressors(X, k0, U) for (X, k0), (U, _) in zip(Xs, data))
        b1 = sum(regressors(X, k0, U).T @ Y[k0:k0 + X.shape[0]] for (X, k0), (U, Y) in zip(Xs, data))
        A1[np.diag_indices_from(A1)] += ridge * np.trace(A1) / A1.shape[0]
        CD = np.linalg.solve(A1, b1).T
        C = CD[:, :n]
        D = CD[:, n:] if feedthrough else np.zeros((n_y, n_u))
        # A, B, K from x_{k+1} = A x_k + B u_k + K e_k
        A2 = np.zeros((n + n_u + n_y,) * 2)
        b2 = np.zeros((n + n_u + n_y, n))
        for (X, k0), (U, Y) in zip(Xs, data):
            m = X.shape[0]
            Uk, Yk = U[k0:k0 + m], Y[k0:k0 + m]
            E = Yk - X @ C.T - Uk @ D.T
            R = np.hstack([X[:-1], Uk[:-1], E[:-1]])
            A2 += R.T @ R
            b2 += R.T @ X[1:]
        A2[np.diag_indices_from(A2)] += ridge * np.trace(A2) / A2.shape[0]
        ABK = np.linalg.solve(A2, b2).T
        out[n] = {"A": ABK[:, :n], "B": ABK[:, n:n + n_u], "K": ABK[:, n + n_u:], "C": C, "D": D,
                  "x0": [X[0] for X, _ in Xs], "k0": [k0 for _, k0 in Xs], "sv": S}
    return out


def _simulate_lti(A, B, C, D, U: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Open-loop response ``y`` (..., N, n_y) of the discrete model to inputs ``U`` (..., N, n_u)
    from ``x0`` (..., n); leading axes are a batch."""
    U = np.asarray(U, dtype=float)
    N = U.shape[-2]
    X = np.full(U.shape[:-1] + (A.shape[0],), np.nan)
    x = np.array(x0, dtype=float)
    BU = U @ B.T
    AT = A.T
    for k in range(N):
        X[..., k, :] = x
        x = x @ AT + BU[..., k, :]
        if not np.all(np.abs(x) < 1e12):
            break
    return X @ C.T + U @ D.T


def _d2c(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The continuous ``(Ac, Bc)`` whose zero-order-hold discretization at ``dt`` is ``(A, B)``; None if none is real."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:], M[n:, n:] = A, B, np.eye(m)
    try:
        L = logm(M)
    except (ValueError, np.linalg.LinAlgError):
        return None
    if not np.all(np.isfinite(L)) or np.max(np.abs(np.imag(L))) > 1e-8 * max(1.0, np.max(np.abs(L))):
        return None
    L = np.real(L) / dt
    if not np.allclose(expm(L * dt)[:n], M[:n], rtol=1e-6, atol=1e-9):
        return None
    return L[:n, :n], L[:n, n:]


# --------------------------------------------------------------------------- model
@dataclass
class N4SIDModel:
    """Per-bin discrete LTI models identified by SSARX (matrices padded to the largest order).

    Attributes
    ----------
    spec : BaselineSpec
    winds : ndarray (n_b,)            nominal wind of each bin [m/s]
    orders : ndarray of int (n_b,)    state dimension of each bin
    A, B, C, D, K : ndarrays (n_b, ...) scaled-deviation matrices, zero beyond each bin's order
    Ac, Bc : ndarrays                  continuous equivalents (NaN where none exists)
    u_op, y_op, u_scale, y_scale : ndarrays (n_b, n_u | n_y)
    dt : float                         identification step [s]
    gen_speed_max : float              highest training operating-point generator speed [rad/s]
    """

    spec: BaselineSpec
    winds: np.ndarray
    orders: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    K: np.ndarray
    Ac: np.ndarray
    Bc: np.ndarray
    u_op: np.ndarray
    y_op: np.ndarray
    u_scale: np.ndarray
    y_scale: np.ndarray
    dt: float
    gen_speed_max: float
    report: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    kind = "n4sid"
    _ARRAYS = ("winds", "orders", "A", "B", "C", "D", "K", "Ac", "Bc", "u_op", "y_op", "u_scale", "y_scale")

    # ------------------------------------------------------------ lookup
    def bin_index(self, s) -> np.ndarray:
        """Nearest bin of each scheduling wind (no interpolation between bins)."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        return np.argmin(np.abs(s[:, None] - self.winds[None]), axis=1)

    def u_op_of(self, bins: np.ndarray, name: str) -> np.ndarray:
        return self.u_op[bins, list(self.spec.inputs).index(name)]

    @property
    def continuous(self) -> bool:
        return bool(np.all(np.isfinite(self.Ac)))

    # ------------------------------------------------------------ prediction
    def steady_state(self, b: int, u: np.ndarray) -> np.ndarray:
        """Steady state of bin ``b`` for physical inputs ``u`` (n_u,), scaled coordinates."""
        n = int(self.orders[b])
        du = (u - self.u_op[b]) / self.u_scale[b]
        x = np.zeros(self.A.shape[1])
        x[:n] = np.linalg.solve(np.eye(n) - self.A[b, :n, :n], self.B[b, :n] @ du)
        return x

    def predict(self, U: np.ndarray, x0: np.ndarray | None = None, wind: float | None = None) -> np.ndarray:
        """Outputs (N, n_y) for inputs ``U`` (N, n_u) sampled at :attr:`dt`, from state ``x0``
        (scaled; default: the steady state of the first input) of the bin nearest ``wind``
        (default: the mean of ``U[:, 0]``)."""
        U = np.asarray(U, dtype=float)
        b = int(self.bin_index(np.mean(U[:, 0]) if wind is None else wind)[0])
        n = int(self.orders[b])
        x0 = self.steady_state(b, U[0]) if x0 is None else np.asarray(x0, dtype=float)
        du = (U - self.u_op[b]) / self.u_scale[b]
        y = _simulate_lti(self.A[b, :n, :n], self.B[b, :n], self.C[b, :, :n], self.D[b], du, x0[:n])
        return self.y_op[b] + y * self.y_scale[b]

    def predict_run(self, ts: TimeSeries) -> TimeSeries:
        """Open-loop prediction of a run's outputs from its recorded inputs (steady initial state)."""
        spec = self.spec
        seq = prepare_sequences(ts, spec, transient=0.0)
        Y = self.predict(seq.U)
        t = ts.time[0] + spec.dt * np.arange(Y.shape[0])
        return TimeSeries(t, {name: Y[:, i] for i, name in enumerate(spec.outputs)}, f"n4sid:{ts.source}")

    def plant(self, **kw) -> "N4SIDPlant":
        return N4SIDPlant(self, **kw)

    # ------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> Path:
        header = {"format": FORMAT, "spec": self.spec.to_dict(), "dt": self.dt, "gen_speed_max": self.gen_speed_max,
                  "report": self.report, "meta": self.meta,
                  "bins": "nearest bin by mean wind; no interpolation (identified states differ per bin)"}
        return write_model_file(path, header, {k: getattr(self, k) for k in self._ARRAYS})

    @classmethod
    def load(cls, path: str | Path) -> "N4SIDModel":
        header, arrays = read_model_file(path, FORMAT)
        spec = BaselineSpec(**{**header["spec"], "inputs": tuple(header["spec"]["inputs"]),
                               "outputs": tuple(header["spec"]["outputs"])})
        return cls(spec, **{k: arrays[k] for k in cls._ARRAYS}, dt=header["dt"],
                   gen_speed_max=header["gen_speed_max"], report=header.get("report", {}), meta=header.get("meta", {}))


class N4SIDPlant(DiscretePlant):
    """An :class:`N4SIDModel` as a plant: exact re-discretization at the engine's step when
    the model has a continuous equivalent, else its own step with averaged inputs."""

    def __init__(self, model: N4SIDModel, **kw):
        super().__init__(model, **kw)
        self._disc: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def model_step(self, dt: float) -> float:
        return float(dt) if self.model.continuous else float(self.model.dt)

    def _matrices(self, h: float):
        key = round(h, 12)
        if key not in self._disc:
            m = self.model
            if abs(h - m.dt) < 1e-12 or not m.continuous:
                self._disc[key] = (m.A, m.B)
            else:
                n, nu = m.Ac.shape[1], m.Bc.shape[2]
                Ad, Bd = np.zeros_like(m.A), np.zeros_like(m.B)
                for b in range(len(m.winds)):
                    Z = np.zeros((n + nu, n + nu))
                    Z[:n, :n], Z[:n, n:] = m.Ac[b], m.Bc[b]
                    E = expm(Z * h)
                    Ad[b], Bd[b] = E[:n, :n], E[:n, n:]
                self._disc[key] = (Ad, Bd)
        return self._disc[key]

    def _start(self, y_init, u0, bins):
        m = self.model
        x = np.array([m.steady_state(int(b), u0[j]) for j, b in enumerate(bins)])
        return x, self._y(x, u0, bins)

    def _y(self, x, u, bins):
        m = self.model
        du = (u - m.u_op[bins]) / m.u_scale[bins]
        ys = np.einsum("nij,nj->ni", m.C[bins], x) + np.einsum("nij,nj->ni", m.D[bins], du)
        return m.y_op[bins] + ys * m.y_scale[bins]

    def _step(self, x, u, bins, h):
        m = self.model
        Ad, Bd = self._matrices(h)
        du = (u - m.u_op[bins]) / m.u_scale[bins]
        with np.errstate(over="ignore", invalid="ignore"):
            x_new = np.einsum("nij,nj->ni", Ad[bins], x) + np.einsum("nij,nj->ni", Bd[bins], du)
            return x_new, self._y(x_new, u, bins)


# --------------------------------------------------------------------------- fit
def fit_n4sid(runs: Iterable[TimeSeries], spec: BaselineSpec | None = None,
              options: N4SIDOptions | None = None) -> N4SIDModel:
    """Identify one discrete LTI model per wind bin by SSARX.

    Parameters
    ----------
    runs : iterable of TimeSeries
        Training runs (the same the DFSM is fitted on).
    spec : BaselineSpec, optional
        Channels and the identification step (default 0.1 s).
    options : N4SIDOptions, optional
    """
    runs = list(runs)
    if not runs:
        raise DFSMError("no training runs given")
    spec = (spec or BaselineSpec()).resolved(runs)
    opt = options or N4SIDOptions()
    t0 = _time.perf_counter()
    seqs = [prepare_sequences(ts, spec) for ts in runs]
    groups: dict[float, list[Sequences]] = {}
    for s in seqs:
        groups.setdefault(bin_key(s.mean_wind, spec.bin_width), []).append(s)
    groups = dict(sorted(groups.items()))
    gs = list(spec.outputs).index("gen_speed")
    fitted, reports = [], []
    for key, members in groups.items():
        tb = _time.perf_counter()
        U_all = np.vstack([s.U for s in members])
        Y_all = np.vstack([s.Y for s in members])
        u_op, y_op = U_all.mean(0), Y_all.mean(0)
        u_sc = np.where(U_all.std(0) > 0, U_all.std(0), 1.0)
        y_sc = np.where(Y_all.std(0) > 0, Y_all.std(0), 1.0)
        data = [((s.U - u_op) / u_sc, (s.Y - y_op) / y_sc) for s in members]
        cands = [opt.order] if opt.order is not None else list(range(1, opt.max_order + 1))
        models = ssarx(data, cands, opt.past, opt.future, opt.ridge, opt.feedthrough)
        scores = {}
        for n, mdl in models.items():
            rho = float(np.max(np.abs(np.linalg.eigvals(mdl["A"])))) if n else 0.0
            if rho >= 1.0 - opt.stability_margin:
                scores[n] = (np.inf, rho)
                continue
            errs = []
            by_len: dict[int, list[int]] = {}
            for j, ((U, _), k0) in enumerate(zip(data, mdl["k0"])):
                by_len.setdefault(U.shape[0] - k0, []).append(j)
            for m_len, js in by_len.items():  # runs of one length simulated as a batch
                Ub = np.stack([data[j][0][mdl["k0"][j]:] for j in js])
                Yb = np.stack([data[j][1][mdl["k0"][j]:] for j in js])
                yhat = _simulate_lti(mdl["A"], mdl["B"], mdl["C"], mdl["D"], Ub, np.stack([mdl["x0"][j] for j in js]))
                e = np.mean((yhat - Yb) ** 2, axis=(1, 2))
                errs.extend(np.where(np.isfinite(e), e, np.inf))
            scores[n] = (float(np.sqrt(np.mean(errs))), rho)
        best = min(scores, key=lambda n: scores[n][0])
        if not np.isfinite(scores[best][0]):
            if opt.order is None:
                raise DFSMError(f"n4sid: no stable model of order 1..{opt.max_order} at {key:g} m/s")
            best = opt.order  # a fixed order is kept even if unstable: its simulations will fail, reported
        mdl = models[best]
        cont = _d2c(mdl["A"], mdl["B"], spec.dt)
        fitted.append((np.mean([s.mean_wind for s in members]), best, mdl, cont, u_op, y_op, u_sc, y_sc,
                       float(np.max(np.abs([s.Y[:, gs].mean() for s in members])))))
        reports.append({"wind": float(np.mean([s.mean_wind for s in members])), "n_runs": len(members),
                        "order": int(best), "spectral_radius": scores[best][1],
                        "train_nrmse": scores[best][0], "continuous": cont is not None,
                        "scores": {int(n): v[0] for n, v in scores.items()}, "solve_s": _time.perf_counter() - tb})
    nmax = max(f[1] for f in fitted)
    n_b, n_u, n_y = len(fitted), len(spec.inputs), len(spec.outputs)
    A, B, K = np.zeros((n_b, nmax, nmax)), np.zeros((n_b, nmax, n_u)), np.zeros((n_b, nmax, n_y))
    C, D = np.zeros((n_b, n_y, nmax)), np.zeros((n_b, n_y, n_u))
    Ac, Bc = np.zeros_like(A), np.zeros_like(B)
    for b, (_, n, mdl, cont, *_rest) in enumerate(fitted):
        A[b, :n, :n], B[b, :n], K[b, :n], C[b, :, :n], D[b] = mdl["A"], mdl["B"], mdl["K"], mdl["C"], mdl["D"]
        if cont is None:
            Ac[b], Bc[b] = np.nan, np.nan
        else:
            Ac[b, :n, :n], Bc[b, :n] = cont
    model = N4SIDModel(
        spec, np.array([f[0] for f in fitted]), np.array([f[1] for f in fitted]), A, B, C, D, K, Ac, Bc,
        np.array([f[4] for f in fitted]), np.array([f[5] for f in fitted]), np.array([f[6] for f in fitted]),
        np.array([f[7] for f in fitted]), spec.dt, max(f[8] for f in fitted),
    )
    model.report = {"bins": reports, "construction_s": _time.perf_counter() - t0, "algorithm": "SSARX",
                    "options": opt.__dict__.copy()}
    model.meta = {"training": training_meta(seqs)}
    return model

