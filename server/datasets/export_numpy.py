"""Export a built dataset as plain files: NumPy arrays, PNG images and a CSV of labels.

``out/`` gets ``labels.npy``, ``splits.npz``, ``stats.json``, ``card.json`` (copies),
``frames.csv`` (row, split, session, frame_seq, capture_ns, label) and, per row,
``color/<row>.png`` (RGB) and ``depth/<row>.png`` (16-bit, mm, 0 = invalid). Anything that
reads PNG and CSV can use it; nothing steerlab-specific is needed.
"""

from __future__ import annotations

import csv
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable

import numpy as np

from server.datasets.files import partial_folder, require_files


def export_numpy(dataset_dir: Path, out: Path, workers: int = 2,
                 progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Write ``out`` (must not exist) from the dataset folder; return a summary.
    ``progress(done, total)`` is called as frames are written."""
    import cv2

    dataset_dir, out = Path(dataset_dir), Path(out)
    require_files(dataset_dir)
    if out.exists():
        raise FileExistsError(f"{out} already exists; remove it or give another folder with -o")
    tmp = partial_folder(out)
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "color").mkdir(parents=True)
    (tmp / "depth").mkdir()
    for name in ("labels.npy", "splits.npz", "stats.json", "card.json"):
        shutil.copy2(dataset_dir / name, tmp / name)
    color = np.load(dataset_dir / "color.npy", mmap_mode="r")
    depth = np.load(dataset_dir / "depth.npy", mmap_mode="r")
    labels = np.load(dataset_dir / "labels.npy")
    with np.load(dataset_dir / "splits.npz") as z:
        split_of = {int(i): k for k in ("train", "val", "test") for i in z[k]}
    with np.load(dataset_dir / "frames.npz") as z:
        sess, seq, cap = z["session"], z["frame_seq"], z["capture_ns"]
        ids = [str(s) for s in z["session_ids"]]

    def write(i: int) -> None:
        cv2.imwrite(str(tmp / "color" / f"{i:06d}.png"), cv2.cvtColor(np.asarray(color[i]), cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(tmp / "depth" / f"{i:06d}.png"), np.asarray(depth[i]))

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for done, _ in enumerate(pool.map(write, range(len(labels))), 1):
            if progress is not None:
                progress(done, len(labels))
    with open(tmp / "frames.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["row", "split", "session", "frame_seq", "capture_ns", "label"])
        for i in range(len(labels)):
            w.writerow([i, split_of[i], ids[int(sess[i])], int(seq[i]), int(cap[i]), f"{float(labels[i]):.6g}"])
    os.replace(tmp, out)
    return {"format": "numpy", "path": str(out), "frames": len(labels)}
