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
Files in ``runs/<id>/export/``: ``model.ts`` (TorchScript), ``model.onnx``, ``model_card.json``,
``model_card.md``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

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


def export_run(run_dir: str | Path, *, metrics: dict[str, Any] | None = None, check_n: int = 3) -> dict[str, Any]:
    """Write TorchScript + ONNX + model card for the run; verify both against the checkpoint.

    Parity: on ``check_n`` random raw frames, each export's outputs must match the eager
    checkpoint model (with the same Normalizer) to 1e-4 absolute; the max differences are recorded.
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
        traced = torch.jit.trace(wrapper, (rgb, depth))
        traced.save(str(out_dir / "model.ts"))
        dyn = {name: {0: "n"} for name in ["rgb", "depth", *output_names]}
        torch.onnx.export(wrapper, (rgb, depth), str(out_dir / "model.onnx"), input_names=["rgb", "depth"],
                          output_names=output_names, dynamic_axes=dyn, opset_version=OPSET, dynamo=False)
        check_rgb, check_depth = example_inputs(check_n, size, seed=1)
        ref = _outputs(wrapper(check_rgb, check_depth))
        ts = _outputs(torch.jit.load(str(out_dir / "model.ts"))(check_rgb, check_depth))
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
    card = model_card(run_dir.name, ckpt, count_params(model), size, output_names, metrics, parity)
    (out_dir / "model_card.json").write_text(json.dumps(card, indent=2))
    (out_dir / "model_card.md").write_text(card_markdown(card))
    if not parity["ok"]:
        raise RuntimeError(f"export parity failed: {parity}")
    return card


def model_card(run_id: str, ckpt: dict[str, Any], params: int, size: int, outputs: list[str], metrics: dict[str, Any] | None,
               parity: dict[str, Any]) -> dict[str, Any]:
    table = None
    if metrics:
        table = {mode: {k: m[k] for k in ("mae", "rmse", "medae", "variance_score")} for mode, m in metrics["modes"].items()}
        table["inference"] = metrics.get("inference")
    return {
        "run": run_id,
        "arch": ckpt["arch"],
        "params": params,
        "model_config": ckpt["config"],
        "train_config": ckpt.get("train_config"),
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
        "metrics": table,
        "parity": parity,
    }


def _train_summary(config: dict[str, Any] | None) -> str:
    """The training settings a reader of the card wants first, as JSON (or ``n/a``)."""
    if not config:
        return "n/a"
    return json.dumps({k: config.get(k) for k in ("epochs", "lr", "seed", "batch_train", "preset")})


def card_markdown(card: dict[str, Any]) -> str:
    lines = [f"# Model card: {card['arch']} (run {card['run']})", "",
             f"- Parameters: {card['params']:,}",
             f"- Dataset: `{card['dataset'].get('id')}`, hash `{card['dataset'].get('hash')}`",
             f"- Best validation Huber loss: {card['best_val_loss']} (epoch {card['checkpoint_epoch']})",
             f"- Training: {_train_summary(card['train_config'])}",
             "", "## Interface", "",
             "| name | dtype | shape | meaning |", "|---|---|---|---|"]
    for name, spec in card["interface"]["inputs"].items():
        lines.append(f"| input `{name}` | {spec['dtype']} | {spec['shape']} | {spec.get('layout', spec.get('unit'))} |")
    for name, spec in card["interface"]["outputs"].items():
        lines.append(f"| output `{name}` | {spec['dtype']} | {spec['shape']} | {spec.get('unit', spec.get('order'))} |")
    lines += ["", "Normalization is inside the model. Files: `model.onnx` (opset "
              f"{card['interface']['files']['onnx_opset']}), `model.ts` (TorchScript).", ""]
    if card["metrics"]:
        lines += ["## Test metrics", "", "| input | MAE | RMSE | MedAE | VS |", "|---|---|---|---|---|"]
        for mode in ("both", "color", "depth"):
            m = card["metrics"].get(mode)
            if m:
                lines.append(f"| {mode} | {m['mae']:.4f} | {m['rmse']:.4f} | {m['medae']:.4f} | {m['variance_score']:.3f} |")
        inf = card["metrics"].get("inference")
        if inf:
            lines += ["", f"Inference, batch {inf['batch']}: {inf['median_ms']:.2f} ms median on {inf['name']} ({inf['amp']})."]
    p = card["parity"]
    lines += ["", "## Export parity", "", f"Max |difference| vs checkpoint on {p['frames']} frames: TorchScript "
              f"{p['torchscript_max_abs_diff']:.2e}, ONNX {p['onnx_max_abs_diff']:.2e}.", ""]
    return "\n".join(lines)
