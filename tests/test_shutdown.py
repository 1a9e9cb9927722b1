"""SIGTERM to ``steerlab serve`` while everything runs at once: a (tiny) training job, a run page's
progress socket, a live viewer, the operator's control socket and a recording. The server
exits by itself and cleanly; the job is requeued with its checkpoint (resumable), the run is
not marked failed, and the recording has its footer and is ``complete``."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import httpx

from server.cli.serve import free_port
from server.settings import DataDir
from server.synthetic.dataset import make_synthetic_dataset

ROOT = Path(__file__).resolve().parents[1]


def _wait_for(cond: Callable[[], Any], what: str, proc: subprocess.Popen[str], tries: int = 1200) -> Any:
    import threading

    ev = threading.Event()
    for _ in range(tries):
        got = cond()
        if got:
            return got
        assert proc.poll() is None, f"serve exited while waiting for {what}"
        ev.wait(0.1)
    raise AssertionError(f"never: {what}")


def test_sigterm_serve_with_a_training_job_sockets_and_a_recording(tmp_path: Path, zenoh_endpoint: str,
                                                                   start_agent: Callable[..., Any]) -> None:
    from websockets.sync.client import connect

    paths = DataDir(tmp_path / "data").ensure()
    make_synthetic_dataset(paths.datasets / "tiny", n=20, seed=2)
    token = f"stl_t_{secrets.token_urlsafe(24)}"
    port = free_port()
    base = f"127.0.0.1:{port}"
    auth = {"Authorization": f"Bearer {token}"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--data-dir", str(paths.root), "--port", str(port),
         "--listen", zenoh_endpoint, "--log-level", "warning"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env={**os.environ, "STEERLAB_TOKEN": token})
    http = httpx.Client(base_url=f"http://{base}", headers=auth, timeout=10)
    try:
        _wait_for(lambda: _ok(http, "/api/health"), "the server", proc)
        start_agent("sim1")
        _wait_for(lambda: any(r["alive"] and r["state"] for r in _ok(http, "/api/robots") or []), "the agent", proc)
        made = http.post("/api/runs", json={"dataset_id": "tiny", "model": "netgated", "preset": "tiny",
                                            "epochs": 10_000, "lr": 1e-3, "after": []})
        assert made.status_code in (200, 201), made.text
        run_id, job_id = made.json()["run"]["id"], made.json()["job"]["id"]
        sid = http.post("/api/recording/sim1/start", json={"operator": "t"}).json()["session_id"]
        with contextlib.ExitStack() as sockets:
            ws = lambda path: sockets.enter_context(connect(f"ws://{base}{path}", additional_headers=auth,  # noqa: E731
                                                            open_timeout=10))
            progress, live, control = ws(f"/ws/runs/{run_id}/progress"), ws("/ws/live/sim1"), ws("/ws/control/sim1?name=op")
            assert isinstance(live.recv(timeout=30), bytes)  # a frame reached the viewer
            control.send(json.dumps({"type": "intent", "intent": "go", "cid": 1}))
            # The run page follows training until a checkpoint exists.
            seen: list[str] = []
            while not (paths.runs / run_id / "last.pt").exists():
                msg = json.loads(progress.recv(timeout=120))
                seen += [e.get("type", "?") for e in msg["events"]]
            assert "start" in seen and "step" in seen, seen
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=30)  # a hang guard, not a speed limit: the figure is printed
            print(f"serve exited {time.monotonic() - t0:.2f} s after SIGTERM")
    finally:
        http.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and "Traceback" not in out, out

    from mcap.reader import make_reader

    from server.catalog import Catalog
    from server.catalog import jobs as J
    from server.catalog import runs as R
    from server.catalog import sessions

    cat = Catalog(paths.catalog)
    try:
        job, run = J.get_job(cat, job_id), R.get_run(cat, run_id)
        assert job is not None and job.status == "queued", job  # requeued: the next start resumes it
        assert run is not None and run.status != "failed" and (paths.runs / run_id / "last.pt").exists(), run
        row = sessions.get(cat, sid)
        assert row is not None and row.status == "complete", row
        with open(paths.root / row.path, "rb") as f:
            assert make_reader(f).get_summary() is not None  # footer and summary written
    finally:
        cat.close()


def _ok(http: httpx.Client, path: str) -> Any:
    try:
        r = http.get(path)
    except httpx.HTTPError:
        return None
    return r.json() if r.status_code == 200 else None
