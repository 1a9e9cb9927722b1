"""The dataset export formats, one place for the CLI, the routes and the export job.

``lerobot`` (LeRobot v3.0, needs pyarrow and pandas) and ``numpy`` (NumPy arrays, PNG images,
a CSV of labels). Each writer takes ``(dataset_dir, out, progress=)`` and counts frames (the
LeRobot one counts images: colour, then depth). The writers are imported when one is used.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from server.settings import DataDir

FORMATS = ("lerobot", "numpy")
Progress = Callable[[int, int], None]


def export_folder(paths: DataDir, dataset_id: str, fmt: str) -> Path:
    """Where the server (and, by default, the CLI) exports a dataset: ``<data>/exports/<id>-<format>``."""
    return paths.exports / f"{dataset_id}-{fmt}"


def check_format(fmt: str) -> None:
    """Raise ValueError for an unknown format, and ExportUnavailable when the format's packages
    are missing (so a request can be refused before an export job is queued)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; use {' or '.join(FORMATS)}")
    if fmt == "lerobot":
        from server.datasets.export_lerobot import check_dependencies

        check_dependencies()


def export_dataset(fmt: str, dataset_dir: Path, out: Path, progress: Progress | None = None) -> dict[str, Any]:
    """Write ``out`` (must not exist) in ``fmt`` from a built dataset folder; return its summary."""
    check_format(fmt)
    if fmt == "lerobot":
        from server.datasets.export_lerobot import export_lerobot

        return export_lerobot(dataset_dir, out, progress=progress)
    from server.datasets.export_numpy import export_numpy

    return export_numpy(dataset_dir, out, progress=progress)
