"""High-fidelity time series as artifacts: one compressed ``.npz`` per run, content-addressed.

A stored run is ``timeseries/<sha[:2]>/<sha>.npz`` under the artifact folder: the arrays
``time`` and one per signal, plus ``__meta__`` (JSON of the run's ``meta`` and ``source``).
The round trip is exact (float64 arrays), so a DFSM fitted on stored runs is the DFSM the
runs in memory would give.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from typing import Any

import numpy as np
from service.store.artifacts import ArtifactStore

__all__ = ["store_series", "load_series", "series_payload"]

_META = "__meta__"


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    return str(v)


def store_series(store, ts) -> str:
    """Write ``ts`` (a :class:`~dfsm_core.timeseries.TimeSeries`) to the artifact store; its relative path."""
    buf = io.BytesIO()
    meta = json.dumps({"source": ts.source, "meta": _jsonable(ts.meta)}, sort_keys=True, allow_nan=True)
    arrays = {"time": np.asarray(ts.time, dtype=float)}
    for name, values in ts.data.items():
        if name in ("time", _META):
            continue
        arrays[f"s_{name}"] = np.asarray(values, dtype=float)
    np.savez_compressed(buf, **arrays, **{_META: np.frombuffer(meta.encode("utf-8"), dtype=np.uint8)})
    data = buf.getvalue()
    sha = hashlib.sha256(data).hexdigest()
    rel = ArtifactStore.content_name("timeseries", sha, ".npz")
    if store.exists(rel):
        return rel
    store.ensure()
    fd, tmp = tempfile.mkstemp(prefix="ts-", suffix=".npz", dir=store.root / store.STAGING)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        store.put(tmp, rel)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return rel


def load_series(store, rel: str):
    """The :class:`~dfsm_core.timeseries.TimeSeries` stored at ``rel``."""
    from dfsm_core.timeseries import TimeSeries

    with np.load(store.path(rel), allow_pickle=False) as z:
        info = json.loads(bytes(z[_META]).decode("utf-8"))
        data = {k[2:]: np.array(z[k]) for k in z.files if k.startswith("s_")}
        return TimeSeries(np.array(z["time"]), data, info.get("source", rel), info.get("meta", {}))


def series_payload(ts, signals: list[str] | None = None, every: int = 1) -> dict:
    """JSON-ready ``{time, signals: {name: [...]}, source, meta}`` (optionally some signals, every n-th sample)."""
    every = max(int(every), 1)
    names = list(ts.data) if not signals else signals
    unknown = [n for n in names if n not in ts.data]
    if unknown:
        raise ValueError(f"signals: unknown signal {unknown[0]!r}; the run has {sorted(ts.data)}")
    return {"source": ts.source, "meta": _jsonable(ts.meta), "n_samples": int(ts.time[::every].size),
            "time": ts.time[::every].tolist(), "signals": {n: ts.data[n][::every].tolist() for n in names}}
