"""The HTTP API (datasets, auth, health) through FastAPI's TestClient, on SQLite AND PostgreSQL.

Every refusal asserts the status, the exact ``detail`` and that nothing was stored: no rows,
no files in the artifact folder (staging included).
"""
from __future__ import annotations

import hashlib
import io
from pathlib import Path

import pytest

from dfsm_core.io import read_run
from service.store.artifacts import ArtifactStore

from .conftest import TEST_PEPPER, row_counts, stored_files, problem

UNAUTHORIZED = {"detail": "Invalid or missing API key"}


def _csv(rows: int = 50, *, nan_at: int | None = None, dt: float = 0.1) -> bytes:
    lines = ["Time,Wind1VelX,GenSpeed,BldPitch1"]
    for i in range(rows):
        gen = "nan" if i == nan_at else f"{7.5 + 0.01 * i:.4f}"
        lines.append(f"{i * dt:.4f},{11.0 + 0.1 * (i % 7):.4f},{gen},{2.0 + 0.001 * i:.5f}")
    return ("\n".join(lines) + "\n").encode()


def _expected_dfsm_message(tmp_path: Path, filename: str, content: bytes, signals=None) -> str:
    """What dfsm_core.io.read_run says about these bytes, with the path shown as the file name."""
    probe = tmp_path / "probe" / filename
    probe.parent.mkdir(exist_ok=True)
    probe.write_bytes(content)
    with pytest.raises(ValueError) as info:
        read_run(probe, signals)
    return str(info.value).replace(str(probe), filename)


def _assert_nothing_stored(client, settings) -> None:
    engine = client.app.state.db.engine
    assert row_counts(engine, "datasets", "dataset_files") == {"datasets": 0, "dataset_files": 0}
    assert stored_files(settings.artifact_dir) == [], "no artifact (or staged) file may be left"


# ------------------------------------------------------------------ auth
def test_missing_or_invalid_key_is_401(client, make_team):
    team = make_team("acme")
    for headers in ({}, {"Authorization": "Basic dXNlcjpwYXNz"}, {"Authorization": "Bearer "},
                    {"Authorization": "Bearer dfsm_wrongwrongwrongwrongwrongwrong"},
                    {"Authorization": f"Bearer {team.key}x"}):
        for method, path in (("get", "/v1/datasets"), ("get", "/v1/datasets/1"), ("post", "/v1/datasets"),
                             ("get", "/v1/teams/me")):
            r = getattr(client, method)(path, headers=headers)
            assert r.status_code == 401, (headers, path)
            assert problem(r) == UNAUTHORIZED
            assert r.headers["www-authenticate"] == "Bearer"
    assert client.get("/v1/teams/me", headers=team.headers).json()["name"] == "acme"


def test_keys_can_be_issued_and_revoked_over_http(client, make_team):
    team = make_team("acme")
    r = client.post("/v1/teams/me/keys", headers=team.headers, json={"label": "ci"})
    assert r.status_code == 201
    new = r.json()
    assert new["key"].startswith(new["prefix"]) and new["label"] == "ci"
    new_headers = {"Authorization": f"Bearer {new['key']}"}
    listed = client.get("/v1/teams/me/keys", headers=new_headers).json()
    assert listed["count"] == 2 and all("key" not in k for k in listed["data"])
    assert client.delete(f"/v1/teams/me/keys/{new['id']}", headers=team.headers).json()["revoked_at"]
    assert client.get("/v1/teams/me", headers=new_headers).status_code == 401
    other = make_team("other")
    r = client.delete(f"/v1/teams/me/keys/{listed['data'][0]['id']}", headers=other.headers)
    assert (r.status_code, problem(r)) == (404, {"detail": "API key not found"})


# ------------------------------------------------------------------ upload, list, get
def test_upload_real_openfast_runs_then_list_and_get(client, settings, make_team, openfast_dir):
    team = make_team("acme")
    paths = [openfast_dir / "U12_S12001.outb", openfast_dir / "smoke_U12_steady.out"]
    files = [("files", (p.name, p.read_bytes(), "application/octet-stream")) for p in paths]
    r = client.post("/v1/datasets", headers=team.headers, files=files,
                    data={"name": "12 m/s runs", "signals": "wind, gen_speed,pitch"})
    assert r.status_code == 201, r.text
    ds = r.json()
    assert ds["name"] == "12 m/s runs" and ds["kind"] == "openfast" and len(ds["files"]) == 2
    store = ArtifactStore(settings.artifact_dir)
    for i, (p, f) in enumerate(zip(paths, ds["files"])):
        sha = hashlib.sha256(p.read_bytes()).hexdigest()
        assert f["position"] == i and f["filename"] == p.name and f["sha256"] == sha
        assert f["size_bytes"] == p.stat().st_size
        assert f["channels"] == {"wind": "Wind1VelX", "gen_speed": "GenSpeed", "pitch": "BldPitch1"}
        ts = read_run(p, ["wind", "gen_speed", "pitch"])
        assert f["n_samples"] == ts.n_t and f["duration"] == pytest.approx(ts.duration)
        assert f["dt"] == pytest.approx(ts.dt) and f["mean_wind"] == pytest.approx(ts.meta["mean_wind"])
        stored = store.path(f"datasets/{sha[:2]}/{sha}{p.suffix}")
        assert stored.read_bytes() == p.read_bytes(), "content-addressed copy of the upload"
    assert f["format"] == "out" and ds["files"][0]["format"] == "outb"
    assert abs(ds["files"][0]["mean_wind"] - 12.0) < 0.5

    listed = client.get("/v1/datasets", headers=team.headers).json()
    assert listed["count"] == 1 and listed["data"] == [ds]
    assert client.get(f"/v1/datasets/{ds['id']}", headers=team.headers).json() == ds

    # the same bytes again: a second dataset, the stored file is reused
    r = client.post("/v1/datasets", headers=team.headers, files=files[:1])
    assert r.status_code == 201 and r.json()["name"] == "U12_S12001"
    assert r.json()["files"][0]["channels"]["wind_rotor"] == "RtVAvgxh", "no signals: every known signal found"
    assert len(stored_files(settings.artifact_dir)) == 2


def test_list_paginates(client, make_team):
    team = make_team("acme")
    ids = []
    for i in range(3):
        r = client.post("/v1/datasets", headers=team.headers, files={"files": (f"run{i}.csv", _csv(20 + i))})
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    page = client.get("/v1/datasets?offset=1&limit=1", headers=team.headers).json()
    assert page["count"] == 3 and [d["id"] for d in page["data"]] == [ids[1]]
    assert [d["id"] for d in client.get("/v1/datasets", headers=team.headers).json()["data"]] == ids[::-1]
    r = client.get("/v1/datasets?limit=0", headers=team.headers)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "limit"
    r = client.get("/v1/datasets?offset=-1", headers=team.headers)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "offset"
    r = client.get("/v1/datasets/abc", headers=team.headers)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "dataset_id"


def test_another_teams_dataset_is_not_found(client, make_team):
    a, b = make_team("alpha"), make_team("beta")
    r = client.post("/v1/datasets", headers=a.headers, files={"files": ("a.csv", _csv())})
    assert r.status_code == 201
    ds_id = r.json()["id"]
    for team, path in ((b, f"/v1/datasets/{ds_id}"), (a, f"/v1/datasets/{ds_id + 1000}")):
        r = client.get(path, headers=team.headers)
        assert (r.status_code, problem(r)) == (404, {"detail": "Dataset not found"})
    assert client.get("/v1/datasets", headers=b.headers).json() == {"data": [], "count": 0}
    assert client.get(f"/v1/datasets/{ds_id}", headers=a.headers).status_code == 200


# ------------------------------------------------------------------ bad input: 4xx, nothing stored
def test_truncated_outb_is_422_and_nothing_is_stored(client, settings, make_team, openfast_dir, tmp_path):
    team = make_team("acme")
    full = (openfast_dir / "U12_S12001.outb").read_bytes()
    truncated = full[: len(full) // 2]
    expected = _expected_dfsm_message(tmp_path, "U12_cut.outb", truncated)
    assert expected.startswith("U12_cut.outb: truncated OpenFAST binary file")
    # a good file first: it must not be left behind either
    files = [("files", ("U12_S12001.outb", full)), ("files", ("U12_cut.outb", truncated))]
    r = client.post("/v1/datasets", headers=team.headers, files=files)
    assert (r.status_code, problem(r)) == (422, {"detail": expected})
    assert str(settings.artifact_dir) not in r.text, "no server path in the message"
    _assert_nothing_stored(client, settings)


def test_unknown_signal_is_422_naming_the_file_and_channel(client, settings, make_team, tmp_path):
    team = make_team("acme")
    content = _csv()
    for signals in ("wind,no_such_signal", "wind,surge"):  # unknown name; known but absent from the file
        expected = _expected_dfsm_message(tmp_path, "run.csv", content, [s for s in signals.split(",")])
        r = client.post("/v1/datasets", headers=team.headers, files={"files": ("run.csv", content)},
                        data={"signals": signals})
        assert (r.status_code, problem(r)) == (422, {"detail": expected})
        detail = r.json()["detail"]
        assert detail.startswith("run.csv: ") and signals.split(",")[1] in detail
        _assert_nothing_stored(client, settings)


def test_nan_in_a_csv_is_422_naming_the_file_and_channel(client, settings, make_team, tmp_path):
    team = make_team("acme")
    content = _csv(nan_at=7)
    expected = _expected_dfsm_message(tmp_path, "bad.csv", content)
    r = client.post("/v1/datasets", headers=team.headers,
                    files=[("files", ("good.csv", _csv())), ("files", ("bad.csv", content))])
    assert (r.status_code, problem(r)) == (422, {"detail": expected})
    assert r.json()["detail"].startswith("bad.csv: channel 'GenSpeed'") and "non-finite" in r.json()["detail"]
    _assert_nothing_stored(client, settings)


@pytest.mark.parametrize("size", [5_000, 2_500_000], ids=["streamed", "content-length"])
def test_oversized_upload_is_413_naming_the_limit(db_url, tmp_path, make_team, size):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.store.settings import Settings

    settings = Settings(database_url=db_url, artifact_dir=tmp_path / "artifacts", api_key_pepper="integration-test-pepper",
                        env="test", max_upload_bytes=1_000)
    team = make_team("acme")
    with TestClient(create_app(settings)) as client:
        body = _csv(rows=size // 25)
        assert len(body) > size
        r = client.post("/v1/datasets", headers=team.headers, files={"files": ("big.csv", body)})
        assert (r.status_code, problem(r)) == (413, {
            "detail": "Upload too large: the files of one request may total at most 1 kB (DFSM_MAX_UPLOAD_BYTES=1000)"})
        _assert_nothing_stored(client, settings)
        small = client.post("/v1/datasets", headers=team.headers, files={"files": ("s.csv", _csv(rows=10))})
        assert small.status_code == 201, "a file under the cap is accepted"


def test_malformed_requests_are_clear_4xx(client, settings, make_team, tmp_path):
    team = make_team("acme")
    nan_csv = _csv(nan_at=0)
    h = team.headers
    cases = [
        (dict(files={"name": (None, "x")}), 422, "no file uploaded: send one or more files in the multipart field 'files'"),
        (dict(files={"file": ("a.csv", _csv())}), 422, "file part in field 'file'; send the files in the field 'files'"),
        (dict(files={"files": ("a.csv", _csv())}, data={"colour": "red"}), 422,
         "unknown form field 'colour'; expected 'files' (files), 'name' and 'signals'"),
        (dict(files={"files": ("notes.txt", b"hello")}), 422,
         "notes.txt: unknown file extension '.txt'; expected one of .outb, .out, .csv, .parquet"),
        # a client-side path is reduced to its base name, in messages too
        (dict(files={"files": ("../../etc/x.csv", nan_csv)}), 422, _expected_dfsm_message(tmp_path, "x.csv", nan_csv)),
        (dict(files={"files": ("C:\\data\\y.csv", nan_csv)}), 422, _expected_dfsm_message(tmp_path, "y.csv", nan_csv)),
        (dict(json={"files": []}), 415,
         "expected a multipart/form-data upload with one or more file parts named 'files'"),
        (dict(data={"name": "x"}), 415,
         "expected a multipart/form-data upload with one or more file parts named 'files'"),
    ]
    for kwargs, code, detail in cases:
        r = client.post("/v1/datasets", headers=h, **kwargs)
        assert r.status_code == code, (kwargs, r.text)
        assert problem(r) == {"detail": detail}
        _assert_nothing_stored(client, settings)
    r = client.post("/v1/datasets", headers={**h, "Content-Type": "multipart/form-data; boundary=zzz"},
                    content=b'--zzz\r\nContent-Disposition: form-data; name="files"; filename="a.csv"\r\n\r\nTime,')
    assert (r.status_code, problem(r)) == (422, {
        "detail": "the multipart/form-data body ended inside a file part (incomplete upload)"})
    _assert_nothing_stored(client, settings)


def test_mixed_openfast_and_table_files_are_refused(client, settings, make_team, openfast_dir):
    team = make_team("acme")
    files = [("files", ("a.csv", _csv())), ("files", ("s.out", (openfast_dir / "smoke_U12_steady.out").read_bytes()))]
    r = client.post("/v1/datasets", headers=team.headers, files=files)
    assert (r.status_code, problem(r)) == (422, {"detail": (
        "a dataset holds either OpenFAST outputs (.outb/.out) or tables (.csv/.parquet), not both; "
        "upload them as two datasets")})
    _assert_nothing_stored(client, settings)


def test_parquet_tables_are_datasets_of_kind_csv(client, make_team):
    pd = pytest.importorskip("pandas")
    team = make_team("acme")
    buf = io.BytesIO()
    pd.read_csv(io.BytesIO(_csv())).to_parquet(buf)
    r = client.post("/v1/datasets", headers=team.headers, files={"files": ("run.parquet", buf.getvalue())})
    assert r.status_code == 201, r.text
    assert r.json()["kind"] == "csv" and r.json()["files"][0]["format"] == "parquet"


# ------------------------------------------------------------------ health and docs
def test_health_reports_database_schema_and_redis(client, db_url, tmp_path, backend, make_team):
    r = client.get("/v1/health")  # without a key: only ok / not ok
    assert (r.status_code, r.json()) == (200, {"status": "ok"})
    r = client.get("/v1/health", headers={"Authorization": "Bearer dfsm_not_a_key_of_anyone_at_all"})
    assert (r.status_code, r.json()) == (200, {"status": "ok"})
    team = make_team("healthy")
    r = client.get("/v1/health", headers=team.headers)
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok" and body["version"]
    assert body["database"] == {"ok": True, "dialect": backend, "revision": "0003", "head": "0003",
                                "at_head": True, "error": None}
    assert body["redis"] == {"configured": False, "ok": None, "error": None}

    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.store.settings import Settings

    for redis_url, code in (("redis://127.0.0.1:6379/0", 200), ("redis://127.0.0.1:1/0", 503)):
        s = Settings(database_url=db_url, artifact_dir=tmp_path / "a", api_key_pepper=TEST_PEPPER, env="test",
                     redis_url=redis_url)
        with TestClient(create_app(s)) as c:
            r = c.get("/v1/health")
            assert r.status_code == code, r.text
            if code == 503:
                assert problem(r) == {"detail": "not ok"} and "health" not in r.json(), "nothing more without a key"
            r = c.get("/v1/health", headers=team.headers)
            report = r.json() if code == 200 else r.json()["health"]
            assert report["redis"]["ok"] is (code == 200)
            assert report["status"] == ("ok" if code == 200 else "degraded")


def test_openapi_documents_the_upload_form(client):
    assert client.get("/docs").status_code == 200
    spec = client.get("/openapi.json").json()
    post = spec["paths"]["/v1/datasets"]["post"]
    form = post["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert form["required"] == ["files"] and set(form["properties"]) == {"files", "name", "signals"}
    assert {"/v1/health", "/v1/datasets/{dataset_id}", "/v1/teams/me"} <= set(spec["paths"])
