"""Who may use the server: tokens, one-time sign-in links, sessions, roles, and the middleware.

A robot on a shared Wi-Fi must not be drivable by whoever finds its port. Everything under
``/api/`` and ``/ws/`` (and the OpenAPI pages) needs a login; the static web UI (HTML, CSS,
JS: no data) and ``GET /api/health`` stay public, so the login page can load.

- **Tokens** (``stl_<kid>_<secret>``) are the credentials: API clients send
  ``Authorization: Bearer <token>``, people paste one into the login page. Each has a role,
  ``operator`` or ``viewer``, and may expire. Only an HMAC-SHA-256 digest is stored, in
  ``<data>/auth.json`` (mode 0600): tokens are random 192-bit secrets, so a slow password
  hash would buy nothing and would cost ~90 ms of CPU per check. Entries an older version
  hashed with scrypt are verified with scrypt once, off the event loop, and rewritten.
  ``STEERLAB_TOKEN`` (a secret chosen outside) must carry at least :data:`MIN_TOKEN_BITS`.
  At first start an operator token is made and shown once.
- **Sign-in links** (``/login?token=<code>``) are one-time codes kept in memory only, valid
  for :data:`LINK_TTL_S`; ``steerlab demo`` and ``serve`` print one at start.
- **Sessions** are random cookies (``HttpOnly; SameSite=Strict``), kept in memory: a server
  restart signs everyone out, which is the safe side.
- **Roles** are checked centrally by method: GET/HEAD is a viewer's, anything else an
  operator's (driving, recording, deleting, training, deploying), except the emergency stop,
  which every signed-in user may press. The control WebSocket reads the role from the scope
  (``scope["steerlab.principal"]``) and lets viewers only watch.
- **WebSockets**: every ``websocket`` scope, whichever router serves it, has its ``Origin``
  checked (cross-site WebSocket hijacking) and, with auth on, its session. Revoking a token
  closes the sockets opened with it (or with a session it signed in) at once.
- **Tokens in the URL**: the Foxglove relay (``/ws/foxglove/<robot>``) also takes the token as
  ``?token=``, because a Foxglove client cannot set headers; a socket signed in that way may
  come from any ``Origin`` (the Foxglove web app's page), and the query is redacted from the
  server's log (:class:`RedactTokens`).
- **Host**: every request's ``Host`` must be an IP literal, a localhost name or an allowed
  name (DNS rebinding: a page on a domain that resolves to 127.0.0.1 is refused).
- **Failures** (wrong tokens and links) are counted per client address, on every path;
  past :data:`MAX_FAILURES_PER_MIN` in a minute the address gets 429 for wrong ones, but a
  valid credential is always accepted (tokens are too long to guess; the limit keeps the
  noise down, it is not what stops guessing).

:class:`AuthMiddleware` is pure ASGI and wraps the whole app, so routers written by anyone
are covered without knowing about it.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import ipaddress
import json
import math
import os
import re
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Awaitable, Callable, Iterable, MutableMapping
from urllib.parse import urlsplit

ROLES = ("viewer", "operator")
COOKIE = "steerlab_session"
SESSION_TTL_S = 12 * 3600
LINK_TTL_S = 3600
SCRYPT = {"n": 2**14, "r": 8, "p": 1, "dklen": 32}  # only to verify entries of older versions
MAX_FAILURES_PER_MIN = 20
MIN_TOKEN_BITS = 128
PRINCIPAL_KEY = "steerlab.principal"
MAX_BODY = 1024 * 1024  # no request body is near this: files are imported by path, not uploaded
REVOKED_CLOSE = 4001  # WebSocket close code: the credential it was opened with was revoked
LOCAL_NAMES = {"localhost", "localhost.localdomain", "ip6-localhost", "ip6-loopback"}

PUBLIC_API = {"/api/health", "/api/auth/login", "/api/auth/me", "/login"}
PROTECTED_PAGES = {"/docs", "/redoc", "/openapi.json", "/docs/oauth2-redirect"}
# Sockets that also take the token as ``?token=`` (a Foxglove client can set no header). Such
# a socket may come from any Origin: a page cannot send that credential without knowing it.
QUERY_TOKEN_PREFIXES = ("/ws/foxglove/",)
QUERY_TOKEN_KEY = "steerlab.query_token"
# Mutating requests a viewer may still make: safety first, and signing out.
VIEWER_POSTS = ("/api/auth/logout",)


@dataclass(frozen=True)
class Principal:
    """Who is calling: a role and a name (the token's or the session's), and the id of the
    token behind it (``kid``; None for the start-up link and with auth off)."""

    role: str
    name: str
    via: str  # "token" | "session" | "open" (auth off)
    kid: str | None = None

    def can(self, role: str) -> bool:
        return ROLES.index(self.role) >= ROLES.index(role)


def _scrypt(secret: str, salt: bytes) -> str:
    return hashlib.scrypt(secret.encode("utf-8"), salt=salt, **SCRYPT).hex()


def _hmac(secret: str, salt: bytes) -> str:
    return hmac.new(salt, secret.encode("utf-8"), hashlib.sha256).hexdigest()


def _digest(value: str) -> str:
    return hashlib.sha256(value.encode("utf-8")).hexdigest()


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def token_bits(secret: str) -> float:
    """An upper bound on a secret's entropy: its length times log2 of the character classes
    it uses (lower, upper, digits, other), and nothing for few distinct characters."""
    if len(set(secret)) < 8:
        return 0.0
    classes = [any(c.islower() for c in secret) * 26, any(c.isupper() for c in secret) * 26,
               any(c.isdigit() for c in secret) * 10, any(not c.isalnum() for c in secret) * 33]
    return len(secret) * math.log2(max(2, sum(classes)))


class WeakTokenError(ValueError):
    """``STEERLAB_TOKEN`` is too easy to guess."""


class AuthStore:
    """Tokens on disk (HMAC digests), links and sessions in memory. Thread-safe.

    Open WebSockets register a callback under their token id (:meth:`watch`); revoking the
    token calls them.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._scrypt_gate = threading.Semaphore(1)  # legacy scrypt entries: one check at a time
        self._tokens: dict[str, dict[str, Any]] = {}
        self._links: dict[str, tuple[str, str, float, str | None]] = {}
        self._sessions: dict[str, tuple[Principal, float]] = {}
        self._failures: dict[str, list[float]] = {}
        self._watchers: dict[str, set[Callable[[], None]]] = {}
        self._last_used: dict[str, float] = {}  # kid -> wall time of its last accepted use (memory only)
        self.first_token: str | None = None  # plaintext of a token made at this start; shown once
        if self.path.exists():
            data = json.loads(self.path.read_text())
            self._tokens = {t["kid"]: t for t in data.get("tokens", [])}

    # -- tokens ------------------------------------------------------------------------------

    @classmethod
    def open(cls, data_dir: Path, env_token: str | None = None) -> "AuthStore":
        """Load ``<data_dir>/auth.json``; make an operator token if there is none (first start).
        ``env_token`` (``STEERLAB_TOKEN``) is added as an operator token if it is new; one of
        less than :data:`MIN_TOKEN_BITS` raises :class:`WeakTokenError`."""
        store = cls(Path(data_dir) / "auth.json")
        if env_token:
            if token_bits(env_token) < MIN_TOKEN_BITS:
                raise WeakTokenError(
                    f"STEERLAB_TOKEN is too weak (under {MIN_TOKEN_BITS} bits: use 22+ random characters, e.g. "
                    "python -c 'import secrets; print(secrets.token_urlsafe(32))')")
            if store.verify_token(env_token) is None:
                store.add_token("operator", "env", secret=env_token)
        elif not store._tokens:
            store.first_token = store.add_token("operator", "admin")
        return store

    def add_token(self, role: str, name: str, secret: str | None = None, expires_in_s: float | None = None) -> str:
        """Create a token for ``role`` (valid for ``expires_in_s``, or until revoked); return its
        plaintext (shown once, never stored)."""
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}")
        if expires_in_s is not None and not (math.isfinite(expires_in_s) and expires_in_s > 0):
            raise ValueError("expires_in_s must be a positive number")
        kid = secrets.token_hex(4)
        token = secret or f"stl_{kid}_{secrets.token_urlsafe(24)}"
        if secret:  # a token chosen outside (STEERLAB_TOKEN) is found by a short hash of it
            kid = _digest(secret)[:8]
        salt = secrets.token_bytes(16)
        now = time.time()
        entry = {"kid": kid, "role": role, "name": name[:64], "salt": salt.hex(), "alg": "hmac-sha256",
                 "hash": _hmac(token, salt), "created_at": _iso(now),
                 "expires_at": None if expires_in_s is None else _iso(now + expires_in_s)}
        with self._lock:
            self._tokens[kid] = entry
            self._save()
        return token

    def revoke(self, kid: str) -> bool:
        """Remove a token, end the sessions it signed in, and close the sockets opened with it."""
        with self._lock:
            gone = self._tokens.pop(kid, None)
            self._last_used.pop(kid, None)
            if gone is not None:
                self._save()
                self._sessions = {k: v for k, v in self._sessions.items() if v[0].kid != kid}
                self._links = {k: v for k, v in self._links.items() if v[3] != kid}
            watchers = list(self._watchers.pop(kid, ()))
        for close in watchers:
            close()
        return gone is not None

    def watch(self, kid: str, close: Callable[[], None]) -> Callable[[], None]:
        """Call ``close`` (from any thread) when token ``kid`` is revoked; returns the undo."""
        with self._lock:
            self._watchers.setdefault(kid, set()).add(close)

        def unwatch() -> None:
            with self._lock:
                self._watchers.get(kid, set()).discard(close)
        return unwatch

    def list_tokens(self) -> list[dict[str, Any]]:
        """Every token without its secret; ``last_used_at`` is the last request it (or a session
        it signed in) made since this server started, kept in memory so that using a token
        never writes to disk (None: not used since the start)."""
        with self._lock:
            return [{"kid": t["kid"], "role": t["role"], "name": t["name"], "created_at": t["created_at"],
                     "expires_at": t.get("expires_at"), "expired": _expired(t),
                     "last_used_at": _iso(self._last_used[t["kid"]]) if t["kid"] in self._last_used else None}
                    for t in self._tokens.values()]

    def _used(self, kid: str | None) -> None:
        if kid is not None:
            with self._lock:
                if kid in self._tokens:
                    self._last_used[kid] = time.time()

    def _candidate(self, token: str) -> dict[str, Any] | None:
        parts = token.split("_")
        kid = parts[1] if len(parts) >= 3 and parts[1] in self._tokens else _digest(token)[:8]
        return self._tokens.get(kid)

    def verify_token(self, token: str) -> Principal | None:
        """The principal of a valid, unexpired token, else None. One HMAC per call: the token
        names its entry (or hashes to it). A legacy scrypt entry costs one scrypt (use
        :meth:`averify_token` on the event loop) and is rewritten as HMAC once verified."""
        if not token or len(token) > 256:
            return None
        with self._lock:
            t = self._candidate(token)
            if t is None or _expired(t):
                return None
            t = dict(t)
        salt = bytes.fromhex(t["salt"])
        if t.get("alg", "scrypt") == "scrypt":
            with self._scrypt_gate:
                ok = hmac.compare_digest(_scrypt(token, salt), t["hash"])
            if ok:
                self._migrate(t["kid"], token)
        else:
            ok = hmac.compare_digest(_hmac(token, salt), t["hash"])
        if not ok:
            return None
        self._used(t["kid"])
        return Principal(t["role"], t["name"], "token", t["kid"])

    async def averify_token(self, token: str) -> Principal | None:
        """:meth:`verify_token` for the event loop: legacy scrypt entries run on a thread."""
        with self._lock:
            t = self._candidate(token) if token and len(token) <= 256 else None
            slow = t is not None and t.get("alg", "scrypt") == "scrypt"
        if slow:
            return await asyncio.to_thread(self.verify_token, token)
        return self.verify_token(token)

    def _migrate(self, kid: str, token: str) -> None:
        with self._lock:
            t = self._tokens.get(kid)
            if t is None or t.get("alg", "scrypt") != "scrypt":
                return
            salt = secrets.token_bytes(16)
            t.update(alg="hmac-sha256", salt=salt.hex(), hash=_hmac(token, salt))
            t.setdefault("expires_at", None)
            self._save()

    def _save(self) -> None:
        """Write auth.json atomically, readable by the owner only."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump({"version": 2, "tokens": list(self._tokens.values())}, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o600)
        os.replace(tmp, self.path)

    # -- links and sessions ---------------------------------------------------------------

    def issue_link(self, role: str = "operator", name: str = "link", ttl_s: float = LINK_TTL_S,
                   kid: str | None = None) -> str:
        """A one-time sign-in code for ``/login?token=<code>`` (for token ``kid``, if any)."""
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}")
        code = secrets.token_urlsafe(24)
        with self._lock:
            self._links[_digest(code)] = (role, name, time.monotonic() + ttl_s, kid)
        return code

    def redeem_link(self, code: str) -> Principal | None:
        """Use a sign-in code: valid once, before it expires."""
        with self._lock:
            hit = self._links.pop(_digest(code or ""), None)
        if hit is None or hit[2] < time.monotonic():
            return None
        return Principal(hit[0], hit[1], "session", hit[3])

    def new_session(self, principal: Principal) -> str:
        sid = secrets.token_urlsafe(32)
        with self._lock:
            now = time.monotonic()
            self._sessions = {k: v for k, v in self._sessions.items() if v[1] > now}
            self._sessions[_digest(sid)] = (Principal(principal.role, principal.name, "session", principal.kid),
                                            now + SESSION_TTL_S)
        return sid

    def session(self, sid: str | None) -> Principal | None:
        if not sid or len(sid) > 256:
            return None
        with self._lock:
            hit = self._sessions.get(_digest(sid))
        if hit is None or hit[1] < time.monotonic():
            return None
        self._used(hit[0].kid)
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
            if recent:
                self._failures[client] = recent
            else:
                self._failures.pop(client, None)
            return len(recent) >= MAX_FAILURES_PER_MIN

    def failed(self, client: str) -> None:
        with self._lock:
            hits = self._failures.setdefault(client, [])
            hits.append(time.monotonic())
            del hits[:-MAX_FAILURES_PER_MIN]  # the count saturates: memory stays bounded


def _expired(entry: dict[str, Any]) -> bool:
    at = entry.get("expires_at")
    return at is not None and at <= _iso(time.time())


# -- the middleware --------------------------------------------------------------------------

Scope = MutableMapping[str, Any]
ASGIApp = Callable[[Scope, Any, Any], Awaitable[None]]


def headers_of(scope: Scope) -> dict[str, str]:
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}


def origin_ok(headers: dict[str, str]) -> bool:
    """No ``Origin`` (a script) or the server's own origin (the page it served)."""
    origin = headers.get("origin")
    if not origin:
        return True
    return urlsplit(origin).netloc.lower() == headers.get("host", "").lower()


def host_name(host_header: str) -> str:
    """The name part of a ``Host`` header (``[::1]:8000`` -> ``::1``), lower case."""
    host = host_header.strip().lower()
    if host.startswith("["):
        return host[1:host.find("]")] if "]" in host else host
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def host_ok(host_header: str | None, allowed: Iterable[str]) -> bool:
    """Whether a request's ``Host`` may be served: absent (HTTP/1.0 scripts), an IP literal
    (never the target of DNS rebinding), a localhost name, or a name in ``allowed``."""
    if not host_header:
        return True
    name = host_name(host_header).rstrip(".")
    if name in LOCAL_NAMES or name.endswith(".localhost") or name in allowed:
        return True
    try:
        ipaddress.ip_address(name)
        return True
    except ValueError:
        return False


def cookie_of(headers: dict[str, str], name: str = COOKIE) -> str | None:
    """Our cookie's value from the ``Cookie`` header, whatever other sites' cookies hold
    (JSON, spaces, brackets): pairs are split on ``;`` and ``=`` only, never refused whole."""
    raw = headers.get("cookie")
    if not raw:
        return None
    for pair in raw.split(";"):
        key, sep, value = pair.partition("=")
        if sep and key.strip() == name:
            return value.strip().strip('"') or None
    return None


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


def credentials_in(headers: dict[str, str]) -> bool:
    """Whether a request carries a credential (a bearer token or our cookie)."""
    return headers.get("authorization", "").lower().startswith("bearer ") or cookie_of(headers) is not None


def query_token(scope: Scope) -> str | None:
    """The ``token`` query parameter of a socket that may carry one (:data:`QUERY_TOKEN_PREFIXES`)."""
    from urllib.parse import parse_qs

    if scope.get("type") != "websocket" or not scope.get("path", "").startswith(QUERY_TOKEN_PREFIXES):
        return None
    raw = scope.get("query_string", b"").decode("latin-1")
    values = parse_qs(raw, max_num_fields=16).get("token") if raw else None
    return values[0] if values else None


class RedactTokens:
    """A logging filter that hides ``token=...`` in log lines (uvicorn logs socket and login URLs).

    The token is redacted inside each string argument, and the argument tuple keeps its shape:
    uvicorn's access formatter unpacks ``record.args`` itself, so a record flattened to a bare
    message would make every sign-in request a logging error instead of a log line.
    """

    PATTERN = re.compile(r"(token=)[^&\s\"']+")

    def _redact(self, value: Any) -> Any:
        return self.PATTERN.sub(r"\1<redacted>", value) if isinstance(value, str) and "token=" in value else value

    def filter(self, record: Any) -> bool:
        try:
            text = record.getMessage()
        except Exception:  # noqa: BLE001 - a broken record is not ours to fix
            return True
        if "token=" not in text:
            return True
        if isinstance(record.args, tuple):
            record.msg = self._redact(record.msg)
            record.args = tuple(self._redact(a) for a in record.args)
        elif isinstance(record.args, dict):
            record.msg = self._redact(record.msg)
            record.args = {k: self._redact(v) for k, v in record.args.items()}
        else:
            record.msg, record.args = self.PATTERN.sub(r"\1<redacted>", text), None
        return True


def principal_of(store: AuthStore, headers: dict[str, str]) -> Principal | None:
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return store.verify_token(auth[7:].strip())
    return store.session(cookie_of(headers))


async def aprincipal_of(store: AuthStore, headers: dict[str, str]) -> Principal | None:
    """:func:`principal_of` without blocking the event loop."""
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return await store.averify_token(auth[7:].strip())
    return store.session(cookie_of(headers))


class AuthMiddleware:
    """Host and Origin checks on every request; with ``enabled``, login and roles too.

    ``store_of(scope)`` returns the :class:`AuthStore` (made by the lifespan) or None while
    the server starts; ``allowed_hosts`` are the names (besides IP literals and localhost)
    a ``Host`` header may give.
    """

    def __init__(self, app: ASGIApp, enabled: bool, store_of: Callable[[Scope], AuthStore | None],
                 allowed_hosts: Iterable[str] = ()) -> None:
        self.app = app
        self.enabled = enabled
        self.store_of = store_of
        self.allowed_hosts = {h.lower().rstrip(".") for h in allowed_hosts}

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = headers_of(scope)
        path = scope.get("path", "")
        if not host_ok(headers.get("host"), self.allowed_hosts):
            await _deny(kind, send, 421, "unknown Host: add it with --allowed-host (DNS rebinding guard)")
            return
        qtoken = query_token(scope) if self.enabled else None
        if kind == "websocket" and not origin_ok(headers) and qtoken is None:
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
        store = self.store_of(scope)
        public = not needs_login(path)
        if store is None:
            if public:
                await self.app(scope, receive, send)
            else:
                await _deny(kind, send, 503, "server is starting")
            return
        bearer = headers.get("authorization", "").lower().startswith("bearer ") or qtoken is not None
        if qtoken is not None:
            principal = await store.averify_token(qtoken)
            if principal is not None:
                scope[QUERY_TOKEN_KEY] = True
        else:
            principal = await aprincipal_of(store, headers) if credentials_in(headers) else None
        if principal is None and bearer:
            # A wrong token counts like a wrong password, on every path (/api/auth/me too). A
            # stale cookie does not: session ids are 256-bit, and a restart ends every session.
            client = (scope.get("client") or ("?", 0))[0]
            if store.too_many_failures(client):
                await _deny(kind, send, 429, "too many failed sign-ins; wait a minute")
                return
            store.failed(client)
        if public:
            if principal is not None:
                scope[PRINCIPAL_KEY] = principal
            await self.app(scope, receive, send)
            return
        if principal is None:
            await _deny(kind, send, 401, "login required")
            return
        assert principal is not None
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
        if kind == "websocket" and principal.kid is not None:
            await _revocable(self.app, scope, receive, send, store, principal.kid)
            return
        await self.app(scope, receive, send)


async def _revocable(app: ASGIApp, scope: Scope, receive: Any, send: Any, store: AuthStore, kid: str) -> None:
    """Run a WebSocket app that ends when token ``kid`` is revoked: the client gets a close
    frame (:data:`REVOKED_CLOSE`) and the handler's next ``receive`` a disconnect."""
    loop = asyncio.get_running_loop()
    revoked = asyncio.Event()
    state = {"accepted": False, "closed": False}

    def on_revoke() -> None:
        loop.call_soon_threadsafe(revoked.set)

    async def guarded_send(msg: dict[str, Any]) -> None:
        if state["closed"]:
            return  # the handler still writing after the close: dropped, not an error
        if msg.get("type") == "websocket.accept":
            state["accepted"] = True
        elif msg.get("type") == "websocket.close":
            state["closed"] = True
        await send(msg)

    async def guarded_receive() -> Any:
        # Straight through, no race per message: a race made two tasks and an asyncio.wait for
        # every message, and each of its hops waited behind whatever else the loop had ready
        # (the operator's commands too). A revocation is seen by the watcher below, which
        # closes the socket; the pending receive then gets uvicorn's disconnect.
        if revoked.is_set():
            return await _close_revoked()
        return await receive()

    async def _close_revoked() -> dict[str, Any]:
        if not state["closed"]:
            state["closed"] = True
            await send({"type": "websocket.close", "code": REVOKED_CLOSE if state["accepted"] else 1008,
                        "reason": "token revoked"})
        return {"type": "websocket.disconnect", "code": REVOKED_CLOSE}

    unwatch = store.watch(kid, on_revoke)
    task = asyncio.ensure_future(app(scope, guarded_receive, guarded_send))
    watcher = asyncio.ensure_future(revoked.wait())
    try:
        await asyncio.wait({task, watcher}, return_when=asyncio.FIRST_COMPLETED)
        if not task.done():
            # The handler may be busy elsewhere (writing frames): close now, and give it a
            # moment to see the disconnect before it is cancelled.
            await _close_revoked()
            try:
                await asyncio.wait_for(asyncio.shield(task), 0.5)
            except asyncio.TimeoutError:
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)
        else:
            task.result()
    finally:
        watcher.cancel()
        unwatch()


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
