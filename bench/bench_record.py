"""Benchmark the recorder at 30 and 90 fps: frames lost, CPU, MB/s written.

Feeds realistic framesets (240x240 JPEG of ~19 KB and a 16-bit depth PNG, see
``server.synthetic.framesets``) to a real :class:`RecordingManager` at a fixed rate, as the
Zenoh callback would, plus sent commands at 20 Hz and states at 10 Hz, for ``--seconds``
per rate (default 300, the issue's 5 minutes). Prints one JSON object.

    python bench/bench_record.py --seconds 60
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robot_agent.codec import decode_depth  # noqa: E402
from robot_agent.protocol import Command, Mode, State  # noqa: E402
from server.catalog import Catalog  # noqa: E402
from server.recording import RecordingManager  # noqa: E402
from server.synthetic.framesets import framesets, renumber  # noqa: E402
from server.settings import DataDir  # noqa: E402


def thread_cpu_s(native_id: int) -> float:
    """User+system CPU seconds of one thread of this process (Linux /proc)."""
    try:
        fields = Path(f"/proc/self/task/{native_id}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def process_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def run_rate(rate: float, seconds: float, queue_size: int, distinct: int, root: Path) -> dict:
    paths = DataDir(root / f"rate{rate:g}").ensure()
    catalog = Catalog(paths.catalog)
    rec = RecordingManager(paths, catalog, queue_size=queue_size)
    base = framesets(distinct, seed=int(rate), distinct=distinct)
    wire_bytes = sum(len(f.color_jpeg) + len(f.depth_png) for f in base) / len(base)
    raw_bytes = sum(len(f.color_jpeg) + decode_depth(f.depth_png).nbytes for f in base) / len(base)
    n = int(rate * seconds)
    sid = rec.start("bench", {"operator": "bench", "world": "synthetic"})
    session = rec._active["bench"]  # the writer thread, to read its own CPU time
    max_queue = 0
    late = 0
    cpu0, wall0 = process_cpu_s(), time.perf_counter()
    t0_ns = time.time_ns()
    for i in range(n):
        target = wall0 + i / rate
        delay = target - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        elif delay < -1.0 / rate:
            late += 1
        capture_ns = t0_ns + int(i * 1e9 / rate)
        rec.on_frameset("bench", renumber(base[i % distinct], i + 1, capture_ns), time.time_ns())
        if i % max(1, round(rate / 20)) == 0:
            rec.on_command_sent("bench", Command(i, capture_ns, 0.1, 0.0, Mode.TELEOP, "bench"))
        if i % max(1, round(rate / 10)) == 0:
            rec.on_state("bench", State(robot_id="bench", stamp_ns=capture_ns, mode="teleop", applied={}))
        if i % 16 == 0:
            max_queue = max(max_queue, session.queue.qsize())
    feed_wall = time.perf_counter() - wall0
    writer_cpu = thread_cpu_s(session.thread.native_id)
    t_stop = time.perf_counter()
    summary = rec.stop("bench")
    stop_s = time.perf_counter() - t_stop
    wall = time.perf_counter() - wall0
    cpu = process_cpu_s() - cpu0
    catalog.close()
    size = (paths.root / summary["path"]).stat().st_size
    return {
        "rate_hz": rate,
        "seconds": seconds,
        "session_id": sid,
        "frames_sent": n,
        "frames_written": summary["frames"],
        "lost_overflow": summary["lost_overflow"],
        "lost_gap": summary["lost_gap"],
        "lost_total": summary["lost"],
        "feeder_late_ticks": late,
        "max_queue_depth": max_queue,
        "queue_size": queue_size,
        "wall_s": round(wall, 2),
        "stop_s": round(stop_s, 3),
        "cpu_process_pct_of_one_core": round(100 * cpu / wall, 1),
        "cpu_writer_thread_pct_of_one_core": round(100 * writer_cpu / feed_wall, 1),
        "file_mb": round(size / 1e6, 1),
        "mb_per_s_written": round(size / 1e6 / wall, 2),
        "wire_kb_per_frame": round(wire_bytes / 1e3, 1),
        "stored_raw_kb_per_frame": round(raw_bytes / 1e3, 1),
        "compression_ratio": round(raw_bytes * summary["frames"] / size, 2),
    }


def writer_capacity(frames: int, distinct: int, root: Path) -> dict:
    """Frames per second the writer sustains flat out: queue everything at once, time the drain."""
    paths = DataDir(root / "capacity").ensure()
    catalog = Catalog(paths.catalog)
    rec = RecordingManager(paths, catalog, queue_size=frames + 1)
    base = framesets(distinct, seed=99, distinct=distinct)
    batch = [renumber(base[i % distinct], i + 1, 1_700_000_000_000_000_000 + i * 33_333_333) for i in range(frames)]
    rec.start("cap", {})
    session = rec._active["cap"]
    t0 = time.perf_counter()
    for fs in batch:
        rec.on_frameset("cap", fs, 0)
    enqueue_s = time.perf_counter() - t0
    summary = rec.stop("cap")
    wall = time.perf_counter() - t0
    catalog.close()
    assert summary["frames"] == frames and session.error is None
    return {"frames": frames, "writer_fps": round(frames / wall, 1), "on_frameset_us": round(1e6 * enqueue_s / frames, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=300.0, help="duration per rate (default 300)")
    ap.add_argument("--rates", default="30,90", help="comma-separated frame rates")
    ap.add_argument("--queue", type=int, default=512, help="recorder queue size (the server's default)")
    ap.add_argument("--distinct", type=int, default=60, help="distinct synthetic images cycled through")
    ap.add_argument("--capacity-frames", type=int, default=900, help="frames for the flat-out writer test (0: skip)")
    ap.add_argument("--data-dir", type=Path, default=None, help="where to write (default: a temp dir, removed)")
    args = ap.parse_args()
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_record_") as tmp:
        root = args.data_dir or Path(tmp)
        for rate in (float(r) for r in args.rates.split(",")):
            results.append(run_rate(rate, args.seconds, args.queue, args.distinct, root))
            print(json.dumps(results[-1]), file=sys.stderr, flush=True)  # partial results survive a crash
        capacity = writer_capacity(args.capacity_frames, args.distinct, root) if args.capacity_frames else None
    print(json.dumps({
        "bench": "record",
        "machine": f"{platform.machine()} {os.cpu_count()} cpus, python {platform.python_version()}",
        "results": results,
        "writer_capacity": capacity,
    }, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
