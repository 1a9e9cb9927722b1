"""What an attack costs the server's event loop: per-iteration CPU, the busiest callbacks, GC pauses.

The real app (login on) under uvicorn on a thread, the sim agent and one attack of
``bench_attacks.py`` each in a process of its own (as with ``steerlab serve``). While the attack runs, every
callback the event loop runs is timed in CPU time of the loop's thread (``time.thread_time``:
what the loop itself spends, not the time the scheduler of a loaded machine takes from it),
summed per loop iteration, and every collection of Python's cycle collector is timed (wall
time). This is how the causes in docs/reliability.md were found; the figures are a loaded
machine's too, but CPU time barely depends on the load.

    python bench/loop_probe.py half_open [--seconds 5]

Prints one JSON object: the iterations over 3 ms of CPU (count, the worst, how many callbacks
they ran), single callbacks over 10 ms, the callbacks with the most CPU in all, and per
generation the number of collections and the longest.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import gc
import json
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import bench_attacks  # noqa: E402

LOOP_THREAD = "uvicorn"  # BackgroundServer's thread


class Probe:
    """Times the loop's callbacks and iterations (on the uvicorn thread only) and GC pauses."""

    def __init__(self) -> None:
        self.iterations: list[tuple[float, int]] = []  # (CPU ms, callbacks) of iterations over 3 ms
        self.per_callback: collections.Counter[str] = collections.Counter()  # CPU s
        self.single: list[tuple[float, str]] = []  # callbacks over 10 ms of CPU
        self.collections: list[tuple[int, float]] = []  # (generation, wall ms)
        self._busy = [0.0, 0]
        self._gc_t0 = 0.0
        self.recording = False

    def install(self) -> None:
        probe = self
        run_once = asyncio.base_events.BaseEventLoop._run_once  # type: ignore[attr-defined]
        run = asyncio.events.Handle._run

        def timed_run_once(loop: Any) -> None:
            if threading.current_thread().name != LOOP_THREAD or not probe.recording:
                return run_once(loop)
            probe._busy = [0.0, 0]
            run_once(loop)
            if probe._busy[0] > 0.003:
                probe.iterations.append((probe._busy[0] * 1000, probe._busy[1]))

        def timed_run(handle: Any) -> None:
            if threading.current_thread().name != LOOP_THREAD or not probe.recording:
                return run(handle)
            t = time.thread_time()
            run(handle)
            d = time.thread_time() - t
            probe._busy[0] += d
            probe._busy[1] += 1
            name = _callback_name(handle)
            probe.per_callback[name] += d
            if d > 0.010:
                probe.single.append((round(d * 1000, 1), name))

        asyncio.base_events.BaseEventLoop._run_once = timed_run_once  # type: ignore[attr-defined]
        asyncio.events.Handle._run = timed_run  # type: ignore[method-assign]
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        if not self.recording:
            return
        if phase == "start":
            self._gc_t0 = time.perf_counter()
        else:
            self.collections.append((info["generation"], (time.perf_counter() - self._gc_t0) * 1000))

    def report(self) -> dict[str, Any]:
        worst = sorted(self.iterations)[-10:]
        return {
            "iterations_over_3ms": len(self.iterations),
            "iterations_over_10ms": sum(ms > 10 for ms, _ in self.iterations),
            "worst_iterations": [{"cpu_ms": round(ms, 1), "callbacks": n} for ms, n in worst],
            "callbacks_over_10ms": self.single,
            "cpu_s_in_callbacks": round(sum(self.per_callback.values()), 3),
            "busiest_callbacks_s": [[k, round(v, 3)] for k, v in self.per_callback.most_common(10)],
            "gc": {str(g): {"collections": sum(1 for x, _ in self.collections if x == g),
                            "longest_ms": round(max([ms for x, ms in self.collections if x == g] or [0.0]), 1)}
                   for g in (0, 1, 2)},
        }


def _callback_name(handle: Any) -> str:
    cb = handle._callback
    name = getattr(cb, "__qualname__", type(cb).__name__)
    owner = getattr(cb, "__self__", None)
    if isinstance(owner, asyncio.Task):  # a task step: name its coroutine
        name = getattr(owner.get_coro(), "__qualname__", name)
    return str(name)


def _drain(conn: Any) -> None:
    """Read the agent's reports (applied commands) so that its pipe never fills."""
    while True:
        try:
            conn.recv()
        except (EOFError, OSError):
            return


def main() -> None:
    import multiprocessing as mp

    from bench_control import _agent_child
    from robot_agent.zenoh_config import free_tcp_endpoint, listener
    from server.cli.serve import BackgroundServer, announce_login, free_port
    from server.settings import Settings

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("attack", choices=sorted(bench_attacks.ATTACKS))
    ap.add_argument("--seconds", type=float, default=5.0, help="how long the attack runs")
    a = ap.parse_args()
    probe = Probe()
    probe.install()
    ep = free_tcp_endpoint()
    with tempfile.TemporaryDirectory(prefix="steerlab-probe-") as tmp:
        settings = Settings(data_dir=Path(tmp), host="127.0.0.1", port=free_port(), zenoh=listener(ep), auth=True)
        with BackgroundServer(settings) as srv:
            lines: list[str] = []
            announce_login(srv.app, srv.url, lines.append)
            token = lines[1].rsplit(" ", 1)[1]
            ctx = mp.get_context("spawn")
            agent_stop = ctx.Event()
            reports, child_end = ctx.Pipe(duplex=False)
            agent = ctx.Process(target=_agent_child, args=(ep, "empty_room", child_end, agent_stop))
            agent.start()
            threading.Thread(target=_drain, args=(reports,), daemon=True).start()
            try:
                bridge = srv.services.bridge
                bridge.wait_for(lambda: (r := bridge.robot("sim1", create=False)) is not None and r.state is not None, 60)
                go, stop, made = ctx.Event(), ctx.Event(), ctx.Value("q", 0)
                child = ctx.Process(target=bench_attacks._attack_child,
                                    args=(a.attack, bench_attacks.Target(srv.url, token), go, stop, made))
                child.start()
                threading.Event().wait(2.0)  # the attacker's imports done; the server idle
                probe.recording = True
                t0 = time.monotonic()
                go.set()
                threading.Event().wait(a.seconds)
                stop.set()
                child.join(60)
                threading.Event().wait(1.0)  # what the attack's end costs (closing its sockets)
                probe.recording = False
                elapsed = time.monotonic() - t0
            finally:
                agent_stop.set()
                agent.join(20)
    print(json.dumps({"benchmark": "loop_probe", "attack": a.attack, "attack_requests": made.value,
                      "seconds": round(elapsed, 1), **probe.report(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}))


if __name__ == "__main__":
    main()
