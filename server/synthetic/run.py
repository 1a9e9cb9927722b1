"""Exported models without training: for tests, the autopilot benchmark and smoke runs.

:func:`make_run` writes a run folder whose ``best.pt`` is in the learn stage's checkpoint format
(random weights, or a steering rule baked in) and exports it with the real
``server.learn.model_export.export_run``, so what the autopilot loads here is exactly what a trained
run exports: ``export/model.onnx``, ``model.ts`` and ``model_card.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

DUMMY_STATS = {"rgb_mean": [100.0, 100.0, 100.0], "rgb_std": [50.0, 50.0, 50.0], "depth_mean": 2000.0, "depth_std": 1000.0}


def make_run(run_dir: str | Path, arch: str = "netgated", preset: str = "tiny", *, omega: float | None = None,
             seed: int = 0, export: bool = True) -> dict[str, Any]:
    """Write ``run_dir/best.pt`` (+ ``config.json``) for ``arch``/``preset`` and export it.

    ``omega`` given: the head's last layer is zeroed with that bias, so the model always
    outputs ``omega`` rad/s (a controllable autopilot for tests). Returns the model card.
    """
    import torch

    from server.learn.models import build_model, config_dict, make_config
    from server.learn.train import CHECKPOINT_FORMAT

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    model = build_model(arch, make_config(arch, preset))
    if omega is not None:
        head: torch.nn.Module = model.head  # type: ignore[assignment]  # nn.Module's __getattr__ is typed Tensor | Module
        last = [m for m in head.modules() if isinstance(m, torch.nn.Linear)][-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias.fill_(float(omega))
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "arch": arch,
        "config": config_dict(model),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "stats": DUMMY_STATS,
        "dataset": {"id": "untrained", "hash": "", "path": ""},
        "train_config": {"model": arch, "preset": preset, "epochs": 0, "lr": 0.0, "seed": seed, "batch_train": 10},
        "epoch": 0,
        "val_loss": None,
    }
    torch.save(ckpt, run_dir / "best.pt")
    (run_dir / "config.json").write_text(json.dumps({"dataset": "", "model": arch, "preset": preset, "seed": seed}))
    if not export:
        return {}
    from server.learn.model_export import export_run

    return export_run(run_dir, metrics={}, check_n=1)
