"""``steerlab demo`` as a user runs it: one process, the URL printed, SIGTERM/SIGINT shut down cleanly."""

from __future__ import annotations

import contextlib
import re
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import pytest

from server.cli.serve import free_port


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_demo_starts_records_and_stops_cleanly(tmp_path: Path, zenoh_endpoint: str, sig: int) -> None:
    port = free_port()
    data = tmp_path / "data"
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "demo", "--world", "empty_room", "--data-dir", str(data),
         "--port", str(port), "--listen", zenoh_endpoint, "--log-level", "warning"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=Path(__file__).resolve().parents[1])
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # blocks until the demo prints; the pytest timeout guards it
            lines.append(line)
            if "API clients" in line:
                break
        text = "".join(lines)
        assert f"http://127.0.0.1:{port}/#/drive?robot=sim1" in text, lines
        assert "/login?token=" in text, lines  # the one-time sign-in link
        token = re.search(r"operator token[^:]*: (\S+)", text)
        assert token, lines
        base = f"http://127.0.0.1:{port}"
        assert httpx.get(f"{base}/api/robots", timeout=5).status_code == 401  # login required
        auth = {"Authorization": f"Bearer {token.group(1)}"}
        robots = httpx.get(f"{base}/api/robots", headers=auth, timeout=5).json()
        assert robots and robots[0]["robot_id"] == "sim1" and robots[0]["alive"]
        sid = httpx.post(f"{base}/api/recording/sim1/start", json={"operator": "t"}, headers=auth,
                         timeout=10).json()["session_id"]
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=30)
        lines.append(out)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = "".join(lines)
    assert proc.returncode == 0, text
    assert "stopped cleanly" in text and "Traceback" not in text, text
    # The recording was closed by the shutdown, not left for crash recovery.
    from server.catalog import Catalog
    from server.catalog import sessions

    row = sessions.get(Catalog(data / "catalog.db"), sid)
    assert row is not None and row.status not in ("recording",), row


def test_sigterm_with_open_sockets_finishes_the_recording(tmp_path: Path, zenoh_endpoint: str) -> None:
    """Run pages, live viewers and a driver left open do not hold the shutdown: the recording
    gets its footer and ``complete``, the process exits by itself."""
    port = free_port()
    data = tmp_path / "data"
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "demo", "--world", "empty_room", "--data-dir", str(data),
         "--port", str(port), "--listen", zenoh_endpoint, "--log-level", "warning", "--no-auth"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=Path(__file__).resolve().parents[1])
    base = f"127.0.0.1:{port}"
    with contextlib.ExitStack() as sockets:
        _sigterm_with_sockets(proc, base, sockets, data)


def _sigterm_with_sockets(proc: Any, base: str, sockets: Any, data: Path) -> None:
    from websockets.sync.client import connect

    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if "/#/drive?robot=sim1" in line:
                break
        sid = httpx.post(f"http://{base}/api/recording/sim1/start", json={"operator": "t"}, timeout=10).json()["session_id"]
        opened = [sockets.enter_context(connect(f"ws://{base}{path}", open_timeout=10)) for path in
                  ["/ws/runs/x/progress"] * 3 + ["/ws/live/sim1?flow=0"] * 2 + ["/ws/control/sim1?name=op"]]
        opened[3].recv(timeout=10)  # a frame reached a viewer: the recording has frames too
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and "stopped cleanly" in out and "Traceback" not in out, out
    from mcap.reader import make_reader

    from server.catalog import Catalog
    from server.catalog import sessions

    row = sessions.get(Catalog(data / "catalog.db"), sid)
    assert row is not None and row.status == "complete", row
    with open(data / row.path if not Path(row.path).is_absolute() else row.path, "rb") as f:
        assert make_reader(f).get_summary() is not None  # the footer and summary were written
