"""Access control on the real app under uvicorn: nobody who does not belong gets in.

Every HTTP route and every WebSocket of every router (whoever wrote it) is enumerated from the
app itself, so a router added later is covered by these tests too.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Iterator

import httpx
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from server.auth import COOKIE, MAX_FAILURES_PER_MIN
from tests.conftest import signed_in_server


@pytest.fixture
def auth_server(server_settings: Any) -> Iterator[Any]:
    """The real app with login required, and its one-time operator token captured."""
    with signed_in_server(server_settings) as srv:
        yield srv


def _bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _concrete(path: str) -> str:
    """A route template with every parameter filled in (``{name:path}`` too)."""
    return re.sub(r"\{[^}]+\}", "x1", path)


def _walk(routes: list[Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(full path, route) of every route, through included routers."""
    for r in routes:
        inner = getattr(r, "original_router", None)
        if inner is not None:
            yield from _walk(inner.routes, prefix + r.include_context.prefix)
        elif hasattr(r, "path"):
            yield prefix + r.path, r


def _http_routes(app: Any) -> list[tuple[str, str]]:
    out = []
    for path, r in _walk(app.routes):
        if path.startswith("/api") and getattr(r, "methods", None):
            out += [(m, _concrete(path)) for m in sorted(r.methods)]
    return out


def _ws_routes(app: Any) -> list[str]:
    return [_concrete(path) for path, r in _walk(app.routes) if type(r).__name__.endswith("WebSocketRoute")]


def _ws_status(url: str, headers: dict[str, str] | None = None) -> int:
    """101 if the handshake succeeds, else the HTTP status the server answered."""
    try:
        with connect(url, additional_headers=headers or {}, open_timeout=5):
            return 101
    except InvalidStatus as exc:
        return exc.response.status_code


def test_every_api_route_needs_a_login_and_static_files_do_not(auth_server: Any) -> None:
    routes = _http_routes(auth_server.app)
    assert len(routes) > 20 and any(p.startswith("/api/sessions") for _, p in routes)
    public = {"/api/health", "/api/auth/login", "/api/auth/me"}
    with httpx.Client(base_url=auth_server.url, timeout=10) as c:
        for method, path in routes:
            if path in public:
                continue
            r = c.request(method, path, json={})
            assert r.status_code == 401, (method, path, r.status_code)
            assert r.headers["www-authenticate"].startswith("Bearer")
        for path in ("/openapi.json", "/docs"):
            assert c.get(path).status_code == 401
        assert c.get("/api/health").status_code == 200
        assert c.get("/api/auth/me").json() == {"auth": True, "role": None, "name": None}
        assert c.get("/").status_code == 200 and c.get("/js/pages/login.js").status_code == 200
        assert c.get("/api/robots", headers=_bearer("stl_nope_nope")).status_code == 401


def test_every_websocket_needs_a_session_and_the_same_origin(auth_server: Any) -> None:
    base = auth_server.url.replace("http://", "ws://")
    paths = _ws_routes(auth_server.app)
    assert "/ws/control/x1" in paths and "/ws/live/x1" in paths
    with httpx.Client(base_url=auth_server.url) as c:
        c.get(auth_server.link.replace(auth_server.url, ""))
        cookie = f"{COOKIE}={c.cookies[COOKIE]}"
    host = auth_server.url.split("//")[1]
    for path in paths:
        assert _ws_status(base + path) == 403, path
        assert _ws_status(base + path, {"Cookie": f"{COOKIE}=forged"}) == 403, path
        assert _ws_status(base + path, {"Cookie": cookie, "Origin": "http://evil.example"}) == 403, path
    for path in ("/ws/control/sim1", "/ws/live/sim1"):
        assert _ws_status(base + path, {"Cookie": cookie, "Origin": f"http://{host}"}) == 101, path
        assert _ws_status(base + path, _bearer(auth_server.token)) == 101, path


def test_one_time_link_sets_a_strict_httponly_cookie_and_cannot_be_reused(auth_server: Any) -> None:
    with httpx.Client(base_url=auth_server.url) as c:
        r = c.get(auth_server.link.replace(auth_server.url, ""), follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/#/drive"
        cookie = r.headers["set-cookie"]
        assert "HttpOnly" in cookie and "samesite=strict" in cookie.lower()
        assert c.get("/api/robots").status_code == 200
        assert c.get("/api/auth/me").json()["role"] == "operator"
        c.post("/api/auth/logout")
        assert c.get("/api/robots").status_code == 401
    again = httpx.get(auth_server.link, follow_redirects=False)
    assert again.status_code == 303 and "error=link" in again.headers["location"] and "set-cookie" not in again.headers


def test_tokens_are_stored_hashed_and_owner_only(auth_server: Any) -> None:
    path = Path(auth_server.settings.data_dir) / "auth.json"
    assert os.stat(path).st_mode & 0o777 == 0o600
    text = path.read_text()
    secret = auth_server.token.split("_", 2)[2]
    assert secret not in text and auth_server.token not in text
    entry = json.loads(text)["tokens"][0]
    assert entry["role"] == "operator" and len(entry["hash"]) == 64 and secret not in entry["hash"]
    r = httpx.get(f"{auth_server.url}/api/robots", headers=_bearer(auth_server.token))
    assert r.status_code == 200
    # A restart with the same data dir keeps the token and makes no new one.
    from server.auth import AuthStore

    again = AuthStore.open(Path(auth_server.settings.data_dir))
    assert again.first_token is None and again.verify_token(auth_server.token) is not None


def test_viewers_read_and_e_stop_but_cannot_drive_record_delete_or_train(auth_server: Any) -> None:
    op = _bearer(auth_server.token)
    made = httpx.post(f"{auth_server.url}/api/auth/tokens", json={"role": "viewer", "name": "guest"}, headers=op)
    assert made.status_code == 201
    viewer = _bearer(made.json()["token"])
    with httpx.Client(base_url=auth_server.url, headers=viewer, timeout=10) as c:
        assert c.get("/api/robots").status_code == 200
        assert c.get("/api/sessions").status_code == 200
        assert c.post("/api/control/sim1/estop").status_code == 200
        for method, path in [("POST", "/api/recording/sim1/start"), ("POST", "/api/recording/sim1/stop"),
                             ("DELETE", "/api/sessions/x1"), ("POST", "/api/runs"), ("POST", "/api/datasets"),
                             ("POST", "/api/deploy/robots/sim1/push"), ("POST", "/api/auth/tokens"),
                             ("POST", "/api/sessions/import")]:
            r = c.request(method, path, json={})
            assert r.status_code == 403, (method, path, r.status_code)
        assert c.get("/api/auth/tokens").status_code == 403
    # On the control socket a viewer watches: no lease, no intents, no takeover; e-stop works.
    base = auth_server.url.replace("http://", "ws://")
    with connect(f"{base}/ws/control/sim1?name=guest", additional_headers=viewer) as ws:
        msgs = [json.loads(ws.recv(timeout=5)) for _ in range(2)]
        assert {"type": "role", "role": "viewer"}.items() <= next(m for m in msgs if m["type"] == "role").items()
        for msg in ({"type": "takeover"}, {"type": "intent", "intent": "go", "cid": 7}):
            ws.send(json.dumps(msg))
            reply = _next(ws, "error")
            assert "viewer" in reply["message"]
        ws.send(json.dumps({"type": "estop"}))
        assert _next(ws, "control")["stop_reason"] == "estop"
    assert auth_server.services.control.channel("sim1").holder is None


def _next(ws: Any, kind: str) -> dict[str, Any]:
    while True:
        m = json.loads(ws.recv(timeout=5))
        if m["type"] == kind:
            return m


def test_cross_site_posts_with_the_cookie_are_refused(auth_server: Any) -> None:
    with httpx.Client(base_url=auth_server.url) as c:
        c.get(auth_server.link.replace(auth_server.url, ""))
        r = c.post("/api/control/sim1/estop", headers={"Origin": "http://evil.example"})
        assert r.status_code == 403
        assert c.post("/api/control/sim1/estop", headers={"Origin": auth_server.url}).status_code == 200


def test_guessing_tokens_is_rate_limited(auth_server: Any) -> None:
    with httpx.Client(base_url=auth_server.url) as c:
        codes = [c.post("/api/auth/login", json={"token": f"guess{i}"}).status_code
                 for i in range(MAX_FAILURES_PER_MIN + 1)]
        assert codes[:MAX_FAILURES_PER_MIN] == [401] * MAX_FAILURES_PER_MIN and codes[-1] == 429
        # The right token is never locked out by someone's guessing from the same address...
        assert c.post("/api/auth/login", json={"token": auth_server.token}).status_code == 200
        assert c.post("/api/auth/login", json={"token": "guess-again"}).status_code == 429
        # Guessing Bearer tokens on the API is limited the same way...
        assert c.get("/api/robots", headers=_bearer("stl_guess_x")).status_code == 429
        # ...but whoever holds a valid token is not locked out by someone else's guessing.
        assert c.get("/api/robots", headers=_bearer(auth_server.token)).status_code == 200


def test_login_page_in_chromium(auth_server: Any, chromium: Any, start_agent: Any) -> None:
    start_agent("sim1")
    page = chromium.new_page()
    try:
        page.goto(f"{auth_server.url}/#/drive")
        page.wait_for_selector("#login-form", timeout=10000)
        page.fill("#login-token", "wrong")
        page.click("#login-submit")
        page.wait_for_selector("#login-msg.error", timeout=5000)
        page.fill("#login-token", auth_server.token)
        page.click("#login-submit")
        page.wait_for_selector('#who[data-role="operator"]', timeout=10000)
        assert page.evaluate("location.hash").startswith("#/drive")
        # The Drive page's control socket is let in by the session cookie (same origin).
        page.wait_for_selector('#role[data-state="operator"]', timeout=10000)
        assert page.evaluate("document.cookie") == ""  # HttpOnly: scripts never see the session
    finally:
        page.close()
