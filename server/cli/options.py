"""Options every command shares: ``--data-dir`` and opening that directory.

There is one ``--data-dir`` option for all commands; its default is
:func:`server.settings.default_data_dir` (``$STEERLAB_DATA_DIR``, else ``./steerlab-data``), so
the server, the CLI and the job processes agree on where data lives.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, TypeVar

import click

from server.catalog import Catalog
from server.settings import DataDir, default_data_dir

F = TypeVar("F", bound=Callable[..., Any])


def _resolve(ctx: click.Context, param: click.Parameter, value: Path | None) -> Path:
    return Path(value) if value is not None else default_data_dir()


def data_dir_option(fn: F) -> F:
    """``--data-dir DIR`` (default ``$STEERLAB_DATA_DIR`` or ``./steerlab-data``); the command gets a :class:`Path`."""
    return click.option(
        "--data-dir",
        type=click.Path(file_okay=False, path_type=Path),
        default=None,
        callback=_resolve,
        help="steerlab data directory [default: $STEERLAB_DATA_DIR or ./steerlab-data].",
    )(fn)


def open_data_dir(data_dir: Path) -> tuple[DataDir, Catalog]:
    """The data directory (created if missing) and its migrated catalog."""
    paths = DataDir(Path(data_dir)).ensure()
    return paths, Catalog(paths.catalog)
