"""Who may use the server: tokens, one-time sign-in links, sessions, roles, and the middleware.

A robot on a shared Wi-Fi must not be drivable by whoever finds its port. Everything under
``/api/`` and ``/ws/`` (and the OpenAPI pages) needs a login; the static web UI (HTML, CSS,
JS: no data) and ``GET /api/health`` stay public, so the login page can load.

- **Tokens** (``stl_<kid>_<secret>``) are the credentials: API clients send
  ``Authorization: Bearer <token>``, people paste one into the login page. Each has a role,
  ``operator`` or ``viewer``. Only a scrypt hash is stored, in ``<data>/auth.json`` (mode
  0600). At first start an operator token is made and shown once.
- **Sign-in links** (``/login?token=<code>``) are one-time codes kept in memory only, valid
  for :data:`LINK_TTL_S`; ``steerlab demo`` and ``serve`` print one at start.
- **Sessions** are random cookies (``HttpOnly; SameSite=Strict``), kept in memory: a server
  restart signs everyone out, which is the safe side.
- **Roles** are checked centrally by method: GET/HEAD is a viewer's, anything else an
  operator's (driving, recording, deleting, training, deploying), except the emergency stop,
  which every signed-in user may press. The control WebSocket reads the role from the scope
  (``scope["steerlab.principal"]``) and lets viewers only watch.
- **WebSockets**: every ``websocket`` scope, whichever router serves it, has its ``Origin``
  checked (cross-site WebSocket hijacking) and, with auth on, its session.

:class:`AuthMiddleware` is pure ASGI and wraps the whole app, so routers written by anyone
are covered without knowing about it.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Awaitable, Callable
from urllib.parse import urlsplit

ROLES = ("viewer", "operator")
COOKIE = "steerlab_session"
SESSION_TTL_S = 12 * 3600
LINK_TTL_S = 3600
SCRYPT = {"n": 2**14, "r": 8, "p": 1, "dklen": 32}
MAX_FAILURES_PER_MIN = 20
PRINCIPAL_KEY = "steerlab.principal"
MAX_BODY = 1024 * 1024  # no request body is near this: files are imported by path, not uploaded

PUBLIC_API = {"/api/health", "/api/auth/login", "/api/auth/me", "/login"}
PROTECTED_PAGES = {"/docs", "/redoc", "/openapi.json", "/docs/oauth2-redirect"}
# Mutating requests a viewer may still make: safety first, and signing out.
VIEWER_POSTS = ("/api/auth/logout",)


@dataclass(frozen=True)
class Principal:
    """Who is calling: a role and a name (the token's or the session's)."""

    role: str
    name: str
    via: str  # "token" | "session" | "open" (auth off)

    def can(self, role: str) -> bool:
        return ROLES.index(self.role) >= ROLES.index(role)


def _scrypt(secret: str, salt: bytes) -> str:
    return hashlib.scrypt(secret.encode("utf-8"), salt=salt, **SCRYPT).hex()


def _digest(value: str) -> str:
    return hashlib.sha256(value.encode("utf-8")).hexdigest()


class AuthStore:
    """Tokens on disk (hashed), links and sessions in memory. Thread-safe."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._tokens: dict[str, dict[str, Any]] = {}
        self._links: dict[str, tuple[str, str, float]] = {}
        self._sessions: dict[str, tuple[Principal, float]] = {}
        self._verified: dict[str, Principal] = {}  # sha256(token) -> principal, skips scrypt
        self._failures: dict[str, list[float]] = {}
        self.first_token: str | None = None  # plaintext of a token made at this start; shown once
        if self.path.exists():
            data = json.loads(self.path.read_text())
            self._tokens = {t["kid"]: t for t in data.get("tokens", [])}

    # -- tokens ------------------------------------------------------------------------------

    @classmethod
    def open(cls, data_dir: Path, env_token: str | None = None) -> "AuthStore":
        """Load ``<data_dir>/auth.json``; make an operator token if there is none (first start).
        ``env_token`` (``STEERLAB_TOKEN``) is added as an operator token if it is new."""
        store = cls(Path(data_dir) / "auth.json")
        if env_token:
            if store.verify_token(env_token) is None:
                store.add_token("operator", "env", secret=env_token)
        elif not store._tokens:
            store.first_token = store.add_token("operator", "admin")
        return store

    def add_token(self, role: str, name: str, secret: str | None = None) -> str:
        """Create a token for ``role``; return its plaintext (shown once, never stored)."""
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}")
        kid = secrets.token_hex(4)
        token = secret or f"stl_{kid}_{secrets.token_urlsafe(24)}"
        if secret:  # a token chosen outside (STEERLAB_TOKEN) is found by a short hash of it
            kid = _digest(secret)[:8]
        salt = secrets.token_bytes(16)
        entry = {"kid": kid, "role": role, "name": name[:64], "salt": salt.hex(), "hash": _scrypt(token, salt),
                 "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        with self._lock:
            self._tokens[kid] = entry
            self._save()
        return token

    def revoke(self, kid: str) -> bool:
        with self._lock:
            gone = self._tokens.pop(kid, None)
            if gone is not None:
                self._save()
                self._verified.clear()
                self._sessions = {k: v for k, v in self._sessions.items() if v[0].name != gone["name"]}
        return gone is not None

    def list_tokens(self) -> list[dict[str, Any]]:
        with self._lock:
            return [{k: t[k] for k in ("kid", "role", "name", "created_at")} for t in self._tokens.values()]

    def verify_token(self, token: str) -> Principal | None:
        """The principal of a valid token, else None. scrypt runs once per distinct token."""
        if not token or len(token) > 256:
            return None
        key = _digest(token)
        with self._lock:
            hit = self._verified.get(key)
            if hit is not None:
                return hit
            # At most one scrypt per request: the token names its entry (or hashes to it), so
            # a stream of made-up tokens costs no CPU.
            parts = token.split("_")
            kid = parts[1] if len(parts) >= 3 and parts[1] in self._tokens else _digest(token)[:8]
            candidates = [self._tokens[kid]] if kid in self._tokens else []
        for t in candidates:
            if hmac.compare_digest(_scrypt(token, bytes.fromhex(t["salt"])), t["hash"]):
                p = Principal(t["role"], t["name"], "token")
                with self._lock:
                    if t["kid"] in self._tokens:
                        self._verified[key] = p
                return p
        return None

    def _save(self) -> None:
        """Write auth.json atomically, readable by the owner only."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump({"version": 1, "tokens": list(self._tokens.values())}, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o600)
        os.replace(tmp, self.path)

    # -- links and sessions ---------------------------------------------------------------

    def issue_link(self, role: str = "operator", name: str = "link", ttl_s: float = LINK_TTL_S) -> str:
        """A one-time sign-in code for ``/login?token=<code>``."""
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}")
        code = secrets.token_urlsafe(24)
        with self._lock:
            self._links[_digest(code)] = (role, name, time.monotonic() + ttl_s)
        return code

    def redeem_link(self, code: str) -> Principal | None:
        """Use a sign-in code: valid once, before it expires."""
        with self._lock:
            hit = self._links.pop(_digest(code or ""), None)
        if hit is None or hit[2] < time.monotonic():
            return None
        return Principal(hit[0], hit[1], "session")

    def new_session(self, principal: Principal) -> str:
        sid = secrets.token_urlsafe(32)
        with self._lock:
            now = time.monotonic()
            self._sessions = {k: v for k, v in self._sessions.items() if v[1] > now}
            self._sessions[_digest(sid)] = (Principal(principal.role, principal.name, "session"), now + SESSION_TTL_S)
        return sid

    def session(self, sid: str | None) -> Principal | None:
        if not sid:
            return None
        with self._lock:
            hit = self._sessions.get(_digest(sid))
        if hit is None or hit[1] < time.monotonic():
            return None
        return hit[0]

    def end_session(self, sid: str | None) -> None:
        if sid:
            with self._lock:
                self._sessions.pop(_digest(sid), None)

    # -- brute force -----------------------------------------------------------------------

    def too_many_failures(self, client: str) -> bool:
        now = time.monotonic()
        with self._lock:
            recent = [t for t in self._failures.get(client, []) if now - t < 60]
            self._failures[client] = recent
            return len(recent) >= MAX_FAILURES_PER_MIN

    def failed(self, client: str) -> None:
        with self._lock:
            self._failures.setdefault(client, []).append(time.monotonic())


# -- the middleware --------------------------------------------------------------------------

Scope = dict[str, Any]
ASGIApp = Callable[[Scope, Any, Any], Awaitable[None]]


def headers_of(scope: Scope) -> dict[str, str]:
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}


def origin_ok(headers: dict[str, str]) -> bool:
    """No ``Origin`` (a script) or the server's own origin (the page it served)."""
    origin = headers.get("origin")
    if not origin:
        return True
    return urlsplit(origin).netloc.lower() == headers.get("host", "").lower()


def cookie_of(headers: dict[str, str], name: str = COOKIE) -> str | None:
    from http.cookies import CookieError, SimpleCookie

    raw = headers.get("cookie")
    if not raw:
        return None
    try:
        c = SimpleCookie()
        c.load(raw)
    except CookieError:
        return None
    morsel = c.get(name)
    return morsel.value if morsel is not None else None


def needs_login(path: str) -> bool:
    """Everything under /api and /ws and the API docs, except the public endpoints."""
    if path in PUBLIC_API:
        return False
    return path.startswith("/api/") or path == "/api" or path.startswith("/ws/") or path in PROTECTED_PAGES


def required_role(method: str, path: str) -> str:
    """Viewers may read; everything that changes something is an operator's, but the e-stop."""
    if method in ("GET", "HEAD", "OPTIONS") or path.startswith("/ws/"):
        return "viewer"
    if path.startswith("/api/control/") and path.endswith("/estop"):
        return "viewer"
    if path in VIEWER_POSTS:
        return "viewer"
    return "operator"


def principal_of(store: AuthStore, headers: dict[str, str]) -> Principal | None:
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return store.verify_token(auth[7:].strip())
    return store.session(cookie_of(headers))


class AuthMiddleware:
    """Origin checks on every WebSocket; with ``enabled``, login and roles on every request.

    ``store_of(scope)`` returns the :class:`AuthStore` (made by the lifespan) or None while
    the server starts.
    """

    def __init__(self, app: ASGIApp, enabled: bool, store_of: Callable[[Scope], AuthStore | None]) -> None:
        self.app = app
        self.enabled = enabled
        self.store_of = store_of

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = headers_of(scope)
        path = scope.get("path", "")
        if kind == "websocket" and not origin_ok(headers):
            await _deny_ws(send, 1008)  # another site's page
            return
        if kind == "http":
            length = headers.get("content-length")
            if length is not None and (not length.isdigit() or int(length) > MAX_BODY):
                await _deny(kind, send, 413, f"request body over {MAX_BODY} bytes")
                return
            receive = _limited(receive, MAX_BODY)
        if not self.enabled:
            scope[PRINCIPAL_KEY] = Principal("operator", "open", "open")
            await self.app(scope, receive, send)
            return
        if not needs_login(path):
            await self.app(scope, receive, send)
            return
        store = self.store_of(scope)
        if store is None:
            await _deny(kind, send, 503, "server is starting")
            return
        principal = principal_of(store, headers)
        if principal is None:
            client = (scope.get("client") or ("?", 0))[0]
            if store.too_many_failures(client):
                await _deny(kind, send, 429, "too many failed sign-ins; wait a minute")
                return
            if "authorization" in headers:
                store.failed(client)  # a wrong token counts like a wrong password
            await _deny(kind, send, 401, "login required")
            return
        method = scope.get("method", "GET")
        if kind == "http" and principal.via == "session" and method not in ("GET", "HEAD", "OPTIONS") \
                and not origin_ok(headers):
            await _deny(kind, send, 403, "cross-site request refused")
            return
        role = required_role(method if kind == "http" else "GET", path)
        if not principal.can(role):
            await _deny(kind, send, 403, f"{principal.role} role: this needs an {role}")
            return
        scope[PRINCIPAL_KEY] = principal
        await self.app(scope, receive, send)


def _limited(receive: Any, limit: int) -> Any:
    """``receive`` that ends a (chunked) body running past ``limit`` as a client disconnect."""
    seen = 0

    async def inner() -> Any:
        nonlocal seen
        msg = await receive()
        if msg.get("type") == "http.request":
            seen += len(msg.get("body", b""))
            if seen > limit:
                return {"type": "http.disconnect"}
        return msg

    return inner


async def _deny_ws(send: Any, code: int) -> None:
    # Closing before accept makes the server answer the handshake with HTTP 403.
    await send({"type": "websocket.close", "code": code})


async def _deny(kind: str, send: Any, status: int, detail: str) -> None:
    if kind == "websocket":
        await _deny_ws(send, 1008 if status != 503 else 1013)
        return
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if status == 401:
        headers.append((b"www-authenticate", b'Bearer realm="steerlab"'))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    # The request body (if any) is left unread; uvicorn discards it with the connection.
    await send({"type": "http.response.body", "body": body})


def principal_from(conn: Any) -> Principal:
    """The principal the middleware put on a Request/WebSocket (an operator when auth is off
    or the app runs without the middleware, e.g. in a unit test of one router)."""
    return conn.scope.get(PRINCIPAL_KEY) or Principal("operator", "open", "open")


def login_url(base_url: str, code: str) -> str:
    return f"{base_url}/login?token={code}"
