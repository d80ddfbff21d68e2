"""A DFSM model fitted by a real Celery worker (``dfsm.fit_model`` on the ``lofi`` queue) on
real Redis and PostgreSQL, submitted over HTTP; the infrastructure is the worker tests'
(:mod:`tests.integration.test_worker`: one PostgreSQL database and one Redis key prefix per
module, worker subprocesses with ``--pool=solo``)."""
from __future__ import annotations

import time

import pytest

from dfsm_core.dfsm import DFSM

from .test_worker import api, new_team, redis_prefix, stack, workers  # noqa: F401 - fixtures

TRAINING = ("U12_S12001.outb", "U14_S14001.outb", "U16_S16001.outb")


def test_a_celery_worker_fits_a_model_from_uploaded_openfast_runs(api, stack, workers, openfast_dir,  # noqa: F811
                                                                  tmp_path):
    _, h = new_team(stack, "models")
    files = [("files", (n, (openfast_dir / n).read_bytes(), "application/octet-stream")) for n in TRAINING]
    r = api.post("/v1/datasets", headers=h, files=files)
    assert r.status_code == 201, r.text
    ds = r.json()
    r = api.post("/v1/models", headers=h, json={"name": "celery fit", "dataset_ids": [ds["id"]]})
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    assert r.json()["status"] == "queued", "nothing consumes the queue yet: the API only sent the message"

    w = workers()  # consumes control, lofi, hifi
    deadline = time.monotonic() + 240
    while True:
        body = api.get(f"/v1/models/{mid}", headers=h).json()
        if body["status"] in ("done", "failed"):
            break
        assert time.monotonic() < deadline, f"model {mid} stuck in {body['status']}"
        time.sleep(0.2)
    assert body["status"] == "done", body["error"]
    assert "dfsm.fit_model" in w.log.read_text(), "the Celery task ran the fit"
    summ = body["summary"]
    assert summ["n_bins"] == 3 and summ["max_real_eig_grid"] < 0
    for wind, f in zip(summ["winds"], ds["files"]):
        assert wind == pytest.approx(f["mean_wind"], abs=0.5)

    r = api.get(f"/v1/models/{mid}/file", headers=h)
    assert r.status_code == 200
    path = tmp_path / "celery.dfsm.npz"
    path.write_bytes(r.content)
    assert DFSM.load(path).fingerprint() == body["fingerprint"]
