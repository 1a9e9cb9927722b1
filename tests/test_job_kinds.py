"""Every background process is a job of the one queue that the app's services own and close.

One job of each registered kind is started through the real app; closing the app must leave
no job process (nor anything it started) and no model-push thread behind.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any, Iterator

import pytest
from fastapi.testclient import TestClient

from server.jobs.kinds import JOB_KINDS
from server.settings import DataDir, Settings

pytestmark = pytest.mark.slow


def _settings(data: DataDir, **kw: Any) -> Settings:
    from robot_agent.zenoh_config import free_tcp_endpoint, listener

    return Settings(data_dir=data.root, zenoh=listener(free_tcp_endpoint()), auth=False, **kw)


def _process_groups() -> dict[int, int]:
    """pid -> process group of every process on the machine."""
    out = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            out[int(entry.name)] = int(fields[2])
    return out


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.fixture
def data(tmp_path: Path) -> DataDir:
    """A dataset to train on, a recorded session to build from, an exported run to evaluate."""
    from server.catalog import Catalog
    from server.synthetic.dataset import make_synthetic_dataset
    from server.synthetic.run import make_run
    from server.synthetic.session import record_session

    paths = DataDir(tmp_path / "data").ensure()
    make_synthetic_dataset(paths.datasets / "tiny", n=20, seed=4)
    make_run(paths.runs / "exported", "netgated", "tiny", omega=0.1)
    catalog = Catalog(paths.catalog)
    try:
        record_session(paths, catalog, 60)
    finally:
        catalog.close()
    return paths


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    """The real app on a data directory holding one exported run."""
    from server.app import create_app
    from server.synthetic.run import make_run

    paths = DataDir(tmp_path / "data").ensure()
    make_run(paths.runs / "exported", "netgated", "tiny", omega=0.1)
    with TestClient(create_app(_settings(paths)), base_url="http://localhost") as c:
        yield c


def test_closing_the_app_ends_every_job_process_and_push(data: DataDir) -> None:
    from server.app import create_app
    from server.catalog import jobs as J

    assert set(JOB_KINDS) == {"train", "eval", "report", "export", "dataset_build", "dataset_export", "closedloop", "dagger"}
    app = create_app(_settings(data, max_parallel_jobs=len(JOB_KINDS)))
    with TestClient(app, base_url="http://localhost") as c:
        s = app.state.services
        run = c.post("/api/runs", json={"dataset_id": "tiny", "preset": "tiny", "epochs": 100_000, "amp": "off", "after": []})
        assert run.status_code == 201, run.text
        jobs = {"train": run.json()["job"]["id"]}
        session = c.get("/api/sessions").json()[0]["id"]
        build = c.post("/api/datasets", json={"sessions": [session], "split": "random"})
        assert build.status_code == 200, build.text
        jobs["dataset_build"] = build.json()["id"]
        cl = c.post("/api/deploy/closedloop", json={"run_ids": ["exported"], "episodes": 100, "seconds": 600})
        assert cl.status_code == 202, cl.text
        jobs["closedloop"] = cl.json()["id"]
        # The dagger worker starts and refuses this run (no expert labels): a short-lived process.
        jobs["dagger"] = s.jobs.submit("dagger", {"from_run": "exported", "dagger_id": "dg-close", "iterations": 1,
                                                  "suite": "quick"}).id
        # The export worker starts and finds no such dataset in the catalog: a short-lived process.
        jobs["dataset_export"] = s.jobs.submit("dataset_export", {"dataset_id": "tiny", "format": "numpy"}).id
        for kind in ("eval", "report", "export"):
            jobs[kind] = s.jobs.submit(kind, {"run_id": "exported", "timing_runs": 3}).id
        assert set(jobs) == set(JOB_KINDS)
        push = c.post("/api/deploy/robots/ghost/push", json={"run_id": "exported"})  # a push thread; no such robot
        assert push.status_code == 202, push.text

        def all_launched() -> bool:
            rows = [J.get_job(s.catalog, j) for j in jobs.values()]
            return all(r is not None and r.pid for r in rows)

        assert s.jobs.wait_for(all_launched, 120), [J.get_job(s.catalog, j) for j in jobs.values()]
        pids = {kind: J.get_job(s.catalog, j).pid for kind, j in jobs.items()}
        # Long by construction: these two are certainly still running when the app closes.
        assert _alive(pids["train"]) and _alive(pids["closedloop"]), pids
    # The app is closed: no job process, nothing in their process groups, no push thread.
    left = {pid: pgid for pid, pgid in _process_groups().items() if pgid in set(pids.values()) or pid in set(pids.values())}
    assert left == {}, (left, pids)
    assert not [t.name for t in threading.enumerate() if t.name.startswith("deploy-") and t.is_alive()]
    assert [p for p in pids.values() if _alive(p)] == []
    from server.catalog import Catalog

    catalog = Catalog(data.catalog)
    try:
        statuses = {kind: J.get_job(catalog, j).status for kind, j in jobs.items()}
    finally:
        catalog.close()
    assert "running" not in statuses.values(), statuses
    assert statuses["train"] == statuses["closedloop"] == "queued"  # put back, to run again at the next start


def test_a_closed_loop_evaluation_runs_as_a_queue_job(client: TestClient) -> None:
    s = client.app.state.services
    assert client.post("/api/deploy/closedloop", json={"run_ids": ["nope"]}).status_code == 404
    assert client.get("/api/deploy/closedloop/999999").status_code == 404
    bad = client.post("/api/deploy/closedloop", json={"run_ids": ["exported"], "expert_views": ["xray"]})
    assert bad.status_code == 422
    r = client.post("/api/deploy/closedloop", json={"run_ids": ["exported"], "episodes": 1, "seconds": 2,
                                                    "worlds": ["empty_room"], "expert_views": ["camera"]})
    assert r.status_code == 202, r.text
    view = r.json()
    assert view["state"] == "queued" and view["request"]["runs"] == ["exported"]
    job = s.jobs.wait(view["id"], timeout=300)
    assert job.status == "done", job.error
    done = client.get(f"/api/deploy/closedloop/{view['id']}").json()
    # the model, the expert and the camera-view expert, one episode each
    assert done["state"] == "done" and done["done"] == done["total"] == 3
    assert set(done["summary"]) == {"exported", "expert", "expert-camera"}
    assert done["result"] == f"job-{view['id']}"  # its figures, as the Deploy page shows them
    figures = client.get(f"/api/deploy/results/{done['result']}/figures").json()
    assert [f["name"] for f in figures["figures"]][:2] == ["rates", "steering-levels"]
    assert [j["id"] for j in client.get("/api/deploy/closedloop").json()] == [view["id"]]
    report = client.get(f"/api/deploy/closedloop/{view['id']}/report")
    assert report.status_code == 200 and report.headers["content-type"].startswith("text/html")
    assert "exported" in report.text


def test_closedloop_queue_adds_a_job_the_app_runs_with_its_options(client: TestClient) -> None:
    from click.testing import CliRunner

    from server.cli import main

    s = client.app.state.services
    root = str(s.paths.root)
    refused = CliRunner().invoke(main, ["closedloop", "exported", "--queue", "--json", "--data-dir", root])
    assert refused.exit_code != 0 and "--queue" in refused.output
    out = CliRunner().invoke(main, ["closedloop", "exported", "--episodes", "1", "--seconds", "2", "--worlds", "empty_room",
                                    "--no-expert", "--backend", "torchscript", "--workers", "1", "--queue", "--data-dir", root])
    assert out.exit_code == 0, out.output
    job_id = int(out.stdout.strip())
    # the app's queue polls the catalog, so a job another process added runs without a wake-up
    job = s.jobs.wait(job_id, timeout=300)
    assert job.status == "done", job.error
    assert job.args["backend"] == "torchscript" and job.args["expert"] is False
    done = client.get(f"/api/deploy/closedloop/{job_id}").json()
    assert set(done["summary"]) == {"exported"} and done["done"] == done["total"] == 1  # no expert episodes
