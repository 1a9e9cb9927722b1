"""The server's routers, one module per resource.

Each module named in :data:`ROUTER_MODULES` exposes ``router`` (prefix ``/api/<resource>``)
and may expose ``ws_router`` for WebSocket endpoints under ``/ws/`` (and ``page_router`` for
top-level pages such as ``/login``). Keep endpoints under ``/api/`` and ``/ws/``: the auth
middleware treats every other path as a public static file. Add a module here to
mount it; :func:`server.app.create_app` includes them in this order. Routers never import each
other: what several of them share (the services, the curation library, error mapping) is here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any, TypeVar

from fastapi import Depends, HTTPException, Request, WebSocket
from fastapi.requests import HTTPConnection
from fastapi import Path as PathParam

from server.services import Services

T = TypeVar("T")

JobId = Annotated[int, PathParam(ge=1, le=2**63 - 1, description="a job id (SQLite INTEGER range)")]

ROUTER_MODULES: list[str] = [
    "health", "auth", "steering", "robots", "control", "live", "recording", "system",  # the server, driving, recording
    "sessions", "datasets",  # curate
    "runs", "jobs",  # learn
    "deploy",  # deploy
    "foxglove_relay",  # Foxglove live
]


def services_of(conn: HTTPConnection) -> Services:
    """The app's :class:`~server.services.Services`, or 503 while the server starts."""
    services: Services | None = conn.app.state.services
    if services is None:
        raise HTTPException(503, "server is starting")
    return services


ServicesDep = Annotated[Services, Depends(services_of)]
"""A route's ``s: ServicesDep`` parameter: the app's services (503 while the server starts)."""


def same_origin(ws: WebSocket) -> bool:
    """Whether a WebSocket may be accepted: no ``Origin`` (a script, not a browser) or the
    page's own origin. Browsers let any web page open a WebSocket to 127.0.0.1; without this
    check a page on another site could drive the robot (cross-site WebSocket hijacking). The
    check is the auth middleware's own (:func:`server.auth.origin_ok`), so there is one."""
    from server.auth import origin_ok

    return origin_ok({"origin": ws.headers.get("origin", ""), "host": ws.headers.get("host", "")})


SLOT_KEY = "steerlab.socket_slot"
TOO_MANY_SOCKETS = 1008  # close code past Settings.max_sockets_per_user, with a reason


def socket_owner(ws: WebSocket) -> str:
    """Who a socket counts against: its token (or the token its session came from), its
    session's name, or with auth off its client address."""
    from server.auth import principal_from

    p = principal_from(ws)
    if p.kid is not None:
        return f"token:{p.kid}"
    if p.via == "open":
        return f"addr:{ws.client.host if ws.client else '?'}"
    return f"{p.via}:{p.name}"


async def admit_robot_socket(ws: WebSocket, robot_id: str, subprotocol: str | None = None) -> Any:
    """Accept a robot's WebSocket and return the services, or close it and return None.

    Closes with 1008 (policy violation) for a bad robot id, another site's page, or a user
    already holding ``max_sockets_per_user`` robot sockets (the reason says which), and 1013
    (try again later) while the server is still starting. A socket the middleware signed in
    by an explicit ``?token=`` (:data:`server.auth.QUERY_TOKEN_KEY`) may come from any page:
    no browser adds that credential by itself. An admitted socket holds a slot until
    :func:`release_robot_socket`.
    """
    from robot_agent.protocol import validate_robot_id
    from server.auth import QUERY_TOKEN_KEY

    try:
        validate_robot_id(robot_id)
    except ValueError:
        await ws.close(code=1008)
        return None
    if not same_origin(ws) and not ws.scope.get(QUERY_TOKEN_KEY):
        await ws.close(code=1008)
        return None
    services = ws.app.state.services
    if services is None:
        await ws.close(code=1013)
        return None
    owner, cap = socket_owner(ws), services.settings.max_sockets_per_user
    await ws.accept(subprotocol=subprotocol)
    if services.user_sockets.get(owner, 0) >= cap:
        await ws.close(code=TOO_MANY_SOCKETS, reason=f"too many sockets: at most {cap} per user")
        return None
    services.user_sockets[owner] = services.user_sockets.get(owner, 0) + 1
    ws.scope[SLOT_KEY] = owner
    return services


def release_robot_socket(ws: WebSocket, services: Any) -> None:
    """Give back the slot :func:`admit_robot_socket` took (call in the handler's ``finally``)."""
    owner = ws.scope.pop(SLOT_KEY, None)
    if owner is not None:
        left = services.user_sockets.get(owner, 1) - 1
        if left > 0:
            services.user_sockets[owner] = left
        else:
            services.user_sockets.pop(owner, None)


def check_robot_id(robot_id: str) -> str:
    """Validate a robot id from a path, as a 422 instead of a 500."""
    from robot_agent.protocol import validate_robot_id

    try:
        return validate_robot_id(robot_id)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None


MAX_PATH_PARAM = 256


def check_path_params(request: Request) -> None:
    """Every router's guard (see :func:`server.app.create_app`): a path parameter is at most
    :data:`MAX_PATH_PARAM` characters and holds no control characters (``%00``), so no id
    reaches a file system call that would fail with "name too long" or "embedded null byte"."""
    for name, value in request.path_params.items():
        if isinstance(value, str) and (len(value) > MAX_PATH_PARAM or any(ord(c) < 32 or ord(c) == 127 for c in value)):
            raise HTTPException(422, f"{name}: at most {MAX_PATH_PARAM} characters, no control characters")


def library(request: Request) -> Any:
    """The app's curation :class:`~server.curate.library.Library` (owned by the services)."""
    return services_of(request).library


def http_errors(fn: Callable[[], T]) -> T:
    """Run ``fn`` and turn curation errors into HTTP errors with their message."""
    from server.curate.edit_rules import EditError
    from server.curate.session_export import ExportError
    from server.curate.frames import MissingTopics, RecordingCorrupt, RecordingMissing
    from server.curate.importer import ImportError_
    from server.curate.library import SessionNotFound, SessionStateError

    try:
        return fn()
    except SessionNotFound as exc:
        raise HTTPException(404, str(exc)) from None
    except RecordingMissing as exc:
        raise HTTPException(404, f"recording file missing: {exc}") from None
    except (RecordingCorrupt, MissingTopics, EditError, ImportError_) as exc:
        raise HTTPException(422, str(exc)) from None
    except (SessionStateError, ExportError) as exc:
        raise HTTPException(409, str(exc)) from None
    except IndexError as exc:
        raise HTTPException(404, str(exc)) from None
    except ValueError as exc:
        raise HTTPException(400, str(exc)) from None
