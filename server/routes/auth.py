"""Sign in and out, one-time links, and token management (``/api/auth``, ``/login``).

The checks themselves live in :mod:`server.auth` (a middleware around the whole app); these
endpoints only create and end sessions and manage tokens. ``/login?token=<code>`` is the
one-time link that ``steerlab demo`` prints: it sets the session cookie and sends the browser
to the app.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Request, Response
from fastapi import Path as PathParam
from fastapi.responses import RedirectResponse
from pydantic import Field

from server.routes.body import Body
from server.auth import COOKIE, PRINCIPAL_KEY, SESSION_TTL_S, AuthStore, Principal, cookie_of, headers_of, login_url, principal_from

router = APIRouter(prefix="/api/auth", tags=["auth"])
page_router = APIRouter(tags=["auth"])


class LoginRequest(Body):
    """A token (or the password it stands for) typed into the login page."""

    token: str = Field(min_length=1, max_length=256)


class TokenRequest(Body):
    """A new token: its role, a name to tell it by, and optionally how long it is valid."""

    role: Literal["operator", "viewer"] = "viewer"
    name: str = Field(default="viewer", min_length=1, max_length=64, pattern=r"^[\w .@-]+$")
    expires_in_days: float | None = Field(default=None, gt=0, le=3650, description="None: until revoked")


def _store(request: Request) -> AuthStore:
    store: AuthStore | None = request.app.state.auth
    if store is None:
        raise HTTPException(404, "authentication is off on this server")
    return store


def _set_cookie(response: Response, request: Request, sid: str) -> None:
    response.set_cookie(COOKIE, sid, max_age=SESSION_TTL_S, httponly=True, samesite="strict", path="/",
                        secure=request.url.scheme == "https")


def _client(request: Request) -> str:
    return request.client.host if request.client else "?"


@router.post("/login")
def login(body: LoginRequest, request: Request, response: Response) -> dict[str, Any]:
    """Exchange a token for a session cookie (HttpOnly, SameSite=Strict).

    A valid token always signs in, however many wrong ones came from the same address: the
    limit answers wrong tokens with 429 (tokens are too long to guess; it keeps the noise down).
    """
    store = _store(request)
    client = _client(request)
    principal = store.verify_token(body.token)
    if principal is None:
        if store.too_many_failures(client):
            raise HTTPException(429, "too many failed sign-ins; wait a minute")
        store.failed(client)
        raise HTTPException(401, "wrong token")
    _set_cookie(response, request, store.new_session(principal))
    return {"role": principal.role, "name": principal.name}


@router.post("/logout")
def logout(request: Request, response: Response) -> dict[str, Any]:
    store = _store(request)
    store.end_session(cookie_of(headers_of(request.scope)))
    response.delete_cookie(COOKIE, path="/")
    return {"ok": True}


@router.get("/me")
def me(request: Request) -> dict[str, Any]:
    """Public: whether auth is on and who the caller is (null when not signed in)."""
    store = request.app.state.auth
    if store is None:
        return {"auth": False, "role": "operator", "name": None}
    p = request.scope.get(PRINCIPAL_KEY)  # set by the middleware, failures counted there
    return {"auth": True, "role": None if p is None else p.role, "name": None if p is None else p.name}


@router.get("/tokens")
def list_tokens(request: Request) -> list[dict[str, Any]]:
    """Tokens (ids, roles, names, created, expiry, last use since the server started; never the
    secrets), the caller's own marked ``yours``. Operators only: it reveals who has access."""
    me = _operator(request)
    return [{**t, "yours": t["kid"] == me.kid} for t in _store(request).list_tokens()]


@router.post("/tokens", status_code=201)
def create_token(body: TokenRequest, request: Request) -> dict[str, Any]:
    """A new token, shown once, and a one-time sign-in link for the same role (a session
    signed in by the link ends when the token is revoked)."""
    store = _store(request)
    expires = None if body.expires_in_days is None else body.expires_in_days * 86400
    token = store.add_token(body.role, body.name, expires_in_s=expires)
    kid = token.split("_")[1]
    code = store.issue_link(body.role, body.name, kid=kid)
    entry = next(t for t in store.list_tokens() if t["kid"] == kid)
    return {"token": token, "kid": kid, "role": body.role, "expires_at": entry["expires_at"],
            "link": login_url(str(request.base_url).rstrip("/"), code)}


@router.delete("/tokens/{kid}")
def revoke_token(kid: Annotated[str, PathParam(max_length=64)], request: Request) -> dict[str, Any]:
    """Revoke a token: its sessions end and its open WebSockets close (code 4001) at once."""
    if not _store(request).revoke(kid):
        raise HTTPException(404, f"no token {kid!r}")
    return {"revoked": kid}


def _operator(request: Request) -> Principal:
    p = principal_from(request)
    if not p.can("operator"):
        raise HTTPException(403, "operators only")
    return p


@page_router.get("/login", include_in_schema=False)
def login_link(request: Request, token: str = "") -> RedirectResponse:
    """The one-time link: a valid code sets the session cookie and opens the app; a used or
    expired one opens the login page with a message."""
    store = request.app.state.auth
    if store is None:
        return RedirectResponse("/#/drive", status_code=303)
    principal = store.redeem_link(token) if len(token) <= 256 else None
    if principal is None:
        store.failed(_client(request))
        return RedirectResponse("/#/login?error=link", status_code=303)
    response = RedirectResponse("/#/drive", status_code=303)
    _set_cookie(response, request, store.new_session(principal))
    response.headers["Cache-Control"] = "no-store"
    response.headers["Referrer-Policy"] = "no-referrer"
    return response
