"""Export a built dataset as a LeRobotDataset v3.0 folder (images, no videos).

Layout written (LeRobot ``CODEBASE_VERSION = "v3.0"``):

- ``meta/info.json``: codebase_version, fps, totals, ``data_path`` =
  ``data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet``, ``video_path`` null, features;
- ``meta/stats.json``: min/max/mean/std/count per feature (images per channel, in [0, 1]);
- ``meta/tasks.parquet``: one task, "avoid obstacles" (columns ``task_index``, ``task``);
- ``meta/episodes/chunk-000/file-000.parquet``: one episode per source session, with its
  ``dataset_from_index``/``dataset_to_index`` and data file;
- ``data/chunk-000/file-000.parquet``: one row per frame: ``observation.images.color`` (PNG
  bytes, RGB), ``observation.images.depth`` (16-bit PNG bytes, mm), ``action`` = [angular
  velocity], ``timestamp`` (true capture time since the episode start, not frame/fps),
  ``frame_index``, ``episode_index``, ``index``, ``task_index``; plus ``steerlab.split``.
- ``meta/steerlab.json``: our card and the per-frame split (LeRobot splits are by episode).

Needs ``pyarrow`` (``pip install pyarrow``); without it this raises a clear error.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASK = "avoid obstacles"


class ExportUnavailable(RuntimeError):
    """A dependency of the export is missing."""


def _pyarrow() -> Any:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ExportUnavailable("the LeRobot export needs pyarrow: pip install pyarrow") from None
    return pa, pq


def _img_stats(arr: np.ndarray, rows: np.ndarray, scale: float) -> dict[str, Any]:
    x = arr[rows].astype(np.float64) / scale
    axes = tuple(range(x.ndim - 1)) if x.ndim == 4 else tuple(range(x.ndim))

    def ch(v: Any) -> list[list[list[float]]]:  # LeRobot's (C, 1, 1) image stats
        return [[[float(a)]] for a in np.atleast_1d(v)]

    return {"min": ch(x.min(axis=axes)), "max": ch(x.max(axis=axes)), "mean": ch(x.mean(axis=axes)),
            "std": ch(x.std(axis=axes)), "count": [len(rows)]}


def export_lerobot(dataset_dir: Path, out: Path, fps: int = 30, robot_type: str = "steerlab-diffdrive",
                   stats_sample: int = 512) -> dict[str, Any]:  # fmt: skip
    """Write ``out`` (must not exist) from the dataset folder; return a summary."""
    import cv2

    pa, pq = _pyarrow()
    dataset_dir, out = Path(dataset_dir), Path(out)
    if out.exists():
        raise FileExistsError(f"{out} already exists")
    card = json.loads((dataset_dir / "card.json").read_text())
    color = np.load(dataset_dir / "color.npy", mmap_mode="r")
    depth = np.load(dataset_dir / "depth.npy", mmap_mode="r")
    labels = np.load(dataset_dir / "labels.npy")
    with np.load(dataset_dir / "splits.npz") as z:
        splits = {k: z[k] for k in ("train", "val", "test")}
    with np.load(dataset_dir / "frames.npz") as z:
        sess, cap = z["session"], z["capture_ns"]
    n, size = len(labels), int(color.shape[1])
    split_of = np.empty(n, dtype=object)
    for k, v in splits.items():
        split_of[v] = k
    tmp = out.with_name(f".{out.name}.part")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "data/chunk-000").mkdir(parents=True)
    (tmp / "meta/episodes/chunk-000").mkdir(parents=True)
    # episodes: maximal runs of one session (rows are grouped by session)
    starts = np.flatnonzero(np.r_[True, sess[1:] != sess[:-1]])
    ends = np.r_[starts[1:], n]
    episode = np.zeros(n, np.int64)
    frame_index = np.zeros(n, np.int64)
    timestamp = np.zeros(n, np.float32)
    for e, (a, b) in enumerate(zip(starts, ends)):
        episode[a:b] = e
        frame_index[a:b] = np.arange(b - a)
        timestamp[a:b] = (cap[a:b] - cap[a]) / 1e9
    png_c = [cv2.imencode(".png", cv2.cvtColor(np.asarray(color[i]), cv2.COLOR_RGB2BGR))[1].tobytes() for i in range(n)]
    png_d = [cv2.imencode(".png", np.asarray(depth[i]))[1].tobytes() for i in range(n)]
    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    table = pa.table({
        "observation.images.color": pa.array([{"bytes": b, "path": None} for b in png_c], type=image_type),
        "observation.images.depth": pa.array([{"bytes": b, "path": None} for b in png_d], type=image_type),
        "action": pa.array([[float(x)] for x in labels], type=pa.list_(pa.float32(), 1)),
        "timestamp": pa.array(timestamp, type=pa.float32()),
        "frame_index": pa.array(frame_index, type=pa.int64()),
        "episode_index": pa.array(episode, type=pa.int64()),
        "index": pa.array(np.arange(n), type=pa.int64()),
        "task_index": pa.array(np.zeros(n, np.int64), type=pa.int64()),
        "steerlab.split": pa.array(split_of.tolist(), type=pa.string()),
    })  # fmt: skip
    pq.write_table(table, tmp / DATA_PATH.format(chunk_index=0, file_index=0))
    ep_table = pa.table({
        "episode_index": pa.array(np.arange(len(starts)), type=pa.int64()),
        "tasks": pa.array([[TASK]] * len(starts), type=pa.list_(pa.string())),
        "length": pa.array(ends - starts, type=pa.int64()),
        "data/chunk_index": pa.array(np.zeros(len(starts), np.int64)),
        "data/file_index": pa.array(np.zeros(len(starts), np.int64)),
        "dataset_from_index": pa.array(starts.astype(np.int64)),
        "dataset_to_index": pa.array(ends.astype(np.int64)),
        "steerlab.session": pa.array([card["sessions"][int(sess[a])]["id"] for a in starts], type=pa.string()),
    })  # fmt: skip
    pq.write_table(ep_table, tmp / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": pa.array([0], type=pa.int64()), "task": pa.array([TASK])}),
                   tmp / "meta/tasks.parquet")

    def img(c: int) -> dict[str, Any]:
        return {"dtype": "image", "shape": [size, size, c], "names": ["height", "width", "channels"]}

    features = {
        "observation.images.color": img(3),
        "observation.images.depth": {**img(1), "info": {"unit": "mm", "bit_depth": 16, "invalid": 0}},
        "action": {"dtype": "float32", "shape": [1], "names": ["angular_velocity"]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": len(starts),
        "total_frames": n, "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200, "fps": int(fps), "splits": {"train": f"0:{len(starts)}"},
        "data_path": DATA_PATH, "video_path": None, "features": features,
    }  # fmt: skip
    sample = np.linspace(0, n - 1, min(n, stats_sample)).astype(np.int64)
    stats = {
        "observation.images.color": _img_stats(color, sample, 255.0),
        "observation.images.depth": _img_stats(depth[..., None] if depth.ndim == 3 else depth, sample, 1.0),
        "action": {"min": [float(labels.min())], "max": [float(labels.max())], "mean": [float(labels.mean())],
                   "std": [float(labels.std())], "count": [n]},
    }  # fmt: skip
    (tmp / "meta/info.json").write_text(json.dumps(info, indent=2))
    (tmp / "meta/stats.json").write_text(json.dumps(stats, indent=2))
    (tmp / "meta/steerlab.json").write_text(json.dumps({"card": card, "splits": {k: v.tolist() for k, v in splits.items()}}))
    os.replace(tmp, out)
    return {"format": "lerobot", "path": str(out), "frames": n, "episodes": len(starts), "codebase_version": CODEBASE_VERSION}
