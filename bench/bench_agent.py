"""Agent benchmarks: command latency and frameset streaming over loopback Zenoh.

Prints one JSON object. The agent drives the MuJoCo sim (``empty_room``) in real time;
the client is a second Zenoh session in this process, connected over TCP on loopback with
shared memory off, so the figures stand for a network link rather than same-process delivery.

    python bench/bench_agent.py [--commands 1000] [--seconds 20] [--rates 30,90] [--burn K]
    python bench/bench_agent.py --tx-queue-ab 3 --burn 2 --seconds 15
    python bench/bench_agent.py --encoder-ab 3 --burn 1 --rate 30 --seconds 20
    python bench/bench_agent.py --command-floor 2 --burn 1 --seconds 60

``--tx-queue-ab N`` instead compares, in the same run, 90 Hz streaming with Zenoh's default
transmit queue for the ``data`` priority (2 batches) against steerlab's
(``DATA_TX_QUEUE_BATCHES``), N rounds each, alternating; ``--burn K`` runs K busy-looping
processes meanwhile, as another user's work would on a shared machine.

``--encoder-ab N`` compares, in the same run, the agent encoding JPEG / PNG on its loop thread
(``encoder="inline"``) against its encoder threads with the camera's noise model still on the loop
(``threads-noise-on-loop``, the threaded path before the noise moved) and with it on the encoder
threads (``"threads"``), N rounds each, alternating, at ``--rate`` Hz, with commands sent at 100 Hz throughout (their publish -> applied
latency is measured in the same window), under ``--burn K`` busy processes. CPU per frame is the
whole process's CPU time (agent + client) over the frames the agent sent; the loop thread's own
CPU per frame is given beside it (``loop_thread_cpu_ms_per_frame``, from /proc).

``--command-floor N`` measures what the command latency is made of: the same 100 Hz commands with
an idle agent (1 Hz, no frame subscriber: the command path alone, Zenoh and the Python callback),
with a streaming agent whose camera hands out one still frame (no render or noise), and with the
full 30 Hz tick, N rounds each, alternating, under ``--burn K``; each with its histogram.
"""

from __future__ import annotations

import argparse
import gc
import multiprocessing as mp
import json
import os
import resource
import sys
import threading
import time
from pathlib import Path
from typing import Iterable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robot_agent.agent import Agent, AgentConfig  # noqa: E402
from robot_agent.hardware.base import CameraFrame  # noqa: E402
from robot_agent.protocol import Command, Frameset, Keys, Mode  # noqa: E402
from robot_agent.sim import build_sim  # noqa: E402
from robot_agent.zenoh_config import connector, free_tcp_endpoint, listener  # noqa: E402


def pct(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 3) if values else float("nan")


def start_agent(ep: str, rate: float, on_applied=None, encoder: str = "threads") -> Agent:
    """The agent on the sim. ``encoder`` is an AgentConfig encoder, or ``threads-noise-on-loop``:
    encoder threads with the camera's noise model kept on the loop thread (as before it moved);
    a ``+fifo`` suffix runs the loop thread under SCHED_FIFO (``AgentConfig.loop_priority``)."""
    cam, drive, world = build_sim("empty_room", seed=0, realtime=True, camera_hz=rate)
    priority = 0
    if encoder.endswith("+fifo"):
        encoder, priority = encoder.removesuffix("+fifo"), FIFO_PRIORITY
    if encoder == "threads-noise-on-loop":
        cam.capture_deferred = cam.capture  # type: ignore[method-assign]
        encoder = "threads"
    agent = Agent(AgentConfig(robot_id="bench", rate_hz=rate, encoder=encoder, loop_priority=priority), cam, drive,
                  connector(ep), world=world, on_applied=on_applied)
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


def thread_cpu_s(native_id: int | None) -> float:
    """CPU seconds (user + system) of one thread of this process, from /proc (Linux); nan elsewhere."""
    try:
        fields = Path(f"/proc/self/task/{native_id}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class GcTimes:
    """Python's garbage collections in this process while it is open: how many per generation,
    and each one that took over 5 ms, with its ``time.perf_counter`` (to match with a missed
    tick's ``at_s``)."""

    def __init__(self) -> None:
        self.counts = [0, 0, 0]
        self.long: list[dict] = []
        self._t0 = 0.0

    def _callback(self, phase: str, info: dict) -> None:
        now = time.perf_counter()
        if phase == "start":
            self._t0 = now
            return
        self.counts[info["generation"]] += 1
        ms = (now - self._t0) * 1e3
        if ms > 5:
            self.long.append({"generation": info["generation"], "ms": round(ms, 3), "at_s": round(now, 4)})

    def __enter__(self) -> GcTimes:
        gc.callbacks.append(self._callback)
        return self

    def __exit__(self, *exc: object) -> None:
        gc.callbacks.remove(self._callback)

    def summary(self) -> dict:
        return {"collections_by_generation": self.counts, "over_5ms": self.long}


def bench_streaming(rate: float, seconds: float, encoder: str = "threads", commands: bool = False) -> dict:
    """Frames sustained, lost and latency at ``rate`` Hz for ``seconds``; with ``commands``, command latency too."""
    import zenoh

    ep = free_tcp_endpoint()
    server = listener(ep).open()
    lat: list[float] = []
    seqs: list[int] = []

    def on_frame(sample) -> None:
        t = time.time_ns()
        fs = Frameset.decode(sample.payload.to_bytes())
        lat.append((t - fs.capture_ns) / 1e6)
        seqs.append(fs.seq)

    cmd_lat: dict[int, float] = {}

    def on_applied(cmd: Command, t_ns: int) -> None:
        if cmd.sender == "bench":
            cmd_lat[cmd.seq] = (t_ns - cmd.stamp_ns) / 1e6

    sub = server.declare_subscriber(Keys("bench").frames, on_frame)
    agent = start_agent(ep, rate, on_applied, encoder)
    sending = threading.Event()
    cmd_thread = None
    if commands:
        pub = server.declare_publisher(Keys("bench").cmd, priority=zenoh.Priority.REAL_TIME,
                                       congestion_control=zenoh.CongestionControl.DROP, express=True)

        def send() -> None:
            seq = 0
            while not sending.is_set():
                seq += 1
                pub.put(Command(seq, time.time_ns(), 0.1, (seq % 7 - 3) / 10, Mode.TELEOP, "bench").encode())
                sending.wait(0.01)

        cmd_thread = threading.Thread(target=send, daemon=True)
        cmd_thread.start()
    try:
        agent.started.wait(10)
        t_end = time.time() + 2.0
        while time.time() < t_end and not seqs:
            time.sleep(0.01)
        lat.clear(), seqs.clear(), cmd_lat.clear()
        sent0, dropped0 = agent.counters.frames_sent, agent.counters.frames_dropped
        agent.tick_timing.reset()
        loop_id = agent._thread.native_id if agent._thread is not None else None
        with GcTimes() as gc_times:
            cpu0, wall0, loop0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter(), thread_cpu_s(loop_id)
            time.sleep(seconds)
            sent1, dropped1 = agent.counters.frames_sent, agent.counters.frames_dropped
            ticks = agent.tick_timing.summary()
        cpu1, wall1, loop1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter(), thread_cpu_s(loop_id)
        window_cmds = list(cmd_lat.values())
        time.sleep(0.5)  # let frames in flight arrive before counting
        lo, hi = sent0 + dropped0 + 1, sent1 + dropped1  # frame seq = sent + dropped + 1
        got = [q for q in seqs if lo <= q <= hi]
        cpu_s = cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime
        cpu = cpu_s / (wall1 - wall0)
        out = {
            "encoder": encoder,
            "loop_priority": agent.counters.loop_priority,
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
            "cpu_ms_per_frame": round(1000 * cpu_s / max(sent1 - sent0, 1), 3),
            "loop_thread_cpu_ms_per_frame": round(1000 * (loop1 - loop0) / max(sent1 - sent0, 1), 3),
            # Every tick that made the loop miss (up to 64), split into its phases, and which
            # phase was the longest in each: robot_agent/tick_timing.py.
            "missed_ticks": {"longest_phase": ticks["longest_phase"], "phase_max_ms": ticks["max_ms"],
                             "misses": ticks["misses"]},
            "gc": gc_times.summary(),
        }
        if commands:
            out["command_latency"] = {"applied": len(window_cmds), "p50_ms": pct(window_cmds, 50), "p99_ms": pct(window_cmds, 99),
                                      "max_ms": round(max(window_cmds), 3) if window_cmds else None}
        return out
    finally:
        sending.set()
        if cmd_thread is not None:
            cmd_thread.join(2)
        agent.stop()
        sub.undeclare()
        server.close()


def _burn(stop: "mp.synchronize.Event") -> None:
    while not stop.is_set():
        sum(i * i for i in range(10_000))


class Burners:
    """``k`` busy-looping processes, as another user's work on the same cores (a context manager)."""

    def __init__(self, k: int) -> None:
        self.stop = mp.Event()
        self.procs = [mp.Process(target=_burn, args=(self.stop,), daemon=True) for _ in range(k)]

    def __enter__(self) -> Burners:
        for pr in self.procs:
            pr.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        for pr in self.procs:
            pr.join(5)


def _merge_counts(counts: "Iterable[dict[str, int]]") -> dict[str, int]:
    """The sum of several {phase: misses} counts."""
    total: dict[str, int] = {}
    for c in counts:
        for k, v in c.items():
            total[k] = total.get(k, 0) + v
    return total


ENCODER_VARIANTS = ("inline", "threads-noise-on-loop", "threads", "inline+fifo", "threads+fifo")
DEFAULT_ENCODER_VARIANTS = ("inline", "threads-noise-on-loop", "threads")
FIFO_PRIORITY = 10
"""SCHED_FIFO priority of the ``+fifo`` variants' loop thread."""


def encoder_ab(rounds: int, rate: float, seconds: float, burners: int, variants: tuple[str, ...] = DEFAULT_ENCODER_VARIANTS) -> dict:
    """Inline vs threaded frame encoding (with the noise model on the loop, as before, and off
    it, as now), alternating rounds, commands at 100 Hz throughout; ``variants`` picks which."""
    runs: dict[str, list[dict]] = {name: [] for name in variants}
    with Burners(burners):
        for _ in range(rounds):
            for name, rs in runs.items():
                rs.append(bench_streaming(rate, seconds, name, commands=True))
    summary = {}
    for name, rs in runs.items():
        summary[name] = {
            "frames_sent": sum(r["frames_sent"] for r in rs),
            "ticks_missed": sum(r["frames_dropped_by_agent"] for r in rs),
            "frames_lost_in_transit": sum(r["frames_lost_in_transit"] for r in rs),
            "cpu_ms_per_frame": [r["cpu_ms_per_frame"] for r in rs],
            "loop_thread_cpu_ms_per_frame": [r["loop_thread_cpu_ms_per_frame"] for r in rs],
            "command_p99_ms": [r["command_latency"]["p99_ms"] for r in rs],
            "capture_to_received_p99_ms": [r["latency_p99_ms"] for r in rs],
            "missed_longest_phase": _merge_counts(r["missed_ticks"]["longest_phase"] for r in rs),
        }
    return {"rate_hz": rate, "rounds": rounds, "seconds": seconds, "burners": burners, "baseline": "inline",
            "summary": summary, "runs": runs}


FLOOR_VARIANTS = {
    "idle": "the agent at 1 Hz, nobody subscribed to its frames: the command path alone",
    "still_frame": "30 Hz, the camera handing out one pre-rendered frame: no render or noise, "
                   "encoding, publishing and physics as usual",
    "full": "30 Hz on the sim, frames received by a subscriber: the --encoder-ab inline run",
}


def command_window(variant: str, seconds: float) -> dict:
    """Publish -> applied for commands sent at 100 Hz for ``seconds``, in one FLOOR_VARIANTS case."""
    import zenoh

    ep = free_tcp_endpoint()
    server = listener(ep).open()
    lat: dict[int, float] = {}

    def on_applied(cmd: Command, t_ns: int) -> None:
        if cmd.sender == "bench":
            lat[cmd.seq] = (t_ns - cmd.stamp_ns) / 1e6

    sub = None
    if variant == "full":
        sub = server.declare_subscriber(Keys("bench").frames, lambda s: Frameset.decode(s.payload.to_bytes()))
    agent = start_agent(ep, 1.0 if variant == "idle" else 30.0, on_applied, "inline")
    if variant == "still_frame":
        # The first capture renders on the loop thread (the GL context is bound to it); every
        # later tick gets that frame again.
        render, kept = agent.camera.capture, []

        def still() -> CameraFrame:
            if not kept:
                kept.append(render())
            return kept[0]

        agent.camera.capture = still  # type: ignore[method-assign]
    pub = server.declare_publisher(Keys("bench").cmd, priority=zenoh.Priority.REAL_TIME,
                                   congestion_control=zenoh.CongestionControl.DROP, express=True)
    try:
        agent.started.wait(10)
        seq, warm_until, t_end = 0, time.monotonic() + 1.0, time.monotonic() + 1.0 + seconds
        while time.monotonic() < t_end:
            seq += 1
            if time.monotonic() < warm_until:
                lat.clear()  # the route's first commands, and the agent's start-up, are not counted
            pub.put(Command(seq, time.time_ns(), 0.1, (seq % 7 - 3) / 10, Mode.TELEOP, "bench").encode())
            time.sleep(0.01)
        time.sleep(0.2)
    finally:
        agent.stop()
        if sub is not None:
            sub.undeclare()
        server.close()
    v = np.array(list(lat.values()))
    edges = [0, 1, 2, 3, 4, 5, 6, 8, 12, 1000]
    return {"applied": int(v.size), "p50_ms": pct(list(v), 50), "p99_ms": pct(list(v), 99),
            "max_ms": round(float(v.max()), 3) if v.size else None,
            "over_2ms_percent": round(100 * float((v > 2).mean()), 2) if v.size else None,
            "over_4ms_percent": round(100 * float((v > 4).mean()), 2) if v.size else None,
            "histogram_ms": {f"{lo}-{hi}": int(n) for lo, hi, n in zip(edges, edges[1:], np.histogram(v, edges)[0])}}


def command_floor(rounds: int, seconds: float, burners: int) -> dict:
    """The command latency's floor on this machine and what a streaming tick adds to it: each
    FLOOR_VARIANTS case, alternating rounds, under ``burners`` busy processes."""
    runs: dict[str, list[dict]] = {name: [] for name in FLOOR_VARIANTS}
    with Burners(burners):
        for _ in range(rounds):
            for name, rs in runs.items():
                rs.append(command_window(name, seconds))
    return {"rounds": rounds, "seconds": seconds, "burners": burners, "variants": FLOOR_VARIANTS,
            "summary": {name: {"p99_ms": [r["p99_ms"] for r in rs], "p50_ms": [r["p50_ms"] for r in rs],
                               "over_4ms_percent": [r["over_4ms_percent"] for r in rs]} for name, rs in runs.items()},
            "runs": runs}


def tx_queue_ab(rounds: int, seconds: float, burners: int) -> dict:
    """90 Hz streaming with Zenoh's default data queue vs ours (and a longer wait before a
    drop), alternating, under ``burners`` busy processes."""
    import robot_agent.zenoh_config as zc

    ours = (zc.DATA_TX_QUEUE_BATCHES, zc.WAIT_BEFORE_DROP_US)
    variants = {"zenoh_default_q2_wait1ms": (2, 1000), f"steerlab_q{ours[0]}_wait{ours[1] // 1000}ms": ours,
                "q16_wait5ms": (16, 5000)}
    runs: dict[str, list[dict]] = {name: [] for name in variants}
    try:
        with Burners(burners):
            for _ in range(rounds):
                for name, (size, wait_us) in variants.items():
                    zc.DATA_TX_QUEUE_BATCHES, zc.WAIT_BEFORE_DROP_US = size, wait_us
                    runs[name].append(bench_streaming(90.0, seconds))
    finally:
        zc.DATA_TX_QUEUE_BATCHES, zc.WAIT_BEFORE_DROP_US = ours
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
    ap.add_argument("--burn", type=int, default=0, metavar="K", help="Busy processes beside the runs (streaming, --tx-queue-ab, --encoder-ab).")
    ap.add_argument("--encoder-ab", type=int, default=0, metavar="N", help="Compare inline vs threaded encoding, N rounds each.")
    ap.add_argument("--rate", type=float, default=30.0, help="Frame rate of the --encoder-ab runs.")
    ap.add_argument("--encoders", default=",".join(DEFAULT_ENCODER_VARIANTS),
                    help=f"Comma list of the --encoder-ab variants to run, of {','.join(ENCODER_VARIANTS)}.")
    ap.add_argument("--rates", default="30,90", help="Comma list of the streaming runs' frame rates (the plain run).")
    ap.add_argument("--command-floor", type=int, default=0, metavar="N",
                    help="Command latency with an idle agent, a still frame and the full tick, N rounds each (--seconds each).")
    a = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    if a.command_floor:
        load = os.getloadavg()
        res = command_floor(a.command_floor, a.seconds, a.burn)
        print(json.dumps({"machine": f"{os.cpu_count()} cores, CPU only", "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                          "loadavg_before": load, "loadavg_after": os.getloadavg(), "command_floor": res}, indent=2))
        return
    if a.encoder_ab:
        load = os.getloadavg()
        variants = tuple(v.strip() for v in a.encoders.split(",") if v.strip())
        unknown = sorted(set(variants) - set(ENCODER_VARIANTS))
        if unknown or not variants:
            ap.error(f"--encoders: unknown {unknown}; choose from {','.join(ENCODER_VARIANTS)}")
        res = encoder_ab(a.encoder_ab, a.rate, a.seconds, a.burn, variants)
        print(json.dumps({"machine": f"{os.cpu_count()} cores, CPU only", "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                          "loadavg_before": load, "loadavg_after": os.getloadavg(), "encoder_ab": res}, indent=2))
        return
    if a.tx_queue_ab:
        print(json.dumps({"machine": f"{os.cpu_count()} cores, CPU only", "tx_queue_ab": tx_queue_ab(a.tx_queue_ab, a.seconds, a.burn)},
                         indent=2))
        return
    rates = [float(r) for r in a.rates.split(",") if r.strip()]
    load = os.getloadavg()
    with Burners(a.burn):
        out = {
            "machine": f"{os.cpu_count()} cores, CPU only",
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "loadavg_before": load,
            "burners": a.burn,
            "command_latency": bench_command_latency(a.commands),
            "streaming": [bench_streaming(rate, a.seconds) for rate in rates],
        }
    out["loadavg_after"] = os.getloadavg()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
