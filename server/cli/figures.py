"""``--figures DIR`` and ``--format``: where the commands that draw figures (``report``,
``closedloop``, ``eval --closed-loop``) also put them, as SVG, PDF and 300 dpi PNG.

The figures are drawn once, by the report that owns them (:mod:`server.learn.report`,
:mod:`server.closedloop.report`); these helpers check the folder before the long work starts
(so a bad folder is one line at once, not a traceback after the evaluation) and copy the drawn
files of the asked formats into it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Callable, TypeVar

import click

from server.plots import parse_formats

F = TypeVar("F", bound=Callable[..., Any])


def _formats(_ctx: click.Context, _param: click.Parameter, value: str) -> tuple[str, ...]:
    try:
        return parse_formats(value)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


def figures_options(help_dir: str) -> Callable[[F], F]:
    """``--figures DIR`` (``figures_dir``: a Path or None) and ``--format`` (``formats``: a tuple)."""

    def decorate(fn: F) -> F:
        fn = click.option("--format", "formats", default="svg,pdf,png", show_default=True, callback=_formats,
                          help="figure formats for --figures: a comma list of svg, pdf, png (PNG at 300 dpi).")(fn)
        return click.option("--figures", "figures_dir", type=click.Path(path_type=Path), default=None, help=help_dir)(fn)

    return decorate


def prepare_figures_dir(path: Path) -> Path:
    """Create the ``--figures`` folder (and its parents) and check that files can be written there;
    a one-line :class:`click.ClickException` naming the problem otherwise."""
    if path.exists() and not path.is_dir():
        raise click.ClickException(f"--figures {path} is a file; name a folder (it is created if missing)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise click.ClickException(f"--figures {path}: cannot create the folder ({exc.strerror or exc}); "
                                   "name a folder you can write to") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise click.ClickException(f"--figures {path}: the folder is not writable; name a folder you can write to")
    return path


def copy_figures(src: Path, dst: Path, formats: tuple[str, ...]) -> list[Path]:
    """Copy the figure files of the given formats from a figures folder to ``dst``; return the copies."""
    prepare_figures_dir(dst)
    return [Path(shutil.copy2(p, dst / p.name)) for p in sorted(src.iterdir()) if p.suffix.lstrip(".") in formats]
