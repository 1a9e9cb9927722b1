"""End to end on a tiny dataset: CLI train/eval/report/export, export parity, and the HTTP API
(runs queued as real job processes, progress over polling and WebSocket, reports, compare)."""

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from fastapi.testclient import TestClient

from server.catalog import Catalog
from server.catalog import runs as R
from server.cli import learn as cli
from server.synthetic.dataset import make_synthetic_dataset
from server.settings import DataDir, Settings


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> DataDir:
    paths = DataDir(tmp_path_factory.mktemp("e2e") / "data").ensure()
    make_synthetic_dataset(paths.datasets / "tiny", n=20, seed=4)
    return paths


@pytest.mark.parametrize("command", [cli.train, cli.eval_, cli.report, cli.export])
def test_help(command) -> None:
    res = CliRunner().invoke(command, ["--help"])
    assert res.exit_code == 0 and "Usage" in res.output


@pytest.fixture(scope="module")
def cli_runs(data: DataDir) -> list[str]:
    """Two tiny runs trained through `steerlab train` (NetConEmb, NetGated)."""
    runs = []
    for model in ("netconemb", "netgated"):
        res = CliRunner().invoke(cli.train, ["--dataset", "tiny", "--model", model, "--preset", "tiny", "--epochs", "2", "--lr", "1e-3",
                                             "--amp", "off", "--data-dir", str(data.root)])
        assert res.exit_code == 0, res.output
        assert "epoch 2: train" in res.output and "data" in res.output
        runs.append(res.output.strip().splitlines()[-1])
    return runs


def test_cli_train_eval_report_export_and_parity(data: DataDir, cli_runs: list[str]) -> None:
    runner = CliRunner()
    args = ["--data-dir", str(data.root)]
    runs = cli_runs
    res = runner.invoke(cli.eval_, [runs[1], "--timing-runs", "3", *args])
    assert res.exit_code == 0, res.output
    # progress counts frames through the model: the test split per input mode, then the timing's batches
    test_n = json.loads((data.runs / runs[1] / "metrics.json").read_text())["dataset"]["test_n"]
    total = 3 * test_n + 2 * (10 + 3) * 5
    assert f"{total}/{total} frames 100%" in res.stderr and "frames/s  ETA" in res.stderr
    assert res.stderr.splitlines()[-1].startswith(f"evaluated {runs[1]}: test MAE ")
    assert "Color images" in res.output and "Depth images" in res.output
    m = json.loads((data.runs / runs[1] / "metrics.json").read_text())
    assert m["inference"]["runs"] == 3 and m["inference"]["forward"]["median_ms"] > 0 and m["test_gates"]
    assert m["precision"] == "fp32" and "vs_r2" in m["modes"]["both"] and "explained_variance" in m["modes"]["both"]
    assert sum(map(sum, m["confusion"]["counts"])) == m["dataset"]["test_n"]
    catalog = Catalog(data.catalog)
    assert R.get_run(catalog, runs[1]).status == "evaluated"
    assert R.get_run(catalog, runs[0]).status == "trained"
    assert runner.invoke(cli.eval_, [runs[0], "--timing-runs", "3", *args]).exit_code == 0

    res = runner.invoke(cli.report, [runs[1], *args])
    assert res.exit_code == 0, res.output
    assert "reports [" in res.stderr and re.fullmatch(r"wrote 1 report\(s\) in [\d.]+ s", res.stderr.splitlines()[-1])
    html = (data.runs / runs[1] / "report.html").read_text()
    assert html.count("<svg") >= 5  # loss, gates, scatter, residuals, confusion
    assert not re.search(r'(src|href)\s*=\s*["\']?(https?:|//)', html)  # self-contained
    res = runner.invoke(cli.report, [*runs, "--compare", *args])
    assert res.exit_code == 0, res.output
    cmp = json.loads(Path(res.stdout.strip().replace(".html", ".json")).read_text())
    assert re.fullmatch(r"wrote a comparison of 2 runs in [\d.]+ s", res.stderr.strip().splitlines()[-1])
    assert len(cmp["table2"]["rows"]) == 2 and len(cmp["table3"]["rows"]) == 4

    res = runner.invoke(cli.export, [runs[1], *args])
    assert res.exit_code == 0, res.output
    check_parity(data, runs[1])


def check_parity(data: DataDir, run_id: str) -> None:
    """ONNX and TorchScript on raw dataset frames == checkpoint + Normalizer (independent of export's own check)."""
    import onnxruntime as ort
    import torch

    from server.learn import data as D
    from server.learn.device import choose_device
    from server.learn.evaluate import predict
    from server.learn.train import load_checkpoint

    folder = data.runs / run_id
    model, ckpt = load_checkpoint(folder / "best.pt")
    ds = D.open_dataset(ckpt["dataset"]["path"])
    idx = ds.splits["test"]
    ref, ref_gates = predict(model, ds, idx, choose_device("cpu", "off"))
    rgb = np.ascontiguousarray(ds.color[idx])
    depth = ds.depth[idx].astype(np.float32)
    sess = ort.InferenceSession(str(folder / "export" / "model.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["rgb", "depth"]
    omega, gates = sess.run(None, {"rgb": rgb, "depth": depth})
    np.testing.assert_allclose(omega, ref, atol=1e-5)
    np.testing.assert_allclose(gates, ref_gates, atol=1e-5)
    ts = torch.jit.load(str(folder / "export" / "model.ts"))
    t_omega, _ = ts(torch.from_numpy(rgb), torch.from_numpy(depth))
    np.testing.assert_allclose(t_omega.detach().numpy(), ref, atol=1e-5)
    card = json.loads((folder / "export" / "model_card.json").read_text())
    assert card["dataset"]["hash"] == ds.hash and card["metrics"]["both"]["mae"] > 0 and card["parity"]["ok"]
    assert "## Interface" in (folder / "export" / "model_card.md").read_text()


def _settings(data: DataDir) -> Settings:
    """The real app's settings on ``data``, Zenoh on a free loopback port, no login."""
    from robot_agent.zenoh_config import free_tcp_endpoint, listener
    from server.cli.serve import free_port

    return Settings(data_dir=data.root, host="127.0.0.1", port=free_port(), zenoh=listener(free_tcp_endpoint()), auth=False)


def test_http_api_runs_a_job_and_streams_progress(data: DataDir) -> None:
    from server.app import create_app

    with TestClient(create_app(_settings(data)), base_url="http://localhost") as client:
        queue = client.app.state.services.jobs
        assert client.post("/api/runs", json={"dataset_id": "nope"}).status_code == 404
        assert client.post("/api/runs", json={"dataset_id": "tiny", "model": "resnet"}).status_code == 422
        r = client.post("/api/runs", json={"dataset_id": "tiny", "model": "netgated", "preset": "tiny", "epochs": 2, "lr": 1e-3,
                                           "amp": "off", "after": ["eval", "report"], "timing_runs": 3})
        assert r.status_code == 201, r.text
        run_id, job_id = r.json()["run"]["id"], r.json()["job"]["id"]
        assert client.post(f"/api/runs/{run_id}/eval").status_code == 409  # busy
        with client.websocket_connect(f"ws://localhost/ws/runs/{run_id}/progress") as ws:
            first = ws.receive_json()
            assert first["events"][0]["type"] == "start"
        job = queue.wait(job_id, timeout=60)
        assert job.status == "done", job.error
        p = client.get(f"/api/runs/{run_id}/progress").json()
        kinds = [e["type"] for e in p["events"]]
        assert kinds[0] == "start" and kinds.count("epoch") == 2 and "end" in kinds
        # then each later stage, as it starts and ends, for the Run page
        stages = [(e["type"], e["phase"]) for e in p["events"][kinds.index("end") + 1:]]
        assert stages == [("phase", "eval"), ("phase_end", "eval"), ("phase", "report"), ("phase_end", "report")]
        assert client.get(f"/api/runs/{run_id}/progress", params={"offset": p["offset"]}).json()["events"] == []
        run = client.get(f"/api/runs/{run_id}").json()
        assert run["status"] == "evaluated" and run["metrics_full"]["modes"]["both"]["n"] == 4
        assert "plots/scatter.svg" in run["files"] and run["jobs"][0]["id"] == job_id
        svg = client.get(f"/api/runs/{run_id}/files/plots/scatter.svg")
        assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml")
        assert client.get(f"/api/runs/{run_id}/files/../../catalog.db").status_code == 404
        assert "<svg" in client.get(f"/api/runs/{run_id}/report.html").text
        assert client.get("/api/runs").json()[0]["id"] == run_id
        cmp = client.get("/api/runs/compare", params={"ids": run_id}).json()
        assert cmp["table2"]["rows"][0][0].startswith("netgated")
        assert "Table 3" in client.get("/api/runs/compare.html", params={"ids": run_id}).text
        assert client.get(f"/api/jobs/{job_id}").json()["status"] == "done"
        log = client.get(f"/api/jobs/{job_id}/log")
        assert log.status_code == 200 and log.headers["content-type"].startswith("text/plain")
        assert log.text.splitlines() == Path(job.log_path).read_text(encoding="utf-8").splitlines()[-200:]
        assert client.get("/api/runs/nope").status_code == 404
        assert client.post(f"/api/runs/{run_id}/cancel").json() == {"cancelled": []}


@pytest.mark.browser
def test_run_pages_in_chromium(data: DataDir, cli_runs: list[str], chromium: Any) -> None:
    """The Runs and Run pages against the real API: charts drawn, Tables 2/3 shown, compare works."""
    from server.cli.serve import BackgroundServer
    from server.learn.evaluate import evaluate
    from server.learn.report import write_report

    for r in cli_runs:
        if not (data.runs / r / "metrics.json").exists():
            evaluate(data.runs / r, timing_runs=2, warmup=1)
        write_report(data.runs / r)
    srv = BackgroundServer(_settings(data)).start()
    errors: list[str] = []
    try:
        page = chromium.new_page()
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{srv.url}/#/run?id={cli_runs[1]}")
        page.wait_for_selector("text=Test metrics (Table 2)", timeout=20000)
        for header, tables in (("VS (R²)", 2), ("explained var.", 2), ("end-to-end ms mean", 1), ("zeroed in", 1)):
            assert page.locator(f"th:text-is('{header}')").count() == tables, header
        assert page.locator("text=computed in fp32").count() == 1
        page.wait_for_function("document.querySelectorAll('svg.chart polyline').length >= 5", timeout=20000)  # step, 2 epoch, 2 gates
        assert page.locator(".figs figure img").count() >= 4 and "jitter" in " ".join(page.locator(".figs").all_inner_texts())
        page.goto(f"{srv.url}/#/runs")
        page.wait_for_selector(f"text={cli_runs[0]}", timeout=20000)
        boxes = page.locator("table input[type=checkbox]").all()
        assert len(boxes) >= 2  # every run in the data dir is listed, all of them evaluated
        for box in boxes:
            box.check()
        page.click("text=Compare selected")  # the app's router opens the Compare page
        page.wait_for_function("location.hash.startsWith('#/compare')", timeout=20000)
        ids = page.evaluate("new URLSearchParams(location.hash.split('?')[1]).get('ids')")
        assert set(cli_runs) <= set(ids.split(","))
        page.wait_for_selector("text=Ablation (Table 3)", timeout=20000)
        page.wait_for_selector("figure[data-figure='loss'] img", timeout=20000)
        assert page.locator("text=Depth images").count() == len(boxes)
        assert page.locator("th:text-is('VS (R²)')").count() == 2  # Tables 2 and 3 of the comparison (its own page)
        page.close()
    finally:
        srv.stop()
    assert errors == []


def test_reads_a_dataset_from_the_real_builder(tmp_path: Path) -> None:
    """Contract with `steerlab dataset build`: its output opens, normalizes and trains here."""
    from server.curate.library import Library
    from server.synthetic.session import record_session
    from server.datasets.build import BuildConfig, build_dataset
    from server.learn import data as D
    from server.learn.config import TrainConfig
    from server.learn.train import train

    paths = DataDir(tmp_path / "data").ensure()
    catalog = Catalog(paths.catalog)
    try:
        session = record_session(paths, catalog, 30, seed=1)
        row = build_dataset(Library(paths, catalog), BuildConfig(sessions=[session], split="random", seed=0,
                                                                 latency_shift_ms=0.0))
    finally:
        catalog.close()
    ds = D.open_dataset(paths.datasets / row.id)
    assert ds.color.dtype == np.uint8 and ds.color.shape[1:] == (240, 240, 3) and ds.depth.dtype == np.uint16
    assert ds.hash == row.hash and len(ds.splits["train"]) + len(ds.splits["val"]) + len(ds.splits["test"]) == 30
    s = train(TrainConfig(dataset=str(ds.path), model="netconemb", preset="tiny", epochs=1, amp="off", max_steps=2), tmp_path / "run")
    assert s["status"] == "stopped" and s["global_step"] == 2 and s["dataset"]["hash"] == row.hash
    from server.learn.score_on import score_on  # per world kind, from the card's sessions

    scored = score_on(tmp_path / "run", ds.path, split="test")
    assert scored["same_dataset"] and scored["dataset"]["frames"] == len(ds.splits["test"])
    assert list(scored["by_world"]) == ["empty_room"] and scored["by_world"]["empty_room"]["n"] == len(ds.splits["test"])


def test_score_a_run_on_another_dataset(data: DataDir, cli_runs: list[str]) -> None:
    """`steerlab eval RUN --on DATASET`: the run's own normalization, a file of its own, metrics.json untouched."""
    import torch

    from server.learn import data as D
    from server.learn.models import forward
    from server.learn.train import load_checkpoint

    make_synthetic_dataset(data.datasets / "other", n=15, seed=11)
    run = cli_runs[1]
    metrics = data.runs / run / "metrics.json"
    before = metrics.read_bytes() if metrics.exists() else None
    res = CliRunner().invoke(cli.eval_, [run, "--on", "other", "--data-dir", str(data.root)])
    assert res.exit_code == 0, res.output
    assert "all: 15 |" in res.output and "15/15 frames 100%" in res.stderr
    out = json.loads((data.runs / run / "scored_on" / "other.json").read_text())
    assert (metrics.read_bytes() if metrics.exists() else None) == before
    assert out["dataset"]["frames"] == 15 and out["precision"] == "fp32" and not out["same_dataset"]
    # Reference: the checkpoint's net on the frames, normalized by hand with the statistics it was trained on.
    model, ckpt = load_checkpoint(data.runs / run / out["checkpoint"])
    ds = D.open_dataset(data.datasets / "other")
    st = ckpt["stats"]
    assert st != ds.stats  # the other dataset's own statistics would score something else
    rgb = (torch.from_numpy(np.asarray(ds.color[:], np.float32)).permute(0, 3, 1, 2)
           - torch.tensor(st["rgb_mean"]).view(1, 3, 1, 1)) / torch.tensor(st["rgb_std"]).view(1, 3, 1, 1)
    depth = ((torch.from_numpy(np.asarray(ds.depth[:], np.float32)) - float(st["depth_mean"])) / float(st["depth_std"])).unsqueeze(1)
    with torch.no_grad():
        pred, _ = forward(model, rgb, depth)
    mae = float(np.mean(np.abs(pred.numpy().astype(np.float64) - np.asarray(ds.labels[:], np.float64))))
    assert out["scores"]["mae"] == pytest.approx(mae, rel=1e-4, abs=1e-7)
    bad = CliRunner().invoke(cli.eval_, [run, "--on", "nope", "--data-dir", str(data.root)])
    assert bad.exit_code != 0 and "no dataset 'nope'" in bad.output
    # the run's report shows it: a table row and the confusion matrix on those frames
    from server.learn.report import write_report

    html = write_report(data.runs / run).read_text()
    assert "Scored on other datasets" in html and "<td>other</td>" in html and f"{1e3 * out['scores']['mae']:.2f}" in html
    names = [f["name"] for f in json.loads((data.runs / run / "plots" / "figures.json").read_text())]
    assert "scored-on-other" in names and (data.runs / run / "plots" / "scored-on-other.pdf").exists()
