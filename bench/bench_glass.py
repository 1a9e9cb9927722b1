"""Glass-to-glass latency: camera capture to the frame painted in the browser.

Same rig as ``bench_control.py`` (``steerlab serve``, the sim agent and extra viewers in
separate processes, loopback TCP Zenoh without shared memory, a recording running). Headless
Chromium opens the Drive page; for each frame it paints, the page logs ``now - capture_ns``,
taken at the ``requestAnimationFrame`` after drawing (``window.__steerlabG2G``). The agent's
camera is stamped with the wall clock just before rendering, so the figure includes render,
JPEG/PNG encoding, Zenoh, the server, the WebSocket, image decoding and the paint.

Goal: p50 < 50 ms. Prints one JSON object.

    python bench/bench_glass.py [--seconds 15] [--viewers 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_control import Rig, pct  # noqa: E402

CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--viewers", type=int, default=3, help="extra live viewers besides the measuring browser")
    ap.add_argument("--no-record", action="store_true")
    a = ap.parse_args()
    from playwright.sync_api import sync_playwright

    with Rig(viewers=a.viewers, record=not a.no_record) as rig, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            page.goto(f"{rig.url}/#/drive?robot=sim1")
            page.wait_for_function("(window.__steerlabG2G || []).length >= 10", timeout=20000)
            page.evaluate("window.__steerlabG2G.length = 0")  # drop the warm-up frames
            page.wait_for_timeout(int(a.seconds * 1000))
            samples = page.evaluate("window.__steerlabG2G.slice()")
            fps = page.evaluate("Number(document.querySelector('#st-fps').textContent)")
        finally:
            browser.close()
    g2g = [s["g2g_ms"] for s in samples]
    server = [s["server_ms"] for s in samples]
    seqs = [s["seq"] for s in samples]
    out = {
        "benchmark": "glass_to_glass",
        "g2g_ms": {"p50": pct(g2g, 50), "p90": pct(g2g, 90), "p99": pct(g2g, 99), "n": len(g2g)},
        "capture_to_server_send_ms": {"p50": pct(server, 50), "p99": pct(server, 99)},
        "browser_fps": fps,
        "frames_not_shown": (max(seqs) - min(seqs) + 1 - len(set(seqs))) if seqs else None,
        "extra_viewers": a.viewers,
        "recording": not a.no_record,
        "goal_p50_ms": 50,
        "cpus": os.cpu_count(),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
