"""Where closed-loop results live, and how the server names them.

Every evaluation writes one folder (``summary.json``, ``report.html``, ``figures/`` with its
``figures.json`` manifest, ``figures.zip``). Those under ``<data>/closedloop/`` are the
*results* the server serves by folder name (``/api/deploy/results/{name}/...``): ``job-<id>``
for the server's jobs, a timestamp for the CLI's. A folder given with ``--out`` elsewhere is
not served.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

RESULTS_DIR = "closedloop"
FIGURES_DIR = "figures"
"""A result's figures as SVG, PDF and 300 dpi PNG, with ``figures.json``."""
FIGURES_ZIP = "figures.zip"
"""The same figures zipped (the report's "Download the figures" link)."""
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$"
"""A result's name: its folder's name (no path separators, no leading dot)."""


def results_root(data_dir: Path) -> Path:
    """``<data>/closedloop/``: the folder whose subfolders are the served results."""
    return Path(data_dir) / RESULTS_DIR


def result_dir(data_dir: Path, name: str) -> Path | None:
    """The folder of result ``name``, or None when there is no such result (or the name is not one)."""
    if not re.match(NAME_PATTERN, name):
        return None
    root = results_root(data_dir)
    d = root / name
    try:
        inside = d.is_dir() and d.resolve().parent == root.resolve()
    except OSError:
        return None
    return d if inside else None


def result_name(data_dir: Path, report: str | Path | None) -> str | None:
    """The name of the result whose report is ``report`` (a run's ``closedloop.json`` keeps that
    path), or None when the report is not in a served result folder."""
    if not report or not isinstance(report, (str, Path)):  # closedloop.json is read as it is
        return None
    folder = Path(report).parent
    return folder.name if result_dir(data_dir, folder.name) is not None and folder.resolve() == (
        results_root(data_dir) / folder.name).resolve() else None


def figure_manifest(folder: Path) -> list[dict[str, Any]] | None:
    """The result's ``figures/figures.json`` (name, title, caption, files per figure), or None
    when it has none (still running, failed, or written before figures were saved)."""
    try:
        data = json.loads((folder / FIGURES_DIR / "figures.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, list) or not all(isinstance(f, dict) and isinstance(f.get("files"), list) for f in data):
        return None
    return data
