"""DistributedDataParallel under torchrun: 2 CPU processes on gloo (loopback) train the same
weights as one process with the same global batch, and only rank 0 writes."""

import json
import os
import subprocess
import sys
from pathlib import Path

import torch

from server.learn.config import TrainConfig
from server.synthetic.dataset import make_synthetic_dataset
from server.learn.train import load_checkpoint, train
from server.settings import DataDir


def test_torchrun_two_cpu_ranks_match_single_process(tmp_path: Path) -> None:
    paths = DataDir(tmp_path / "data").ensure()
    ds = make_synthetic_dataset(paths.datasets / "tiny", n=20, seed=5)  # 12 train frames: even shards, no padding
    repo = Path(__file__).resolve().parent.parent
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(repo), "MASTER_ADDR": "127.0.0.1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "server.cli", "train",
           "--dataset", "tiny", "--model", "netgated", "--preset", "tiny", "--epochs", "2", "--lr", "1e-3", "--seed", "7",
           "--amp", "off", "--run-id", "ddp", "--data-dir", str(paths.root)]
    res = subprocess.run(cmd, env=env, cwd=repo, capture_output=True, text=True, timeout=100)
    assert res.returncode == 0, res.stderr[-3000:]
    run = paths.runs / "ddp"
    events = [json.loads(line) for line in (run / "progress.jsonl").read_text().splitlines()]
    start = events[0]
    assert start["type"] == "start" and start["world_size"] == 2
    assert [e["type"] for e in events].count("start") == 1  # rank 1 wrote nothing
    assert events[-1]["type"] == "end" and events[-1]["status"] == "done"

    torch.set_num_threads(1)
    single = train(TrainConfig(dataset=str(ds), model="netgated", preset="tiny", epochs=2, lr=1e-3, seed=7, amp="off"), tmp_path / "single")
    assert single["global_step"] == events[-1]["global_step"]  # same number of (global) steps
    a, _ = load_checkpoint(run / "last.pt")
    b, _ = load_checkpoint(tmp_path / "single" / "last.pt")
    for (name, va), vb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.allclose(va, vb, atol=2e-5, rtol=1e-4), name
    ddp_epochs = [e for e in events if e["type"] == "epoch"]
    single_epochs = [json.loads(line) for line in (tmp_path / "single" / "progress.jsonl").read_text().splitlines() if '"epoch"' in line]
    single_epochs = [e for e in single_epochs if e["type"] == "epoch"]
    assert len(ddp_epochs) == 2
    for x, y in zip(ddp_epochs, single_epochs, strict=True):
        assert abs(x["val_loss"] - y["val_loss"]) < 1e-5 and abs(x["train_loss"] - y["train_loss"]) < 1e-5
