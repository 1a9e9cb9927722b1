"""Server settings and the layout of the data directory.

Settings come from the CLI and from ``STEERLAB_*`` environment variables; there is no
module-level settings object: :func:`server.app.create_app` takes one.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from robot_agent.zenoh_config import DEFAULT_ENDPOINT, ZenohSettings


@dataclass
class DataDir:
    """Paths inside one steerlab data directory (default ``./steerlab-data``)."""

    root: Path

    @property
    def catalog(self) -> Path:
        return self.root / "catalog.db"

    @property
    def recordings(self) -> Path:
        return self.root / "recordings"

    @property
    def trash(self) -> Path:
        return self.root / "trash"

    @property
    def datasets(self) -> Path:
        return self.root / "datasets"

    @property
    def runs(self) -> Path:
        return self.root / "runs"

    @property
    def exports(self) -> Path:
        return self.root / "exports"

    @property
    def imports(self) -> Path:
        """Files put here (by scp, a share, a USB stick) can be imported through the API; no
        other path on the server can, so a login cannot be used to read the server's disk."""
        return self.root / "imports"

    @property
    def cache(self) -> Path:
        """Derived data that can be rebuilt at any time (frame indexes of recordings)."""
        return self.root / "cache"

    @property
    def tmp(self) -> Path:
        """Scratch space on the same filesystem, so that finished work can be renamed into place."""
        return self.root / "tmp"

    def ensure(self) -> "DataDir":
        """Create the folders, readable by the owner only: recordings hold camera video.
        An existing root is narrowed to 0700 too, which closes everything under it."""
        for p in (self.root, self.recordings, self.trash, self.datasets, self.runs, self.exports, self.imports, self.cache,
                  self.tmp):
            p.mkdir(mode=0o700, parents=True, exist_ok=True)
        if self.root.stat().st_mode & 0o077:
            os.chmod(self.root, 0o700)
        return self


def _env(name: str, default: str) -> str:
    return os.environ.get(f"STEERLAB_{name}", default)


DEFAULT_DATA_DIR = Path("./steerlab-data")
"""Where data lives when neither ``--data-dir`` nor ``STEERLAB_DATA_DIR`` says otherwise."""


def default_data_dir() -> Path:
    """``$STEERLAB_DATA_DIR``, else :data:`DEFAULT_DATA_DIR`: the one place either is read."""
    return Path(_env("DATA_DIR", str(DEFAULT_DATA_DIR)))


def _opt_int(value: str) -> int | None:
    return int(value) if value.strip() else None


def _list(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


@dataclass
class Settings:
    """Everything the server process is configured with."""

    data_dir: Path = field(default_factory=default_data_dir)
    host: str = field(default_factory=lambda: _env("HOST", "127.0.0.1"))
    port: int = field(default_factory=lambda: int(_env("PORT", "8000")))
    zenoh: ZenohSettings = field(default_factory=lambda: ZenohSettings(listen=[_env("ZENOH_LISTEN", DEFAULT_ENDPOINT)]))
    operator_timeout_s: float = 0.5
    command_rate_hz: float = 20.0
    recorder_queue: int = 512
    # Job processes run at once (training, evaluation, dataset builds...); the rest wait in the queue.
    max_parallel_jobs: int = 1
    # Login required (server/auth.py): on unless STEERLAB_AUTH=0 or ``auth=False`` (``--no-auth``),
    # so an app built without thinking about it is never open to the whole network.
    auth: bool = field(default_factory=lambda: _env("AUTH", "1") != "0")
    # A robot whose liveliness token is gone, or that sent no State for robot_lost_s, is lost:
    # the server stops driving it (the operator must say go again) and marks its recording;
    # a recording whose robot stays lost for recording_lost_timeout_s is ended.
    robot_lost_s: float = 2.0
    recording_lost_timeout_s: float = 30.0
    # glibc malloc arenas (server/memory.py): a few keep memory flat over long recordings; 0 = default.
    malloc_arena_max: int = field(default_factory=lambda: int(_env("MALLOC_ARENA_MAX", "2")))
    token: str | None = field(default_factory=lambda: os.environ.get("STEERLAB_TOKEN") or None, repr=False)
    # Limits against clients that hold connections (server/connections.py): 0 = half the
    # open-files limit. A request head must be complete within header_timeout_s.
    max_connections: int = field(default_factory=lambda: int(_env("MAX_CONNECTIONS", "0")))
    header_timeout_s: float = 10.0
    # Live-frame and control sockets one user (token or session) may hold at once.
    max_sockets_per_user: int = field(default_factory=lambda: int(_env("MAX_SOCKETS_PER_USER", "32")))
    # Reverse proxies whose X-Forwarded-For is trusted; none by default (docs/server.md).
    trusted_proxies: list[str] = field(default_factory=lambda: _list(_env("TRUSTED_PROXIES", "")))
    # Foxglove live (server/foxglove_live.py): None = off; else the loopback port of the SDK's
    # server (0 = any free port). Users connect through /ws/foxglove/<robot> (docs/server.md).
    foxglove_port: int | None = field(default_factory=lambda: _opt_int(_env("FOXGLOVE_PORT", "")))
    # Host names (besides IP literals and localhost) the server answers to: DNS rebinding guard.
    allowed_hosts: list[str] = field(default_factory=lambda: _list(_env("ALLOWED_HOSTS", "")))

    @property
    def paths(self) -> DataDir:
        return DataDir(Path(self.data_dir))
