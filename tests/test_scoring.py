"""Scoring as the paper does: fp32 Tables 2 and 3 (bf16 only when asked), R^2 as VS, batch-5
timing with mean and median (forward and end to end), ablation in normalized or raw space,
rescoring a run evaluated by the older scoring, and fp16 training with a gradient scaler."""

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from server.catalog import Catalog
from server.catalog import runs as R
from server.cli import learn as cli
from server.learn import service
from server.learn import data as D
from server.learn import metrics as M
from server.learn import report as rep
from server.learn.device import choose_device
from server.learn.evaluate import evaluate, predict
from server.learn.model_export import Deployable, export_run
from server.synthetic.dataset import make_synthetic_dataset
from server.learn.train import TrainConfig, grad_scaler, load_checkpoint, train
from server.settings import DataDir


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[DataDir, str]:
    """A data dir with a tiny dataset and one tiny NetGated run (2 epochs, fp32) in the catalog."""
    paths = DataDir(tmp_path_factory.mktemp("scoring") / "data").ensure()
    make_synthetic_dataset(paths.datasets / "tiny", n=30, seed=2)
    catalog = Catalog(paths.catalog)
    try:
        run_id = service.create_run(catalog, paths, "tiny", "gated", model="netgated", preset="tiny", epochs=2, lr=1e-3).id
    finally:
        catalog.close()
    cfg = TrainConfig.from_dict(json.loads((paths.runs / run_id / "config.json").read_text()))
    assert cfg.amp == "off"  # training defaults to fp32
    train(cfg, paths.runs / run_id)
    return paths, run_id


def fresh_copy(paths: DataDir, run_id: str, tmp_path: Path) -> Path:
    folder = tmp_path / run_id
    shutil.copytree(paths.runs / run_id, folder)
    return folder


def test_tables_are_fp32_and_bf16_only_when_asked(trained: tuple[DataDir, str], tmp_path: Path) -> None:
    paths, run_id = trained
    folder = fresh_copy(paths, run_id, tmp_path)
    m = evaluate(folder, device="cpu", timing_runs=3, warmup=1)
    assert m["precision"] == "fp32" and all(v["precision"] == "fp32" for v in m["modes"].values())
    assert m["scoring"]["version"] == M.SCORING_VERSION and "fp32" in m["precision_note"]
    # fp32 Tables 2 and 3 are exactly what the exported interface (normalization inside, fp32) predicts
    model, ckpt = load_checkpoint(folder / "best.pt")
    ds = D.open_dataset(ckpt["dataset"]["path"])
    idx = ds.splits["test"]
    with torch.no_grad():
        omega, _ = Deployable(model, ckpt["stats"])(torch.from_numpy(np.ascontiguousarray(ds.color[idx])),
                                                   torch.from_numpy(ds.depth[idx].astype(np.float32)))
    with np.load(folder / "predictions.npz") as z:
        np.testing.assert_allclose(z["pred_both"], omega.numpy(), atol=1e-6)
        y = z["y_true"]
    assert m["modes"]["both"]["vs_r2"] == pytest.approx(M.r2(y, omega.numpy()), abs=1e-5)

    b = evaluate(folder, device="cpu", amp="bf16", timing_amp="bf16", timing_runs=3, warmup=1)
    assert b["precision"] == "bf16" and b["modes"]["both"]["precision"] == "bf16" and b["inference"]["precision"] == "bf16"
    assert "bf16" in rep.run_tables(b)["table2"]["rows"][0]


def test_timing_reports_mean_and_median_forward_and_end_to_end(trained: tuple[DataDir, str], tmp_path: Path) -> None:
    import inspect

    paths, run_id = trained
    assert inspect.signature(evaluate).parameters["timing_runs"].default >= 100
    assert next(p for p in cli.eval_.params if p.name == "timing_runs").default >= 100
    m = evaluate(fresh_copy(paths, run_id, tmp_path), device="cpu", timing_runs=4, warmup=2)
    inf = m["inference"]
    assert inf["batch"] == 5 and inf["runs"] == 4 and inf["warmup"] == 2 and inf["precision"] == "fp32"
    for variant in ("forward", "end_to_end"):
        assert inf[variant]["mean_ms"] > 0 and inf[variant]["median_ms"] > 0
    assert "no host-device copies" in inf["forward"]["includes"]
    assert "copy to the device" in inf["end_to_end"]["includes"] and "normalization" in inf["end_to_end"]["includes"]
    row = rep.table2_rows(m, "net")[0]
    assert row[rep.T2.index("end-to-end ms mean")] == inf["end_to_end"]["mean_ms"]
    assert row[rep.T2.index("inference ms median (forward)")] == inf["forward"]["median_ms"]


def test_ablation_in_normalized_and_raw_space(trained: tuple[DataDir, str], tmp_path: Path) -> None:
    paths, run_id = trained
    folder = fresh_copy(paths, run_id, tmp_path)
    model, ckpt = load_checkpoint(folder / "best.pt")
    ds = D.open_dataset(ckpt["dataset"]["path"])
    idx = ds.splits["test"]
    dev = choose_device("cpu", "off")
    wrapper = Deployable(model, ckpt["stats"])
    rgb = torch.from_numpy(np.ascontiguousarray(ds.color[idx]))
    depth = torch.from_numpy(ds.depth[idx].astype(np.float32))
    with torch.no_grad():
        black, _ = wrapper(torch.zeros_like(rgb), depth)  # raw: black image
        invalid, _ = wrapper(rgb, torch.zeros_like(depth))  # raw: depth 0 = invalid everywhere
        mean_depth, _ = wrapper(rgb, torch.full_like(depth, float(ckpt["stats"]["depth_mean"])))  # normalized 0 = the mean
    np.testing.assert_allclose(predict(model, ds, idx, dev, mode="depth", space="raw")[0], black.numpy(), atol=1e-6)
    np.testing.assert_allclose(predict(model, ds, idx, dev, mode="color", space="raw")[0], invalid.numpy(), atol=1e-6)
    np.testing.assert_allclose(predict(model, ds, idx, dev, mode="color", space="normalized")[0], mean_depth.numpy(), atol=1e-5)
    with pytest.raises(ValueError):
        predict(model, ds, idx, dev, mode="color", space="pixels")

    m = evaluate(folder, device="cpu", timing_runs=2, warmup=0, ablation_spaces=("normalized", "raw"))
    assert m["ablation_space"] == "normalized" and set(m["ablation"]) == {"normalized", "raw"}
    assert m["modes"]["color"] == m["ablation"]["normalized"]["color"]
    assert "black" in m["ablation"]["raw"]["note"] and "mean" in m["ablation"]["normalized"]["note"]
    t3 = rep.table3_rows(m, "net")
    assert [(r[1], r[2]) for r in t3] == [("Color images", "normalized"), ("Depth images", "normalized"),
                                          ("Color images", "raw"), ("Depth images", "raw")]
    with open(folder / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["mode"], r["ablation_space"]) for r in rows] == [("both", ""), ("color", "normalized"), ("depth", "normalized"),
                                                                ("color", "raw"), ("depth", "raw")]
    assert float(rows[3]["vs_r2"]) == pytest.approx(m["ablation"]["raw"]["color"]["vs_r2"])
    assert float(rows[0]["explained_variance"]) == pytest.approx(m["modes"]["both"]["explained_variance"])
    with pytest.raises(ValueError):
        evaluate(folder, device="cpu", timing_runs=1, ablation_spaces=())


# metrics.json as the scoring before R^2 and fp32 wrote it (version 1: no "scoring" key)
OLD_METRICS = {
    "run": "?", "arch": "netgated", "params": 1, "checkpoint": "best.pt", "checkpoint_epoch": 1,
    "dataset": {"id": "tiny", "hash": "", "test_n": 6}, "dataset_mismatch": False,
    "ablation_note": "the missing modality is zeroed in normalized input space (= the train-split mean)",
    "modes": {mode: {"mae": 0.1, "rmse": 0.15, "medae": 0.09, "variance_score": 0.24, "n": 6} for mode in ("both", "color", "depth")},
    "per_level": [], "confusion": {"levels": list(M.LEVELS), "counts": [[0] * 7 for _ in range(7)]},
    "inference": {"batch": 5, "runs": 50, "warmup": 10, "median_ms": 12.5, "p90_ms": 14.0, "threads": 2, "device": "cpu",
                  "amp": "bfloat16", "channels_last": True, "name": "cpu"},
}


def test_steerlab_eval_rescores_a_run_scored_the_old_way(trained: tuple[DataDir, str], tmp_path: Path) -> None:
    """A run with an old metrics.json, report, model card and catalog row: shown as old scoring (never
    as R^2), then `steerlab eval RUN` rewrites all of them with the new scoring."""
    paths, run_id = trained
    data = DataDir(tmp_path / "data").ensure()
    shutil.copytree(paths.datasets / "tiny", data.datasets / "tiny")
    catalog = Catalog(data.catalog)
    try:
        old_id = service.create_run(catalog, data, "tiny", "old", model="netgated", preset="tiny", epochs=2, amp="auto").id
        folder = data.runs / old_id
        for name in ("best.pt", "last.pt", "progress.jsonl", "train_summary.json"):
            shutil.copy(paths.runs / run_id / name, folder / name)
        old = {**OLD_METRICS, "run": old_id}
        (folder / "metrics.json").write_text(json.dumps(old))
        R.update_run(catalog, old_id, status="evaluated", metrics={m: {"variance_score": 0.24} for m in ("both", "color", "depth")})
    finally:
        catalog.close()
    export_run(folder, metrics=old)
    rep.write_report(folder)
    html = (folder / "report.html").read_text()
    assert "old scoring" in html and "Rescore with steerlab eval RUN" in html
    t = rep.run_tables(old)
    assert t["scoring_version"] == 1 and t["table2"]["rows"][0][rep.T2.index("VS (R²)")] is None
    assert t["table2"]["rows"][0][rep.T2.index("explained var.")] == 0.24
    assert "old scoring" in (folder / "export" / "model_card.md").read_text()

    res = CliRunner().invoke(cli.eval_, [old_id, "--timing-runs", "3", "--warmup", "1", "--ablation-space", "all",
                                         "--data-dir", str(data.root)])
    assert res.exit_code == 0, res.output
    assert "VS (R²)" in res.output and "explained var." in res.output and "fp32" in res.output
    m = json.loads((folder / "metrics.json").read_text())
    assert M.scoring_version(m) == M.SCORING_VERSION and "variance_score" not in m["modes"]["both"]
    assert set(m["ablation"]) == {"normalized", "raw"}
    html = (folder / "report.html").read_text()
    assert "old scoring" not in html and "VS (R²)" in html and "end-to-end ms mean" in html
    card = json.loads((folder / "export" / "model_card.json").read_text())
    assert card["metrics"]["scoring_version"] == 2 and card["metrics"]["both"]["vs_r2"] == m["modes"]["both"]["vs_r2"]
    assert card["training_precision"] == "fp32"  # resolved by training, although the config asked "auto"
    md = (folder / "export" / "model_card.md").read_text()
    assert "Training precision: fp32" in md and "VS (R^2)" in md and "computed in fp32" in md and "raw" in md
    catalog = Catalog(data.catalog)
    try:
        row = R.get_run(catalog, old_id)
    finally:
        catalog.close()
    assert row.metrics["both"]["vs_r2"] == m["modes"]["both"]["vs_r2"] and row.metrics["scoring_version"] == 2
    assert row.metrics["inference_ms"] == m["inference"]["forward"]["mean_ms"]

    js = CliRunner().invoke(cli.eval_, [old_id, "--timing-runs", "2", "--warmup", "0", "--json", "--data-dir", str(data.root)])
    assert js.exit_code == 0 and json.loads(js.stdout)["precision"] == "fp32"  # progress goes to stderr, JSON alone on stdout
    cmp = rep.compare([folder], tmp_path / "cmp")
    assert cmp["table2"]["headers"] == rep.T2 and cmp["notes"][old_id]


def test_fp16_training_uses_a_gradient_scaler(trained: tuple[DataDir, str], tmp_path: Path) -> None:
    assert grad_scaler(choose_device("cpu", "fp16")).is_enabled()
    assert not grad_scaler(choose_device("cpu", "off")).is_enabled()
    assert not grad_scaler(choose_device("cpu", "bf16")).is_enabled()
    assert TrainConfig(dataset="x").amp == "off"
    assert next(p for p in cli.train.params if p.name == "amp").default == "off"
    paths, _ = trained
    run = tmp_path / "fp16"
    cfg = TrainConfig(dataset=str(paths.datasets / "tiny"), model="netgated", preset="tiny", epochs=1, lr=1e-3, amp="fp16",
                      device="cpu", max_steps=2)
    s = train(cfg, run)
    assert s["status"] == "stopped" and s["device"]["amp"] == "float16"
    ck = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    assert ck["scaler"]["scale"] > 0  # the scaler's state travels with the checkpoint, so resume keeps it
    s = train(TrainConfig(**{**cfg.to_dict(), "max_steps": 0}), run)  # resume to the end of the epoch
    assert s["status"] == "done" and np.isfinite(s["best_val_loss"])


def test_strict_fp32_turns_tf32_off_and_restores_it() -> None:
    from server.learn.device import strict_fp32

    conv = getattr(torch.backends.cudnn, "conv", None)
    if conv is not None and hasattr(conv, "fp32_precision"):  # torch >= 2.9
        def flags() -> tuple:
            return conv.fp32_precision, torch.backends.cuda.matmul.fp32_precision
        strict = ("ieee", "ieee")
    else:
        def flags() -> tuple:
            return torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
        strict = (False, False)
    before = flags()
    with strict_fp32():
        assert flags() == strict
    assert flags() == before


def test_run_api_serves_old_scoring_tables_and_reports_an_unknown_layout(tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from robot_agent.zenoh_config import free_tcp_endpoint, listener
    from server.app import create_app
    from server.settings import Settings

    data = DataDir(tmp_path / "data").ensure()
    make_synthetic_dataset(data.datasets / "tiny", n=10, seed=0)
    catalog = Catalog(data.catalog)
    try:
        run_id = service.create_run(catalog, data, "tiny", "r", model="netgated", preset="tiny").id
    finally:
        catalog.close()
    settings = Settings(data_dir=data.root, zenoh=listener(free_tcp_endpoint()), auth=False)
    with TestClient(create_app(settings), base_url="http://localhost") as client:
        (data.runs / run_id / "metrics.json").write_text(json.dumps({**OLD_METRICS, "run": run_id}))
        t = client.get(f"/api/runs/{run_id}").json()["tables"]
        assert t["scoring_version"] == 1 and t["table2"]["rows"][0][rep.T2.index("VS (R²)")] is None
        (data.runs / run_id / "metrics.json").write_text(json.dumps({"modes": {}}))
        r = client.get(f"/api/runs/{run_id}")
        assert r.status_code == 200 and r.json()["tables"] is None and "rescore" in r.json()["tables_error"]
