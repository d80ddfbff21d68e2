"""The study spec over HTTP (issue 15): limits, files out of a team's reach, fit options and
unknown fields are 422s naming the field, before anything is stored; the OpenAPI document
carries the spec's JSON Schema."""
from __future__ import annotations

import copy
import os
import time

import pytest

from .conftest import row_counts
from .test_studies_api import TINY


def post(client, team, spec, **extra):
    return client.post("/v1/studies", json={"spec": spec, **extra}, headers=team.headers)


def changed(**parts):
    d = copy.deepcopy(TINY)
    for k, v in parts.items():
        section, _, field = k.partition("__")
        if field:
            d.setdefault(section, {})[field] = v
        else:
            d[section] = v
    return d


CORPUS = [
    (changed(load_cases__mean_winds=[3.0 + 0.001 * i for i in range(20_000)]),
     "load_cases.mean_winds: 20000 mean winds is above the limit of 100 load cases per case set (server setting "
     "DFSM_SPEC_MAX_LOAD_CASES)"),
    (changed(load_cases__seeds=200_000),
     "load_cases.seeds: 200000 seeds per mean wind is above the limit of 20 (server setting DFSM_SPEC_MAX_SEEDS)"),
    (changed(load_cases__duration=1e12),
     "load_cases.duration: 1e+12 s is above the limit of 3600 s per load case (server setting "
     "DFSM_SPEC_MAX_DURATION)"),
    (changed(load_cases__dt=1e-9), "load_cases.dt: 1e-09 s is below the limit of 0.001 s (server setting "
                                   "DFSM_SPEC_MIN_DT)"),
    ({**changed(fidelity="high"), "optimizer": {"single": {"max_evals": 2 ** 70}}},
     "optimizer.single.max_evals: 1180591620717411303424 is above the limit of 5000 (server setting "
     "DFSM_SPEC_MAX_EVALS)"),
    (changed(optimizer__max_hf=2 ** 63),
     "optimizer.max_hf: 9223372036854775808 is above the limit of 500 high-fidelity points (server setting "
     "DFSM_SPEC_MAX_HF)"),
    (changed(dfsm={"build": {"fit": {"margin": "big"}}}),
     "dfsm.build.fit.margin: Input should be a valid number, unable to parse string as a number"),
    (changed(dfsm={"build": {"at": {"omega_pc": 0.9}}}),
     "dfsm.build.at.omega_pc: 0.9 is outside the bounds [0.1, 0.3] (variable 'omega_pc')"),
    (changed(load_cases__waves={"hs": 2.0, "height": 3}),
     "load_cases.waves.height: unknown field; expected one of ['gamma', 'hs', 'tp']"),
    (changed(controller={"template": "/etc/shadow"}),
     "controller.template: '/etc/shadow' is not a file this study may use: name a file the team owns by id "
     "(dfsm.model_id); this server allows no server paths (DFSM_SPEC_FILE_ROOTS is empty)"),
    (changed(controller={"template": "/etc/no-such-file"}),
     "controller.template: '/etc/no-such-file' is not a file this study may use: name a file the team owns by id "
     "(dfsm.model_id); this server allows no server paths (DFSM_SPEC_FILE_ROOTS is empty)"),
    (changed(dfsm={"model": "../../etc/passwd"}),
     "dfsm.model: '../../etc/passwd' is not a file this study may use: name a file the team owns by id "
     "(dfsm.model_id); this server allows no server paths (DFSM_SPEC_FILE_ROOTS is empty)"),
]


@pytest.mark.parametrize("spec,detail", CORPUS, ids=[d.split(":")[0] + f"-{i}" for i, (_, d) in enumerate(CORPUS)])
def test_corpus_is_422_naming_the_field_fast_and_stores_nothing(client, make_team, spec, detail):
    team = make_team("acme")
    t0 = time.perf_counter()
    r = post(client, team, spec)
    elapsed = time.perf_counter() - t0
    assert r.status_code == 422, r.text
    assert r.json()["detail"] == detail
    assert elapsed < 5.0, f"a refused spec took {elapsed:.1f} s"  # seeds 200000 took 4-11 s before the limits
    assert row_counts(client.app.state.db.engine, "studies", "evaluations") == {"studies": 0, "evaluations": 0}


def test_seeds_200000_costs_no_seconds(client, make_team):
    team = make_team("acme")
    post(client, team, changed(load_cases__seeds=200_000))  # warm
    t0 = time.perf_counter()
    for _ in range(5):
        assert post(client, team, changed(load_cases__seeds=200_000)).status_code == 422
    per_submit = (time.perf_counter() - t0) / 5
    assert per_submit < 0.5, f"{per_submit:.2f} s per refused submit (load {os.getloadavg()[0]:.1f})"


def test_unknown_top_level_fields_of_the_request_are_refused(client, make_team):
    team = make_team("acme")
    r = post(client, team, TINY, priority="high")
    assert r.status_code == 422, r.text
    assert "priority" in r.text
    assert row_counts(client.app.state.db.engine, "studies") == {"studies": 0}


def test_allowed_folder_files_are_used_and_others_refused(client, settings, make_team, tmp_path):
    from dfsm_core.optimize.evaluators import EvaluatorError, default_discon_path

    try:
        discon = default_discon_path()
    except EvaluatorError as exc:  # pragma: no cover - depends on the install
        pytest.skip(str(exc))
    from dfsm_core.control.discon import read_discon

    allowed = tmp_path / "decks"
    allowed.mkdir()
    d = read_discon(discon)
    (allowed / str(d["PerfFileName"])).write_bytes(open(d.perf_file_path, "rb").read())
    (allowed / "DISCON.IN").write_bytes(open(discon, "rb").read())
    client.app.state.settings = settings.model_copy(update={"spec_file_roots": str(allowed)})
    team = make_team("acme")
    r = post(client, team, changed(fidelity="high", controller={"template": "DISCON.IN"},
                                   optimizer={"single": {"max_evals": 3}}))
    assert r.status_code == 201, r.text
    assert r.json()["spec"]["controller"]["template"] == str((allowed / "DISCON.IN").resolve())
    client.post(f"/v1/studies/{r.json()['id']}/cancel", headers=team.headers)
    for value in (str(discon), "../DISCON.IN", "/etc/shadow"):
        r = post(client, team, changed(controller={"template": value}))
        assert r.status_code == 422
        assert r.json()["detail"] == (f"controller.template: {value!r} is not a file this study may use: name a "
                                      "file the team owns by id (dfsm.model_id) or a path under one of the folders "
                                      "this server allows (DFSM_SPEC_FILE_ROOTS)")


def test_openapi_documents_the_spec_schema(client):
    doc = client.get("/openapi.json").json()
    create = doc["components"]["schemas"]["StudyCreate"]
    assert create.get("additionalProperties") is False
    spec = create["properties"]["spec"]
    assert {"variables", "load_cases", "hf", "dfsm", "optimizer", "ccd"} <= set(spec["properties"])
    lc = spec["properties"]["load_cases"]
    assert lc["additionalProperties"] is False and lc["properties"]["duration"]["unit"] == "s"
    assert spec["properties"]["fidelity"]["enum"] == ["low", "high", "multi"]
    assert "example" in spec
