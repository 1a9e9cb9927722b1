"""``steerlab jobs list|cancel`` against a real catalog, and a real queue that stops a running
training the command flagged (the run stays resumable)."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

from click.testing import CliRunner

from server.catalog import Catalog
from server.catalog import jobs as J
from server.catalog import runs as R
from server.cli import main
from server.jobs import JobQueue
from server.jobs import progress as P
from server.learn import service
from server.settings import DataDir
from server.synthetic.dataset import make_synthetic_dataset


def _cli(data: Path, *args: str) -> Any:
    return CliRunner().invoke(main, ["jobs", *args, "--data-dir", str(data)])


def test_list_and_cancel_queued_jobs(tmp_path: Path) -> None:
    paths = DataDir(tmp_path / "data").ensure()
    cat = Catalog(paths.catalog)
    a = J.enqueue(cat, "train", {"run_id": "ra"}, "ra")
    b = J.enqueue(cat, "dagger", {"from_run": "ra"}, "ra")
    cat.close()
    out = _cli(paths.root, "list")
    assert out.exit_code == 0
    lines = out.output.splitlines()
    assert [int(line.split()[0]) for line in lines] == [a.id, b.id] and "queued" in lines[0] and "dagger" in lines[1]
    out = _cli(paths.root, "cancel", str(a.id))
    assert out.exit_code == 0 and f"job {a.id} (train) cancelled" in out.output
    assert [r["id"] for r in json.loads(_cli(paths.root, "list", "--json").output)] == [b.id]
    assert "cancelled" in _cli(paths.root, "list", "--all").output
    again = _cli(paths.root, "cancel", str(a.id))
    assert again.exit_code == 0 and "already ended (cancelled)" in again.output
    missing = _cli(paths.root, "cancel", "999")
    assert missing.exit_code != 0 and "no job 999" in missing.output and "Traceback" not in missing.output
    cat = Catalog(paths.catalog)
    assert J.get_job(cat, b.id).status == "queued"  # a refused command changed nothing
    cat.close()


def test_requeue_moves_jobs_to_the_back_in_the_order_given(tmp_path: Path) -> None:
    paths = DataDir(tmp_path / "data").ensure()
    cat = Catalog(paths.catalog)
    running = J.enqueue(cat, "train", {"run_id": "r0", "after": ["eval"]}, "r0")
    assert J.claim_next(cat) is not None
    a = J.enqueue(cat, "train", {"run_id": "ra", "after": ["eval", "export"]}, "ra")
    b = J.enqueue(cat, "closedloop", {"run_ids": ["ra"], "suite": "standard", "record": False})
    c = J.enqueue(cat, "dagger", {"from_run": "rc", "dagger_id": "dagger-c"}, "rc")
    out = _cli(paths.root, "requeue", str(a.id), str(running.id))
    assert out.exit_code == 0, out.output
    assert f"job {a.id} (train ra) is now job" in out.output and f"job {running.id} (train r0) stops and is now job" in out.output
    order = [(j.kind, j.args, j.run_id) for j in J.active(cat) if j.status == "queued"]
    assert order == [("closedloop", b.args, None), ("dagger", c.args, "rc"), ("train", a.args, "ra"), ("train", running.args, "r0")]
    old = J.get_job(cat, a.id)
    assert old is not None and old.status == "cancelled"
    still = J.get_job(cat, running.id)
    assert still is not None and still.status == "running" and still.cancel_requested  # the server's queue stops it
    again = _cli(paths.root, "requeue", str(a.id))
    assert again.exit_code == 0 and "already ended (cancelled)" in again.output
    missing = _cli(paths.root, "requeue", "999", str(b.id))
    assert missing.exit_code != 0 and "no job 999" in missing.output
    kept = J.get_job(cat, b.id)
    assert kept is not None and kept.status == "queued"  # a refused command changed nothing
    cat.close()


def _tiny_run(tmp_path: Path, epochs: int) -> tuple[DataDir, Catalog, str]:
    """A data directory with a tiny synthetic dataset and a NetGated run on it, not started."""
    paths = DataDir(tmp_path / "data").ensure()
    make_synthetic_dataset(paths.datasets / "tiny", n=20, seed=2)
    cat = Catalog(paths.catalog)
    run_id = service.create_run(cat, paths, "tiny", model="netgated", preset="tiny", epochs=epochs, lr=1e-3, amp="off").id
    return paths, cat, run_id


def test_a_running_training_cancelled_from_the_cli_stops_resumably(tmp_path: Path) -> None:
    paths, cat, run_id = _tiny_run(tmp_path, epochs=10_000)
    q = JobQueue(cat, paths, poll_s=0.2, kill_after_s=20)
    stepped = threading.Event()
    q.listeners.append(lambda p: p.get("type") == "step" and stepped.set())
    job = q.submit("train", {"run_id": run_id}, run_id)
    q.start()
    try:
        assert stepped.wait(60)
        assert "running" in _cli(paths.root, "list").output
        out = _cli(paths.root, "cancel", str(job.id))
        assert out.exit_code == 0 and "asked to stop" in out.output
        done = q.wait(job.id, timeout=60)
        assert done.status == "cancelled" and done.returncode == P.EXIT_CANCELLED
        assert R.get_run(cat, run_id).status == "cancelled" and (paths.runs / run_id / "last.pt").exists()
    finally:
        q.stop()
        cat.close()


def test_a_job_cancelled_while_no_server_ran_ends_cancelled_at_the_next_start(tmp_path: Path) -> None:
    paths, cat, run_id = _tiny_run(tmp_path, epochs=1)
    R.update_run(cat, run_id, status="training")
    flagged = J.enqueue(cat, "train", {"run_id": run_id}, run_id)
    assert J.claim_next(cat) is not None  # it was running when its server died: no process is left
    J.set_started(cat, flagged.id, 2**22 + 12345, str(tmp_path / "gone.log"))
    out = _cli(paths.root, "cancel", str(flagged.id))
    assert out.exit_code == 0 and "asked to stop" in out.output
    q = JobQueue(cat, paths, poll_s=0.2)
    q.start()  # recovers before it returns
    try:
        ended = J.get_job(cat, flagged.id)
        assert ended.status == "cancelled" and ended.returncode == P.EXIT_CANCELLED
        run = R.get_run(cat, run_id)
        assert run.status == "cancelled" and "cancelled" in (run.note or "")
    finally:
        q.stop()
        cat.close()
