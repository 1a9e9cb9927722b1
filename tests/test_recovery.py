"""Crash safety: kill -9 mid-recording loses at most the open chunk; SIGTERM closes cleanly."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory

from server.catalog import Catalog
from server.catalog import sessions as db
from server.recording import RecordingManager
from server.recording import ros2msgs as m
from server.recording.recover import is_complete
from server.synthetic.framesets import framesets
from server.settings import DataDir

REPO = Path(__file__).resolve().parents[1]

# Records synthetic framesets as fast as a small sleep allows until SIGTERM (or SIGKILL).
CHILD = r"""
import sys, threading, time
from pathlib import Path
from server.catalog import Catalog
from server.recording import RecordingManager
from server.recording.signals import stop_on_signals
from server.synthetic.framesets import framesets, renumber
from server.settings import DataDir

paths = DataDir(Path(sys.argv[1])).ensure()
rec = RecordingManager(paths, Catalog(paths.catalog), sync_interval_s=0.1, chunk_bytes=200_000)
base = framesets(8)
stop = threading.Event()
with stop_on_signals(stop):
    sid = rec.start("sim1", {"world": "crashtest"})
    print("session", sid, flush=True)
    seq, last, t0 = 0, -1, time.time_ns()
    while not stop.is_set():
        seq += 1
        rec.on_frameset("sim1", renumber(base[seq % 8], seq, t0 + seq * 33_333_333), time.time_ns())
        durable = rec.status("sim1")["durable_frames"]
        if durable != last:
            last = durable
            print("durable", durable, flush=True)
        stop.wait(0.004)
    rec.close()
    print("closed", flush=True)
"""


@pytest.fixture
def paths(data_dir: Path) -> DataDir:
    return DataDir(data_dir).ensure()


def start_child(paths: DataDir) -> tuple[subprocess.Popen, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(paths.root)], cwd=REPO, env=env, stdout=subprocess.PIPE, text=True
    )
    first = proc.stdout.readline().split()
    assert first[:1] == ["session"], first
    return proc, first[1]


def wait_durable(proc: subprocess.Popen, at_least: int) -> int:
    for line in proc.stdout:
        word, n = line.split()
        if word == "durable" and int(n) >= at_least:
            return int(n)
    raise AssertionError(f"child ended early, rc={proc.wait()}")


def frames_in(path: Path) -> list[tuple[int, dict[str, int]]]:
    """(frame_seq, {topic: log_time}) of each frame in a finished file, and its per-frame messages."""
    by_time: dict[int, dict[str, int]] = defaultdict(dict)
    seqs = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, channel, message, ros in reader.iter_decoded_messages():
            by_time[message.log_time][channel.topic] = message.log_time
            if channel.topic == m.TOPIC_FRAME:
                seqs.append((ros.frame_seq, ros.capture_ns))
    return [(seq, by_time[ns]) for seq, ns in seqs]


def test_sigkill_then_recover_keeps_every_complete_chunk(paths: DataDir) -> None:
    proc, sid = start_child(paths)
    durable = wait_durable(proc, 20)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    path = paths.recordings / f"{sid}.mcap"
    crashed_bytes = path.read_bytes()
    assert not is_complete(path)

    catalog = Catalog(paths.catalog)
    assert db.get(catalog, sid).status == "recording"
    rec = RecordingManager(paths, catalog)
    assert rec.recover_unfinished() == [sid]

    assert is_complete(path)
    assert (paths.recordings / f"{sid}.mcap.crashed").read_bytes() == crashed_bytes  # original kept
    frames = frames_in(path)
    assert len(frames) >= durable
    seqs = [s for s, _ in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    for _seq, topics in frames:  # only whole framesets survive
        assert set(topics) >= {m.TOPIC_COLOR, m.TOPIC_DEPTH, m.TOPIC_INFO, m.TOPIC_APPLIED}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        events = [json.loads(r.data) for *_x, r in reader.iter_decoded_messages(topics=[m.TOPIC_EVENTS])]
        f.seek(0)
        meta = {r.name: r.metadata for r in make_reader(f).iter_metadata()}
    assert events[-1]["type"] == "recovered" and events[-1]["original_bytes"] == len(crashed_bytes)
    assert meta[m.METADATA_SESSION]["session_id"] == sid and m.METADATA_RECOVERY in meta

    row = db.get(catalog, sid)
    assert row.status == "recovered" and row.recovered and row.frames == len(frames)
    assert row.bytes == path.stat().st_size and row.crashed_path == f"recordings/{sid}.mcap.crashed"
    assert sum(row.label_histogram.values()) == len(frames) and (paths.root / row.thumbnail).exists()
    assert rec.recover_unfinished() == []  # once only
    catalog.close()


def test_sigterm_closes_a_complete_file(paths: DataDir) -> None:
    proc, sid = start_child(paths)
    wait_durable(proc, 5)
    proc.send_signal(signal.SIGTERM)
    rest = proc.stdout.read()
    assert proc.wait(30) == 0 and rest.rstrip().endswith("closed")
    path = paths.recordings / f"{sid}.mcap"
    assert is_complete(path) and not (paths.recordings / f"{sid}.mcap.crashed").exists()
    catalog = Catalog(paths.catalog)
    row = db.get(catalog, sid)
    assert row.status == "complete" and row.frames == len(frames_in(path)) > 5
    assert RecordingManager(paths, catalog).recover_unfinished() == []
    catalog.close()


def chunk_ends_and_frames(path: Path) -> list[tuple[int, int]]:
    """(end offset of each chunk, frames in it) of a complete file."""
    out, topics = [], {}
    with open(path, "rb") as f:
        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                inner = breakup_chunk(record)
                topics.update({r.id: r.topic for r in inner if isinstance(r, Channel)})
                n = sum(1 for r in inner if isinstance(r, Message) and topics[r.channel_id] == m.TOPIC_FRAME)
                out.append((f.tell(), n))
    return out


def test_truncation_at_any_point_recovers_exactly_the_complete_chunks(paths: DataDir) -> None:
    catalog = Catalog(paths.catalog)
    rec = RecordingManager(paths, catalog, chunk_bytes=300_000)  # 3 frames a chunk
    rec.start("sim1", {})
    for fs in framesets(40, distinct=8):
        rec.on_frameset("sim1", fs, 0)
    full = (paths.root / rec.stop("sim1")["path"]).read_bytes()
    chunks = chunk_ends_and_frames(paths.root / db.list_sessions(catalog)[0].path)
    assert len(chunks) >= 5
    cuts = [chunks[2][0], chunks[2][0] + 1, chunks[3][0] - 10, chunks[-1][0] + 3, len(full) - 1]
    expected = [sum(n for end, n in chunks if end <= cut) for cut in cuts]
    ids = []
    for i, cut in enumerate(cuts):
        sid = f"20000101-00000{i}-sim1-cut{i}"
        (paths.recordings / f"{sid}.mcap").write_bytes(full[:cut])
        db.insert(catalog, db.SessionRow(id=sid, robot_id="sim1", started_at="2000-01-01T00:00:00.000Z",
                                         path=f"recordings/{sid}.mcap", frames=40))  # fmt: skip
        ids.append(sid)
    db.insert(catalog, db.SessionRow(id="gone", robot_id="sim1", started_at="x", path="recordings/gone.mcap"))
    assert sorted(rec.recover_unfinished()) == ids
    for sid, cut, want in zip(ids, cuts, expected):
        row = db.get(catalog, sid)
        assert (row.status, row.frames, row.lost_crash) == ("recovered", want, 40 - want), sid
        assert len(frames_in(paths.recordings / f"{sid}.mcap")) == want
        assert (paths.recordings / f"{sid}.mcap.crashed").read_bytes() == full[:cut]
    assert db.get(catalog, "gone").status == "failed"
    catalog.close()


def test_a_live_session_is_not_recovered_by_another_manager(paths: DataDir) -> None:
    catalog = Catalog(paths.catalog)
    live = RecordingManager(paths, catalog)
    sid = live.start("sim1", {})
    live.on_frameset("sim1", framesets(1)[0], 0)
    other = RecordingManager(paths, Catalog(paths.catalog))  # e.g. a second process on the same data dir
    assert other.recover_unfinished() == []
    assert db.get(catalog, sid).status == "recording"
    assert live.stop("sim1")["frames"] == 1 and is_complete(paths.recordings / f"{sid}.mcap")
    catalog.close()


def test_a_crash_between_recovery_and_catalog_update_is_still_marked_recovered(paths: DataDir) -> None:
    from server.recording.recover import recover_file

    catalog = Catalog(paths.catalog)
    rec = RecordingManager(paths, catalog, chunk_bytes=300_000)
    sid = rec.start("sim1", {})
    for fs in framesets(10, distinct=4):
        rec.on_frameset("sim1", fs, 0)
    path = paths.root / rec.stop("sim1")["path"]
    path.write_bytes(path.read_bytes()[:-100])  # as a crash would have left it
    db.update(catalog, sid, status="recording")
    recover_file(path)  # ...and the recovery finished, but the process died before the catalog update
    assert rec.recover_unfinished() == [sid]
    row = db.get(catalog, sid)
    assert row.status == "recovered" and row.recovered and row.crashed_path == f"recordings/{sid}.mcap.crashed"
    assert row.frames == 10
    catalog.close()
