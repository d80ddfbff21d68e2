"""The dashboard in a real browser: headless Debian Chromium driven by selenium (no display).

A real ``dfsm serve`` app (uvicorn on a local port, embedded SQLite, in-process executor) runs
a small multi-fidelity study submitted as YAML. The browser logs in with the team's API key,
opens the studies list, the finished study (convergence plots with as many points as the API's
iterations hold, the optimum equal to ``GET /v1/studies/{id}/optimum``), one evaluation's HF
and DFSM time series and PSDs, and the models page with the study's fit report; it loads
nothing from another origin. One screenshot per page goes to the test's ``tmp_path``
(and to ``$DFSM_SCREENSHOT_DIR`` when set).

Needs the Debian packages ``chromium`` and ``chromium-driver`` (``.ci/run`` installs them) and
the ``selenium`` package; without them the test fails saying how to install them.
"""
from __future__ import annotations

import os
import shutil
import socket
import threading
import time
from pathlib import Path

import httpx
import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
STUDY = """\
name: browser_tiny
kind: controller
fidelity: multi
variables:
  - {name: omega_pc, lower: 0.1, upper: 0.3, x0: 0.18}
  - {name: zeta_pc, lower: 0.6, upper: 3.0, x0: 2.2}
objectives: [del_t]
constraints:
  - {name: overspeed_ratio, upper: 1.25}
load_cases: {mean_winds: [14], seeds: 1, duration: 120, transient: 30}
dfsm:
  build: {fit: {transient: 30, min_duration: 30}}
optimizer:
  trust_region: {max_iter: 2, lf_maxiter: 4, lf_fd_scheme: forward}
"""


def _need_browser():
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not Path(p).exists()]
    if missing:
        pytest.fail(f"{', '.join(missing)} not found: install the Debian packages with "
                    f"`apt-get install -y chromium chromium-driver` (.ci/run does)", pytrace=False)
    try:
        import selenium  # noqa: F401
    except ImportError:
        pytest.fail("selenium is not installed: pip install selenium (the project's dev extra)", pytrace=False)


@pytest.fixture
def service(tmp_path, monkeypatch):
    """A migrated SQLite database with team ``acme``, and the API on a free port; (url, key)."""
    import uvicorn

    from service.app import create_app
    from service.store.settings import Settings
    from service.store import repository as repo
    from service.store.schema import upgrade
    from service.store.session import session_scope

    for var in ("REDIS_URL", "DFSM_REDIS_URL", "DATABASE_URL", "DFSM_DATABASE_URL"):
        monkeypatch.delenv(var, raising=False)
    url = f"sqlite:///{tmp_path / 'dfsm.db'}"
    upgrade(url)
    monkeypatch.setenv("DFSM_BROWSER_TEST_DB", url)
    settings = Settings(database_url=url, artifact_dir=tmp_path / "artifacts", api_key_pepper="p" * 40)
    app = create_app(settings)
    with session_scope(app.state.db.sessions) as s:
        team = repo.create_team(s, "acme")
        _, key = repo.create_api_key(s, team.id, settings.pepper())
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    deadline = time.time() + 30
    while not srv.started:
        assert time.time() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}", key
    srv.should_exit = True
    th.join(timeout=30)


@pytest.fixture
def browser(tmp_path):
    _need_browser()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
              "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-dev-shm-usage",
              "--window-size=1400,1000", f"--user-data-dir={tmp_path / 'chrome-profile'}"):
        opts.add_argument(a)
    drv = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    drv.set_page_load_timeout(60)
    yield drv
    drv.quit()


@pytest.fixture
def seeded_ccd(service):
    """A done ccd study of team acme with 3 front and 2 dominated points: (id, 3, 2)."""
    from service.store import repository as repo
    from service.store.session import make_engine, make_session_factory, session_scope

    base, key = service
    h = {"Authorization": f"Bearer {key}"}
    team_id = httpx.get(base + "/v1/teams/me", headers=h).json()["id"]
    url = os.environ["DFSM_BROWSER_TEST_DB"]
    engine = make_engine(url)
    try:
        with session_scope(make_session_factory(engine)) as s:
            spec = {"name": "ccd_seeded", "kind": "ccd", "fidelity": "multi",
                    "variables": [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18}],
                    "objectives": [{"name": "del_t", "sense": "min"}, {"name": "gen_speed_std", "sense": "min"}],
                    "constraints": [], "optimizer": {}}
            st = repo.create_study(s, team_id, "ccd_seeded", "ccd", "multi", spec)
            pts = [{"label": f"s={d} w={w}", "x": {"omega_pc": 0.1 + 0.05 * w, "column_spacing": d},
                    "objectives": {"del_t": 1e8 - 1e7 * w, "gen_speed_std": 0.03 + 0.01 * w},
                    "design": d, "on_front": on}
                   for d, w, on in ((51.75, 0, True), (51.75, 1, True), (58.0, 2, True), (45.0, 0, False),
                                    (45.0, 1, False))]
            for p in pts[3:]:
                p["objectives"] = {"del_t": 1.2e8, "gen_speed_std": 0.06}
            repo.replace_pareto_points(s, st.id, [{k: p[k] for k in ("label", "x", "objectives")} for p in pts if p["on_front"]])
            st.progress = {"phase": "done", "message": "seeded", "ccd": {"points": pts, "plant_variable": "column_spacing"}}
            repo.set_study_status(s, st.id, "done")
            sid = st.id
    finally:
        engine.dispose()
    return sid, 3, 2


def _shot(drv, tmp_path, name: str) -> Path:
    """A full-page screenshot (the window is resized to the page's height first)."""
    h = drv.execute_script("return Math.max(document.body.scrollHeight, 1000)")
    drv.set_window_size(1400, min(int(h) + 40, 6000))
    out = tmp_path / "screenshots" / f"{name}.png"
    out.parent.mkdir(exist_ok=True)
    assert drv.save_screenshot(str(out)), name
    extra = os.environ.get("DFSM_SCREENSHOT_DIR")
    if extra:
        Path(extra).mkdir(parents=True, exist_ok=True)
        shutil.copy(out, Path(extra) / out.name)
    drv.set_window_size(1400, 1000)
    return out


def _wait(drv, script: str, timeout: float = 60.0):
    deadline = time.time() + timeout
    while True:
        v = drv.execute_script(script)
        if v:
            return v
        if time.time() > deadline:
            err = drv.execute_script("var e = document.getElementById('page-error'); return e && e.textContent")
            raise AssertionError(f"timed out waiting for: {script} (page error: {err})")
        time.sleep(0.2)


def _points(drv, plot_id: str) -> list[int]:
    """Per trace of a rendered plotly figure: the number of points plotly drew (SVG markers)."""
    return drv.execute_script(
        "var d = document.getElementById(arguments[0]);"
        "return Array.from(d.querySelectorAll('.scatterlayer .trace')).map(t => t.querySelectorAll('.point').length);",
        plot_id)


def test_dashboard_in_headless_chromium(service, browser, seeded_ccd, tmp_path):
    base, key = service
    h = {"Authorization": f"Bearer {key}"}
    r = httpx.post(base + "/v1/studies", content=STUDY.encode(), headers={**h, "Content-Type": "application/yaml"})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    deadline = time.time() + 600
    while (st := httpx.get(f"{base}/v1/studies/{sid}", headers=h).json())["status"] not in ("done", "failed"):
        assert time.time() < deadline, st
        time.sleep(1)
    assert st["status"] == "done", st
    opt = httpx.get(f"{base}/v1/studies/{sid}/optimum", headers=h).json()
    its = httpx.get(f"{base}/v1/studies/{sid}/iterations?after=0", headers=h).json()["data"]
    evs = [e for e in httpx.get(f"{base}/v1/studies/{sid}/evaluations", headers=h).json()["data"]
           if e["fidelity"] == "high"]
    assert its and evs

    drv = browser
    # login
    drv.get(base + "/ui/")
    _wait(drv, "return document.getElementById('api-key')")
    assert "/ui/login" in drv.current_url
    _shot(drv, tmp_path, "01_login")
    drv.find_element("id", "api-key").send_keys(key)
    drv.find_element("id", "login-submit").click()
    # studies list
    _wait(drv, "return document.querySelectorAll('#studies tbody tr').length > 0")
    row = drv.find_element("css selector", f"#studies tbody tr[data-id='{sid}']")
    assert "done" in row.text and "browser_tiny" in row.text
    _shot(drv, tmp_path, "02_studies")

    # the study page
    drv.get(f"{base}/ui/studies/{sid}")
    _wait(drv, "var o = document.getElementById('optimum-objective'); return o && "
               "document.getElementById('plot-objective').dataset.rendered === '1' && "
               "document.getElementById('plot-variables').dataset.rendered === '1'")
    shown = float(drv.find_element("id", "optimum-objective").get_attribute("data-value"))
    assert shown == opt["objective"], "the optimum shown is the API's"
    for name, v in opt["x"].items():
        cell = drv.find_element("css selector", f"#optimum-table td[data-var='{name}']")
        assert float(cell.text.split()[0]) == pytest.approx(v, rel=1e-5), name  # shown to 6 digits
    assert float(drv.find_element("id", "baseline-objective").get_attribute("data-value")) == opt["baseline"]["objective"]
    assert drv.find_element("id", "optimum-title").text.startswith("Optimum")
    # convergence history: one point per iteration and value the API holds
    expected = {}
    for it in its:
        for role, fids in it["payload"].get("values", {}).items():
            for fid in fids:
                expected[(role, fid)] = expected.get((role, fid), 0) + 1
    drawn = _points(drv, "plot-objective")
    assert sorted(drawn) == sorted(expected.values()), (drawn, expected)
    assert sum(drawn) == int(drv.execute_script("return document.getElementById('plot-objective').dataset.points"))
    radius = _points(drv, "plot-radius")
    assert radius[0] == sum(1 for it in its if it["radius"] is not None)
    variables = _points(drv, "plot-variables")
    assert variables[0] == variables[2] == len(its), variables  # the centre of each variable per iteration
    n_points = len({tuple(sorted(e["design_point"].items())) for e in evs})
    if n_points >= 2:
        assert sum(_points(drv, "plot-doe")) == n_points
    _shot(drv, tmp_path, "03_study")

    # one evaluation: HF and DFSM side by side, time series and PSD
    drv.find_element("css selector", f"#evals tr[data-eval='{evs[0]['id']}']").click()
    _wait(drv, "var p = document.getElementById('psd-gen_speed'); return p && p.dataset.rendered === '1'", 120)
    traces = drv.execute_script("return document.getElementById('ts-gen_speed').data.map(t => [t.name, t.x.length])")
    hf = httpx.get(f"{base}/v1/evaluations/{evs[0]['id']}/timeseries?signals=gen_speed&every=2", headers=h).json()
    assert traces[0] == ["HF", hf["n_samples"]] and traces[1][0] == "DFSM" and traces[1][1] > 0, traces
    psd = drv.execute_script("return document.getElementById('psd-gen_speed').data.map(t => t.name)")
    assert psd == ["HF", "DFSM"]
    drv.execute_script("document.getElementById('series-panel').scrollIntoView()")
    _shot(drv, tmp_path, "04_evaluation")

    # models: the study's own fit, with its report
    drv.get(base + "/ui/models")
    _wait(drv, "return document.querySelectorAll('#models tbody tr').length > 0")
    _shot(drv, tmp_path, "05_models")
    mid = st["model_id"]
    report = httpx.get(f"{base}/v1/models/{mid}", headers=h).json()["fit_report"]
    drv.get(f"{base}/ui/models/{mid}")
    _wait(drv, "var p = document.getElementById('plot-eigs'); return p && p.dataset.rendered === '1'")
    assert len(drv.find_elements("css selector", "#bins tbody tr")) == len(report["bins"])
    stability = drv.find_element("id", "model-stability").text
    assert stability.endswith("stable") and "NOT stable" not in stability
    _shot(drv, tmp_path, "06_model")

    # a ccd study's Pareto front (a finished one, written as the control loop writes it)
    cid, front, dominated = seeded_ccd
    drv.get(f"{base}/ui/studies/{cid}")
    _wait(drv, "var p = document.getElementById('plot-pareto'); return p && p.dataset.rendered === '1'")
    assert sorted(_points(drv, "plot-pareto")) == sorted([dominated, front])
    assert len(drv.find_elements("css selector", "#pareto-table tbody tr")) == front
    assert drv.find_element("id", "history-card").get_attribute("hidden") is not None
    _shot(drv, tmp_path, "08_pareto")

    # the API docs render from local assets too
    drv.get(base + "/docs")
    _wait(drv, "return document.querySelectorAll('.opblock').length > 10")
    _shot(drv, tmp_path, "07_docs")
    # nothing was loaded from another origin on any page
    for page in ("/ui/", f"/ui/studies/{sid}", "/docs"):
        drv.get(base + page)
        time.sleep(1)
        names = drv.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
        assert names and all(n.startswith(base) for n in names), names
    shots = sorted(p.name for p in (tmp_path / "screenshots").glob("*.png"))
    assert len(shots) == 8, shots
