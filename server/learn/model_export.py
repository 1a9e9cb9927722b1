"""Exporting a run's best checkpoint to TorchScript and ONNX, normalization built in, plus a model card.

The exported interface (what the deploy stage feeds on the robot, e.g. with onnxruntime):

inputs
  ``rgb``    uint8   (N, 240, 240, 3)  RGB, channel order R, G, B, exactly as the camera frame decodes;
  ``depth``  float32 (N, 240, 240)     millimetres (the uint16 depth image cast to float32), 0 = invalid.
outputs
  ``omega``  float32 (N,)              predicted angular velocity, rad/s (not quantized);
  ``gates``  float32 (N, 2)            NetGated only: (w_rgb, w_depth).

N is dynamic. The models compute in fp32. Normalization ((x - mean) / std per channel with the
dataset's train-split statistics) is inside the graph, so the caller never needs stats.json.
Files in ``runs/<id>/export/``: ``model.ts`` (TorchScript), ``model.onnx``, ``model_int8fc.onnx``
(the same graph with int8 fully connected weights, see :mod:`server.learn.quantize`),
``model_card.json``, ``model_card.md``. The card's ``variants`` give each way to run the export
(each ONNX file on ONNX Runtime, and ``model.onnx`` in bf16 on OpenVINO) with its runtime,
precision, batch-5 time and test MAE measured at export, and whether it is deployable (MAE
within 1 % of fp32's).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from server.learn import data as D
from server.learn import quantize as Q
from server.learn.data import Normalizer
from server.learn.evaluate import best_checkpoint
from server.learn.models import count_params
from server.learn.train import load_checkpoint

OPSET = 17


class Deployable(nn.Module):
    """Raw camera arrays in, angular velocity (and gates) out: Normalizer + the trained net."""

    def __init__(self, model: nn.Module, stats: dict[str, Any]) -> None:
        super().__init__()
        self.norm = Normalizer(stats)
        self.model = model.eval()

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor):  # type: ignore[no-untyped-def]
        x_rgb = (rgb.permute(0, 3, 1, 2).float() - self.norm.rgb_mean) / self.norm.rgb_std  # (N,240,240,3) u8 -> (N,3,240,240)
        x_depth = (depth.unsqueeze(1).float() - self.norm.depth_mean) / self.norm.depth_std  # (N,240,240) mm -> (N,1,240,240)
        return self.model(x_rgb, x_depth)


def example_inputs(n: int = 2, size: int = 240, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 256, (n, size, size, 3), dtype=torch.uint8, generator=g)
    depth = torch.randint(0, 6000, (n, size, size), generator=g).float()
    return rgb, depth


def _outputs(out: Any) -> list[np.ndarray]:
    outs = out if isinstance(out, tuple) else (out,)
    return [o.detach().cpu().numpy() for o in outs]


def _open_dataset(ckpt: dict[str, Any]) -> D.DatasetFiles | None:
    """The run's dataset if it is still there (the int8 variant's accuracy is measured on its test split)."""
    try:
        return D.open_dataset(ckpt["dataset"]["path"])
    except (KeyError, FileNotFoundError):
        return None


def export_run(run_dir: str | Path, *, metrics: dict[str, Any] | None = None, check_n: int = 3,
               timing_runs: int = 10) -> dict[str, Any]:
    """Write TorchScript + ONNX (fp32 and int8-FC) + model card for the run; verify against the checkpoint.

    Parity: on ``check_n`` random raw frames, each fp32 export's outputs must match the eager
    checkpoint model (with the same Normalizer) to 1e-4 absolute; the max differences are recorded.
    The int8-FC and OpenVINO bf16 variants are judged on the test split instead (their MAE vs the fp32 file's).
    """
    import onnxruntime as ort

    run_dir = Path(run_dir)
    ckpt_path = best_checkpoint(run_dir)
    model, ckpt = load_checkpoint(ckpt_path)
    size = int(ckpt["config"]["image_size"])
    wrapper = Deployable(model, ckpt["stats"]).eval()
    out_dir = run_dir / "export"
    out_dir.mkdir(parents=True, exist_ok=True)
    gated = ckpt["arch"] == "netgated"
    output_names = ["omega", "gates"] if gated else ["omega"]
    rgb, depth = example_inputs(2, size)
    with torch.no_grad():
        traced = torch.jit.trace(wrapper, (rgb, depth))  # type: ignore[no-untyped-call]  # unannotated in torch
        traced.save(str(out_dir / "model.ts"))
        dyn = {name: {0: "n"} for name in ["rgb", "depth", *output_names]}
        torch.onnx.export(wrapper, (rgb, depth), str(out_dir / "model.onnx"), input_names=["rgb", "depth"],
                          output_names=output_names, dynamic_axes=dyn, opset_version=OPSET, dynamo=False)
        check_rgb, check_depth = example_inputs(check_n, size, seed=1)
        ref = _outputs(wrapper(check_rgb, check_depth))
        ts = _outputs(torch.jit.load(str(out_dir / "model.ts"))(check_rgb, check_depth))  # type: ignore[no-untyped-call]  # unannotated in torch
    Q.quantize_fc(out_dir / "model.onnx", out_dir / Q.VARIANTS["int8-fc"].file)
    sess = ort.InferenceSession(str(out_dir / "model.onnx"), providers=["CPUExecutionProvider"])
    onnx_out = sess.run(None, {"rgb": check_rgb.numpy(), "depth": check_depth.numpy()})
    parity = {
        "torchscript_max_abs_diff": max(float(np.max(np.abs(a - b))) for a, b in zip(ref, ts, strict=True)),
        "onnx_max_abs_diff": max(float(np.max(np.abs(a - b))) for a, b in zip(ref, onnx_out, strict=True)),
        "frames": check_n,
    }
    parity["ok"] = parity["torchscript_max_abs_diff"] < 1e-4 and parity["onnx_max_abs_diff"] < 1e-4
    if metrics is None and (run_dir / "metrics.json").exists():
        metrics = json.loads((run_dir / "metrics.json").read_text())
    variants = Q.measure_variants(out_dir, _open_dataset(ckpt), size, timing_runs)
    card = model_card(run_dir.name, ckpt, count_params(model), size, output_names, metrics, parity, training_precision(run_dir, ckpt),
                      variants)
    (out_dir / "model_card.json").write_text(json.dumps(card, indent=2))
    (out_dir / "model_card.md").write_text(card_markdown(card))
    if not parity["ok"]:
        raise RuntimeError(f"export parity failed: {parity}")
    return card


def refresh_card(run_dir: str | Path, metrics: dict[str, Any]) -> bool:
    """Put new metrics into an existing model card (json and md) without exporting again; False if none."""
    run_dir = Path(run_dir)
    path = run_dir / "export" / "model_card.json"
    if not path.exists():
        return False
    card = json.loads(path.read_text())
    card["metrics"] = card_metrics(metrics)
    ckpt = {"train_config": card.get("train_config")}
    card["training_precision"] = training_precision(run_dir, ckpt)
    path.write_text(json.dumps(card, indent=2))
    (run_dir / "export" / "model_card.md").write_text(card_markdown(card))
    return True


def card_metrics(metrics: dict[str, Any] | None) -> dict[str, Any] | None:
    """The card's metrics: Tables 2 and 3 (VS = R^2, explained variance apart), their precision, the timing.

    A metrics.json of scoring version 1 (VS was explained variance, under autocast) is carried
    with its old keys and ``scoring_version`` 1, so the card never calls it R^2.
    """
    if not metrics:
        return None
    version = int((metrics.get("scoring") or {}).get("version", 1))
    keys = ("mae", "rmse", "medae", "vs_r2", "explained_variance") if version >= 2 else ("mae", "rmse", "medae", "variance_score")
    table: dict[str, Any] = {mode: {k: m[k] for k in keys} for mode, m in metrics["modes"].items()}
    table["scoring_version"] = version
    table["precision"] = metrics.get("precision")
    table["precision_note"] = metrics.get("precision_note")
    table["ablation"] = {space: {mode: {k: b[mode][k] for k in keys} for mode in ("color", "depth")} | {"note": b.get("note")}
                         for space, b in (metrics.get("ablation") or {}).items()}
    table["inference"] = metrics.get("inference")
    return table


def training_precision(run_dir: Path, ckpt: dict[str, Any]) -> str:
    """What the weights were trained in: the device's autocast as training resolved it (train_summary.json),
    else the requested ``amp`` of the train config ("off" = fp32)."""
    summary = run_dir / "train_summary.json"
    if summary.exists():
        amp: str | None = (json.loads(summary.read_text()).get("device") or {}).get("amp")
        if amp:
            return {"bfloat16": "bf16", "float16": "fp16"}.get(amp, amp)
    amp = (ckpt.get("train_config") or {}).get("amp", "auto")
    return {"off": "fp32"}.get(amp, f"autocast {amp}")


def model_card(run_id: str, ckpt: dict[str, Any], params: int, size: int, outputs: list[str], metrics: dict[str, Any] | None,
               parity: dict[str, Any], train_precision: str | None = None, variants: dict[str, Any] | None = None) -> dict[str, Any]:
    return {
        "run": run_id,
        "arch": ckpt["arch"],
        "params": params,
        "model_config": ckpt["config"],
        "train_config": ckpt.get("train_config"),
        "training_precision": train_precision,
        "checkpoint_epoch": ckpt.get("epoch"),
        "best_val_loss": ckpt.get("val_loss"),
        "dataset": ckpt["dataset"],
        "normalization": ckpt["stats"],
        "interface": {
            "inputs": {"rgb": {"dtype": "uint8", "shape": ["N", size, size, 3], "layout": "NHWC, RGB"},
                       "depth": {"dtype": "float32", "shape": ["N", size, size], "unit": "mm, 0 = invalid"}},
            "outputs": {name: ({"dtype": "float32", "shape": ["N"], "unit": "rad/s"} if name == "omega"
                               else {"dtype": "float32", "shape": ["N", 2], "order": ["w_rgb", "w_depth"]}) for name in outputs},
            "files": {"torchscript": "model.ts", "onnx": "model.onnx", "onnx_opset": OPSET},
        },
        "precision": "fp32",
        "metrics": card_metrics(metrics),
        "parity": parity,
        "variants": variants or {},
    }


def _train_summary(config: dict[str, Any] | None) -> str:
    """The training settings a reader of the card wants first, as JSON (or ``n/a``)."""
    if not config:
        return "n/a"
    return json.dumps({k: config.get(k) for k in ("epochs", "lr", "seed", "batch_train", "preset", "augment") if k in config})


def card_markdown(card: dict[str, Any]) -> str:
    lines = [f"# Model card: {card['arch']} (run {card['run']})", "",
             f"- Parameters: {card['params']:,}",
             f"- Dataset: `{card['dataset'].get('id')}`, hash `{card['dataset'].get('hash')}`",
             f"- Best validation Huber loss: {card['best_val_loss']} (epoch {card['checkpoint_epoch']})",
             f"- Training precision: {card.get('training_precision') or 'n/a'}",
             f"- Training: {_train_summary(card['train_config'])}",
             "", "## Interface", "",
             "| name | dtype | shape | meaning |", "|---|---|---|---|"]
    for name, spec in card["interface"]["inputs"].items():
        lines.append(f"| input `{name}` | {spec['dtype']} | {spec['shape']} | {spec.get('layout', spec.get('unit'))} |")
    for name, spec in card["interface"]["outputs"].items():
        lines.append(f"| output `{name}` | {spec['dtype']} | {spec['shape']} | {spec.get('unit', spec.get('order'))} |")
    lines += ["", "Normalization is inside the model. Files: `model.onnx` (opset "
              f"{card['interface']['files']['onnx_opset']}), `model.ts` (TorchScript).", ""]
    lines += metrics_markdown(card["metrics"])
    p = card["parity"]
    lines += ["", "## Export parity", "", f"Max |difference| vs checkpoint on {p['frames']} frames: TorchScript "
              f"{p['torchscript_max_abs_diff']:.2e}, ONNX {p['onnx_max_abs_diff']:.2e}.", ""]
    if card.get("variants"):
        lines += ["## Precision variants (measured at export)", "",
                  "| variant | file | runtime | precision | MB | batch 5 | test MAE | MAE vs fp32 | deployable |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for name, v in card["variants"].items():
            mae = f"{v['test_mae']:.4f}" if v.get("test_mae") is not None else "n/a"
            delta = f"{v['mae_delta_pct']:+.2f} %" if v.get("mae_delta_pct") is not None else "n/a"
            ok = "yes" if v["deployable"] else f"no: {v.get('not_deployable_because', '')}"
            ms = f"{v['batch5_ms']:.1f} ms ({v['threads']} threads)" if v.get("batch5_ms") is not None else "n/a"
            runtime = v.get("runtime", "onnxruntime") + (f", ran {v['inference_precision']}" if v.get("inference_precision") else "")
            lines.append(f"| {name} | `{v['file']}` | {runtime} | {v['precision']} | {v['bytes'] / 1e6:.1f} | {ms} | {mae} | {delta} | {ok} |")
        lines.append("")
    return "\n".join(lines)


def metrics_markdown(m: dict[str, Any] | None) -> list[str]:
    """The card's "Test metrics" section: what was computed, in which precision, and the numbers."""
    if not m:
        return []
    if m.get("scoring_version", 1) < 2:
        lines = ["## Test metrics (old scoring)", "", "Scored before VS meant R^2: the last column is explained variance, computed "
                 "under autocast. Rescore with `steerlab eval RUN`, then export again.", "",
                 "| input | MAE | RMSE | MedAE | explained var. |", "|---|---|---|---|---|"]
        lines += [f"| {mode} | {m[mode]['mae']:.4f} | {m[mode]['rmse']:.4f} | {m[mode]['medae']:.4f} | {m[mode]['variance_score']:.3f} |"
                  for mode in ("both", "color", "depth") if m.get(mode)]
        return lines
    lines = ["## Test metrics", "", f"{m['precision_note']}. VS is R^2 = 1 - sum((y - y_hat)^2) / sum((y - mean y)^2); explained "
             "variance = 1 - Var(y - y_hat) / Var(y) does not count a constant bias. Errors in rad/s, on the test split, batches of 5.", "",
             "| input | zeroed in | MAE | RMSE | MedAE | VS (R^2) | explained var. |", "|---|---|---|---|---|---|---|"]
    rows = [("both", "", m["both"])] + [(mode, space, b[mode]) for space, b in (m.get("ablation") or {}).items() for mode in ("color", "depth")]
    lines += [f"| {mode} | {space} | {r['mae']:.4f} | {r['rmse']:.4f} | {r['medae']:.4f} | {r['vs_r2']:.3f} | {r['explained_variance']:.3f} |"
              for mode, space, r in rows]
    notes = {space: b["note"] for space, b in (m.get("ablation") or {}).items()}
    lines += [""] + [f"- Ablation, {space}: {note}." for space, note in notes.items()]
    inf = m.get("inference")
    if inf:
        lines += ["", f"Inference, batch {inf['batch']}, {inf['runs']} timed runs after {inf['warmup']} warm-up, {inf['precision']} on "
                  f"{inf['name']}: forward {inf['forward']['mean_ms']:.2f} ms mean / {inf['forward']['median_ms']:.2f} ms median "
                  f"({inf['forward']['includes']}); end-to-end {inf['end_to_end']['mean_ms']:.2f} ms mean / "
                  f"{inf['end_to_end']['median_ms']:.2f} ms median ({inf['end_to_end']['includes']})."]
    return lines
