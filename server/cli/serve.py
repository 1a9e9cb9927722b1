"""``steerlab serve``: run the server (API, web UI, Zenoh listener) until Ctrl-C.

Also :class:`BackgroundServer`, the same server on a thread, for the demo, tests and
benchmarks. uvicorn turns SIGINT/SIGTERM into a clean lifespan shutdown: robots are stopped,
recordings closed, the Zenoh session closed.
"""

from __future__ import annotations

import logging
import socket
import threading
from pathlib import Path
from typing import Any

import click

from server.cli.options import data_dir_option

WS_MAX_SIZE = 64 * 1024
NO_AUTH_WARNING = ("WARNING: --no-auth: anyone who can reach this port can drive the robot and delete "
                   "recordings. Use it only on a machine nobody else can reach.")


def announce_login(app: Any, base_url: str, echo: Any = None) -> None:
    """Print how to sign in: a one-time link, and the operator token if it was made just now."""
    store = app.state.auth
    if store is None:
        return
    from server.auth import login_url

    echo = echo or (lambda text: click.echo(text, err=True))
    echo(f"  sign in (one-time link, valid 1 h): {login_url(base_url, store.issue_link('operator', 'operator'))}")
    if store.first_token is not None:
        echo(f"  operator token (shown once; store it, the server keeps only a hash): {store.first_token}")
        echo("  API clients: Authorization: Bearer <token>")
        store.first_token = None


def announce_foxglove(app: Any, base_url: str, robot_id: str = "<robot>", echo: Any = None) -> None:
    """Print the URL a Foxglove user opens, when Foxglove live is on."""
    services = getattr(app.state, "services", None)
    live = None if services is None else services.foxglove
    if app.state.settings.foxglove_port is None:
        return
    echo = echo or (lambda text: click.echo(text, err=True))
    if live is None:
        echo("  Foxglove live failed to start; see the log")
        return
    url = base_url.replace("http://", "ws://").replace("https://", "wss://") + f"/ws/foxglove/{robot_id}"
    echo(f"  Foxglove: Open connection -> Foxglove WebSocket -> {url}"
         + ("?token=<token>" if app.state.auth is not None else ""))


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _uvicorn_server(app: Any, settings: Any, log_level: str = "info") -> Any:
    import contextlib
    import signal

    import uvicorn

    from server.connections import ACCEPT_BATCH, default_max_connections, guarded_protocol, widen_listen_backlog

    class _Server(uvicorn.Server):
        """uvicorn.Server that signals when it is serving (startup done, socket bound), and
        treats SIGINT/SIGTERM as "shut down cleanly" without re-raising them afterwards (uvicorn
        re-raises, which turns a clean shutdown into a traceback or a kill by SIGTERM)."""

        def __init__(self, config: uvicorn.Config) -> None:
            super().__init__(config)
            self.ready = threading.Event()

        async def startup(self, sockets: Any = None) -> None:
            await super().startup(sockets)
            widen_listen_backlog(getattr(self, "servers", []))
            self.ready.set()

        @contextlib.contextmanager
        def capture_signals(self) -> Any:
            if threading.current_thread() is not threading.main_thread():
                yield
                return

            def on_signal(sig: int, frame: Any) -> None:
                # A second Ctrl-C skips waiting for open connections.
                self.force_exit = self.should_exit
                self.should_exit = True

            previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
            try:
                yield
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)

    # ws_ping keeps dead sockets from lingering; our own 0.5 s heartbeat does the safety part.
    # ws_max_size: no browser message is near 64 KiB; a bigger frame closes the socket (1009).
    # ws_per_message_deflate off: browsers offer it, and uvicorn would then deflate every live
    # frame (JPEG, which does not shrink) on the event loop; with 32 viewers that alone held
    # the loop most of the time and the operator's commands waited behind it.
    # http: uvicorn's h11 with a request-head timeout and a connection cap (server/connections.py).
    # backlog: asyncio's accept batch per loop iteration; the kernel's queue is widened after
    # start-up (server/connections.py: widen_listen_backlog), so bursts wait there.
    # Proxy headers (X-Forwarded-For) are trusted only from the configured proxies: uvicorn's
    # default trusts 127.0.0.1, which let any local client forge its address.
    # timeout_graceful_shutdown: open requests get 1 s at Ctrl-C, then the lifespan closes
    # recordings and jobs whatever is still open.
    from server.auth import RedactTokens

    for name in ("uvicorn.error", "uvicorn.access"):  # socket URLs may carry ?token= (Foxglove)
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactTokens) for f in logger.filters):
            logger.addFilter(RedactTokens())
    max_conn = settings.max_connections or default_max_connections()
    proxies = settings.trusted_proxies
    return _Server(uvicorn.Config(app, host=settings.host, port=settings.port, log_level=log_level, lifespan="on",
                                  http=guarded_protocol(max_conn, settings.header_timeout_s),
                                  ws_ping_interval=5.0, ws_ping_timeout=5.0, ws_max_size=WS_MAX_SIZE,
                                  ws_per_message_deflate=False,
                                  h11_max_incomplete_event_size=64 * 1024, timeout_keep_alive=5,
                                  timeout_graceful_shutdown=1, proxy_headers=bool(proxies), backlog=ACCEPT_BATCH,
                                  forwarded_allow_ips=",".join(proxies) if proxies else None))


class BackgroundServer:
    """Run ``create_app(settings)`` with uvicorn on a thread; ``with`` starts and stops it."""

    def __init__(self, settings: Any, log_level: str = "warning") -> None:
        from server.app import create_app

        self.settings = settings
        self.app = create_app(settings)
        self.server = _uvicorn_server(self.app, settings, log_level)
        self._thread = threading.Thread(target=self.server.run, name="uvicorn", daemon=True)

    @property
    def url(self) -> str:
        return f"http://{self.settings.host}:{self.settings.port}"

    @property
    def services(self) -> Any:
        return self.app.state.services

    def start(self, timeout: float = 20.0) -> "BackgroundServer":
        import time

        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.ready.wait(0.05):
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError("server failed to start; see the log")
        return self

    def stop(self, timeout: float = 20.0, unfreeze: bool = True) -> None:
        """Shut the server down. Its start-up heap goes back to the cycle collector, for a
        process that goes on (a test session, a benchmark); ``unfreeze=False`` where the process
        ends next (``steerlab demo``): that spares it a last full collection (server/memory.py)."""
        from server.memory import unfreeze_heap

        self.server.should_exit = True
        if self._thread.is_alive():
            self._thread.join(timeout)
        if unfreeze:
            unfreeze_heap()

    def __enter__(self) -> "BackgroundServer":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def build_settings(data_dir: Path | None, host: str | None, port: int | None, listen: tuple[str, ...],
                   connect: tuple[str, ...], zenoh_config: Path | None, auth: bool = True,
                   trusted_proxies: tuple[str, ...] = (), allowed_hosts: tuple[str, ...] = (),
                   foxglove: int | None = None) -> Any:
    """Settings from the environment, overridden by whatever the command line gave. Login is
    required unless ``auth`` is False (``--no-auth``)."""
    from server.settings import Settings

    s = Settings()
    s.auth = auth
    if data_dir is not None:
        s.data_dir = data_dir
    if host is not None:
        s.host = host
    if port is not None:
        s.port = port
    if listen:
        s.zenoh.listen = list(listen)
    if connect:
        s.zenoh.connect = list(connect)
        if not listen:
            s.zenoh.listen = []
    if zenoh_config is not None:
        s.zenoh.config_file = zenoh_config
    if trusted_proxies:
        s.trusted_proxies = list(trusted_proxies)
    if allowed_hosts:
        s.allowed_hosts = [*s.allowed_hosts, *allowed_hosts]
    if foxglove is not None:
        s.foxglove_port = foxglove
    return s


def foxglove_option(fn: Any) -> Any:
    """``--foxglove [PORT]``, shared by ``serve`` and ``demo``."""
    return click.option(
        "--foxglove", type=click.IntRange(0, 65535), is_flag=False, flag_value=0, default=None, metavar="[PORT]",
        help="Serve the live streams to Foxglove at /ws/foxglove/<robot> (same login). PORT: the loopback port of "
             "the foxglove-sdk server behind it [env STEERLAB_FOXGLOVE_PORT; any free port].")(fn)


@click.command()
@data_dir_option
@click.option("--host", help="HTTP host [env STEERLAB_HOST, 127.0.0.1].")
@click.option("--port", type=int, help="HTTP port [env STEERLAB_PORT, 8000].")
@click.option("--listen", multiple=True, help="Zenoh endpoint to listen on [env STEERLAB_ZENOH_LISTEN, tcp/127.0.0.1:7447].")
@click.option("--connect", multiple=True, help="Zenoh endpoint to connect to (a router), instead of listening.")
@click.option("--zenoh-config", type=click.Path(exists=True, path_type=Path), help="A Zenoh JSON5 config file.")
@click.option("--log-level", default="info", type=click.Choice(["debug", "info", "warning", "error"]))
@click.option("--no-auth", is_flag=True, help="Serve without login (anyone who reaches the port can drive). Not for shared networks.")
@click.option("--trusted-proxy", "trusted_proxies", multiple=True,
              help="Address of a reverse proxy whose X-Forwarded-For/-Proto to trust [env STEERLAB_TRUSTED_PROXIES]; none by default.")
@click.option("--allowed-host", "allowed_hosts", multiple=True,
              help="A host name the server is reached by, besides IP addresses and localhost [env STEERLAB_ALLOWED_HOSTS].")
@foxglove_option
def serve(data_dir: Path, host: str | None, port: int | None, listen: tuple[str, ...],
          connect: tuple[str, ...], zenoh_config: Path | None, log_level: str, no_auth: bool,
          trusted_proxies: tuple[str, ...], allowed_hosts: tuple[str, ...], foxglove: int | None) -> None:
    """Run the steerlab server: web UI, JSON API (/docs) and the Zenoh side."""
    from server.app import create_app

    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    settings = build_settings(data_dir, host, port, listen, connect, zenoh_config, auth=not no_auth,
                              trusted_proxies=trusted_proxies, allowed_hosts=allowed_hosts, foxglove=foxglove)
    if no_auth:
        click.secho(NO_AUTH_WARNING, fg="red", bold=True, err=True)
    app = create_app(settings)
    base = f"http://{settings.host}:{settings.port}"

    def on_ready(a: Any) -> None:
        """Once the server is up: print where to sign in and how to reach Foxglove."""
        announce_login(a, base)
        announce_foxglove(a, base)

    app.state.on_ready = on_ready
    server = _uvicorn_server(app, settings, log_level)
    click.echo(f"steerlab server on {base}  (data: {settings.data_dir})")
    server.run()
