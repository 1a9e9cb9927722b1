"""The FastAPI application factory.

``create_app(settings)`` builds the app and nothing else: no Zenoh session, no database and no
thread exists until the lifespan starts, and the lifespan closes all of them (robots stopped
first). :class:`~server.auth.AuthMiddleware` wraps the whole app: with ``settings.auth`` every
``/api`` and ``/ws`` request needs a login, and every WebSocket's ``Origin`` is checked always.
``app.state.on_ready(app)``, if set, runs once the lifespan is up (the CLIs print the sign-in
link from it). Routers come from :data:`server.routes.ROUTER_MODULES`; the web UI is served from
``web/`` as static files, with no build step.
"""

from __future__ import annotations

import importlib
import logging
import sys
from contextlib import asynccontextmanager
from pathlib import Path
from typing import AsyncIterator

from fastapi import Depends, FastAPI
from fastapi.staticfiles import StaticFiles

from server.auth import AuthMiddleware
from server.errors import install_error_handlers
from server.routes import ROUTER_MODULES, check_path_params
from server.services import close_services, open_services
from server.settings import Settings

log = logging.getLogger(__name__)


def web_root() -> Path | None:
    """The ``web/`` folder: next to the package in a checkout, or under ``share/`` when installed."""
    for candidate in (Path(__file__).resolve().parent.parent / "web", Path(sys.prefix) / "share" / "steerlab" / "web"):
        if (candidate / "index.html").is_file():
            return candidate
    return None


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the steerlab server app for ``settings`` (defaults from the environment)."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        import asyncio

        from server.connections import quiet_accept_errors
        from server.memory import freeze_startup_heap

        quiet_accept_errors(asyncio.get_running_loop())
        if settings.auth:
            from server.auth import AuthStore

            settings.paths.ensure()
            app.state.auth = AuthStore.open(settings.data_dir, settings.token)
        services = await open_services(settings)
        app.state.services = services
        hook = app.state.on_ready
        if hook is not None:
            hook(app)
        # What the first requests would import on the event loop (anyio's backend runs every
        # sync route on a thread; to_thread's pool), imported now, and frozen with the rest.
        import anyio._backends._asyncio  # noqa: F401
        import concurrent.futures.thread  # noqa: F401

        freeze_startup_heap()  # full GC pauses walk only what came after start-up (server/memory.py)
        try:
            yield
        finally:
            await close_services(services)

    app = FastAPI(
        title="steerlab",
        summary="Collect, curate, learn and deploy end-to-end obstacle avoidance.",
        version=_version(),
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.auth = None
    app.state.services = None  # set while the lifespan runs; routes answer 503 before
    app.state.on_ready = None
    # Wraps everything, the static files and every router included: login, roles and the
    # Origin check of every WebSocket (server/auth.py).
    app.add_middleware(AuthMiddleware, enabled=settings.auth, store_of=lambda scope: scope["app"].state.auth,
                       allowed_hosts=allowed_hosts(settings))
    install_error_handlers(app)
    for name in ROUTER_MODULES:
        module = importlib.import_module(f"server.routes.{name}")
        app.include_router(module.router, dependencies=[Depends(check_path_params)])
        for extra in ("ws_router", "page_router"):
            extra_router = getattr(module, extra, None)
            if extra_router is not None:
                app.include_router(extra_router)
    root = web_root()
    if root is not None:
        app.mount("/", StaticFiles(directory=root, html=True), name="web")
    else:
        log.warning("web/ not found: serving the API only")
    return app


def allowed_hosts(settings: Settings) -> list[str]:
    """Names a request's ``Host`` may give besides IP literals and localhost: the configured
    host, this machine's names, and ``settings.allowed_hosts``."""
    import socket

    names = [settings.host, socket.gethostname(), socket.getfqdn(), *settings.allowed_hosts]
    return [n for n in names if n]


def _version() -> str:
    from robot_agent import software_version

    return software_version()
