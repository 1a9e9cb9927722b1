"""Attacks beside an operator driving and a recording: control p99, /api/health, frames lost, server CPU/RSS.

The rig of ``bench_load.py`` (``steerlab serve`` with login on, the sim agent, the operator's
control socket, a recording per phase), with one attack from docs/reliability.md running in
a process of its own during each phase (an attacker is another program: its client work must
not share the GIL of the operator being measured). Every attack is bounded in count and in time (it
stops when the phase ends). A phase without an attack comes first, as the same-run baseline.

    python bench/bench_attacks.py [--intents 100] [--only half_open,me_guess]

Prints one JSON object: per phase the control latency (intent -> agent applies it, ms), the
latency of ``GET /api/health`` polled every 100 ms, the recording's frames and losses, and the
server's CPU (% of one core) and peak RSS.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import threading
import time
from pathlib import Path
from dataclasses import dataclass
from typing import Any, Callable
from urllib.parse import urlsplit

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_control import summary  # noqa: E402
from bench_load import Load  # noqa: E402

Attack = Callable[["Target", Any], int]


@dataclass(frozen=True)
class Target:
    """What an attack needs to know of the server (picklable: attacks run in their own process)."""

    url: str
    token: str


def _attack_child(name: str, target: Target, go: Any, stop: Any, made: Any) -> None:
    """Run one attack in a process of its own, from ``go`` until ``stop``: an attacker is
    another program, so its client work (parsing, reading frames) never shares this
    benchmark's GIL with the operator it measures."""
    go.wait()
    try:
        made.value = ATTACKS[name](target, stop)
    except Exception as exc:  # noqa: BLE001 - reported, the phase goes on
        made.value = -1
        print(f"attack {name} failed: {exc!r}", file=sys.stderr)


class AttackRig(Load):
    """bench_load's rig, plus attacks, a health poller and the server's CPU/RSS."""

    def _proc(self) -> tuple[float, int]:
        """(CPU seconds, RSS bytes) of the server process."""
        stat = Path(f"/proc/{self.server.pid}/stat").read_text().rsplit(")", 1)[1].split()
        cpu = (int(stat[11]) + int(stat[12])) / os.sysconf("SC_CLK_TCK")
        rss = next(int(line.split()[1]) * 1024 for line in Path(f"/proc/{self.server.pid}/status").read_text().splitlines()
                   if line.startswith("VmRSS:"))
        return cpu, rss

    def run_phase(self, name: str, attack: str | None, intents: int) -> dict[str, Any]:
        import httpx

        stop = threading.Event()
        health: list[float] = []
        peak = [self._proc()[1]]
        go, attack_stop, made = self.ctx.Event(), self.ctx.Event(), self.ctx.Value("q", 0)
        child = None
        if attack:  # started (and its imports done) before the phase; it waits for ``go``
            child = self.ctx.Process(target=_attack_child, args=(attack, Target(self.url, self.token), go, attack_stop, made))
            child.start()

        def poll() -> None:
            with httpx.Client(base_url=self.url, timeout=30) as c:
                while not stop.is_set():
                    t = time.perf_counter()
                    try:
                        c.get("/api/health")
                        health.append((time.perf_counter() - t) * 1000)
                    except httpx.HTTPError:
                        health.append(float("inf"))
                    peak[0] = max(peak[0], self._proc()[1])
                    stop.wait(0.1)

        def starter() -> None:
            # The operator is driving already (its control socket open, a command applied since)
            # when the attack starts: an attack may fill the connection cap, which refuses new
            # sockets (the operator's too), not the ones already open.
            self.driving.wait(30)
            with self.cv:
                self.cv.wait_for(lambda: len(self.applied) > applied0, 30)
            go.set()

        threads = [threading.Thread(target=poll, daemon=True), threading.Thread(target=starter, daemon=True)]
        applied0 = len(self.applied)
        cpu0, t0 = self._proc()[0], time.monotonic()
        for t in threads:
            t.start()
        try:
            out = self.phase(0, intents)
        finally:
            stop.set()
            attack_stop.set()
            go.set()
            for t in threads:
                t.join(30)
            if child is not None:
                child.join(60)
        cpu1, elapsed = self._proc()[0], time.monotonic() - t0
        finite = [h for h in health if h != float("inf")]
        return {"attack": name, "attack_requests": made.value, "control_ms": out["control_ms"],
                "control_split_ms": out["control_split_ms"],
                "health_ms": {**summary(finite, len(health)), "failed": len(health) - len(finite)},
                "recording": out["recording"], "server_cpu_pct": round(100 * (cpu1 - cpu0) / elapsed, 1),
                "server_rss_mb": round(peak[0] / 2**20, 1), "seconds": round(elapsed, 1)}


# -- the attacks (each bounded in count, and stops with the phase) --------------------------

def _addr(target: Target) -> tuple[str, int]:
    u = urlsplit(target.url)
    return u.hostname or "127.0.0.1", u.port or 80


def half_open(target: Target, stop: Any, n: int = 1100) -> int:
    """Half-sent request heads, held open (finding 1)."""
    held = []
    for _ in range(n):
        if stop.is_set():
            break
        try:
            s = socket.create_connection(_addr(target), timeout=2)
            s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")
            held.append(s)
        except OSError:
            pass
    stop.wait()
    for s in held:
        s.close()
    return len(held)


def _hammer(target: Target, stop: Any, n: int, request: Callable[[Any, int], Any]) -> int:
    import httpx

    done = 0
    with httpx.Client(base_url=target.url, timeout=10) as c:
        for i in range(n):
            if stop.is_set():
                break
            try:
                request(c, i)
            except httpx.HTTPError:
                pass
            done += 1
    return done


def me_guess(target: Target, stop: Any) -> int:
    """Token guessing on the public /api/auth/me, with a real key id (findings 2, 3)."""
    kid = target.token.split("_")[1]
    return _hammer(target, stop, 3000, lambda c, i: c.get("/api/auth/me", headers={"Authorization": f"Bearer stl_{kid}_{i}"}))


def wrong_tokens(target: Target, stop: Any) -> int:
    """Wrong bearer tokens on the API with spoofed X-Forwarded-For (findings 3, 14)."""
    return _hammer(target, stop, 3000, lambda c, i: c.get("/api/robots", headers={
        "Authorization": f"Bearer stl_x_{i}", "X-Forwarded-For": f"10.0.{i // 256 % 256}.{i % 256}"}))


def hub_ids(target: Target, stop: Any) -> int:
    """Control status and e-stops on made-up robot ids (finding 7)."""
    h = {"Authorization": f"Bearer {target.token}"}
    return _hammer(target, stop, 2000, lambda c, i: c.post(f"/api/control/ghost{i}/estop", headers=h))


def bad_input(target: Target, stop: Any) -> int:
    """The inputs that once got a 500 (findings 11, 12, 15), round and round."""
    h = {"Authorization": f"Bearer {target.token}", "Content-Type": "application/json"}
    cases = [("GET", "/api/datasets/jobs/%C2%B2", None), ("GET", "/api/deploy/closedloop/%00", None),
             ("GET", "/api/deploy/closedloop/" + "a" * 5000, None),
             ("POST", "/api/datasets/preview", '{"latency_shift_ms": NaN}'),
             ("POST", "/api/runs", '{"dataset_id": "x", "lr": Infinity}'),
             ("POST", "/api/runs", '{"dataset_id": "x", "export": true}')]
    return _hammer(target, stop, 2000, lambda c, i: c.request(cases[i % len(cases)][0], cases[i % len(cases)][1],
                                                           content=cases[i % len(cases)][2], headers=h))


def rebinding(target: Target, stop: Any) -> int:
    """Requests whose Host and Origin name another domain (finding 9)."""
    port = _addr(target)[1]
    return _hammer(target, stop, 2000, lambda c, i: c.post("/api/control/sim1/estop", headers={
        "Host": f"evil.example:{port}", "Origin": f"http://evil.example:{port}"}))


def progress_pages(target: Target, stop: Any, n: int = 500) -> int:
    """Run pages opened and left (finding 5)."""
    from websockets.sync.client import connect

    h = {"Authorization": f"Bearer {target.token}"}
    for _ in range(n):
        if stop.is_set():
            break
        try:
            connect(target.url.replace("http://", "ws://") + "/ws/runs/x/progress", additional_headers=h,
                    open_timeout=5).close()
        except Exception:  # noqa: BLE001 - refused: counted as an attempt
            continue
    return n


def live_sockets(target: Target, stop: Any, n: int = 200) -> int:
    """One user's live sockets, opened as a browser opens them (offering permessage-deflate)
    and then never read (finding 8): past the handshake nothing is read, so the server's
    sends meet full TCP buffers, as with a stalled viewer."""
    import base64

    host, port = _addr(target)
    head = (f"GET /ws/live/sim1?flow=0 HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Version: 13\r\n"
            f"Sec-WebSocket-Extensions: permessage-deflate; client_max_window_bits\r\n"
            f"Authorization: Bearer {target.token}\r\n")
    held = []
    for _ in range(n):
        if stop.is_set():
            break
        try:
            s = socket.create_connection((host, port), timeout=5)
            key = base64.b64encode(os.urandom(16)).decode()
            s.sendall((head + f"Sec-WebSocket-Key: {key}\r\n\r\n").encode())
            answer = b""
            while b"\r\n\r\n" not in answer:  # the response head only (101, or a refusal)
                chunk = s.recv(1)
                if not chunk:
                    break
                answer += chunk
            held.append(s)
        except OSError:
            pass
    stop.wait()
    for s in held:
        s.close()
    return len(held)


ATTACKS: dict[str, Attack] = {"half_open": half_open, "me_guess": me_guess, "wrong_tokens": wrong_tokens,
                              "hub_ids": hub_ids, "bad_input": bad_input, "rebinding": rebinding,
                              "progress_pages": progress_pages, "live_sockets": live_sockets}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--intents", type=int, default=100, help="operator intents per phase (20 per second)")
    ap.add_argument("--only", default="", help="comma-separated attacks (default: all)")
    a = ap.parse_args()
    names = [n for n in a.only.split(",") if n] or list(ATTACKS)
    load = os.getloadavg()
    with AttackRig() as rig:
        phases = [rig.run_phase("none", None, a.intents)]
        for name in names:
            phases.append(rig.run_phase(name, name, a.intents))
    print(json.dumps({"benchmark": "attacks", "phases": phases, "auth": True, "cpus": os.cpu_count(),
                      "loadavg_before": [round(x, 2) for x in load], "loadavg_after": [round(x, 2) for x in os.getloadavg()],
                      "date": time.strftime("%Y-%m-%d")}))


if __name__ == "__main__":
    main()
