"""Recurrent neural network baseline (paper: "Long Short-Term Memory Networks").

As in the paper: one global network for all wind speeds (training one LSTM over several
winds is straightforward, unlike the per-bin linear models), predicting the outputs of the
current step from the outputs of the previous step and the current inputs::

    y[k] = f_LSTM(y[k-1], u[k])

with one LSTM layer of ``hidden`` cells (the paper: 10) and a fully connected layer, at a
step of 0.5 s by default (the paper's), trained with the recorded previous outputs
(teacher forcing) on windows of the training runs, mean-squared error of the scaled
outputs, Adam. In simulation the network is fed its own previous output; nothing keeps it
stable (the paper: two of ten test cases failed).

PyTorch is needed to *train* (``pip install 'dfsm-service[baselines]'``); it is imported
only inside :func:`fit_lstm`. A trained model runs (prediction, closed loop) in numpy, from
its saved weights, without PyTorch.
"""
from __future__ import annotations

import time as _time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from .._validation import DFSMError
from ..timeseries import TimeSeries
from ._common import (BaselineSpec, DiscretePlant, prepare_sequences, read_model_file, training_meta,
                      write_model_file)

__all__ = ["LSTMOptions", "LSTMModel", "LSTMPlant", "fit_lstm", "torch_available", "TORCH_MISSING"]

FORMAT = "lstm-rnn/1"
#: Why the LSTM cannot be trained on this machine (None when PyTorch imports).
TORCH_MISSING: str | None = None


def torch_available() -> bool:
    """Whether PyTorch can be imported (needed only to train an LSTM)."""
    global TORCH_MISSING
    try:
        import torch  # noqa: F401
    except ImportError as exc:
        TORCH_MISSING = f"PyTorch is not installed ({exc}); install the 'baselines' extra: pip install 'torch==2.13.0'"
        return False
    TORCH_MISSING = None
    return True


@dataclass
class LSTMOptions:
    """Training options of :func:`fit_lstm`.

    Parameters
    ----------
    hidden : int
        LSTM cells (the paper: 10).
    epochs : int
        Passes over the training windows (the paper: 10, with Keras; here windows of 60 s,
        few per run, so more passes: 100 take about 20 s of one CPU on the 15 OpenFAST runs).
    window : float
        Length of a training window [s] (the hidden state starts at zero in each, as in
        simulation); windows overlap by half.
    batch : int
        Windows per gradient step.
    lr : float
        Adam learning rate.
    seed : int
        Seeds the weights' initialization and the windows' shuffling: the same seed, data
        and thread count give the same weights.
    threads : int or None
        ``torch.set_num_threads`` during training (default 1: the network is tiny, and more
        threads only contend on a shared machine; None: leave PyTorch's setting).
    """

    hidden: int = 10
    epochs: int = 100
    window: float = 60.0
    batch: int = 16
    lr: float = 1e-2
    seed: int = 0
    threads: int | None = 1

    def __post_init__(self) -> None:
        for name in ("hidden", "epochs", "batch"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise DFSMError(f"lstm options: {name} must be a positive integer; got {v!r}")
        if not (self.window > 0 and self.lr > 0):
            raise DFSMError("lstm options: window and lr must be positive")


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


@dataclass
class LSTMModel:
    """A trained LSTM (weights in PyTorch's ``nn.LSTM`` layout, gates i, f, g, o)."""

    spec: BaselineSpec
    W_ih: np.ndarray      # (4 H, n_y + n_u)
    W_hh: np.ndarray      # (4 H, H)
    b: np.ndarray         # (4 H,)  b_ih + b_hh
    W_fc: np.ndarray      # (n_y, H)
    b_fc: np.ndarray      # (n_y,)
    u_mean: np.ndarray
    u_std: np.ndarray
    y_mean: np.ndarray
    y_std: np.ndarray
    dt: float
    gen_speed_max: float
    report: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    kind = "lstm"
    _ARRAYS = ("W_ih", "W_hh", "b", "W_fc", "b_fc", "u_mean", "u_std", "y_mean", "y_std")

    @property
    def hidden(self) -> int:
        return int(self.W_hh.shape[1])

    # one global model: every wind maps to "bin" 0
    @property
    def winds(self) -> np.ndarray:
        return np.array([float(np.mean([t["mean_wind"] for t in self.meta.get("training", [])] or [0.0]))])

    def bin_index(self, s) -> np.ndarray:
        return np.zeros(np.atleast_1d(s).shape[0], dtype=int)

    def u_op_of(self, bins, name: str) -> np.ndarray:
        return np.full(len(bins), self.u_mean[list(self.spec.inputs).index(name)])

    def cell(self, h, c, y_prev, u):
        """One step for a batch: ``(h, c, y)`` from the previous ``(h, c)``, outputs and current inputs (physical)."""
        x = np.hstack([(y_prev - self.y_mean) / self.y_std, (u - self.u_mean) / self.u_std])
        g = x @ self.W_ih.T + h @ self.W_hh.T + self.b
        H = self.hidden
        i, f, gg, o = _sigmoid(g[:, :H]), _sigmoid(g[:, H:2 * H]), np.tanh(g[:, 2 * H:3 * H]), _sigmoid(g[:, 3 * H:])
        c = f * c + i * gg
        h = o * np.tanh(c)
        return h, c, self.y_mean + (h @ self.W_fc.T + self.b_fc) * self.y_std

    def predict(self, U: np.ndarray, y0: np.ndarray) -> np.ndarray:
        """Outputs (N, n_y) for inputs ``U`` (N, n_u) at :attr:`dt`, from the initial outputs ``y0``
        (the hidden state starts at zero)."""
        U = np.asarray(U, dtype=float)
        Y = np.empty((U.shape[0], self.W_fc.shape[0]))
        Y[0] = y0
        h = np.zeros((1, self.hidden))
        c = np.zeros((1, self.hidden))
        for k in range(1, U.shape[0]):
            h, c, y = self.cell(h, c, Y[k - 1:k], U[k:k + 1])
            Y[k] = y[0]
        return Y

    def predict_run(self, ts: TimeSeries) -> TimeSeries:
        seq = prepare_sequences(ts, self.spec, transient=0.0)
        Y = self.predict(seq.U, seq.Y[0])
        t = ts.time[0] + self.spec.dt * np.arange(Y.shape[0])
        return TimeSeries(t, {n: Y[:, i] for i, n in enumerate(self.spec.outputs)}, f"lstm:{ts.source}")

    def plant(self, **kw) -> "LSTMPlant":
        return LSTMPlant(self, **kw)

    def save(self, path: str | Path) -> Path:
        header = {"format": FORMAT, "spec": self.spec.to_dict(), "dt": self.dt, "gen_speed_max": self.gen_speed_max,
                  "report": self.report, "meta": self.meta,
                  "network": f"LSTM({self.W_ih.shape[1]} -> {self.hidden}) + Linear({self.hidden} -> {self.W_fc.shape[0]})"}
        return write_model_file(path, header, {k: getattr(self, k) for k in self._ARRAYS})

    @classmethod
    def load(cls, path: str | Path) -> "LSTMModel":
        header, arrays = read_model_file(path, FORMAT)
        spec = BaselineSpec(**{**header["spec"], "inputs": tuple(header["spec"]["inputs"]),
                               "outputs": tuple(header["spec"]["outputs"])})
        return cls(spec, **{k: arrays[k] for k in cls._ARRAYS}, dt=header["dt"], gen_speed_max=header["gen_speed_max"],
                   report=header.get("report", {}), meta=header.get("meta", {}))


class LSTMPlant(DiscretePlant):
    """An :class:`LSTMModel` as a plant: steps every ``model.dt`` (outputs held between steps,
    inputs averaged over the step)."""

    def _start(self, y_init, u0, bins):
        n = u0.shape[0]
        H = self.model.hidden
        y = np.tile(self.model.y_mean, (n, 1)) if y_init is None else y_init.copy()
        return np.zeros((n, 2 * H)), y

    def _step(self, x, u, bins, h):
        H = self.model.hidden
        with np.errstate(over="ignore", invalid="ignore"):
            hh, cc, y = self.model.cell(x[:, :H], x[:, H:], self.y, u)
        return np.hstack([hh, cc]), y


def fit_lstm(runs: Iterable[TimeSeries], spec: BaselineSpec | None = None,
             options: LSTMOptions | None = None) -> LSTMModel:
    """Train one global LSTM on all training runs (needs PyTorch).

    Parameters
    ----------
    runs : iterable of TimeSeries
    spec : BaselineSpec, optional
        Channels; default step 0.5 s (the paper's) unless given.
    options : LSTMOptions, optional
    """
    if not torch_available():
        raise DFSMError(TORCH_MISSING)
    import torch

    runs = list(runs)
    if not runs:
        raise DFSMError("no training runs given")
    spec = (spec or BaselineSpec(dt=0.5)).resolved(runs)
    opt = options or LSTMOptions()
    t0 = _time.perf_counter()
    seqs = [prepare_sequences(ts, spec) for ts in runs]
    U_all, Y_all = np.vstack([s.U for s in seqs]), np.vstack([s.Y for s in seqs])
    u_mean, y_mean = U_all.mean(0), Y_all.mean(0)
    u_std = np.where(U_all.std(0) > 0, U_all.std(0), 1.0)
    y_std = np.where(Y_all.std(0) > 0, Y_all.std(0), 1.0)
    W = max(2, int(round(opt.window / spec.dt)))
    X_w, T_w = [], []
    for s in seqs:
        u = (s.U - u_mean) / u_std
        y = (s.Y - y_mean) / y_std
        inp = np.hstack([y[:-1], u[1:]])  # [y_{k-1}, u_k] -> y_k
        tgt = y[1:]
        for a in range(0, max(1, inp.shape[0] - W + 1), max(1, W // 2)):
            X_w.append(inp[a:a + W])
            T_w.append(tgt[a:a + W])
    L = min(x.shape[0] for x in X_w)
    X_w = np.array([x[:L] for x in X_w], dtype=np.float32)
    T_w = np.array([x[:L] for x in T_w], dtype=np.float32)
    n_y, n_in = len(spec.outputs), X_w.shape[2]

    threads = torch.get_num_threads()
    if opt.threads is not None:
        torch.set_num_threads(opt.threads)
    try:
        gen = torch.Generator().manual_seed(opt.seed)
        torch.manual_seed(opt.seed)
        lstm = torch.nn.LSTM(n_in, opt.hidden, batch_first=True)
        fc = torch.nn.Linear(opt.hidden, n_y)
        params = list(lstm.parameters()) + list(fc.parameters())
        optim = torch.optim.Adam(params, lr=opt.lr)
        Xt, Tt = torch.from_numpy(X_w), torch.from_numpy(T_w)
        losses = []
        for _ in range(opt.epochs):
            perm = torch.randperm(Xt.shape[0], generator=gen)
            total = 0.0
            for a in range(0, Xt.shape[0], opt.batch):
                idx = perm[a:a + opt.batch]
                optim.zero_grad()
                out, _ = lstm(Xt[idx])
                loss = torch.mean((fc(out) - Tt[idx]) ** 2)
                loss.backward()
                optim.step()
                total += float(loss.detach()) * idx.numel()
            losses.append(total / Xt.shape[0])
    finally:
        torch.set_num_threads(threads)
    sd = {k: v.detach().cpu().numpy().astype(np.float64) for k, v in lstm.state_dict().items()}
    gs = list(spec.outputs).index("gen_speed")
    model = LSTMModel(
        spec, sd["weight_ih_l0"], sd["weight_hh_l0"], sd["bias_ih_l0"] + sd["bias_hh_l0"],
        fc.weight.detach().numpy().astype(np.float64), fc.bias.detach().numpy().astype(np.float64),
        u_mean, u_std, y_mean, y_std, spec.dt, float(max(abs(s.Y[:, gs].mean()) for s in seqs)),
    )
    model.report = {"construction_s": _time.perf_counter() - t0, "epochs": opt.epochs, "windows": int(X_w.shape[0]),
                    "window_steps": int(L), "loss": [float(v) for v in losses], "options": asdict(opt),
                    "torch": torch.__version__}
    model.meta = {"training": training_meta(seqs)}
    return model
