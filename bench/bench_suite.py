"""Wall time of the closed-loop suite: the quick suite with 1 and 2 episode processes, and an estimate of the standard one.

    python bench/bench_suite.py [--suite quick] [--model tiny|paper|none] [--no-record]
    python bench/bench_suite.py --episode-ab 4      # one 10 s expert episode, recorded or not, alternating

Drives the expert and (unless ``--model none``) an untrained NetGated of the given size (its
steering is arbitrary; inference cost is what counts) over the suite, once with ``workers=1``
(the baseline, same run) and once with ``workers=2``, recording every episode as a session, and
prints JSON: wall seconds, sim seconds per wall second, and the standard suite's estimated wall
time per driver at the measured rate. Figures go in docs/benchmarks.md with the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="quick")
    ap.add_argument("--model", choices=["tiny", "paper", "none"], default="tiny")
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--episode-ab", type=int, default=0, metavar="N",
                    help="instead: time office/1000 (10 s, expert) N times each without and with recording, alternating")
    ns = ap.parse_args()
    if ns.episode_ab:
        print(json.dumps(episode_ab(ns.episode_ab), indent=1))
        return
    from server.closedloop.runner import run_closed_loop
    from server.synthetic.run import make_run
    from server.closedloop.suite import get_suite

    suite, std = get_suite(ns.suite), get_suite("standard")
    out: dict = {"suite": suite.tag, "model": ns.model, "record": not ns.no_record, "load_avg_start": os.getloadavg(),
                 "date": time.strftime("%Y-%m-%d %H:%M")}
    with tempfile.TemporaryDirectory() as tmp:
        runs = []
        if ns.model != "none":
            make_run(Path(tmp) / "runs" / "netgated", "netgated", ns.model)
            runs = ["netgated"]
        drivers = len(runs) + 1
        sim_s = drivers * len(suite.pairs) * suite.seconds
        for workers in (1, 2):
            t0 = time.perf_counter()
            s = run_closed_loop(runs, data_dir=tmp, suite=suite, workers=workers, record=not ns.no_record,
                                out=Path(tmp) / f"cl-{workers}")
            wall = time.perf_counter() - t0
            out[f"workers_{workers}"] = {
                "wall_s": round(wall, 1), "sim_s": sim_s, "sim_per_wall": round(sim_s / wall, 2),
                "per_episode_speedup": {n: [e["speedup"] for e in d["episodes"]] for n, d in s["drivers"].items()},
                "standard_estimate_min_per_driver": round(len(std.pairs) * std.seconds / (sim_s / wall) / 60, 1)}
    out["load_avg_end"] = os.getloadavg()
    print(json.dumps(out, indent=1))


def episode_ab(n: int) -> dict:
    """The recorder's cost on one episode: the same seeded episode, unrecorded (baseline) and recorded, in turn."""
    from server.closedloop.pool import EpisodeTask, run_task

    out: dict = {"load_avg_start": os.getloadavg(), "date": time.strftime("%Y-%m-%d %H:%M"), "unrecorded_s": [], "recorded_s": []}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(n):
            for key, data_dir in (("unrecorded_s", None), ("recorded_s", tmp)):
                ep = run_task(EpisodeTask(driver="expert", preset="office", seed=1000, seconds=10.0, data_dir=data_dir))
                out[key].append(round(ep.wall_s, 2))
    out["load_avg_end"] = os.getloadavg()
    return out


if __name__ == "__main__":
    main()
