"""Frame index and random access, checked against mcap's own reader on a real recording."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from server.catalog import sessions as S
from server.recording.ros2msgs import TOPIC_DEPTH
from server.catalog.db import Catalog
from server.curate.frames import (
    FrameIndex,
    FrameReader,
    MissingTopics,
    RecordingCorrupt,
    RecordingMissing,
    build_index,  # fmt: skip
    load_index,
)
from server.synthetic.session import record_session
from server.settings import DataDir


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[DataDir, Path]:
    paths = DataDir(tmp_path_factory.mktemp("frames") / "data").ensure()
    cat = Catalog(paths.catalog)
    sid = record_session(paths, cat, 90, labels=[(-0.3, 0.0, 0.2)[i % 3] for i in range(90)])
    path = paths.root / S.get(cat, sid).path
    cat.close()
    return paths, path


def ground_truth(path: Path) -> dict[int, dict[str, object]]:
    """capture_ns -> decoded messages of each frame, by mcap_ros2's reader."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[int, dict[str, object]] = {}
    with open(path, "rb") as f:
        topics = ["/camera/color/image_raw/compressed", TOPIC_DEPTH, "/steerlab/frame"]
        for _s, ch, m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=topics):
            out.setdefault(m.log_time, {})[ch.topic] = msg
    return out


def test_index_and_reader_match_mcap_reader(recording: tuple[DataDir, Path]) -> None:
    _, path = recording
    idx = build_index(path)
    truth = ground_truth(path)
    assert idx.n == 90 == len(truth) and not idx.truncated and idx.incomplete_frames == 0
    assert idx.capture_ns.tolist() == sorted(truth)
    assert idx.seq.tolist() == list(range(1, 91))
    assert np.allclose(idx.angular, [(-0.3, 0.0, 0.2)[i % 3] for i in range(90)])
    assert len(idx.sent_ns) > 0 and len(idx.state_ns) > 0
    with FrameReader(path, idx) as r:
        for i in (0, 1, 44, 89, 17):
            msgs = truth[int(idx.capture_ns[i])]
            assert r.color_jpeg(i) == bytes(msgs["/camera/color/image_raw/compressed"].data)
            d = msgs[TOPIC_DEPTH]
            assert np.array_equal(r.depth_mm(i), np.frombuffer(bytes(d.data), "<u2").reshape(d.height, d.width))
        with pytest.raises(IndexError):
            r.color_jpeg(90)


def test_random_access_matches_sequential_reads(recording: tuple[DataDir, Path]) -> None:
    """Scrubbing jumps around; every jump must land on exactly the frame a sequential read gives.

    (How fast a jump is, is measured in ``bench/bench_curate.py``, not asserted here.)
    """
    _, path = recording
    idx = build_index(path)
    with FrameReader(path, idx) as r:
        sequential = [(r.color_jpeg(i), r.depth_mm(i).tobytes()) for i in range(idx.n)]
    rng = np.random.default_rng(0)
    with FrameReader(path, idx) as r:
        for i in rng.integers(0, idx.n, 60):
            assert (r.color_jpeg(int(i)), r.depth_mm(int(i)).tobytes()) == sequential[int(i)]


def test_cache_is_reused_and_invalidated(recording: tuple[DataDir, Path], tmp_path: Path) -> None:
    _, path = recording
    copy = tmp_path / "rec.mcap"
    shutil.copy(path, copy)
    cache = tmp_path / "cache"
    before = copy.stat().st_mtime_ns
    a = load_index(copy, cache)
    cached = cache / "rec.frames.npz"
    assert cached.exists() and copy.stat().st_mtime_ns == before  # the recording is never touched
    b = FrameIndex.load(cached)
    assert b.key == a.key and np.array_equal(b.capture_ns, a.capture_ns) and b.events == a.events
    stamp = cached.stat().st_mtime_ns
    assert load_index(copy, cache).n == a.n and cached.stat().st_mtime_ns == stamp  # served from the cache
    os.utime(copy, ns=(before + 10**9, before + 10**9))  # the file "changed": the cache is stale
    assert load_index(copy, cache).key != a.key


def test_truncated_recording_keeps_whole_chunks(recording: tuple[DataDir, Path], tmp_path: Path) -> None:
    _, path = recording
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    idx = build_index(cut)
    assert idx.truncated and 0 < idx.n < 90
    full = build_index(path)
    assert idx.capture_ns.tolist() == full.capture_ns[: idx.n].tolist()


def test_bad_files_give_clear_errors(recording: tuple[DataDir, Path], tmp_path: Path) -> None:
    _, path = recording
    with pytest.raises(RecordingMissing, match="does not exist"):
        build_index(tmp_path / "gone.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello world, not mcap")
    with pytest.raises(RecordingCorrupt, match="bad magic"):
        build_index(junk)
    data = bytearray(path.read_bytes())
    idx = build_index(path)
    off = int(idx.chunk_offset[1])
    data[off + 100 : off + 400] = b"\x00" * 300  # damage the compressed bytes of the second chunk
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    with pytest.raises(RecordingCorrupt, match="corrupt"):
        build_index(damaged)
    from mcap_ros2.writer import Writer

    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        sch = w.register_msgdef("std_msgs/msg/String", "string data\n")
        w.write_message("/chatter", sch, {"data": "hi"}, log_time=1, publish_time=1)
        w.finish()
    with pytest.raises(MissingTopics, match="lacks /camera/color/image_raw/compressed"):
        build_index(other)


def test_chunks_decompressed_into_a_buffer_are_the_same_and_checked(recording: tuple[DataDir, Path], tmp_path: Path) -> None:
    """The bulk path (a chunk decompressed into the caller's buffer) gives the same bytes, falls
    back where the buffer is too small, and still fails a damaged chunk on its CRC."""
    _, path = recording
    idx = build_index(path)
    scratch = bytearray(int(idx.chunk_usize.max()))
    with FrameReader(path, idx) as r:
        for ci in range(len(idx.chunk_offset)):
            plain = r.chunk(ci, keep=False)
            into = r.chunk(ci, keep=False, into=scratch)
            assert isinstance(into, memoryview) and into.obj is scratch and bytes(into) == plain
            assert r.chunk(ci, keep=False, into=bytearray(10)) == plain
        i = int(np.flatnonzero(idx.color_chunk == 1)[0])
        assert r.color_jpeg(i, r.chunk(1, keep=False, into=scratch)) == r.color_jpeg(i)
    data = bytearray(path.read_bytes())
    off, n = int(idx.chunk_offset[1]), int(idx.chunk_length[1])
    data[off + n // 2] ^= 0x01  # one bit of the compressed bytes: zstd may decode it, the CRC may not pass
    damaged = tmp_path / "bitflip.mcap"
    damaged.write_bytes(bytes(data))
    with FrameReader(damaged, idx) as r, pytest.raises(RecordingCorrupt):
        r.chunk(1, keep=False, into=scratch)
