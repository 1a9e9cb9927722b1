"""Curation benchmark: dataset build from MCAP (frames/s) and viewer frame fetch latency (p50/p99).

    python bench/bench_curate.py [--frames 3000] [--sessions 3] [--fetches 300]
    python bench/bench_curate.py --frames 1500 --baseline-rev main --rounds 2 --no-fetch

Prints one JSON object. Sessions are recorded first with the real recorder (synthetic 240x240
frames of realistic JPEG/PNG size). Figures:

- ``index``: building the frame index of one recording (first open; later opens use the cache).
- ``build``: dataset build with 1 decoding thread, 2 workers (``workers_2``: forked processes, as
  in the build job's process, which runs alone) and 2 threads (``workers_2_threads``: what the
  builder does beside other threads), ``--rounds`` times in turn, best of the rounds (the goal:
  >= 1000 frames/s on 2 cores), from recordings whose index is cached; ``build_cold`` includes
  indexing. Each also gives the CPU time per frame (all threads and the ended decoding
  processes) and the rate that implies on two otherwise idle cores, since wall-clock figures on
  a shared machine say more about the neighbours than about the code, and the speedup of 2
  workers over 1 in each round (parallel efficiency: 2.0 is perfect).
- ``fetch_reader``: one color JPEG + one depth frame by index through :class:`FrameReader`,
  random order; ``fetch_http``: the same through the real server (``/frames/{i}/color.jpg`` +
  ``depth.jpg``, the viewer's requests), random order and a sequential scrub.
- ``build_vs_baseline`` (with ``--baseline-rev REV``): the builder of git revision ``REV``
  (``server/datasets/build.py`` as it was there, loaded beside this one) and this builder, in
  alternating rounds on the same recordings, 2 threads each: frames/s, CPU per frame, and that
  both give the same dataset hash and statistics (the bench fails otherwise).
- ``baseline_fetch_scan``: the naive way, mcap's reader scanning to frame ``i`` (the baseline the
  index is measured against), on fewer samples.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import subprocess
import sys
import types
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _cpu() -> float:
    """CPU seconds used by this process so far (user + system, all threads), and by its children
    that have ended (the builder's decoding processes end with each build)."""
    import resource

    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)))


@contextlib.contextmanager
def another_thread(on: bool) -> Iterator[None]:
    """Keep a second, idle thread alive while on: the builder then decodes on threads, as it does
    in a process that runs other threads (it forks decoding processes only where it runs alone)."""
    if not on:
        yield
        return
    started, done = threading.Event(), threading.Event()
    t = threading.Thread(target=lambda: (started.set(), done.wait()), daemon=True)
    t.start()
    started.wait()
    try:
        yield
    finally:
        done.set()
        t.join()


def pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1e3
    return {"p50_ms": round(float(np.percentile(a, 50)), 2), "p99_ms": round(float(np.percentile(a, 99)), 2),
            "mean_ms": round(float(a.mean()), 2), "n": len(xs)}


BASELINE_HELPERS = ("server/datasets/split.py",)
"""Modules the builder imports that are taken from the baseline revision too (its statistics and splits)."""


def _module_at(rev: str, path: str, name: str) -> types.ModuleType:
    root = Path(__file__).resolve().parent.parent
    src = subprocess.run(["git", "-C", str(root), "show", f"{rev}:{path}"], check=True, capture_output=True, text=True).stdout
    mod = types.ModuleType(name)
    mod.__file__ = f"{rev}:{path}"
    sys.modules[name] = mod  # dataclasses look their module up
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    return mod


def baseline_builder(rev: str) -> types.ModuleType:
    """``server.datasets.build`` as it is at git revision ``rev``, as a module of its own, with the
    helpers of :data:`BASELINE_HELPERS` as they are at ``rev`` (the MCAP reading is this tree's)."""
    saved = {}
    for path in BASELINE_HELPERS:
        dotted = path.removesuffix(".py").replace("/", ".")
        saved[dotted] = sys.modules.get(dotted)
        sys.modules[dotted] = _module_at(rev, path, dotted.rsplit(".", 1)[-1] + "_baseline")
    try:  # the builder's "from server.datasets.split import ..." binds the baseline's helpers
        return _module_at(rev, "server/datasets/build.py", "build_baseline")
    finally:
        for dotted, mod in saved.items():
            if mod is None:
                sys.modules.pop(dotted, None)
            else:
                sys.modules[dotted] = mod


def drop(lib: object, row: object) -> None:
    """Delete a built dataset's folder: each build then starts with as much free page cache as the
    first (400 MB a build piled up in the cache made later builds pay for reclaiming it)."""
    shutil.rmtree(lib.paths.root / row.path)  # type: ignore[attr-defined]


def build_vs_baseline(lib: object, sids: list[str], rev: str, rounds: int, workers: int) -> dict[str, object]:
    """The builder at ``rev`` against this one, alternating ``rounds`` times; same hash required."""
    from server.datasets import build as new

    old = baseline_builder(rev)
    res: dict[str, list[dict[str, float]]] = {"baseline": [], "this": []}
    hashes, stats = set(), set()
    for _ in range(rounds):
        for name, mod in (("baseline", old), ("this", new)):
            c0 = _cpu()
            row = mod.build_dataset(lib, mod.BuildConfig(sessions=sids, workers=workers))
            cpu_s = _cpu() - c0
            hashes.add(row.hash)
            stats.add((lib.paths.root / row.path / "stats.json").read_text())  # type: ignore[attr-defined]
            drop(lib, row)
            res[name].append({"frames_per_s": row.card["build"]["frames_per_s"], "pool": row.card["build"].get("pool"),
                              "decode_frames_per_s": row.card["build"]["decode_frames_per_s"],
                              "cpu_ms_per_frame": round(cpu_s / row.frames * 1e3, 3)})
    assert len(hashes) == 1 and len(stats) == 1, f"the builders disagree: {hashes}"
    best = {k: max(r["frames_per_s"] for r in v) for k, v in res.items()}
    return {"baseline_rev": rev, "workers": workers, "rounds": rounds, "same_hash": True, "hash": hashes.pop(),
            "best_frames_per_s": best, "speedup_best": round(best["this"] / best["baseline"], 3), "runs": res}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=3000, help="frames in total, over all sessions")
    ap.add_argument("--sessions", type=int, default=3)
    ap.add_argument("--fetches", type=int, default=300)
    ap.add_argument("--baseline-rev", default=None, metavar="REV", help="also compare with the builder at this git revision")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of the build variants, and of each builder for --baseline-rev")
    ap.add_argument("--no-fetch", action="store_true", help="skip the frame fetch figures (build only)")
    args = ap.parse_args()

    from server.catalog.db import Catalog
    from server.curate.frames import FrameReader, build_index
    from server.curate.library import Library
    from server.synthetic.session import record_session
    from server.datasets.build import BuildConfig, build_dataset
    from server.settings import DataDir

    out: dict[str, object] = {"machine": f"{platform.machine()}, {os.cpu_count()} cpus", "python": platform.python_version(),
                              "loadavg_at_start": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="bench-curate-") as tmp:
        paths = DataDir(Path(tmp) / "data").ensure()
        cat = Catalog(paths.catalog)
        per = args.frames // args.sessions
        t = time.perf_counter()
        sids = [record_session(paths, cat, per, seed=s, distinct=100, robot_id=f"sim{s}") for s in range(args.sessions)]
        out["setup"] = {"sessions": args.sessions, "frames": per * args.sessions, "record_s": round(time.perf_counter() - t, 2),
                        "mcap_bytes": sum((paths.recordings / f"{s}.mcap").stat().st_size for s in sids)}

        lib = Library(paths, cat)
        rec0 = lib.recording_path(lib.session(sids[0]))
        t = time.perf_counter()
        idx = build_index(rec0)
        dt = time.perf_counter() - t
        out["index"] = {"frames": idx.n, "seconds": round(dt, 3), "frames_per_s": round(idx.n / dt, 1)}

        cold = build_dataset(Library(paths, cat), BuildConfig(sessions=sids, workers=2))  # indexes + caches
        out["build_cold"] = {"workers": 2, **cold.card["build"]}
        builds: dict[str, dict[str, object]] = {}
        for _round in range(args.rounds):
            fps: dict[str, float] = {}
            for key, workers, beside in (("workers_1", 1, False), ("workers_2", 2, False), ("workers_2_threads", 2, True)):
                with another_thread(beside):  # a second thread in the process: the builder decodes on threads
                    c0 = _cpu()
                    row = build_dataset(lib, BuildConfig(sessions=sids, workers=workers))
                    cpu_s = _cpu() - c0
                assert row.hash == cold.hash
                drop(lib, row)
                fps[key] = row.card["build"]["frames_per_s"]
                prev = builds.get(key)
                if prev is None or fps[key] > prev["frames_per_s"]:  # type: ignore[operator]
                    builds[key] = {"frames": row.frames, **row.card["build"], "cpu_ms_per_frame": round(cpu_s / row.frames * 1e3, 3),
                                   "implied_frames_per_s_on_2_idle_cores": round(2 * row.frames / cpu_s, 1)}
            for key in ("workers_2", "workers_2_threads"):  # 2 workers against 1 in the same round: 2.0 is perfect
                builds[key].setdefault("speedup_over_1_worker_per_round", []).append(round(fps[key] / fps["workers_1"], 2))  # type: ignore[union-attr]
        out["build"] = builds
        out["build_goal_frames_per_s"] = 1000
        if args.baseline_rev:
            out["build_vs_baseline"] = build_vs_baseline(lib, sids, args.baseline_rev, args.rounds, 2)
        if args.no_fetch:
            lib.close()
            cat.close()
            out["loadavg_at_end"] = os.getloadavg()
            print(json.dumps(out, indent=1))
            return

        rng = np.random.default_rng(0)
        r = FrameReader(rec0, idx)
        times = []
        for i in rng.integers(0, idx.n, args.fetches):
            t = time.perf_counter()
            r.color_jpeg(int(i))
            r.depth_mm(int(i))
            times.append(time.perf_counter() - t)
        out["fetch_reader_random"] = pct(times)
        r.close()

        from mcap.reader import make_reader

        def scan_to(i: int) -> None:
            want = int(idx.capture_ns[i])
            with open(rec0, "rb") as f:
                for _s, _c, m in make_reader(f).iter_messages(topics=["/camera/color/image_raw/compressed"]):
                    if m.log_time == want:
                        return

        times = []
        for i in rng.integers(0, idx.n, 20):
            t = time.perf_counter()
            scan_to(int(i))
            times.append(time.perf_counter() - t)
        out["baseline_fetch_scan"] = pct(times)

        out["fetch_http"] = http_fetches(paths, cat, sids[0], idx.n, args.fetches)
        lib.close()
        cat.close()
    out["loadavg_at_end"] = os.getloadavg()
    print(json.dumps(out, indent=1))


def http_fetches(paths: object, cat: object, sid: str, n: int, fetches: int) -> dict[str, object]:
    """Viewer requests against the real app under uvicorn, on loopback."""
    import httpx

    import server.app as app_module
    from robot_agent.zenoh_config import free_tcp_endpoint, listener
    from server.cli.serve import BackgroundServer, free_port
    from server.settings import Settings

    for m in ("sessions", "datasets"):
        if m not in app_module.ROUTER_MODULES:
            app_module.ROUTER_MODULES = [*app_module.ROUTER_MODULES, m]
    settings = Settings(data_dir=paths.root, host="127.0.0.1", port=free_port(), zenoh=listener(free_tcp_endpoint()), auth=False)  # type: ignore[attr-defined]
    res: dict[str, object] = {}
    with BackgroundServer(settings) as srv, httpx.Client(base_url=srv.url, timeout=30) as c:
        c.get(f"/api/sessions/{sid}/timeline").raise_for_status()
        rng = np.random.default_rng(1)
        for name, order in (("random", rng.integers(0, n, fetches)), ("scrub", np.arange(min(n, fetches)))):
            times = []
            for i in order:
                t = time.perf_counter()
                a = c.get(f"/api/sessions/{sid}/frames/{int(i)}/color.jpg")
                b = c.get(f"/api/sessions/{sid}/frames/{int(i)}/depth.jpg")
                times.append(time.perf_counter() - t)
                assert a.status_code == b.status_code == 200
            res[name] = pct(times)
    res["note"] = "color.jpg + depth.jpg (false color) per frame, sequential requests on one connection"
    return res


if __name__ == "__main__":
    main()
