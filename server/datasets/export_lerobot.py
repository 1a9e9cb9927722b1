"""Export a built dataset as a LeRobotDataset v3.0 folder (images, no videos).

Layout written (LeRobot ``CODEBASE_VERSION = "v3.0"``, as LeRobot 0.4 reads it):

- ``meta/info.json``: codebase_version, fps (the recordings' rate), totals, ``data_path`` =
  ``data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet``, ``video_path`` null, and the
  features; a ``shape [1]`` feature is a plain scalar column, as LeRobot maps it; depth has
  ``info.is_depth_map``;
- ``meta/stats.json``: min/max/mean/std/count and q01..q99 per feature (images per channel,
  colour in [0, 1], depth in mm);
- ``meta/tasks.parquet``: one task, "avoid obstacles", as the index of a ``task_index`` column;
- ``meta/episodes/chunk-000/file-000.parquet``: one row per episode with its data and metadata
  file indices, ``dataset_from_index``/``dataset_to_index``, ``stats/<feature>/<stat>`` and the
  source session (``steerlab.session``). An episode is a run of evenly spaced frames of one
  session: every gap (lost frames, an excluded range) starts a new one, because LeRobot
  resolves ``delta_timestamps`` by frame index;
- ``data/chunk-000/file-000.parquet``: one row per frame: ``observation.images.color`` (PNG
  bytes, RGB), ``observation.images.depth`` (16-bit PNG bytes, mm), ``action`` (angular
  velocity, float32), ``timestamp`` (capture time since the episode start), ``frame_index``,
  ``episode_index``, ``index``, ``task_index``: exactly the columns ``info.json`` declares;
- ``meta/steerlab.json``: our card, the per-frame split and each episode's session and splits
  (LeRobot splits are by episode; ours are per frame).

Needs ``pyarrow`` and ``pandas`` (``pip install steerlab[lerobot]``); without it this raises a clear error.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Callable

import numpy as np

from server.datasets import lerobot_stats as S
from server.datasets.files import partial_folder, require_files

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


def check_dependencies() -> None:
    """Raise ExportUnavailable, naming the package, unless pyarrow and pandas can be imported."""
    _pyarrow()
    try:
        import pandas  # noqa: F401
    except ImportError:
        raise ExportUnavailable("the LeRobot export needs pandas: pip install pandas") from None


def episode_bounds(sess: np.ndarray, seq: np.ndarray, frame: np.ndarray, cap: np.ndarray,
                   period_ns: float) -> np.ndarray:
    """Row indices where an episode starts: a new session, or any gap in one.

    A gap is a frame-sequence or recording-index step other than one (lost frames, an excluded
    range) or a capture-time step over 1.5 frame periods. LeRobot resolves ``delta_timestamps``
    by frame index, so an episode must hold evenly spaced frames only.
    """
    n = len(sess)
    if n == 0:
        return np.zeros(0, np.int64)
    new = np.r_[True, (sess[1:] != sess[:-1]) | (np.diff(seq) != 1) | (np.diff(frame) != 1)
                | (np.diff(cap) > 1.5 * period_ns)]
    return np.flatnonzero(new).astype(np.int64)


def _frame_period_ns(sess: np.ndarray, cap: np.ndarray) -> float:
    """The median capture-time step inside sessions (the recording rate)."""
    d = np.diff(cap)[sess[1:] == sess[:-1]]
    d = d[d > 0]
    return float(np.median(d)) if len(d) else 1e9 / 30


def _png(img: np.ndarray, rgb: bool) -> bytes:
    import cv2

    return cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if rgb else img)[1].tobytes()


def _write_tasks(path: Path) -> None:
    """``meta/tasks.parquet`` as LeRobot writes it: a pandas frame indexed by the task string."""
    try:
        import pandas as pd
    except ImportError:
        raise ExportUnavailable("the LeRobot export needs pandas: pip install pandas") from None
    pd.DataFrame({"task_index": [0]}, index=pd.Index([TASK], name="task")).to_parquet(path)


def export_lerobot(dataset_dir: Path, out: Path, fps: int | None = None, robot_type: str = "steerlab-diffdrive",
                   stats_sample: int = 512, episode_stats_sample: int = 64,
                   progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:  # fmt: skip
    """Write ``out`` (must not exist) from the dataset folder; return a summary.

    ``fps`` defaults to the recordings' own rate (the median capture step). ``progress(done,
    total)`` counts images encoded (colour, then depth: twice the frames).
    """
    pa, pq = _pyarrow()
    dataset_dir, out = Path(dataset_dir), Path(out)
    require_files(dataset_dir)
    if out.exists():
        raise FileExistsError(f"{out} already exists; remove it or give another folder with -o")
    card = json.loads((dataset_dir / "card.json").read_text())
    color = np.load(dataset_dir / "color.npy", mmap_mode="r")
    depth = np.load(dataset_dir / "depth.npy", mmap_mode="r")
    labels = np.load(dataset_dir / "labels.npy").astype(np.float32)
    with np.load(dataset_dir / "splits.npz") as z:
        splits = {k: z[k] for k in ("train", "val", "test")}
    with np.load(dataset_dir / "frames.npz") as z:
        sess, seq, cap, frame = z["session"], z["frame_seq"], z["capture_ns"], z["frame"]
    n, size = len(labels), int(color.shape[1])
    period = _frame_period_ns(sess, cap)
    fps = int(fps) if fps else max(1, round(1e9 / period))
    starts = episode_bounds(sess, seq, frame, cap, period)
    ends = np.r_[starts[1:], n].astype(np.int64)
    tmp = partial_folder(out)
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "data/chunk-000").mkdir(parents=True)
    (tmp / "meta/episodes/chunk-000").mkdir(parents=True)
    episode = np.zeros(n, np.int64)
    frame_index = np.zeros(n, np.int64)
    timestamp = np.zeros(n, np.float32)
    for e, (a, b) in enumerate(zip(starts, ends)):
        episode[a:b] = e
        frame_index[a:b] = np.arange(b - a)
        timestamp[a:b] = (cap[a:b] - cap[a]) / 1e9
    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    done = [0]

    def encoded(arr: np.ndarray, i: int, rgb: bool) -> bytes:
        done[0] += 1
        if progress is not None:
            progress(done[0], 2 * n)
        return _png(np.asarray(arr[i]), rgb)


    def images(arr: Any, rgb: bool) -> Any:
        return pa.array([{"bytes": encoded(arr, i, rgb), "path": None} for i in range(n)], type=image_type)

    columns = {
        "observation.images.color": images(color, True),
        "observation.images.depth": images(depth, False),
        "action": pa.array(labels, type=pa.float32()),
        "timestamp": pa.array(timestamp, type=pa.float32()),
        "frame_index": pa.array(frame_index, type=pa.int64()),
        "episode_index": pa.array(episode, type=pa.int64()),
        "index": pa.array(np.arange(n), type=pa.int64()),
        "task_index": pa.array(np.zeros(n, np.int64), type=pa.int64()),
    }
    pq.write_table(pa.table(columns), tmp / DATA_PATH.format(chunk_index=0, file_index=0))

    def feature_stats(rows: np.ndarray) -> dict[str, dict[str, Any]]:
        d = np.asarray(depth[rows])
        return {
            "observation.images.color": S.image_stats(np.asarray(color[rows]), 255.0),
            "observation.images.depth": S.image_stats(d[..., None] if d.ndim == 3 else d, 1.0),
        }

    def scalar_stats(a: int, b: int) -> dict[str, dict[str, Any]]:
        return {"action": S.vector_stats(labels[a:b]), "timestamp": S.vector_stats(timestamp[a:b]),
                "frame_index": S.vector_stats(frame_index[a:b]), "episode_index": S.vector_stats(episode[a:b]),
                "index": S.vector_stats(np.arange(a, b)), "task_index": S.vector_stats(np.zeros(b - a))}  # fmt: skip

    ep_stats = []
    for a, b in zip(starts, ends):
        rows = np.unique(np.linspace(a, b - 1, min(int(b - a), episode_stats_sample)).astype(np.int64))
        ep_stats.append(S.flatten({**feature_stats(rows), **scalar_stats(int(a), int(b))}))
    session_of = [card["sessions"][int(sess[a])]["id"] for a in starts]
    ne = len(starts)
    zeros = np.zeros(ne, np.int64)
    ep_columns: dict[str, Any] = {
        "episode_index": pa.array(np.arange(ne), type=pa.int64()),
        "tasks": pa.array([[TASK]] * ne, type=pa.list_(pa.string())),
        "length": pa.array(ends - starts, type=pa.int64()),
        "data/chunk_index": pa.array(zeros), "data/file_index": pa.array(zeros),
        "dataset_from_index": pa.array(starts), "dataset_to_index": pa.array(ends),
        "meta/episodes/chunk_index": pa.array(zeros), "meta/episodes/file_index": pa.array(zeros),
        "steerlab.session": pa.array(session_of, type=pa.string()),
        "steerlab.first_frame_seq": pa.array(seq[starts].astype(np.int64)),
        "steerlab.first_capture_ns": pa.array(cap[starts].astype(np.int64)),
    }  # fmt: skip
    for key in (ep_stats[0] if ep_stats else {}):
        ep_columns[key] = pa.array([s[key] for s in ep_stats])
    pq.write_table(pa.table(ep_columns), tmp / "meta/episodes/chunk-000/file-000.parquet")
    _write_tasks(tmp / "meta/tasks.parquet")

    def img(c: int) -> dict[str, Any]:
        return {"dtype": "image", "shape": [size, size, c], "names": ["height", "width", "channels"]}

    def scalar(dt: str) -> dict[str, Any]:
        return {"dtype": dt, "shape": [1], "names": None}

    features = {
        "observation.images.color": img(3),
        "observation.images.depth": {**img(1), "info": {"is_depth_map": True, "unit": "mm", "bit_depth": 16,
                                                        "invalid": 0}},
        "action": {"dtype": "float32", "shape": [1], "names": ["angular_velocity"]},
        "timestamp": scalar("float32"), "frame_index": scalar("int64"), "episode_index": scalar("int64"),
        "index": scalar("int64"), "task_index": scalar("int64"),
    }  # fmt: skip
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": ne,
        "total_frames": n, "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{ne}"},
        "data_path": DATA_PATH, "video_path": None, "features": features,
    }  # fmt: skip
    sample = np.unique(np.linspace(0, n - 1, min(n, stats_sample)).astype(np.int64))
    stats = {**feature_stats(sample), **scalar_stats(0, n)}
    (tmp / "meta/info.json").write_text(json.dumps(info, indent=2))
    (tmp / "meta/stats.json").write_text(json.dumps(stats, indent=2))
    split_of = {int(i): k for k, v in splits.items() for i in v}
    (tmp / "meta/steerlab.json").write_text(json.dumps({
        "card": card, "splits": {k: v.tolist() for k, v in splits.items()},
        "episodes": [{"episode_index": e, "session": session_of[e], "from": int(a), "to": int(b),
                      "splits": sorted({split_of[i] for i in range(int(a), int(b))})}
                     for e, (a, b) in enumerate(zip(starts, ends))],
    }))  # fmt: skip
    os.replace(tmp, out)
    return {"format": "lerobot", "path": str(out), "frames": n, "episodes": ne, "fps": fps,
            "codebase_version": CODEBASE_VERSION}
