"""Precision variants: the int8 fully-connected ONNX file (an exact Gemm rewrite, int8 weights) and model.onnx
in bf16 on OpenVINO, each with its accuracy measured on the test split."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from server.learn import quantize as Q


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny NetConEmb trained on a synthetic dataset, exported (all variants, MAE measured)."""
    from server.learn.config import TrainConfig
    from server.learn.model_export import export_run
    from server.synthetic.dataset import make_synthetic_dataset
    from server.learn.train import train

    root = tmp_path_factory.mktemp("quant")
    ds = make_synthetic_dataset(root / "ds", n=20, seed=3)
    cfg = TrainConfig(dataset=str(ds), model="netconemb", preset="tiny", epochs=1, lr=1e-3, amp="off")
    train(cfg, root / "run")
    export_run(root / "run", metrics={}, check_n=1, timing_runs=2)
    return root / "run" / "export"


def _run(path: Path, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
    return Q.session(path, 1).run(None, {"rgb": rgb, "depth": depth})[0]


def test_gemm_rewrite_is_exact_and_weights_become_int8(exported: Path, tmp_path: Path) -> None:
    src = onnx.load(str(exported / "model.onnx"))
    assert any(n.op_type == "Gemm" for n in src.graph.node)
    rewritten = Q.gemm_to_matmul(src)
    assert not any(n.op_type == "Gemm" for n in rewritten.graph.node)
    onnx.save(rewritten, str(tmp_path / "mm.onnx"))
    g = np.random.default_rng(1)
    rgb = g.integers(0, 256, (3, 240, 240, 3), dtype=np.uint8)
    depth = g.integers(0, 6000, (3, 240, 240)).astype(np.float32)
    ref = _run(exported / "model.onnx", rgb, depth)
    np.testing.assert_allclose(_run(tmp_path / "mm.onnx", rgb, depth), ref, rtol=1e-5, atol=1e-6)

    q = onnx.load(str(exported / "model_int8fc.onnx"))
    ops = [n.op_type for n in q.graph.node]
    assert ops.count("MatMulInteger") == 4 and "Gemm" not in ops and "ConvInteger" not in ops  # 4 FC layers, convs fp32
    int8 = [i for i in q.graph.initializer if i.data_type == onnx.TensorProto.INT8]
    assert sum(int(np.prod(i.dims)) for i in int8) >= 0.9 * sum(
        int(np.prod(i.dims)) for i in src.graph.initializer if len(i.dims) == 2)
    out = _run(exported / "model_int8fc.onnx", rgb, depth)
    assert out.shape == ref.shape and np.all(np.isfinite(out))


def test_card_records_precision_and_the_measured_mae_delta(exported: Path) -> None:
    from server.learn import data as D

    card = json.loads((exported / "model_card.json").read_text())
    v = card["variants"]
    assert card["precision"] == "fp32" and set(v) == {"fp32", "int8-fc", "openvino-bf16"}
    ds = D.open_dataset(card["dataset"]["path"])
    idx = ds.splits["test"]
    labels = ds.labels[idx].astype(np.float64)
    maes = {}
    for name in v:
        pred = Q.onnx_predictions(Q.variant_session(name, exported, v[name]["threads"]), ds.color, ds.depth, idx)
        maes[name] = float(np.mean(np.abs(pred - labels)))
        assert v[name]["test_mae"] == pytest.approx(maes[name], rel=1e-5) and v[name]["test_n"] == len(idx)
    for name in ("int8-fc", "openvino-bf16"):
        delta = 100 * (maes[name] - maes["fp32"]) / maes["fp32"]
        assert v[name]["mae_delta_pct"] == pytest.approx(delta, abs=1e-3)
        assert v[name]["deployable"] == (delta <= Q.MAX_MAE_DELTA_PCT)
    assert "int8" in v["int8-fc"]["precision"] and v["int8-fc"]["bytes"] < v["fp32"]["bytes"]
    md = (exported / "model_card.md").read_text()
    assert "## Precision variants" in md and "| openvino-bf16 | `model.onnx` | openvino" in md


def test_openvino_variant_is_model_onnx_in_bf16(exported: Path) -> None:
    """No file of its own: the card names the runtime, the precision asked for and the one this CPU ran."""
    v = json.loads((exported / "model_card.json").read_text())["variants"]["openvino-bf16"]
    assert (v["file"], v["runtime"], v["precision_hint"]) == ("model.onnx", "openvino", "bf16")
    assert "bf16" in v["precision"] and v["inference_precision"] in ("bf16", "f32")
    assert v["bytes"] == (exported / "model.onnx").stat().st_size and v["batch5_ms"] > 0


def test_variant_without_a_dataset_is_not_deployable(exported: Path) -> None:
    v = Q.measure_variants(exported, None, 240, timing_runs=1)
    assert v["fp32"]["deployable"] and not v["int8-fc"]["deployable"] and not v["openvino-bf16"]["deployable"]
    assert "not measured" in v["int8-fc"]["not_deployable_because"]
    assert "not measured" in v["openvino-bf16"]["not_deployable_because"]


def test_openvino_variant_without_openvino_is_listed_not_deployable(exported: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the export runs without the openvino extra, the card says why the variant cannot drive."""
    from server.learn import data as D

    card = json.loads((exported / "model_card.json").read_text())
    monkeypatch.setattr(Q, "has_openvino", lambda: False)
    v = Q.measure_variants(exported, D.open_dataset(card["dataset"]["path"]), 240, timing_runs=1)
    assert v["int8-fc"]["test_mae"] is not None and v["openvino-bf16"]["deployable"] is False
    assert v["openvino-bf16"]["not_deployable_because"] == "openvino is not installed where the model was exported"


def test_subset_dataset_keeps_the_first_frames_of_each_split(tmp_path: Path) -> None:
    from server.learn import data as D
    from server.synthetic.dataset import make_synthetic_dataset, subset_dataset

    src = D.open_dataset(make_synthetic_dataset(tmp_path / "full", n=30, seed=2))
    sub = D.open_dataset(subset_dataset(src.path, tmp_path / "sub", 5, 2, 3))
    assert [len(sub.splits[k]) for k in ("train", "val", "test")] == [5, 2, 3] and len(sub.labels) == 10
    for k, n in (("train", 5), ("val", 2), ("test", 3)):
        want = np.sort(src.splits[k][:n])
        np.testing.assert_array_equal(sub.color[sub.splits[k]], src.color[want])
        np.testing.assert_array_equal(sub.labels[sub.splits[k]], src.labels[want])
    assert sub.stats == src.stats
