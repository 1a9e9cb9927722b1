"""The files a built dataset folder holds, a check that names what is missing and how to fix it, and
where an export is written until it is complete."""

from __future__ import annotations

from pathlib import Path

FILES = ("color.npy", "depth.npy", "labels.npy", "splits.npz", "stats.json", "card.json", "frames.npz")


def partial_folder(out: Path) -> Path:
    """Where an export to ``out`` is written before it is renamed into place (``.<name>.part``
    beside it), so that an unfinished export never looks like a finished one."""
    return Path(out).with_name(f".{Path(out).name}.part")


def require_files(dataset_dir: Path, names: tuple[str, ...] = FILES) -> None:
    """Raise FileNotFoundError with one line naming the missing files and the command that rebuilds them."""
    dataset_dir = Path(dataset_dir)
    missing = [n for n in names if not (dataset_dir / n).exists()]
    if missing:
        raise FileNotFoundError(f"dataset {dataset_dir.name} is missing {', '.join(missing)} in {dataset_dir}; rebuild it with "
                                f"`steerlab dataset build --from-card {dataset_dir.name}`")
