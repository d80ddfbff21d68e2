"""The paper's baselines for the DFSM: subspace identification (n4sid, per wind bin) and an
LSTM (one global network), with the DFSM's channels, model files and closed-loop plants,
and the accuracy-versus-cost comparison (:mod:`dfsm_core.baselines.compare`).

PyTorch (the ``baselines`` extra) is needed only to train the LSTM, and is imported only
then.
"""
from ._common import BaselineSpec
from .n4sid import N4SIDModel, N4SIDOptions, fit_n4sid

__all__ = ["BaselineSpec", "N4SIDModel", "N4SIDOptions", "fit_n4sid", "LSTMModel", "LSTMOptions", "fit_lstm"]


def __getattr__(name):  # the LSTM module on first use (it never imports torch itself at import time)
    if name in ("LSTMModel", "LSTMOptions", "fit_lstm"):
        from . import lstm

        return getattr(lstm, name)
    raise AttributeError(name)
