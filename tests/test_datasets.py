"""Dataset builds: layout, edits and latency applied, splits, statistics, determinism, exports."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.catalog import datasets as D
from server.catalog.db import Catalog
from server.curate.edit_rules import Edit
from server.curate.frames import FrameReader, RecordingCorrupt
from server.curate.library import Library
from server.synthetic.session import record_session
from server.datasets.build import (
    BuildConfig,
    BuildError,
    build_dataset,
    config_from_card,
)
from server.datasets.split import block_split, blocks, random_split
from server.settings import DataDir


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Library, list[str], D.DatasetRow]:
    paths = DataDir(tmp_path_factory.mktemp("ds") / "data").ensure()
    cat = Catalog(paths.catalog)
    lib = Library(paths, cat)
    a = record_session(paths, cat, 150, seed=1, labels=[(-0.1, 0.2)[(i // 10) % 2] for i in range(150)])
    b = record_session(paths, cat, 90, seed=2, robot_id="sim2")
    lib.add_edit(a, Edit("trim", 10, 140))
    lib.add_edit(a, Edit("exclude", 50, 60))
    lib.add_edit(a, Edit("relabel", 100, 110, 0.3))
    row = build_dataset(lib, BuildConfig(sessions=[a, b], split="block", seed=7, block_s=1.0, latency_shift_ms=70))
    return lib, [a, b], row


def test_layout_matches_the_contract(built: tuple[Library, list[str], D.DatasetRow]) -> None:
    lib, (a, b), row = built
    folder = lib.paths.root / row.path
    assert folder == lib.paths.datasets / row.id
    assert not any(lib.paths.tmp.iterdir())  # nothing left half-written
    color = np.load(folder / "color.npy", mmap_mode="r")
    depth = np.load(folder / "depth.npy", mmap_mode="r")
    labels = np.load(folder / "labels.npy")
    n = row.frames
    assert color.dtype == np.uint8 and color.shape == (n, 240, 240, 3)
    assert depth.dtype == np.uint16 and depth.shape == (n, 240, 240)
    assert labels.dtype == np.float32 and labels.shape == (n,)
    with np.load(folder / "splits.npz") as z:
        splits = {k: z[k] for k in z.files}
    assert set(splits) == {"train", "val", "test"} and all(v.dtype == np.int64 for v in splits.values())
    assert np.array_equal(np.sort(np.concatenate(list(splits.values()))), np.arange(n))
    stats = json.loads((folder / "stats.json").read_text())
    tr = splits["train"]
    c = np.asarray(color[tr], np.float64)
    assert np.allclose(stats["rgb_mean"], c.mean(axis=(0, 1, 2)))
    assert np.allclose(stats["rgb_std"], c.std(axis=(0, 1, 2)))
    d = np.asarray(depth[tr], np.float64)
    assert stats["depth_mean"] == pytest.approx(d.mean()) and stats["depth_std"] == pytest.approx(d.std())
    card = json.loads((folder / "card.json").read_text())
    for key in ("id", "hash", "counts", "label_distribution", "sessions", "split", "latency_shift_ms", "build_config",
                "created_at", "software_version"):
        assert key in card, key
    assert card["counts"]["total"] == n and card["split"] == {"mode": "block", "seed": 7, "block_s": 1.0,
                                                              "fractions": [0.6, 0.2, 0.2]}
    assert card["sessions"][0]["edits"][0] == {"kind": "trim", "start": 10, "end": 140}
    assert D.get(lib.catalog, row.id).sessions == [a, b]


def test_rows_are_the_edited_frames_with_shifted_labels(built: tuple[Library, list[str], D.DatasetRow]) -> None:
    lib, (a, b), row = built
    folder = lib.paths.root / row.path
    with np.load(folder / "frames.npz") as z:
        sess, frame, cap = z["session"], z["frame"], z["capture_ns"]
    labels = np.load(folder / "labels.npy")
    color = np.load(folder / "color.npy", mmap_mode="r")
    depth = np.load(folder / "depth.npy", mmap_mode="r")
    fa = frame[sess == 0]
    shift_frames = int(np.ceil(70 / (1000 / 30)))  # 70 ms at 30 fps: 3 frames later
    assert fa.tolist() == [i for i in range(10, 140) if not 50 <= i < 60]  # the labels of later frames are known
    idx = lib.index(lib.session(a))
    for k in np.flatnonzero(sess == 0)[::17]:
        i = int(frame[k])
        target = int(idx.capture_ns[i]) + 70_000_000
        j = int(np.searchsorted(idx.capture_ns, target, side="right")) - 1
        assert j == i + shift_frames - 1 or j == i + shift_frames
        expect = 0.3 if 100 <= j < 110 else float(idx.angular[j])
        assert labels[k] == pytest.approx(expect)
    nb = int((sess == 1).sum())
    assert nb == 90 - 3  # session b: the last frames have no command 70 ms later
    from robot_agent.codec import decode_color

    k = int(np.flatnonzero(sess == 1)[5])
    with FrameReader(lib.recording_path(lib.session(b)), lib.index(lib.session(b))) as r:
        assert np.array_equal(color[k], decode_color(r.color_jpeg(int(frame[k]))))
        assert np.array_equal(depth[k], r.depth_mm(int(frame[k])))
    assert cap[k] == lib.index(lib.session(b)).capture_ns[int(frame[k])]


def test_rebuild_from_card_gives_the_same_hash(built: tuple[Library, list[str], D.DatasetRow]) -> None:
    lib, (a, _b), row = built
    lib.add_edit(a, Edit("exclude", 120, 130))  # later edits do not change a rebuild from the card
    again = build_dataset(lib, config_from_card(row.card, workers=1))
    assert again.id != row.id and again.hash == row.hash
    assert json.loads((lib.paths.root / again.path / "card.json").read_text())["counts"] == row.card["counts"]
    other = build_dataset(lib, BuildConfig(sessions=row.sessions, split="block", seed=8, block_s=1.0, latency_shift_ms=70))
    assert other.hash != row.hash  # another seed, another split, another hash
    assert {r.id for r in D.by_hash(lib.catalog, row.hash)} == {row.id, again.id}


def test_decoding_processes_and_threads_build_the_same_dataset(built: tuple[Library, list[str], D.DatasetRow]) -> None:
    """Forked decoding processes where the builder runs alone, threads beside another thread: one hash."""
    import threading

    lib, _sids, row = built
    cfg = config_from_card(row.card, workers=2)
    forked = build_dataset(lib, cfg)
    busy, done = threading.Event(), threading.Event()
    other = threading.Thread(target=lambda: (busy.set(), done.wait(60)), daemon=True)
    other.start()
    assert busy.wait(10)
    try:
        threaded = build_dataset(lib, cfg)
    finally:
        done.set()
        other.join(10)
    assert forked.card["build"]["pool"] == "processes" and threaded.card["build"]["pool"] == "threads"
    assert forked.hash == threaded.hash == row.hash
    for name in ("color.npy", "depth.npy", "stats.json"):
        assert (lib.paths.root / forked.path / name).read_bytes() == (lib.paths.root / threaded.path / name).read_bytes()


def test_block_split_keeps_blocks_together() -> None:
    sess = np.repeat([0, 1], [300, 200])
    t = np.concatenate([np.arange(300), np.arange(200)]) * 33_333_333
    sp = block_split(sess, t, seed=3, block_s=2.0)
    where = np.empty(500, object)
    for k, v in sp.items():
        where[v] = k
    for bl in blocks(sess, t, 2.0):
        assert len(set(where[bl])) == 1 and t[bl[-1]] - t[bl[0]] < 2_000_000_000 and len(set(sess[bl])) == 1
    n_train = len(sp["train"])
    assert 0.5 * 500 <= n_train <= 0.7 * 500
    r = random_split(500, 3)
    assert [len(r[k]) for k in ("train", "val", "test")] == [300, 100, 100]
    assert np.array_equal(random_split(500, 3)["val"], r["val"]) and not np.array_equal(random_split(500, 4)["val"], r["val"])


def _reference_stats(color: np.ndarray, depth: np.ndarray) -> dict[str, object]:
    """The statistics as defined: integer histograms and sums, then the card's float64 formulas."""
    hist = np.stack([np.bincount(color[..., ch].ravel(), minlength=256) for ch in range(3)]).astype(np.int64)
    v = np.arange(256, dtype=np.float64)
    n = hist.sum(axis=1).astype(np.float64)
    mean = (hist * v).sum(axis=1) / n
    var = (hist * v * v).sum(axis=1) / n - mean**2
    d = [int(x) for x in depth.ravel()]
    d_mean = sum(d) / len(d)
    d_var = sum(x * x for x in d) / len(d) - d_mean**2
    return {"rgb_mean": [float(x) for x in mean], "rgb_std": [float(max(np.sqrt(max(x, 0.0)), 1e-6)) for x in var],
            "depth_mean": float(d_mean), "depth_std": float(max(np.sqrt(max(d_var, 0.0)), 1e-6)), "pixels": len(d),
            "depth_includes_invalid": True}


def test_statistics_are_exact_in_any_grouping() -> None:
    """Per frame or per block, bright or full-range depth: bit for bit the integer definition (the
    depth sums go through float64 in parts small enough to stay exact)."""
    from server.datasets.split import DEPTH_EXACT_PX, StatsAccumulator

    assert DEPTH_EXACT_PX * 65535**2 <= 2**53  # every float64 partial sum of squares is an exact integer
    rng = np.random.default_rng(5)
    color = rng.integers(0, 256, (6, 240, 240, 3), dtype=np.uint8)
    color[0] = 255
    depth = rng.integers(0, 65536, (6, 240, 240), dtype=np.uint16)
    depth[1] = 65535
    depth[2] = rng.integers(60000, 65536, (240, 240), dtype=np.uint16)
    want = _reference_stats(color, depth)
    whole = StatsAccumulator().add(color, depth).result()
    per_frame = StatsAccumulator()
    for k in (5, 0, 3, 1, 4, 2):
        part = StatsAccumulator()
        part.add_color(color[k])
        part.add_depth(depth[k])
        per_frame.merge(part)
    assert whole == per_frame.result() == want
    big = np.full((40, 240, 240), 65535, np.uint16)  # more than one float64 call's worth
    acc = StatsAccumulator()
    acc.add_depth(big)
    assert acc.d_sq == 40 * 240 * 240 * 65535**2 and acc.d_sum == 40 * 240 * 240 * 65535


def test_resized_build_matches_opencv_resizing(built: tuple[Library, list[str], D.DatasetRow]) -> None:
    """Another image size: color resized INTER_AREA, depth nearest, from the recorded frames; the
    statistics are those of the written training rows."""
    import cv2

    lib, (_a, b), _row = built
    row = build_dataset(lib, BuildConfig(sessions=[b], image_size=100, split="random", seed=1))
    folder = lib.paths.root / row.path
    color = np.load(folder / "color.npy")
    depth = np.load(folder / "depth.npy")
    frame = np.load(folder / "frames.npz")["frame"]
    assert color.shape == (row.frames, 100, 100, 3) and depth.shape == (row.frames, 100, 100)
    r = lib.reader(lib.session(b))
    for k in (0, row.frames // 2, row.frames - 1):
        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(r.color_jpeg(int(frame[k])), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert np.array_equal(color[k], cv2.resize(rgb, (100, 100), interpolation=cv2.INTER_AREA))
        d = np.ascontiguousarray(r.depth_mm(int(frame[k])))
        assert np.array_equal(depth[k], cv2.resize(d, (100, 100), interpolation=cv2.INTER_NEAREST))
    tr = np.load(folder / "splits.npz")["train"]
    assert json.loads((folder / "stats.json").read_text()) == _reference_stats(color[tr], depth[tr])


def test_bad_builds_fail_cleanly(built: tuple[Library, list[str], D.DatasetRow], tmp_path: Path) -> None:
    lib, (_a, b), _ = built
    before = len(D.list_datasets(lib.catalog))
    with pytest.raises(BuildError, match="at least one session"):
        build_dataset(lib, BuildConfig(sessions=[]))
    with pytest.raises(BuildError, match="unknown split mode"):
        build_dataset(lib, BuildConfig(sessions=[b], split="diagonal"))
    with pytest.raises(ValueError, match="between 0 and"):
        build_dataset(lib, BuildConfig(sessions=[b], latency_shift_ms=-3))
    path = lib.recording_path(lib.session(b))
    data = bytearray(path.read_bytes())
    idx = lib.index(lib.session(b))
    off = int(idx.chunk_offset[2])
    data[off + 50 : off + 90] = b"\xff" * 40
    original = path.read_bytes()
    path.write_bytes(bytes(data))  # a corrupt recording (same size: only the CRC can tell)
    try:
        with pytest.raises(RecordingCorrupt):
            build_dataset(lib, BuildConfig(sessions=[b]))
    finally:
        path.write_bytes(original)  # the module's other tests use this session
    assert len(D.list_datasets(lib.catalog)) == before
    assert not any(lib.paths.tmp.iterdir()) and len(list(lib.paths.datasets.iterdir())) == before


def test_exports(built: tuple[Library, list[str], D.DatasetRow], tmp_path: Path) -> None:
    lib, _, row = built
    from server.datasets.export_numpy import export_numpy

    folder = lib.paths.root / row.path
    res = export_numpy(folder, tmp_path / "np")
    assert res["frames"] == row.frames
    import cv2

    d = cv2.imread(str(tmp_path / "np/depth/000003.png"), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and np.array_equal(d, np.load(folder / "depth.npy", mmap_mode="r")[3])
    lines = (tmp_path / "np/frames.csv").read_text().splitlines()
    assert lines[0].startswith("row,split,session") and len(lines) == row.frames + 1

    import pyarrow.parquet as pq

    from server.datasets.export_lerobot import export_lerobot

    out = tmp_path / "lerobot"
    res = export_lerobot(folder, out)
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == row.frames and info["total_episodes"] == 3  # the excluded range splits a
    t = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert t.num_rows == row.frames and "observation.images.color" in t.column_names
    ep = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert ep["dataset_to_index"][-1] == row.frames
    assert pq.read_table(out / "meta/tasks.parquet").num_rows == 1
    png = t.column("observation.images.color")[0].as_py()["bytes"]
    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.array_equal(rgb, np.load(folder / "color.npy", mmap_mode="r")[0])


def test_dataset_cli(built: tuple[Library, list[str], D.DatasetRow], tmp_path: Path) -> None:
    from click.testing import CliRunner

    from server.cli.dataset import dataset

    lib, _, row = built

    def run(*a: str) -> Any:
        return CliRunner().invoke(dataset, [*a, "--data-dir", str(lib.paths.root)])

    r = run("show", row.id)
    assert r.exit_code == 0 and row.hash in r.output and "latency shift 70 ms" in r.output
    r = run("build", "--from-card", row.id, "--workers", "1")
    assert r.exit_code == 0 and "reproduces the card's hash" in r.output, r.output
    assert row.id in run("list").output
    r = run("build")
    assert r.exit_code != 0 and "at least one session" in r.output
    r = run("export", row.id, "--format", "numpy", "-o", str(tmp_path / "x"))
    assert r.exit_code == 0 and (tmp_path / "x/frames.csv").exists()
    assert "no dataset" in run("show", "nope").output


def test_a_dataset_that_does_not_fit_is_refused_before_any_row(built: tuple[Library, list[str], D.DatasetRow]) -> None:
    """Under a file size limit (RLIMIT_FSIZE: the kernel refuses the block reservation as a full disk
    does) the build says how much it needs and how much is free, and leaves nothing behind."""
    import resource
    import signal
    import subprocess
    import sys

    lib, _, row = built
    before = sorted(p.name for p in lib.paths.datasets.iterdir())

    def limited() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))

    res = subprocess.run([sys.executable, "-m", "server.cli", "dataset", "build", "--from-card", row.id, "--workers", "1",
                          "--data-dir", str(lib.paths.root)], capture_output=True, text=True, preexec_fn=limited, timeout=300)
    assert res.returncode != 0
    assert "not enough disk space for the dataset" in res.stderr and "GB are free" in res.stderr, res.stderr[-2000:]
    assert "Traceback" not in res.stderr
    assert sorted(p.name for p in lib.paths.datasets.iterdir()) == before
    assert not list(lib.paths.tmp.glob("*.building"))


def test_mode_filter_keeps_only_take_over_frames(tmp_path: Path) -> None:
    """DAgger: from an autopilot session, keep only the frames an operator drove."""
    from robot_agent.protocol import Mode

    paths = DataDir(tmp_path / "data").ensure()
    cat = Catalog(paths.catalog)
    lib = Library(paths, cat)
    modes = [Mode.TELEOP if 40 <= i < 70 else Mode.AUTOPILOT for i in range(100)]
    labels = [0.3 if m == Mode.TELEOP else -0.1 for m in modes]
    sid = record_session(paths, cat, 100, seed=3, labels=labels, modes=modes)
    row = build_dataset(lib, BuildConfig(sessions=[sid], split="random", seed=0, modes=["teleop"], latency_shift_ms=0.0))
    folder = paths.datasets / row.id
    assert np.load(folder / "labels.npy").tolist() == pytest.approx([0.3] * 30)
    assert np.load(folder / "frames.npz")["frame_seq"].tolist() == list(range(41, 71))
    assert row.card["sessions"][0]["seed"] == 3
    with pytest.raises(BuildError, match="no frames"):
        build_dataset(lib, BuildConfig(sessions=[sid], split="random", modes=["stop"]))


def test_defaults_keep_moving_operator_frames_with_the_response_lag(tmp_path: Path) -> None:
    """By default a dataset keeps frames an operator drove forward, labelled with the response lag."""
    from robot_agent.protocol import Mode

    from server.datasets.build import auto_shift_ms

    paths = DataDir(tmp_path / "data").ensure()
    cat = Catalog(paths.catalog)
    lib = Library(paths, cat)
    modes = [Mode.AUTOPILOT if i < 10 else Mode.STOP if i < 20 else Mode.TELEOP for i in range(60)]
    linear = [0.0 if 25 <= i < 30 else 0.1 for i in range(60)]  # teleop, but standing still
    sid = record_session(paths, cat, 60, seed=1, modes=modes, linear=linear, rate_hz=10.0)
    # No reaction time in this session's metadata: 0.25 s, rounded up to 3 ticks, plus one.
    assert auto_shift_ms(lib.session(sid), lib.index(lib.session(sid))) == 400.0
    row = build_dataset(lib, BuildConfig(sessions=[sid], split="random", seed=0))
    kept = np.load(paths.datasets / row.id / "frames.npz")["frame_seq"].tolist()
    # frames 21..60 are teleop; 26..30 stand still; the last 4 have no frame 400 ms later
    assert kept == [*range(21, 26), *range(31, 57)]
    s = row.card["sessions"][0]
    assert (s["latency_shift_ms"], s["dropped_by_mode"], s["dropped_stopped"]) == (400.0, 20, 5)
    assert row.card["latency_shift_ms"] == "auto" and row.card["frames_kept"] == {"modes": ["teleop"], "stopped": False,
                                                                                 "max_rate_hz": None}
    labels = np.load(paths.datasets / row.id / "labels.npy")
    idx = lib.index(lib.session(sid))
    assert labels[0] == pytest.approx(idx.angular[20 + 4])  # frame 21 takes frame 25's label
    everything = build_dataset(lib, BuildConfig(sessions=[sid], split="random", seed=0, latency_shift_ms=0.0,
                                                modes=["teleop", "autopilot", "stop"], include_stopped=True))
    assert everything.frames == 60
    cat.close()


def test_a_rebuild_from_an_old_card_keeps_every_frame(tmp_path: Path) -> None:
    """Cards from before the label defaults rebuild as they were built: all modes, stopped frames, no shift."""
    from server.datasets.build import config_from_card

    old = {"sessions": [{"id": "s1", "edits": []}], "split": {"mode": "random", "seed": 0}, "latency_shift_ms": 0.0,
           "build_config": {"sessions": ["s1"], "split": "random", "latency_shift_ms": 0.0, "modes": None}}
    cfg = config_from_card(old)
    assert (cfg.latency_shift_ms, cfg.include_stopped, sorted(cfg.modes or [])) == (0.0, True, ["autopilot", "stop", "teleop"])


def test_build_from_more_sessions_than_the_library_keeps_open(tmp_path: Path) -> None:
    """A build must not read through readers that the viewer's reader cache evicts and closes."""
    paths = DataDir(tmp_path / "data").ensure()
    cat = Catalog(paths.catalog)
    lib = Library(paths, cat, open_readers=2)
    ids = [record_session(paths, cat, 40, seed=s, robot_id=f"r{s}") for s in range(5)]
    row = build_dataset(lib, BuildConfig(sessions=ids, split="random", seed=0, latency_shift_ms=0.0))
    assert row.frames == 200
    for sid in ids:  # the viewer keeps working alongside
        lib.reader(lib.session(sid))


def test_hash_equals_an_independent_rebuild_from_the_mcap_files(built: tuple[Library, list[str], D.DatasetRow]) -> None:
    """The content hash, recomputed from the recordings with the mcap library's reader and plain
    OpenCV decoding, in the hash's documented layout (v1: 128-row blocks of color then depth
    bytes, then labels and splits): a faster builder must give exactly this hash."""
    import hashlib

    import cv2
    from mcap.reader import make_reader

    from server.curate.frames import TOPIC_COLOR, TOPIC_DEPTH
    from server.curate.mcapio import compressed_image, raw_image

    lib, sids, row = built
    folder = lib.paths.root / row.path
    frames = np.load(folder / "frames.npz")
    images: dict[str, tuple[list[bytes], list[np.ndarray]]] = {}
    for sid in sids:
        color, depth = [], []
        with open(lib.recording_path(lib.session(sid)), "rb") as f:
            for _s, ch, msg in make_reader(f).iter_messages(topics=[TOPIC_COLOR, TOPIC_DEPTH], log_time_order=True):
                if ch.topic == TOPIC_COLOR:
                    color.append(bytes(compressed_image(memoryview(msg.data))[2]))
                else:
                    _, h, w, enc, big, _step, px = raw_image(memoryview(msg.data))
                    assert enc == "16UC1"
                    depth.append(np.frombuffer(px, ">u2" if big else "<u2", count=h * w).reshape(h, w).astype(np.uint16))
        images[sid] = (color, depth)
    ids = [str(s) for s in frames["session_ids"]]
    n = len(frames["frame"])
    h = hashlib.sha256(f"steerlab-dataset-v1 n={n} size=240 block=128\n".encode())
    for lo in range(0, n, 128):
        block = hashlib.sha256()
        rows = range(lo, min(lo + 128, n))
        rgb = [cv2.cvtColor(cv2.imdecode(np.frombuffer(images[ids[frames["session"][r]]][0][frames["frame"][r]], np.uint8),
                                         cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for r in rows]
        dep = [images[ids[frames["session"][r]]][1][frames["frame"][r]] for r in rows]
        block.update(np.ascontiguousarray(np.stack(rgb)).tobytes())
        block.update(np.ascontiguousarray(np.stack(dep)).tobytes())
        h.update(block.digest())
    h.update(np.load(folder / "labels.npy").astype("<f4").tobytes())
    splits = np.load(folder / "splits.npz")
    for k in ("train", "val", "test"):
        h.update(k.encode())
        h.update(splits[k].astype("<i8").tobytes())
    assert h.hexdigest() == row.hash


def test_a_rate_cap_keeps_every_third_frame_of_a_30_hz_session(built: tuple[Library, list[str], D.DatasetRow]) -> None:
    from server.datasets.build import cap_rate

    lib, (_a, b), _row = built
    capped = build_dataset(lib, BuildConfig(sessions=[b], split="random", latency_shift_ms=0.0, max_rate_hz=10.0))
    full = build_dataset(lib, BuildConfig(sessions=[b], split="random", latency_shift_ms=0.0))
    folder = lib.paths.root / capped.path
    cap_ns = np.load(folder / "frames.npz")["capture_ns"]
    full_ns = np.load(lib.paths.root / full.path / "frames.npz")["capture_ns"]
    assert np.array_equal(np.sort(cap_ns), np.sort(full_ns)[::3])  # frames 0, 3, 6, ... of the session
    entry = capped.card["sessions"][0]
    assert entry["dropped_by_rate"] == full.frames - capped.frames > 0
    assert capped.card["frames_kept"]["max_rate_hz"] == 10.0
    assert build_dataset(lib, config_from_card(capped.card, workers=1)).hash == capped.hash  # the card rebuilds it
    # A camera's jitter does not drop a frame that is due; a frame early by more than a quarter period is dropped.
    t = np.array([0, 98, 205, 290, 330, 401], np.int64) * 1_000_000
    assert cap_rate(t, np.arange(6), 10.0).tolist() == [0, 1, 2, 3, 5]
    assert cap_rate(t, np.array([1, 3, 4]), 10.0).tolist() == [1, 3]
    with pytest.raises(BuildError, match="max_rate_hz"):
        cap_rate(t, np.arange(6), 0.0)
