"""Agent benchmarks: command latency and frameset streaming over loopback Zenoh.

Prints one JSON object. The agent drives the MuJoCo sim (``empty_room``) in real time;
the client is a second Zenoh session in this process, connected over TCP on loopback with
shared memory off, so the figures stand for a network link rather than same-process delivery.

    python bench/bench_agent.py [--commands 1000] [--seconds 20]
    python bench/bench_agent.py --tx-queue-ab 3 --burn 2 --seconds 15

``--tx-queue-ab N`` instead compares, in the same run, 90 Hz streaming with Zenoh's default
transmit queue for the ``data`` priority (2 batches) against steerlab's
(``DATA_TX_QUEUE_BATCHES``), N rounds each, alternating; ``--burn K`` runs K busy-looping
processes meanwhile, as another user's work would on a shared machine.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import json
import os
import resource
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robot_agent.agent import Agent, AgentConfig  # noqa: E402
from robot_agent.protocol import Command, Frameset, Keys, Mode  # noqa: E402
from robot_agent.sim import build_sim  # noqa: E402
from robot_agent.zenoh_config import connector, free_tcp_endpoint, listener  # noqa: E402


def pct(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 3) if values else float("nan")


def start_agent(ep: str, rate: float, on_applied=None) -> Agent:
    cam, drive, world = build_sim("empty_room", seed=0, realtime=True, camera_hz=rate)
    agent = Agent(AgentConfig(robot_id="bench", rate_hz=rate), cam, drive, connector(ep), world=world, on_applied=on_applied)
    agent.start()
    return agent


def bench_command_latency(n: int) -> dict:
    """Publish -> applied on the agent, over n commands sent at 100 Hz."""
    import zenoh

    ep = free_tcp_endpoint()
    server = listener(ep).open()
    applied: dict[int, int] = {}
    done = threading.Event()

    def on_applied(cmd: Command, t_ns: int) -> None:
        if cmd.sender == "bench":
            applied[cmd.seq] = t_ns - cmd.stamp_ns
            if len(applied) >= n:
                done.set()

    agent = start_agent(ep, 30.0, on_applied)
    try:
        keys = Keys("bench")
        pub = server.declare_publisher(
            keys.cmd, priority=zenoh.Priority.REAL_TIME, congestion_control=zenoh.CongestionControl.DROP, express=True
        )
        agent.started.wait(10)
        # Wait until the route is up: the first command that gets applied.
        seq = 0
        while not applied and seq < 500:
            seq += 1
            pub.put(Command(seq, time.time_ns(), 0.1, 0.1, Mode.TELEOP, "bench").encode())
            time.sleep(0.01)
        applied.clear()
        first = seq + 1
        for i in range(n):
            pub.put(Command(first + i, time.time_ns(), 0.1, (i % 7 - 3) / 10, Mode.TELEOP, "bench").encode())
            time.sleep(0.01)
        done.wait(5)
        lat = [v / 1e6 for v in applied.values()]
        return {
            "commands": n,
            "applied": len(lat),
            "p50_ms": pct(lat, 50),
            "p99_ms": pct(lat, 99),
            "max_ms": round(max(lat), 3) if lat else None,
            "goal": "p99 < 5 ms",
        }
    finally:
        agent.stop()
        server.close()


def bench_streaming(rate: float, seconds: float) -> dict:
    """Frames sustained, lost and latency at ``rate`` Hz for ``seconds``."""
    ep = free_tcp_endpoint()
    server = listener(ep).open()
    lat: list[float] = []
    seqs: list[int] = []

    def on_frame(sample) -> None:
        t = time.time_ns()
        fs = Frameset.decode(sample.payload.to_bytes())
        lat.append((t - fs.capture_ns) / 1e6)
        seqs.append(fs.seq)

    sub = server.declare_subscriber(Keys("bench").frames, on_frame)
    agent = start_agent(ep, rate)
    try:
        agent.started.wait(10)
        t_end = time.time() + 2.0
        while time.time() < t_end and not seqs:
            time.sleep(0.01)
        lat.clear(), seqs.clear()
        sent0, dropped0 = agent.counters.frames_sent, agent.counters.frames_dropped
        cpu0, wall0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        time.sleep(seconds)
        sent1, dropped1 = agent.counters.frames_sent, agent.counters.frames_dropped
        cpu1, wall1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        time.sleep(0.5)  # let frames in flight arrive before counting
        lo, hi = sent0 + dropped0 + 1, sent1 + dropped1  # frame seq = sent + dropped + 1
        got = [q for q in seqs if lo <= q <= hi]
        cpu = (cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime) / (wall1 - wall0)
        return {
            "rate_hz": rate,
            "seconds": seconds,
            "fps_received": round(len(got) / (wall1 - wall0), 2),  # frames of the window, arrived
            "frames_received": len(got),
            "frames_sent": sent1 - sent0,
            "frames_lost_in_transit": max(0, (sent1 - sent0) - len(set(got))),
            "frames_dropped_by_agent": dropped1 - dropped0,
            "latency_p50_ms": pct(lat, 50),
            "latency_p99_ms": pct(lat, 99),
            "process_cpu_percent": round(100 * cpu, 1),
        }
    finally:
        agent.stop()
        sub.undeclare()
        server.close()


def _burn(stop: "mp.synchronize.Event") -> None:
    while not stop.is_set():
        sum(i * i for i in range(10_000))


def tx_queue_ab(rounds: int, seconds: float, burners: int) -> dict:
    """90 Hz streaming with Zenoh's default data queue vs ours (and a longer wait before a
    drop), alternating, under ``burners`` busy processes."""
    import robot_agent.zenoh_config as zc

    ours = (zc.DATA_TX_QUEUE_BATCHES, zc.WAIT_BEFORE_DROP_US)
    variants = {"zenoh_default_q2_wait1ms": (2, 1000), f"steerlab_q{ours[0]}_wait{ours[1] // 1000}ms": ours,
                "q16_wait5ms": (16, 5000)}
    stop = mp.Event()
    procs = [mp.Process(target=_burn, args=(stop,), daemon=True) for _ in range(burners)]
    for pr in procs:
        pr.start()
    runs: dict[str, list[dict]] = {name: [] for name in variants}
    try:
        for _ in range(rounds):
            for name, (size, wait_us) in variants.items():
                zc.DATA_TX_QUEUE_BATCHES, zc.WAIT_BEFORE_DROP_US = size, wait_us
                runs[name].append(bench_streaming(90.0, seconds))
    finally:
        zc.DATA_TX_QUEUE_BATCHES, zc.WAIT_BEFORE_DROP_US = ours
        stop.set()
        for pr in procs:
            pr.join(5)
    summary = {name: {"frames_sent": sum(r["frames_sent"] for r in rs),
                      "frames_lost_in_transit": sum(r["frames_lost_in_transit"] for r in rs),
                      "frames_dropped_by_agent": sum(r["frames_dropped_by_agent"] for r in rs),
                      "latency_p99_ms": [r["latency_p99_ms"] for r in rs]} for name, rs in runs.items()}
    return {"rate_hz": 90.0, "rounds": rounds, "seconds": seconds, "burners": burners, "summary": summary, "runs": runs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--commands", type=int, default=1000)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--tx-queue-ab", type=int, default=0, metavar="N", help="Compare data tx queue sizes, N rounds each.")
    ap.add_argument("--burn", type=int, default=0, metavar="K", help="Busy processes beside the --tx-queue-ab runs.")
    a = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    if a.tx_queue_ab:
        print(json.dumps({"machine": f"{os.cpu_count()} cores, CPU only", "tx_queue_ab": tx_queue_ab(a.tx_queue_ab, a.seconds, a.burn)},
                         indent=2))
        return
    out = {
        "machine": f"{os.cpu_count()} cores, CPU only",
        "command_latency": bench_command_latency(a.commands),
        "streaming": [bench_streaming(30.0, a.seconds), bench_streaming(90.0, a.seconds)],
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
