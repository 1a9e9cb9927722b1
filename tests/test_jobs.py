"""The job queue with real subprocesses and a real SQLite catalog: run, progress, cancel, requeue."""

import dataclasses
import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from server.catalog import Catalog
from server.catalog import jobs as J
from server.catalog import runs as R
from server.jobs import JobQueue
from server.jobs import progress as P
from server.learn import service
from server.synthetic.dataset import make_synthetic_dataset
from server.settings import DataDir


def test_web_side_modules_do_not_import_torch() -> None:
    code = ("import sys; import server.routes.runs, server.routes.jobs, server.jobs, server.catalog.runs, server.catalog.jobs, "
            "server.learn.service, server.learn.report, server.learn.worker, server.cli.learn; "
            "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'onnx', 'onnxruntime'))))")
    out = subprocess.run([sys.executable, "-c", "import json; " + code], capture_output=True, text=True, check=True, cwd=Path(__file__).parent.parent)
    assert json.loads(out.stdout) == []


def test_progress_lines() -> None:
    assert P.parse('@progress {"a": 1}\n') == {"a": 1}
    assert P.parse("hello") is None and P.parse("@progress [1]") is None and P.parse("@progress {bad") is None


@pytest.fixture()
def env(tmp_path: Path):
    paths = DataDir(tmp_path / "data").ensure()
    make_synthetic_dataset(paths.datasets / "tiny", n=20, seed=2)
    catalog = Catalog(paths.catalog)
    yield paths, catalog
    catalog.close()


def new_run(catalog: Catalog, paths: DataDir, **kw) -> str:
    cfg = {**dict(model="netgated", preset="tiny", epochs=1, lr=1e-3, amp="off"), **kw}
    return service.create_run(catalog, paths, "tiny", **cfg).id


def test_job_and_run_rows_hold_every_column_and_answer_json(env) -> None:
    paths, catalog = env
    for table, row_class in (("jobs", J.JobRow), ("runs", R.RunRow)):
        columns = [c["name"] for c in catalog.conn.execute(f"PRAGMA table_info({table})").fetchall()]
        assert columns == [f.name for f in dataclasses.fields(row_class)]  # in column order, as the API answered before
    run = service.create_run(catalog, paths, "tiny", "r1", model="netgated", preset="tiny", epochs=1)
    job = J.enqueue(catalog, "train", {"run_id": run.id}, run.id)
    assert job.status == "queued" and not job.finished and job.args == {"run_id": "r1"} and job.progress is None
    answer = json.loads(json.dumps(job.to_dict()))
    assert answer["cancel_requested"] is False and answer["args"] == {"run_id": "r1"} and answer["run_id"] == "r1"
    R.update_run(catalog, run.id, status="evaluated", metrics={"both": {"mae": 0.1}})
    stored = R.get_run(catalog, run.id)
    assert stored is not None and stored.metrics == {"both": {"mae": 0.1}} and stored.config["model"] == "netgated"
    assert json.loads(json.dumps(stored.to_dict()))["metrics"] == {"both": {"mae": 0.1}}
    with pytest.raises(dataclasses.FrozenInstanceError):
        stored.status = "failed"  # a row is what the catalog held; change it with update_run
    cancelled = J.request_cancel(catalog, job.id)
    assert cancelled is not None and cancelled.finished and cancelled.cancel_requested


def test_job_runs_train_then_eval_in_its_own_process(env) -> None:
    paths, catalog = env
    run_id = new_run(catalog, paths)
    q = JobQueue(catalog, paths, poll_s=0.2)
    q.start()
    try:
        job = q.submit("train", {"run_id": run_id, "after": ["eval"], "timing_runs": 3}, run_id)
        done = q.wait(job.id, timeout=60)
    finally:
        q.stop()
    assert done.status == "done", done.error
    assert done.returncode == 0 and done.pid and Path(done.log_path).exists()
    assert done.progress["type"] == "done"
    run = R.get_run(catalog, run_id)
    assert run.status == "evaluated" and run.epochs_done == 1 and run.best_val_loss is not None
    assert set(run.metrics) >= {"both", "color", "depth", "inference_ms"}
    assert (paths.runs / run_id / "metrics.json").exists()


def test_failing_job_records_the_error(env) -> None:
    paths, catalog = env
    q = JobQueue(catalog, paths, poll_s=0.2)
    q.start()
    try:
        job = q.submit("eval", {"run_id": "no-such-run"})
        done = q.wait(job.id, timeout=30)
    finally:
        q.stop()
    assert done.status == "failed" and done.returncode not in (0, P.EXIT_CANCELLED)
    assert "FileNotFoundError" in done.error
    with pytest.raises(ValueError):
        q.submit("rm -rf", {})


def test_one_at_a_time_cancel_and_requeue_on_shutdown(env) -> None:
    paths, catalog = env
    long_a = new_run(catalog, paths, epochs=10_000)
    long_b = new_run(catalog, paths, epochs=10_000)
    q = JobQueue(catalog, paths, poll_s=0.2, kill_after_s=20)
    stepped: dict[int, threading.Event] = {}

    def on_progress(p: dict) -> None:
        if p.get("type") in ("step", "epoch"):
            stepped.setdefault(p["job_id"], threading.Event()).set()

    q.listeners.append(on_progress)
    a = q.submit("train", {"run_id": long_a}, long_a)
    b = q.submit("train", {"run_id": long_b}, long_b)
    stepped[a.id] = threading.Event()
    stepped[b.id] = threading.Event()
    q.start()
    try:
        assert stepped[a.id].wait(60)
        assert J.get_job(catalog, b.id).status == "queued"  # one at a time
        q.cancel(a.id)
        ja = q.wait(a.id, timeout=30)
        assert ja.status == "cancelled" and ja.returncode == P.EXIT_CANCELLED
        assert R.get_run(catalog, long_a).status == "cancelled"
        assert (paths.runs / long_a / "last.pt").exists()  # resumable
        assert stepped[b.id].wait(60)
    finally:
        q.stop()
    # shutdown put the running job back in the queue; its run resumes at the next start
    jb = J.get_job(catalog, b.id)
    assert jb.status == "queued", jb
    q2 = JobQueue(catalog, paths, poll_s=0.2)
    resumed = threading.Event()
    q2.listeners.append(lambda p: p.get("type") == "start" and p.get("resumed_at", 0) > 0 and resumed.set())
    q2.start()
    try:
        assert resumed.wait(60)
        q2.cancel(b.id)
        assert q2.wait(b.id, timeout=30).status == "cancelled"
    finally:
        q2.stop()


def test_a_dataset_build_runs_beside_training_not_behind_it(env) -> None:
    """Lanes: training holds the compute lane for hours; a dataset build (data lane) starts and
    finishes meanwhile, and a second training job still waits its turn."""
    from server.jobs.kinds import JOB_KINDS
    from server.synthetic.session import record_session

    paths, catalog = env
    assert JOB_KINDS["dataset_build"].lane == JOB_KINDS["dataset_export"].lane == "data"
    assert {JOB_KINDS[k].lane for k in ("train", "eval", "report", "export", "closedloop", "dagger")} == {"compute"}
    sid = record_session(paths, catalog, 40)
    long_a = new_run(catalog, paths, epochs=10_000)
    long_b = new_run(catalog, paths, epochs=10_000)
    q = JobQueue(catalog, paths, poll_s=0.2, kill_after_s=20)
    stepped = threading.Event()
    q.listeners.append(lambda p: p.get("type") in ("step", "epoch") and stepped.set())
    a = q.submit("train", {"run_id": long_a}, long_a)
    b = q.submit("train", {"run_id": long_b}, long_b)
    build = q.submit("dataset_build", {"sessions": [sid], "name": "beside", "split": "random", "latency_shift_ms": 0})
    q.start()
    try:
        assert stepped.wait(60)
        done = q.wait(build.id, timeout=120)
        assert done.status == "done", done.error
        assert J.get_job(catalog, a.id).status == "running" and J.get_job(catalog, b.id).status == "queued"
        q.cancel(a.id)
        assert q.wait(a.id, timeout=30).status == "cancelled"
    finally:
        q.stop()
