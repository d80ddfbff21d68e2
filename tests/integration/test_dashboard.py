"""The dashboard's login session, pages and local assets through the API (TestClient), on
SQLite and PostgreSQL. The real-browser test is ``tests/e2e/test_dashboard_browser.py``."""
from __future__ import annotations

import re

from service.ui.session import COOKIE


def _login(client, key, nxt="/ui/"):
    return client.post("/ui/login", data={"key": key, "next": nxt}, follow_redirects=False)


def test_login_sets_a_signed_httponly_samesite_cookie(client, make_team):
    team = make_team("acme")
    assert client.get("/ui/", follow_redirects=False).headers["location"] == "/ui/login?next=/ui/"
    bad = _login(client, "dfsm_" + "x" * 43)
    assert bad.status_code == 303 and "error=Invalid" in bad.headers["location"] and COOKIE not in bad.cookies
    assert "Invalid or revoked API key" in client.get(bad.headers["location"]).text
    r = _login(client, team.key, "/ui/studies/7")
    assert r.status_code == 303 and r.headers["location"] == "/ui/studies/7"
    cookie = r.headers["set-cookie"]
    assert cookie.startswith(f"{COOKIE}=") and "HttpOnly" in cookie and "SameSite=strict" in cookie
    assert team.key not in cookie, "the key never goes into the cookie"
    page = client.get("/ui/")
    assert page.status_code == 200 and 'data-page="studies"' in page.text and "team acme" in page.text
    assert "default-src 'self'" in page.headers["content-security-policy"]
    # the cookie reads the API's JSON (GET) ...
    assert client.get("/v1/studies").json() == {"data": [], "count": 0}
    # ... but never acts: a state-changing request still needs the Bearer header
    assert client.post("/v1/teams/me/keys", json={"label": "x"}).status_code == 401
    # a tampered cookie is no session
    client.cookies.set(COOKIE, client.cookies.get(COOKIE)[:-2] + "xx")
    assert client.get("/v1/studies").status_code == 401
    assert client.get("/ui/", follow_redirects=False).status_code == 303


def test_revoking_the_key_ends_its_sessions(client, make_team):
    team = make_team("acme")
    extra = client.post("/v1/teams/me/keys", headers=team.headers, json={"label": "ui"}).json()
    _login(client, extra["key"])
    assert client.get("/v1/teams/me").json()["name"] == "acme"
    client.delete(f"/v1/teams/me/keys/{extra['id']}", headers=team.headers)
    assert client.get("/v1/teams/me").status_code == 401
    assert client.get("/ui/models", follow_redirects=False).status_code == 303
    client.post("/ui/logout")


def test_logout_clears_the_cookie(client, make_team):
    team = make_team("acme")
    _login(client, team.key)
    r = client.post("/ui/logout", follow_redirects=False)
    assert r.status_code == 303 and f'{COOKIE}=""' in r.headers["set-cookie"]
    assert client.get("/v1/studies").status_code == 401


def test_docs_and_assets_are_served_locally(client):
    for page in ("/docs", "/redoc"):
        html = client.get(page).text
        urls = re.findall(r'(?:src|href)="([^"]+)"', html)
        assert urls and all(u.startswith("/") for u in urls), (page, urls)
        assert "validator.swagger.io" not in html and "cdn" not in html.lower()
        for u in urls:
            assert client.get(u).status_code == 200, u
    js = client.get("/ui/static/vendor/plotly.min.js")
    assert js.status_code == 200 and "plotly.js v" in js.text[:200]
    assert client.get("/ui/static/dashboard.js").status_code == 200
    assert client.get("/", follow_redirects=False).headers["location"] == "/ui/"
    assert "/ui/login" not in client.get("/openapi.json").text, "the dashboard is not part of the API schema"
