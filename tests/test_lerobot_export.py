"""The LeRobot v3 export, read the way LeRobot reads it.

LeRobot loads ``data/*/*.parquet`` with Hugging Face ``datasets``' ``Dataset.from_parquet``,
cast to the features ``meta/info.json`` declares (images -> ``Image``, ``shape [1]`` -> a
scalar ``Value``); that is the call that failed on a column not declared in ``info.json``. The
test makes that same call, checks ``tasks.parquet``, the episode boundaries (a new episode at
every gap, the source session recorded) and that every frame equals the dataset's arrays. An
optional test loads the export with LeRobot itself where a release imports.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.catalog.db import Catalog
from server.curate.edit_rules import Edit
from server.curate.library import Library
from server.synthetic.session import record_session
from server.datasets.build import BuildConfig, build_dataset
from server.settings import DataDir

pytest.importorskip("pyarrow", reason="the LeRobot export needs pyarrow (pip install steerlab[lerobot])")
datasets = pytest.importorskip("datasets", reason="the test reads the export with Hugging Face datasets")

STAT_KEYS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from server.datasets.export_lerobot import export_lerobot

    root = tmp_path_factory.mktemp("lerobot")
    paths = DataDir(root / "data").ensure()
    cat = Catalog(paths.catalog)
    lib = Library(paths, cat)
    a = record_session(paths, cat, 120, seed=1, drop=range(30, 33))  # a loss gap after frame 29
    b = record_session(paths, cat, 50, seed=2, robot_id="sim2")
    lib.add_edit(a, Edit("exclude", 67, 77))  # recording frames 67..76
    row = build_dataset(lib, BuildConfig(sessions=[a, b], split="block", seed=3, block_s=1.0, latency_shift_ms=0.0))
    folder = paths.root / row.path
    out = root / "export"
    summary = export_lerobot(folder, out)
    return {"sessions": (a, b), "folder": folder, "out": out, "summary": summary, "frames": row.frames}


def hf_features(info: dict[str, Any]) -> Any:
    """LeRobot's mapping of ``info.json`` features to ``datasets.Features``."""
    out = {}
    for key, ft in info["features"].items():
        shape = tuple(ft["shape"])
        if ft["dtype"] == "image":
            out[key] = datasets.Image()
        elif shape == (1,):
            out[key] = datasets.Value(ft["dtype"])
        else:
            out[key] = datasets.Sequence(length=shape[0], feature=datasets.Value(ft["dtype"]))
    return datasets.Features(out)


def load_frames(out: Path) -> Any:
    info = json.loads((out / "meta/info.json").read_text())
    files = sorted(str(p) for p in (out / "data").glob("*/*.parquet"))
    return datasets.Dataset.from_parquet(files, features=hf_features(info), cache_dir=str(out.parent / "hf-cache"))


def test_loads_cast_to_the_declared_features(exported: dict[str, Any]) -> None:
    out = exported["out"]
    info = json.loads((out / "meta/info.json").read_text())
    ds = load_frames(out)
    assert len(ds) == exported["frames"] == info["total_frames"]
    assert set(ds.column_names) == set(info["features"])
    assert info["features"]["observation.images.depth"]["info"]["is_depth_map"] is True
    assert info["fps"] == 30 and exported["summary"]["fps"] == 30
    assert isinstance(ds[0]["action"], float)


def test_every_frame_equals_the_dataset_arrays(exported: dict[str, Any]) -> None:
    folder = exported["folder"]
    color = np.load(folder / "color.npy")
    depth = np.load(folder / "depth.npy")
    labels = np.load(folder / "labels.npy")
    ds = load_frames(exported["out"])
    for i, item in enumerate(ds):
        assert item["index"] == i
        assert np.array_equal(np.asarray(item["observation.images.color"].convert("RGB")), color[i])
        d = np.asarray(item["observation.images.depth"])
        assert d.shape == depth[i].shape and np.array_equal(d.astype(np.uint16), depth[i])
        assert np.float32(item["action"]) == labels[i]


def test_tasks_parquet_is_indexed_by_the_task_string(exported: dict[str, Any]) -> None:
    import pandas as pd

    tasks = pd.read_parquet(exported["out"] / "meta/tasks.parquet")
    assert list(tasks.columns) == ["task_index"]
    assert tasks.index[int(tasks["task_index"].iloc[0])] == "avoid obstacles"
    ds = load_frames(exported["out"])
    assert set(ds["task_index"]) == {0} and tasks.iloc[0].name == "avoid obstacles"


def test_a_new_episode_at_every_gap_with_its_source_session(exported: dict[str, Any]) -> None:
    import pandas as pd

    out, (a, b) = exported["out"], exported["sessions"]
    ep = pd.read_parquet(out / "meta/episodes/chunk-000/file-000.parquet")
    with np.load(exported["folder"] / "frames.npz") as z:
        seq, frame = z["frame_seq"], z["frame"]
    # session a stores seqs 0..29 and 33..119 as recording frames 0..116; frames 67..76 are excluded
    assert list(ep["steerlab.session"]) == [a, a, a, b]
    assert list(ep["length"]) == [30, 37, 40, 50]
    assert list(ep["dataset_from_index"]) == [0, 30, 67, 107] and list(ep["dataset_to_index"]) == [30, 67, 107, 157]
    assert list(ep["steerlab.first_frame_seq"]) == [int(seq[i]) for i in (0, 30, 67, 107)]
    assert list(frame[[0, 30, 67, 107]]) == [0, 30, 77, 0]
    for col in ("meta/episodes/chunk_index", "meta/episodes/file_index", "data/chunk_index", "data/file_index"):
        assert list(ep[col]) == [0, 0, 0, 0]
    assert {f"stats/action/{k}" for k in STAT_KEYS} <= set(ep.columns)
    ds = load_frames(out).select_columns(["episode_index", "frame_index", "timestamp"])
    e, fi, ts = (np.asarray(ds[c]) for c in ("episode_index", "frame_index", "timestamp"))
    for k, r in ep.iterrows():
        rows = slice(int(r["dataset_from_index"]), int(r["dataset_to_index"]))
        assert (e[rows] == k).all() and np.array_equal(fi[rows], np.arange(int(r["length"])))
        steps = np.diff(ts[rows])
        assert ts[rows][0] == 0 and np.allclose(steps, 1 / 30, atol=1e-4)  # no jump inside an episode
    meta = json.loads((out / "meta/steerlab.json").read_text())
    assert [x["session"] for x in meta["episodes"]] == [a, a, a, b]


def test_stats_have_lerobot_quantiles(exported: dict[str, Any]) -> None:
    stats = json.loads((exported["out"] / "meta/stats.json").read_text())
    labels = np.load(exported["folder"] / "labels.npy")
    for feat in ("observation.images.color", "observation.images.depth", "action", "timestamp", "index"):
        assert set(stats[feat]) == STAT_KEYS, feat
    assert np.asarray(stats["observation.images.color"]["q50"]).shape == (3, 1, 1)
    assert stats["action"]["q01"][0] <= stats["action"]["q50"][0] <= stats["action"]["q99"][0]
    assert stats["action"]["min"] == [pytest.approx(float(labels.min()))] and stats["action"]["count"] == [len(labels)]


def _lerobot_dataset_class() -> Any:
    """LeRobot's dataset class, or skip: it needs its own torch/torchvision pair, absent in CI."""
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except Exception as exc:  # noqa: BLE001 - ImportError, or torchvision failing to load its ops
        pytest.skip(f"LeRobot does not import here: {type(exc).__name__}: {exc}")
    return LeRobotDataset


def test_lerobot_itself_loads_the_export(exported: dict[str, Any]) -> None:
    LeRobotDataset = _lerobot_dataset_class()
    out, labels = exported["out"], np.load(exported["folder"] / "labels.npy")
    ds = LeRobotDataset("local/steerlab", root=out, delta_timestamps={"action": [0.0, 1 / 30]})
    assert len(ds) == exported["frames"] and ds.num_episodes == 4
    item = ds[0]
    assert item["task"] == "avoid obstacles"
    assert float(item["action"][0]) == pytest.approx(float(labels[0]))
    assert float(item["action"][1]) == pytest.approx(float(labels[1]))


def test_the_export_job_reports_images_done_of_total_and_writes_once(exported: dict[str, Any]) -> None:
    """``dataset_export`` as the server's queue runs it: its own process, ``@progress`` lines."""
    import os
    import subprocess
    import sys

    from server.jobs import progress as P

    paths = DataDir(exported["folder"].parent.parent)
    cat = Catalog(paths.catalog)
    try:
        from server.catalog import datasets as D

        dataset_id = D.list_datasets(cat)[0].id
    finally:
        cat.close()
    cmd = [sys.executable, "-m", "server.datasets.worker", "dataset_export", "--data-dir", str(paths.root), "--args",
           json.dumps({"dataset_id": dataset_id, "format": "lerobot"})]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    records = []
    for _ in range(2):
        done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
        assert done.returncode == P.EXIT_DONE, done.stdout + done.stderr
        records.append([r for r in map(P.parse, done.stdout.splitlines()) if r is not None])
    first, second = records
    bars = [r for r in first if r["type"] == "export"]
    assert bars and all(r["unit"] == "images" and r["total"] == 2 * exported["frames"] for r in bars)
    assert bars[-1]["done"] == bars[-1]["total"] and [r["done"] for r in bars] == sorted(r["done"] for r in bars)
    out = Path(first[-1]["path"])
    assert first[-1]["type"] == "end" and first[-1]["frames"] == exported["frames"] and (out / "meta/info.json").is_file()
    assert out == paths.exports / f"{dataset_id}-lerobot" and not list(paths.exports.glob(".*.part"))
    assert second == [{"type": "end", "format": "lerobot", "path": str(out), "frames": exported["frames"], "existing": True}]
