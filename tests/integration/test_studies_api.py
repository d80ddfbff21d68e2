"""Studies through the HTTP API (TestClient) with the in-process executor, on SQLite AND PostgreSQL.

The study is the smallest multi-fidelity controller study the spec allows: two controller
variables, one 120 s load case, a DFSM fitted on the HF run at x0, two trust-region
iterations. Its optimum must be the one :func:`dfsm_core.studies.run_study` finds in process
(the service splits the HF work into per-load-case rows, stores the training runs as
artifacts and fits the DFSM in a task; none of that may change the result).
"""
from __future__ import annotations

import copy
import json
import time

import numpy as np
import pytest

from service.store import repository as repo
from service.store.session import session_scope

from .conftest import row_counts, problem

TINY = {
    "name": "tiny_mf",
    "kind": "controller",
    "fidelity": "multi",
    "variables": [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18},
                  {"name": "zeta_pc", "lower": 0.6, "upper": 3.0, "x0": 2.2}],
    "objectives": ["del_t"],
    "constraints": [{"name": "overspeed_ratio", "upper": 1.25}],
    "load_cases": {"mean_winds": [14], "seeds": 1, "duration": 120, "transient": 30},
    # design_points 0: the DFSM is trained at x0 only, so the study's HF rows are the
    # optimizer's points (counted below); the training design has its own test
    "dfsm": {"build": {"fit": {"transient": 30, "min_duration": 30}, "design_points": 0}},
    "optimizer": {"trust_region": {"max_iter": 2, "lf_maxiter": 4, "lf_fd_scheme": "forward"}},
}
TERMINAL = ("done", "failed", "cancelled")
STUDY_NOT_FOUND = {"detail": "Study not found"}
EVALUATION_NOT_FOUND = {"detail": "Evaluation not found"}


@pytest.fixture(scope="session")
def reference():
    """The tiny study run by the library alone (no service): the optimum to reproduce."""
    import warnings

    from dfsm_core.optimize import OptimizeWarning
    from dfsm_core.studies import StudySpec, run_study

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OptimizeWarning)
        return run_study(StudySpec.from_dict(copy.deepcopy(TINY)))


def poll(client, headers, study_id, until=lambda s: s["status"] in TERMINAL, timeout=180.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        r = client.get(f"/v1/studies/{study_id}", headers=headers)
        assert r.status_code == 200, r.text
        body = r.json()
        if until(body):
            return body
        assert time.monotonic() < deadline, f"study {study_id} stuck: {body['status']} {body['progress']}"
        time.sleep(0.2)


def assert_same_optimum(opt: dict, ref) -> None:
    # the service fits the DFSM from stored runs and aggregates HF metrics from per-case rows,
    # the library does both in process: the last bit can differ, and the subproblem's SLSQP
    # (ftol 1e-10) carries that to a few 1e-9 relative in x and the objective (measured 5e-9)
    for k, v in ref.x.items():
        assert opt["x"][k] == pytest.approx(v, rel=1e-7, abs=1e-12), f"optimum {k}"
    assert opt["objective"] == pytest.approx(ref.objective, rel=1e-7), "objective del_t"
    assert opt["n_hf"] == ref.n_hf, "distinct HF evaluations"
    assert opt["n_lf"] == ref.n_lf, "distinct LF evaluations"
    assert opt["status"] == ref.status and opt["message"] == ref.message


# ------------------------------------------------------------------ the main job
def test_multifidelity_study_runs_to_the_library_optimum(client, make_team, reference):
    team = make_team("acme")
    h = team.headers
    r = client.post("/v1/studies", json={"spec": TINY}, headers=h)
    assert r.status_code == 201, r.text
    created = r.json()
    assert created["status"] == "queued" and created["fidelity"] == "multi" and created["kind"] == "controller"
    assert r.headers["location"] == f"/v1/studies/{created['id']}"
    sid = created["id"]
    assert created["spec"]["load_cases"]["mean_winds"] == [14.0], "the stored spec is the normalized one"

    seen_phases = set()
    body = poll(client, h, sid, until=lambda s: seen_phases.add(s["progress"].get("phase")) or s["status"] in TERMINAL)
    assert body["status"] == "done", body
    assert body["error"] is None and body["finished_at"] is not None and body["model_id"] is not None
    assert body["progress"]["phase"] == "done"

    opt = client.get(f"/v1/studies/{sid}/optimum", headers=h)
    assert opt.status_code == 200, opt.text
    opt = opt.json()
    assert opt["study_id"] == sid and opt["feasible"] is True and opt["fidelity"] == "multi"
    assert_same_optimum(opt, reference)
    # max_iter=2 stops the run before its convergence test: the optimum says so
    assert opt["converged"] is False and reference.converged is False and opt["success"] is False
    assert opt["message"].startswith("not converged: iteration limit max_iter=2"), opt["message"]
    assert opt["at_bounds"] == reference.at_bounds

    # iteration history: the trust region's records, pollable with ?after=
    its = client.get(f"/v1/studies/{sid}/iterations", headers=h).json()
    assert its["count"] == len(reference.history) == 2
    for row, rec in zip(its["data"], reference.history):
        assert row["index"] == rec.iteration
        assert row["accepted"] == rec.accepted
        assert row["merit"] == pytest.approx(rec.merit, rel=1e-7)  # see assert_same_optimum
        assert row["radius"] == pytest.approx(rec.radius)
        assert set(row["center"]) == {"omega_pc", "zeta_pc"}
    assert its["data"][0]["center"] == {"omega_pc": 0.18, "zeta_pc": 2.2}
    assert [i["seq"] for i in its["data"]] == [1, 2], "seq = index + 1: the ?after= cursor"
    every = client.get(f"/v1/studies/{sid}/iterations?after=0", headers=h).json()
    assert [i["index"] for i in every["data"]] == [0, 1], "?after=0 includes iteration 0"
    later = client.get(f"/v1/studies/{sid}/iterations?after=1", headers=h).json()
    assert [i["index"] for i in later["data"]] == [1] and later["count"] == 1
    assert client.get(f"/v1/studies/{sid}/iterations?after=-1", headers=h).status_code == 422

    # evaluations: one HF row per (point, load case), all done, each with its time series
    evs = client.get(f"/v1/studies/{sid}/evaluations", headers=h).json()
    assert evs["count"] == reference.n_hf, "one load case: one row per distinct HF point"
    assert [e["seq"] for e in evs["data"]] == list(range(1, reference.n_hf + 1))
    assert all(e["state"] == "done" and e["fidelity"] == "high" and e["has_timeseries"] for e in evs["data"])
    assert all(e["cached"] is False for e in evs["data"])
    assert {e["load_case"]["mean_wind"] for e in evs["data"]} == {14.0}
    assert len({e["content_key"] for e in evs["data"]}) == reference.n_hf
    assert set(evs["data"][0]["metrics"]) == {"del", "gen_speed_std", "overspeed_ratio", "power_mean",
                                              "ptfm_pitch_max"}
    tail = client.get(f"/v1/studies/{sid}/evaluations?after={reference.n_hf - 1}", headers=h).json()
    assert [e["seq"] for e in tail["data"]] == [reference.n_hf]

    one = evs["data"][0]
    r = client.get(f"/v1/evaluations/{one['id']}", headers=h)
    assert r.status_code == 200 and r.json()["content_key"] == one["content_key"]
    ts = client.get(f"/v1/evaluations/{one['id']}/timeseries?signals=gen_speed,twr_bs_my&every=10", headers=h)
    assert ts.status_code == 200, ts.text
    ts = ts.json()
    assert set(ts["signals"]) == {"gen_speed", "twr_bs_my"}
    assert ts["n_samples"] == len(ts["time"]) == 241 and ts["time"][1] == pytest.approx(0.5)
    r = client.get(f"/v1/evaluations/{one['id']}/timeseries?signals=nope", headers=h)
    assert r.status_code == 422 and r.json()["detail"].startswith("signals: unknown signal 'nope'; the run has [")

    # the list, the Pareto front of a single-objective study, the fitted DFSM row
    lst = client.get("/v1/studies", headers=h).json()
    assert lst["count"] == 1 and lst["data"][0]["id"] == sid
    assert client.get("/v1/studies?status=done", headers=h).json()["count"] == 1
    assert client.get("/v1/studies?status=running", headers=h).json()["count"] == 0
    assert client.get(f"/v1/studies/{sid}/pareto", headers=h).json() == {"data": [], "count": 0}
    assert row_counts(client.app.state.db.engine, "dfsm_models") == {"dfsm_models": 1}
    assert "done" in seen_phases


def test_the_hf_cache_is_shared_by_the_team_only(client, make_team):
    """A point the team already paid for is not simulated again; another team pays for its own."""
    team = make_team("acme")
    h = team.headers
    hf_only = {**copy.deepcopy(TINY), "fidelity": "high", "optimizer": {"single": {"max_evals": 3}}}
    first = client.post("/v1/studies", json={"spec": hf_only}, headers=h).json()["id"]
    assert poll(client, h, first)["status"] == "done"
    engine = client.app.state.db.engine
    n_rows = row_counts(engine, "evaluations")["evaluations"]
    assert n_rows == 3
    # a study whose one evaluation is at the same x0: the first study's row
    at_x0 = {**copy.deepcopy(TINY), "fidelity": "high", "optimizer": {"single": {"max_evals": 1}}}
    second = client.post("/v1/studies", json={"spec": at_x0, "name": "again"}, headers=h).json()
    assert second["name"] == "again"
    assert poll(client, h, second["id"])["status"] == "done"
    assert row_counts(engine, "evaluations")["evaluations"] == n_rows, "no new HF evaluation"
    (ev,) = client.get(f"/v1/studies/{second['id']}/evaluations", headers=h).json()["data"]
    assert ev["cached"] is True and ev["study_id"] == first
    assert ev["id"] == client.get(f"/v1/studies/{first}/evaluations", headers=h).json()["data"][0]["id"]
    opt = client.get(f"/v1/studies/{second['id']}/optimum", headers=h).json()
    assert opt["x"] == {"omega_pc": 0.18, "zeta_pc": 2.2} and opt["n_hf"] == 1
    # another team: its own row for the same content
    other = make_team("globex")
    third = client.post("/v1/studies", json={"spec": at_x0}, headers=other.headers).json()["id"]
    assert poll(client, other.headers, third)["status"] == "done"
    assert row_counts(engine, "evaluations")["evaluations"] == n_rows + 1
    (ev3,) = client.get(f"/v1/studies/{third}/evaluations", headers=other.headers).json()["data"]
    assert ev3["cached"] is False and ev3["content_key"] == ev["content_key"] and ev3["id"] != ev["id"]
    assert client.get(f"/v1/studies/{third}/optimum", headers=other.headers).json()["objective"] == opt["objective"]


CCD_TINY = {
    "name": "ccd_tiny", "kind": "ccd", "fidelity": "high",
    "variables": [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18}],
    "objectives": ["del_t", "gen_speed_std"],
    "load_cases": {"mean_winds": [14], "seeds": 1, "duration": 120, "transient": 30},
    "ccd": {"plant_variable": "column_spacing", "designs": [48.0, 51.75], "weights": [[1, 0], [0, 1]]},
    "optimizer": {"single": {"max_evals": 3}},
}


def test_ccd_study_writes_its_pareto_front(client, make_team):
    """Nested control co-design (one task for the whole sweep): the combined front is stored."""
    team = make_team("acme")
    h = team.headers
    sid = client.post("/v1/studies", json={"spec": CCD_TINY}, headers=h).json()["id"]
    body = poll(client, h, sid)
    assert body["status"] == "done", body
    front = client.get(f"/v1/studies/{sid}/pareto", headers=h).json()
    assert front["count"] >= 2 and len({p["label"] for p in front["data"]}) == front["count"]
    for p in front["data"]:
        assert set(p["x"]) == {"omega_pc", "column_spacing"} and p["x"]["column_spacing"] in (48.0, 51.75)
        assert set(p["objectives"]) == {"del_t", "gen_speed_std"}
    values = [(p["objectives"]["del_t"], p["objectives"]["gen_speed_std"]) for p in front["data"]]
    for a in values:  # non-dominated
        assert not any(b[0] <= a[0] and b[1] <= a[1] and b != a for b in values)
    assert body["progress"]["ccd"]["designs"] == [48.0, 51.75]
    r = client.get(f"/v1/studies/{sid}/optimum", headers=h)
    assert (r.status_code, problem(r)) == (404, {"detail": "Study is multi-objective: its result is the Pareto front "
                                                         f"(GET /v1/studies/{sid}/pareto)"})


# ------------------------------------------------------------------ bad input
BAD = [
    ({"variables": [{"name": "omega_pc", "lower": 0.3, "upper": 0.1}]},
     "variables[0].lower: lower bound 0.3 must be below upper bound 0.1 (variable 'omega_pc')"),
    ({"objectives": ["power"]},
     "objectives[0]: unknown metric 'power'; known metrics: ['del_t', 'gen_speed_std', 'overspeed_ratio', "
     "'power_mean', 'aep', 'ptfm_pitch_max']"),
    ({"variables": [{"name": "omega_pc", "lower": float("nan"), "upper": 0.3}]},
     "variables[0].lower: must be finite; got nan"),
    ({"hf": {"backend": "ansys"}}, "hf.backend: must be one of ['reference', 'openfast', 'external']; got 'ansys'"),
    ({"hf": {"backend": "openfast"}}, "hf.deck: required with backend 'openfast': the path of the OpenFAST template "
                                      "deck (.fst) the case decks are written from"),
    ({"constraints": [{"name": "overspeed_ratio", "upper": float("inf")}]},
     "constraints[0].upper: must be finite; got inf"),
    ({"optimizer": {"trust_region": {"max_iter": 0}}},
     "optimizer.trust_region.max_iter: must be a positive integer; got 0"),
    ({"fidelity": "medium"}, "fidelity: must be one of ['low', 'high', 'multi']; got 'medium'"),
    ({"surprise": 1}, "surprise: unknown field; expected one of ['ccd', 'constraints', 'controller', 'dfsm', "
                      "'fidelity', 'hf', 'kind', 'load_cases', 'name', 'objectives', 'optimizer', 'variables']"),
]


@pytest.mark.parametrize("change,detail", BAD, ids=[d.split(":")[0] for _, d in BAD])
def test_bad_spec_is_422_naming_the_field_and_stores_nothing(client, make_team, change, detail):
    team = make_team("acme")
    # json.dumps writes NaN and Infinity tokens, which JSON parsers (Python's, the server's) accept
    body = json.dumps({"spec": {**copy.deepcopy(TINY), **change}})
    r = client.post("/v1/studies", content=body, headers={**team.headers, "Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert problem(r) == {"detail": detail}
    assert row_counts(client.app.state.db.engine, "studies", "evaluations") == {"studies": 0, "evaluations": 0}


def test_malformed_bodies_are_422(client, make_team):
    h = make_team("acme").headers
    r = client.post("/v1/studies", json={"name": "x"}, headers=h)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "spec"
    r = client.post("/v1/studies", json={"spec": ["not", "a", "mapping"]}, headers=h)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "spec"
    r = client.post("/v1/studies", json={"spec": {**TINY, "kind": "ccd"}}, headers=h)
    assert (r.status_code, problem(r)) == (422, {"detail": "objectives: a ccd study needs at least 2 objectives; got 1"})
    r = client.get("/v1/studies?status=sleeping", headers=h)
    assert r.status_code == 422
    assert problem(r) == {"detail": "study status must be one of queued, running, awaiting_hf, done, failed, "
                                  "cancelled; got 'sleeping'"}
    assert row_counts(client.app.state.db.engine, "studies") == {"studies": 0}


# ------------------------------------------------------------------ team isolation
def _seed_study(client, team_id: int) -> tuple[int, int]:
    """A study of ``team_id`` with one iteration and one evaluation with a time series (no run)."""
    from dfsm_core.timeseries import TimeSeries
    from service.store.series import store_series
    from service.orchestration.study_specs import normalize_spec

    spec = normalize_spec(TINY)
    rel = store_series(client.app.state.artifacts, TimeSeries(np.arange(5.0), {"gen_speed": np.ones(5)}, "t"))
    with session_scope(client.app.state.db.sessions) as s:
        st = repo.create_study(s, team_id, "seeded", "controller", "multi", spec)
        repo.append_iteration(s, st.id, 0, center={"omega_pc": 0.18, "zeta_pc": 2.2}, radius=0.2, merit=1.0)
        ev, _ = repo.get_or_create_evaluation(s, team_id=team_id, content_key="k" * 64, fidelity="high",
                                              design_point={"omega_pc": 0.18}, load_case={"mean_wind": 14.0},
                                              backend="reference", backend_version="1", study_id=st.id)
        repo.put_evaluation_result(s, ev.id, "done", metrics={"del": 1.0}, artifacts={"timeseries": rel})
        st.optimizer_state = {"format": 1, "rows": [ev.id]}
        return st.id, ev.id


def test_other_teams_ids_are_404_everywhere(client, make_team):
    a, b = make_team("acme"), make_team("globex")
    sid, eid = _seed_study(client, a.id)
    study_urls = [("get", f"/v1/studies/{sid}"), ("post", f"/v1/studies/{sid}/cancel"),
                  ("post", f"/v1/studies/{sid}/resume"), ("get", f"/v1/studies/{sid}/iterations"),
                  ("get", f"/v1/studies/{sid}/iterations?after=0"), ("get", f"/v1/studies/{sid}/evaluations"),
                  ("get", f"/v1/studies/{sid}/optimum"), ("get", f"/v1/studies/{sid}/pareto")]
    eval_urls = [("get", f"/v1/evaluations/{eid}"), ("get", f"/v1/evaluations/{eid}/timeseries")]
    for method, url in study_urls:
        r = getattr(client, method)(url, headers=b.headers)
        assert (r.status_code, problem(r)) == (404, STUDY_NOT_FOUND), url
        missing = url.replace(f"/studies/{sid}", "/studies/999999")
        r = getattr(client, method)(missing, headers=a.headers)
        assert (r.status_code, problem(r)) == (404, STUDY_NOT_FOUND), missing
    for method, url in eval_urls:
        r = getattr(client, method)(url, headers=b.headers)
        assert (r.status_code, problem(r)) == (404, EVALUATION_NOT_FOUND), url
    assert client.get("/v1/studies", headers=b.headers).json() == {"data": [], "count": 0}
    assert client.get("/v1/evaluations", headers=b.headers).json() == {"data": [], "count": 0}
    # the owner sees everything; nothing of it changed by the other team's attempts
    assert client.get(f"/v1/studies/{sid}", headers=a.headers).json()["status"] == "queued"
    assert client.get(f"/v1/studies/{sid}/iterations", headers=a.headers).json()["count"] == 1
    ev = client.get(f"/v1/studies/{sid}/evaluations", headers=a.headers).json()
    assert [e["id"] for e in ev["data"]] == [eid]
    assert client.get(f"/v1/evaluations/{eid}/timeseries", headers=a.headers).json()["signals"] == {
        "gen_speed": [1.0] * 5}
    r = client.get(f"/v1/studies/{sid}/optimum", headers=a.headers)
    assert (r.status_code, problem(r)) == (404, {"detail": "Study is queued: the optimum is available once it is done"})
    for method, url in study_urls + eval_urls:
        assert getattr(client, method)(url).status_code == 401


# ------------------------------------------------------------------ cancel and resume
def test_cancel_then_resume_finishes_with_the_same_optimum(client, make_team, reference):
    team = make_team("acme")
    h = team.headers
    sid = client.post("/v1/studies", json={"spec": TINY}, headers=h).json()["id"]
    # cancel once the first HF request (x0 and its probes) is in: mid-study
    poll(client, h, sid, until=lambda s: s["status"] in TERMINAL or (s["progress"].get("n_hf") or 0) >= 3)
    r = client.post(f"/v1/studies/{sid}/cancel", headers=h)
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    executor = client.app.state.dispatcher
    assert executor.wait_idle(120), "the executor finishes the step it ran, then stops sending work"
    frozen = client.get(f"/v1/studies/{sid}", headers=h).json()
    assert frozen["status"] == "cancelled" and frozen["finished_at"] is not None
    n_it = client.get(f"/v1/studies/{sid}/iterations", headers=h).json()["count"]
    n_ev = client.get(f"/v1/studies/{sid}/evaluations", headers=h).json()["count"]
    assert n_it < len(reference.history)
    r = client.get(f"/v1/studies/{sid}/optimum", headers=h)
    assert (r.status_code, problem(r)) == (404, {"detail": "Study was cancelled before it finished: it has no optimum"})
    time.sleep(0.5)
    assert executor.idle
    assert client.get(f"/v1/studies/{sid}/iterations", headers=h).json()["count"] == n_it
    assert client.get(f"/v1/studies/{sid}/evaluations", headers=h).json()["count"] == n_ev
    # cancelling again changes nothing
    assert client.post(f"/v1/studies/{sid}/cancel", headers=h).json()["status"] == "cancelled"

    r = client.post(f"/v1/studies/{sid}/resume", headers=h)
    assert r.status_code == 200 and r.json()["status"] == "queued" and r.json()["finished_at"] is None
    done = poll(client, h, sid)
    assert done["status"] == "done", done
    assert_same_optimum(client.get(f"/v1/studies/{sid}/optimum", headers=h).json(), reference)
    its = client.get(f"/v1/studies/{sid}/iterations", headers=h).json()
    assert [i["index"] for i in its["data"]] == [0, 1], "no iteration lost or recorded twice"

    r = client.post(f"/v1/studies/{sid}/resume", headers=h)
    assert r.status_code == 409
    assert problem(r) == {"detail": f"study {sid} is done; only a cancelled or failed study can be resumed"}
    assert client.post(f"/v1/studies/{sid}/cancel", headers=h).json()["status"] == "done", "a finished study stays"


def test_a_failing_initial_point_fails_the_study_with_a_reason(client, make_team):
    """A failed HF evaluation is a row in state failed with a reason (metrics null), and a study
    that cannot evaluate its initial point fails with that reason: never an HTTP error."""
    team = make_team("acme")
    h = team.headers
    # the ROSCO tuning refuses omega_pc above 0.3 rad/s: every point of this study fails
    spec = {**copy.deepcopy(TINY), "fidelity": "high",
            "variables": [{"name": "omega_pc", "lower": 0.3, "upper": 0.5, "x0": 0.4}],
            "optimizer": {"single": {"max_evals": 3}}}
    sid = client.post("/v1/studies", json={"spec": spec}, headers=h).json()["id"]
    body = poll(client, h, sid)
    assert body["status"] == "failed", body
    prefix = ("high-fidelity evaluation failed at x0: load case w14_s14001: controller tuning failed: "
              "x_c[0] omega_pc = 0.4 [rad/s] is outside its bounds [0.1, 0.3]")
    assert body["error"].startswith(prefix), body["error"]
    (ev,) = client.get(f"/v1/studies/{sid}/evaluations", headers=h).json()["data"]
    assert ev["state"] == "failed" and ev["metrics"] is None and ev["has_timeseries"] is False
    assert ev["reason"].startswith("controller tuning failed: x_c[0] omega_pc = 0.4 [rad/s]")
    r = client.get(f"/v1/studies/{sid}/optimum", headers=h)
    assert (r.status_code, problem(r)) == (404, {"detail": f"Study failed: it has no optimum ({body['error']})"})
    assert problem(client.get(f"/v1/evaluations/{ev['id']}/timeseries", headers=h)) == {
        "detail": "Time series not found"}


def test_training_design_rows_are_the_design_points_and_the_optimum_is_the_library_one(client, make_team):
    """dfsm.build.design_points 2: HF rows at x0 and two space-filling points train the DFSM
    (one labelled group each in the fit), then the optimizer; same optimum as the library."""
    import warnings

    from dfsm_core.optimize import OptimizeWarning
    from dfsm_core.studies import StudySpec, run_study, training_design

    spec = copy.deepcopy(TINY)
    spec["dfsm"]["build"]["design_points"] = 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OptimizeWarning)
        ref = run_study(StudySpec.from_dict(copy.deepcopy(spec)))
    parsed = StudySpec.from_dict(copy.deepcopy(spec))
    design = training_design(parsed, parsed.dfsm.build)
    assert len(design) == 3 and design[0] == {"omega_pc": 0.18, "zeta_pc": 2.2}
    h = make_team("design").headers
    r = client.post("/v1/studies", json={"spec": spec}, headers=h)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    body = poll(client, h, sid)
    assert body["status"] == "done", body
    opt = client.get(f"/v1/studies/{sid}/optimum", headers=h).json()
    # the same optimum; the service fits on the stored series (round-trip of the artifacts),
    # which moves the last bits (measured: 1.8e-8 relative on zeta_pc)
    for k, v in ref.x.items():
        assert opt["x"][k] == pytest.approx(v, rel=1e-6), f"optimum {k}"
    assert opt["objective"] == pytest.approx(ref.objective, rel=1e-6) and opt["n_hf"] == ref.n_hf
    evs = client.get(f"/v1/studies/{sid}/evaluations", headers=h).json()["data"]
    points = [e["design_point"] for e in evs]
    for p in design:  # every training point has its row (the first ones, in order)
        assert any(all(abs(q[k] - v) < 1e-12 for k, v in p.items()) for q in points), p
    assert len(evs) >= 3
    model = client.get(f"/v1/models/{body['model_id']}", headers=h).json()
    assert set(model["fit_report"]["controllers"]) == {"x_init", "design_1", "design_2"}


def test_awaiting_hf_is_shown_only_while_hf_requests_wait(client, make_team):
    """A study whose HF rows the service computes itself (reference backend, in-process or on
    the hifi workers) is ``running`` to its users, although the control loop stores
    ``awaiting_hf``; only a study waiting for uploads (HF requests) shows ``awaiting_hf``."""
    from service.store import repository as repo
    from service.store.session import session_scope

    team = make_team("acme")
    with session_scope(client.app.state.db.sessions) as s:
        st = repo.create_study(s, team.id, "s", "controller", "multi", {"name": "s"})
        repo.set_study_status(s, st.id, "awaiting_hf")
        st.progress = {"phase": "hf", "hf_rows": [1, 2], "waiting_on": {"running": 2}}
        sid = st.id
    body = client.get(f"/v1/studies/{sid}", headers=team.headers).json()
    assert body["status"] == "running" and body["progress"]["phase"] == "hf"
    with session_scope(client.app.state.db.sessions) as s:
        repo.get_study(s, sid).progress = {"phase": "hf", "hf_rows": [1, 2], "hf_requests": [7]}
    assert client.get(f"/v1/studies/{sid}", headers=team.headers).json()["status"] == "awaiting_hf"
