"""The server under attack and misuse, on the real app under uvicorn on loopback.

Each test is one way the server was made to fail before: connections held open, token
guessing on a public route, revoked tokens still driving, sockets piling up, DNS rebinding,
other sites' cookies, inputs that got a 500, unknown fields dropped, a readable data folder,
forged client addresses.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import socket
import stat
from pathlib import Path
from typing import Any, Iterator

import httpx
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from server.auth import MAX_FAILURES_PER_MIN, REVOKED_CLOSE, AuthStore, WeakTokenError

from tests.conftest import signed_in_server


@pytest.fixture
def auth_server(server_settings: Any) -> Iterator[Any]:
    """Login on, small limits (so the tests reach them quickly), the operator token captured."""
    server_settings.header_timeout_s = 0.5
    server_settings.max_connections = 24
    server_settings.max_sockets_per_user = 3
    with signed_in_server(server_settings) as srv:
        yield srv


def _bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _ws_url(srv: Any, path: str) -> str:
    return srv.url.replace("http://", "ws://") + path


def _close_code(ws: Any) -> tuple[int | None, str]:
    """Read until the server closes ``ws``: its close code and reason."""
    with pytest.raises(ConnectionClosed) as info:
        for _ in range(1000):
            ws.recv(timeout=5)
    rcvd = info.value.rcvd
    return (rcvd.code, rcvd.reason) if rcvd is not None else (None, "")


def _viewer(srv: Any, name: str = "guest", **extra: Any) -> dict[str, Any]:
    r = httpx.post(f"{srv.url}/api/auth/tokens", json={"role": "viewer", "name": name, **extra},
                   headers=_bearer(srv.token), timeout=10)
    assert r.status_code == 201, r.text
    return r.json()


# -- 1. connections ---------------------------------------------------------------------------

def _half_sent(srv: Any) -> socket.socket:
    s = socket.create_connection((srv.settings.host, srv.settings.port), timeout=10)
    s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")  # and never the blank line
    return s


def test_half_sent_requests_are_closed_and_excess_connections_refused(auth_server: Any) -> None:
    s = _half_sent(auth_server)
    assert s.recv(100) == b""  # the server closed it (recv waits at most its 10 s timeout)
    s.close()
    # The operator's socket, opened first, keeps working while connections pile up.
    with connect(_ws_url(auth_server, "/ws/control/sim1?name=op"), additional_headers=_bearer(auth_server.token)) as op:
        op.recv(timeout=5)
        held = [_half_sent(auth_server) for _ in range(auth_server.settings.max_connections + 5)]
        try:
            answers = [h.recv(200) for h in held]
            refused = [a for a in answers if a.startswith(b"HTTP/1.1 503")]
            assert refused, answers[:3]  # past the cap: a clear 503 at once, and closed
            op.send(json.dumps({"type": "ping", "t": 1}))
            while json.loads(op.recv(timeout=5)).get("type") != "pong":
                pass
        finally:
            for h in held:
                h.close()
    assert httpx.get(f"{auth_server.url}/api/health", timeout=10).status_code == 200


def test_accept_errors_are_logged_once_with_a_count(caplog: pytest.LogCaptureFixture) -> None:
    from server.connections import quiet_accept_errors

    loop = asyncio.new_event_loop()
    try:
        quiet_accept_errors(loop)
        with caplog.at_level(logging.ERROR):
            for _ in range(500):
                loop.call_exception_handler({"message": "socket.accept() out of system resource",
                                             "exception": OSError(24, "Too many open files")})
        lines = [r for r in caplog.records if "accept" in r.getMessage()]
        assert len(lines) == 1 and not lines[0].exc_info, [r.getMessage() for r in lines]
    finally:
        loop.close()


def test_sockets_are_not_deflated_on_the_event_loop(auth_server: Any) -> None:
    """Browsers offer permessage-deflate; accepting it made the loop deflate every live JPEG
    (which does not shrink), for every viewer, and the operator's commands waited behind it."""
    for path in ("/ws/live/sim1", "/ws/control/sim1?name=op"):
        with connect(_ws_url(auth_server, path), additional_headers=_bearer(auth_server.token)) as ws:
            assert "permessage-deflate" in (ws.request.headers.get("Sec-WebSocket-Extensions") or "")  # offered
            assert ws.response.headers.get("Sec-WebSocket-Extensions") is None, path  # declined


def test_connections_are_accepted_in_small_batches_from_a_deep_kernel_queue(auth_server: Any) -> None:
    """asyncio accepts up to ``backlog`` connections per loop iteration: 1,100 half-sent
    requests arriving at once made iterations of 2,000 callbacks. The batch is small, and the
    kernel's queue, which asyncio sets to the same number, is widened again after start-up."""
    import subprocess

    from server.connections import ACCEPT_BATCH, LISTEN_BACKLOG

    assert auth_server.server.config.backlog == ACCEPT_BATCH < 64
    out = subprocess.run(["ss", "-ltnH", f"sport = :{auth_server.settings.port}"], capture_output=True, text=True,
                         check=True).stdout.split()
    somaxconn = int(Path("/proc/sys/net/core/somaxconn").read_text())
    assert int(out[2]) == min(LISTEN_BACKLOG, somaxconn), out  # Send-Q of a listening socket: its backlog
    burst = ACCEPT_BATCH + 4
    assert burst < auth_server.settings.max_connections
    with contextlib.ExitStack() as stack:  # a burst bigger than the batch is served, none refused
        socks = [stack.enter_context(socket.create_connection((auth_server.settings.host, auth_server.settings.port)))
                 for _ in range(burst)]
        for s in socks:
            s.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        assert [s.makefile("rb").read(12) for s in socks] == [b"HTTP/1.1 200"] * burst


def test_the_start_up_heap_is_frozen_out_of_the_cycle_collector(server_settings: Any) -> None:
    """A full collection walked every object FastAPI, pydantic, NumPy and Zenoh had made (70 ms
    of CPU on the loop); objects made at start-up are frozen, and handed back at shutdown."""
    import gc

    from server.cli.serve import BackgroundServer

    with BackgroundServer(server_settings):
        assert gc.get_freeze_count() > 10_000
    assert gc.get_freeze_count() == 0


# -- 2, 3, 6. tokens -------------------------------------------------------------------------

def test_guessing_on_auth_me_is_counted_and_rate_limited(auth_server: Any) -> None:
    with httpx.Client(base_url=auth_server.url, timeout=10) as c:
        codes = [c.get("/api/auth/me", headers=_bearer(f"stl_{i:08x}_guess")).status_code
                 for i in range(MAX_FAILURES_PER_MIN + 1)]
        assert codes[:MAX_FAILURES_PER_MIN] == [200] * MAX_FAILURES_PER_MIN and codes[-1] == 429, codes
        # The holder of a valid token is not locked out, on /me nor at login.
        assert c.get("/api/auth/me", headers=_bearer(auth_server.token)).json()["role"] == "operator"
        assert c.post("/api/auth/login", json={"token": auth_server.token}).status_code == 200


def test_a_weak_steerlab_token_is_refused(tmp_path: Path) -> None:
    for weak in ("password", "correct-horse-battery", "a" * 64, "Summer2024!"):
        with pytest.raises(WeakTokenError):
            AuthStore.open(tmp_path, weak)
    strong = "Zq3" + "x9KpL2mN8vR4tY7wB1cD5fG6hJ0sA"  # 32 mixed characters: ~190 bits of room
    assert AuthStore.open(tmp_path, strong).verify_token(strong) is not None


def test_tokens_are_hmac_digests_and_old_scrypt_entries_are_migrated(tmp_path: Path) -> None:
    import hashlib
    import secrets

    from server.auth import SCRYPT

    store = AuthStore.open(tmp_path)
    entry = json.loads((tmp_path / "auth.json").read_text())["tokens"][0]
    assert entry["alg"] == "hmac-sha256" and len(entry["hash"]) == 64
    # An entry as an older version wrote it (scrypt, no "alg"): verified once, then rewritten.
    token, salt = f"stl_0ld0ld00_{secrets.token_urlsafe(24)}", secrets.token_bytes(16)
    legacy = {"kid": "0ld0ld00", "role": "viewer", "name": "old", "salt": salt.hex(),
              "hash": hashlib.scrypt(token.encode(), salt=salt, **SCRYPT).hex(), "created_at": "2024-01-01T00:00:00Z"}
    data = json.loads((tmp_path / "auth.json").read_text())
    data["tokens"].append(legacy)
    (tmp_path / "auth.json").write_text(json.dumps(data))
    store = AuthStore.open(tmp_path)
    assert asyncio.run(store.averify_token(token)).role == "viewer"
    migrated = {t["kid"]: t for t in json.loads((tmp_path / "auth.json").read_text())["tokens"]}["0ld0ld00"]
    assert migrated["alg"] == "hmac-sha256" and migrated["hash"] != legacy["hash"]
    assert AuthStore.open(tmp_path).verify_token(token).name == "old"
    assert AuthStore.open(tmp_path).verify_token(token[:-1] + "x") is None


def test_tokens_may_expire_and_the_list_shows_when(auth_server: Any) -> None:
    lasting = _viewer(auth_server, "week", expires_in_days=7)
    gone = _viewer(auth_server, "blink", expires_in_days=1e-9)
    listed = {t["name"]: t for t in httpx.get(f"{auth_server.url}/api/auth/tokens", headers=_bearer(auth_server.token)).json()}
    assert listed["week"]["expires_at"] == lasting["expires_at"] and not listed["week"]["expired"]
    assert listed["blink"]["expired"] and listed["admin"]["expires_at"] is None
    assert httpx.get(f"{auth_server.url}/api/robots", headers=_bearer(lasting["token"])).status_code == 200
    assert httpx.get(f"{auth_server.url}/api/robots", headers=_bearer(gone["token"])).status_code == 401


# -- 4. revocation ---------------------------------------------------------------------------

def test_revoking_a_token_closes_its_sockets(auth_server: Any) -> None:
    made = httpx.post(f"{auth_server.url}/api/auth/tokens", json={"role": "operator", "name": "op2"},
                      headers=_bearer(auth_server.token), timeout=10).json()
    with httpx.Client(base_url=auth_server.url, timeout=10) as browser:  # the link's session, too
        browser.get(made["link"].replace(auth_server.url, ""))
        cookie = f"steerlab_session={browser.cookies['steerlab_session']}"
    with connect(_ws_url(auth_server, "/ws/control/sim1?name=op2"), additional_headers=_bearer(made["token"])) as ctl, \
            connect(_ws_url(auth_server, "/ws/live/sim1"), additional_headers={"Cookie": cookie}) as live:
        ctl.recv(timeout=5)
        r = httpx.delete(f"{auth_server.url}/api/auth/tokens/{made['kid']}", headers=_bearer(auth_server.token))
        assert r.status_code == 200
        assert _close_code(ctl) == (REVOKED_CLOSE, "token revoked")
        assert _close_code(live)[0] == REVOKED_CLOSE
    assert "sim1" not in auth_server.services.control.channels or \
        not auth_server.services.control.channels["sim1"].clients
    with pytest.raises(InvalidStatus):
        connect(_ws_url(auth_server, "/ws/control/sim1"), additional_headers=_bearer(made["token"]))


# -- 5. progress sockets end with their client -----------------------------------------------

def test_progress_sockets_end_when_their_client_leaves(auth_server: Any) -> None:
    def handlers() -> int:
        loop = auth_server.services.control._loop
        fut = asyncio.run_coroutine_threadsafe(_count_tasks("progress_ws"), loop)
        return fut.result(5)

    for bad in ("abc", "-1", str(10**20), "²"):
        with connect(_ws_url(auth_server, f"/ws/runs/x/progress?offset={bad}"), additional_headers=_bearer(auth_server.token)) as ws:
            assert _close_code(ws)[0] == 1008, bad
    socks = [connect(_ws_url(auth_server, "/ws/runs/x/progress"), additional_headers=_bearer(auth_server.token))
             for _ in range(3)]
    assert handlers() == 3
    for s in socks:
        s.close()
    _wait_for(lambda: handlers() == 0)


async def _count_tasks(name: str) -> int:
    """Tasks whose chain of awaited coroutines runs a function called ``name``."""

    def names(coro: Any) -> Iterator[str]:
        while coro is not None:
            code = getattr(coro, "cr_code", None)
            if code is not None:
                yield code.co_name
            coro = getattr(coro, "cr_await", None)

    return sum(1 for t in asyncio.all_tasks() if name in names(t.get_coro()))


def _wait_for(cond: Any, tries: int = 200) -> None:
    import threading

    ev = threading.Event()
    for _ in range(tries):
        if cond():
            return
        ev.wait(0.05)
    raise AssertionError("condition never held")


# -- 7, 8. bounded hub and sockets -----------------------------------------------------------

def test_made_up_robot_ids_leave_no_control_channels(auth_server: Any) -> None:
    with httpx.Client(base_url=auth_server.url, headers=_bearer(_viewer(auth_server)["token"]), timeout=10) as c:
        for i in range(50):
            assert c.get(f"/api/control/ghost{i}").status_code == 200
            assert c.post(f"/api/control/ghost{i}/estop").status_code == 200
    assert not [rid for rid in auth_server.services.control.channels if rid.startswith("ghost")]


def test_live_sockets_per_user_are_capped_with_a_clear_close(auth_server: Any) -> None:
    made = _viewer(auth_server)
    viewer = _bearer(made["token"])
    cap = auth_server.settings.max_sockets_per_user
    with contextlib.ExitStack() as stack:
        held = [stack.enter_context(connect(_ws_url(auth_server, "/ws/live/sim1"), additional_headers=viewer))
                for _ in range(cap)]
        with connect(_ws_url(auth_server, "/ws/live/sim1"), additional_headers=viewer) as extra:
            code, reason = _close_code(extra)
        assert code == 1008 and "too many sockets" in reason
        # Another user is not affected; and a slot given back can be used again.
        with connect(_ws_url(auth_server, "/ws/control/sim1"), additional_headers=_bearer(auth_server.token)) as op:
            assert json.loads(op.recv(timeout=5))["type"] in ("role", "control")
        held.pop().close()
        _wait_for(lambda: auth_server.services.user_sockets.get(f"token:{made['kid']}", 0) < cap)
        with connect(_ws_url(auth_server, "/ws/live/sim1"), additional_headers=viewer) as again:
            with pytest.raises(TimeoutError):
                again.recv(timeout=0.3)  # open, waiting for frames (no robot), not closed


# -- 9, 10, 14. Host, cookies, proxies -------------------------------------------------------

def test_dns_rebinding_hosts_are_refused_without_auth(live_server: Any) -> None:
    url, port = live_server.url, live_server.settings.port
    evil = {"Host": f"evil.example:{port}", "Origin": f"http://evil.example:{port}"}
    assert httpx.get(f"{url}/api/robots", headers={"Host": evil["Host"]}).status_code == 421
    with pytest.raises(InvalidStatus):
        connect(_ws_url(live_server, "/ws/control/sim1"), additional_headers=evil)
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}", f"{socket.gethostname()}:{port}"):
        assert httpx.get(f"{url}/api/robots", headers={"Host": host}).status_code == 200, host


def test_other_apps_cookies_do_not_sign_the_user_out(auth_server: Any) -> None:
    with httpx.Client(base_url=auth_server.url, timeout=10) as c:
        c.get(auth_server.link.replace(auth_server.url, ""))
        sid = c.cookies["steerlab_session"]
    for other in ('prefs={"theme": "dark", "n": [1,2]}', "a b=c d", "x=[1]", "weird"):
        r = httpx.get(f"{auth_server.url}/api/robots", headers={"Cookie": f"{other}; steerlab_session={sid}"})
        assert r.status_code == 200, other


def test_forwarded_for_is_not_trusted_by_default(auth_server: Any) -> None:
    with httpx.Client(base_url=auth_server.url, timeout=10) as c:
        codes = [c.get("/api/robots", headers={**_bearer("stl_nope_x"), "X-Forwarded-For": f"10.0.0.{i}"}).status_code
                 for i in range(MAX_FAILURES_PER_MIN + 1)]
    assert codes[-1] == 429, codes  # every spoofed address counted as the one real client


# -- 11, 12, 15. no 5xx, finite numbers, no unknown fields -----------------------------------

KNOWN_500S = [
    ("GET", "/api/datasets/jobs/%C2%B2", None),
    ("GET", "/api/datasets/jobs/9223372036854775808", None),
    ("GET", "/api/deploy/closedloop/%00", None),
    ("GET", "/api/deploy/closedloop/%00/report", None),
    ("GET", "/api/deploy/closedloop/" + "a" * 5000, None),
    ("GET", "/api/deploy/results/%00/figures", None),
    ("GET", "/api/deploy/results/" + "a" * 5000 + "/figure/x.svg", None),
    ("GET", "/api/deploy/results/..%2F..%2F/report", None),
    ("POST", "/api/deploy/closedloop", '{"run_ids": ["x"], "seconds": NaN}'),
    ("POST", "/api/datasets", '{"name": "d", "block_s": NaN}'),
    ("POST", "/api/datasets/preview", '{"latency_shift_ms": NaN}'),
    ("POST", "/api/runs", json.dumps({"dataset_id": "d" * 10_000})),
    ("POST", "/api/sessions/import", json.dumps({"path": "p" * 4096})),
    ("POST", "/api/runs", '{"dataset_id": "tiny", "lr": Infinity}'),
    ("POST", "/api/runs", '{"dataset_id": "tiny", "export": true}'),
]


@pytest.mark.parametrize("method,path,body", KNOWN_500S)
def test_inputs_that_got_a_500_get_a_clear_4xx(live_server: Any, method: str, path: str, body: str | None) -> None:
    r = httpx.request(method, live_server.url + path, content=body,
                      headers={"Content-Type": "application/json"} if body else {}, timeout=10)
    assert 400 <= r.status_code < 500, (r.status_code, r.text[:300])
    assert r.json()["detail"]


def test_unknown_fields_are_named_in_the_422(live_server: Any) -> None:
    r = httpx.post(f"{live_server.url}/api/runs", json={"dataset_id": "tiny", "export": True}, timeout=10)
    assert r.status_code == 422 and "export" in r.text
    r = httpx.post(f"{live_server.url}/api/runs", json={"dataset_id": "tiny", "augment": ["rotate"]}, timeout=10)
    assert r.status_code == 422 and "mirror" in r.text  # the allowed augmentations are named
    runs = httpx.get(f"{live_server.url}/api/runs", timeout=10).json()
    assert runs == []  # nothing was queued


# -- 13. the data directory ------------------------------------------------------------------

def test_the_data_directory_is_the_owners_only(live_server: Any, start_agent: Any) -> None:
    start_agent("sim1")
    url = live_server.url
    _wait_for(lambda: any(r["robot_id"] == "sim1" for r in httpx.get(f"{url}/api/robots").json()))
    sid = httpx.post(f"{url}/api/recording/sim1/start", json={"operator": "t"}, timeout=10).json()["session_id"]
    httpx.post(f"{url}/api/recording/sim1/stop", timeout=30)
    root = Path(live_server.settings.data_dir)
    assert stat.S_IMODE(root.stat().st_mode) == 0o700
    files = [p for p in root.rglob("*") if p.is_file()]
    assert any(p.suffix == ".mcap" for p in files) and sid
    for p in files + [p for p in root.rglob("*") if p.is_dir()]:
        assert stat.S_IMODE(p.stat().st_mode) & 0o077 == 0, (p, oct(p.stat().st_mode))


# -- Also: viewers' GETs that write ----------------------------------------------------------

def test_viewers_cannot_make_the_server_write_reports(auth_server: Any) -> None:
    viewer = _bearer(_viewer(auth_server)["token"])
    with httpx.Client(base_url=auth_server.url, headers=viewer, timeout=10) as c:
        assert c.get("/api/runs/compare", params={"ids": "a,b"}).status_code == 403
        assert c.get("/api/runs/compare.html", params={"ids": "a,b"}).status_code == 403
        assert c.get("/api/runs/x/report.html", params={"refresh": "true"}).status_code == 403
    assert not (Path(auth_server.settings.data_dir) / "tmp" / "compare").exists()
