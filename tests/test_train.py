"""Training: overfitting a tiny batch, stop-and-resume equals an uninterrupted run, cancel, early stop."""

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from server.learn import data as D
from server.synthetic.dataset import make_synthetic_dataset
from server.learn.models import build_model, forward, make_config
from server.learn.train import TrainConfig, load_checkpoint, train


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "tiny", n=20, seed=1)


def events(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "progress.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("arch", ["netconemb", "netgated"])
def test_overfits_a_tiny_batch(dataset: Path, arch: str) -> None:
    torch.manual_seed(0)
    ds = D.open_dataset(dataset)
    norm = D.Normalizer(ds.stats)
    rgb, depth, y = D.gather(ds, ds.splits["train"][:4])
    rgb, depth = norm(rgb, depth)
    model = build_model(arch, make_config(arch, "tiny"))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first = None
    for _ in range(40):
        pred, _ = forward(model, rgb, depth)
        loss = F.huber_loss(pred, y)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert y.std() > 0.05
    assert loss.item() < 0.05 * first and loss.item() < 1e-3


def cfg(dataset: Path, **kw) -> TrainConfig:
    base = dict(dataset=str(dataset), model="netgated", preset="tiny", epochs=2, lr=1e-3, seed=3, amp="off")
    return TrainConfig(**{**base, **kw})


def test_stop_after_two_steps_then_resume_equals_uninterrupted(dataset: Path, tmp_path: Path) -> None:
    straight = train(cfg(dataset), tmp_path / "straight")
    assert straight["status"] == "done" and straight["epochs_done"] == 2

    first = train(cfg(dataset, max_steps=2), tmp_path / "resumed")
    assert first["status"] == "stopped" and first["global_step"] == 2 and first["epochs_done"] == 0
    second = train(cfg(dataset), tmp_path / "resumed", resume=True)
    assert second["status"] == "done" and second["global_step"] == straight["global_step"]

    a, _ = load_checkpoint(tmp_path / "straight" / "last.pt")
    b, _ = load_checkpoint(tmp_path / "resumed" / "last.pt")
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k
    # the interrupted epoch reports the same train loss as the uninterrupted one
    straight_epochs = [e for e in events(tmp_path / "straight") if e["type"] == "epoch"]
    resumed_epochs = [e for e in events(tmp_path / "resumed") if e["type"] == "epoch"]
    assert [e["train_loss"] for e in resumed_epochs] == pytest.approx([e["train_loss"] for e in straight_epochs], abs=1e-7)
    ev = events(tmp_path / "resumed")
    assert [e["resumed_at"] for e in ev if e["type"] == "start"] == [0, 2]
    epochs = [e for e in ev if e["type"] == "epoch"]
    assert len(epochs) == 2 and all(len(e["gates"]) == 2 and all(0 < g < 1 for g in e["gates"]) for e in epochs)
    steps = [e for e in ev if e["type"] == "step"]
    assert all(e["samples_per_s"] > 0 and e["data_ms"] >= 0 and e["eta_s"] >= 0 for e in steps)
    assert 0 <= epochs[0]["data_fraction"] < 1


def test_best_checkpoint_and_cancel(dataset: Path, tmp_path: Path) -> None:
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] > 3

    s = train(cfg(dataset, model="netconemb", epochs=5), tmp_path / "run", should_stop=stop)
    assert s["status"] == "cancelled" and s["epochs_done"] == 1
    model, ckpt = load_checkpoint(tmp_path / "run" / "best.pt")
    assert ckpt["arch"] == "netconemb" and ckpt["epoch"] == 0 and ckpt["dataset"]["hash"]
    assert events(tmp_path / "run")[-1]["status"] == "cancelled"


def test_early_stopping(dataset: Path, tmp_path: Path) -> None:
    s = train(cfg(dataset, model="netconemb", epochs=50, lr=0.0, patience=2), tmp_path / "run")
    # lr 0: val loss never improves after epoch 0, so it stops after 1 + patience epochs
    assert s["status"] == "early_stopped" and s["epochs_done"] == 3 and s["best_epoch"] == 0


def test_fp32_train_step_is_the_inline_step_of_earlier_versions(dataset: Path) -> None:
    """compile off, amp off: train_step does exactly the operations the loop used to inline."""
    from server.learn.device import choose_device
    from server.learn.train import _prepare, make_optimizer, train_step

    c = cfg(dataset)
    dev = choose_device("cpu", "off")
    ds = D.open_dataset(dataset)
    norm = D.Normalizer(ds.stats)
    models = []
    for _ in range(2):
        torch.manual_seed(0)
        models.append(build_model("netgated", make_config("netgated", "tiny")).to(memory_format=torch.channels_last))
    opts = [make_optimizer(m, c, dev) for m in models]
    for b in D.epoch_batches(ds.splits["train"], 4, 0, 0, shuffle=True)[:3]:
        rgb, depth, y = _prepare(dev, norm, D.gather(ds, b))
        train_step(models[0], opts[0], dev, c, rgb, depth, y)
        pred, _ = forward(models[1], rgb, depth)  # the loop body before train_step existed
        loss = F.huber_loss(pred.float(), y, delta=c.huber_delta)
        opts[1].zero_grad(set_to_none=True)
        loss.backward()
        opts[1].step()
    for (k, a), b in zip(models[0].state_dict().items(), models[1].state_dict().values(), strict=True):
        assert torch.equal(a, b), k


def test_a_run_from_before_the_compile_option_resumes(dataset: Path, tmp_path: Path) -> None:
    run = tmp_path / "old"
    first = train(cfg(dataset, max_steps=2), run)
    assert first["status"] == "stopped"
    # as an older version wrote them: no "compile" key in the run's config or the checkpoint
    conf = json.loads((run / "config.json").read_text())
    conf.pop("compile")
    conf["max_steps"] = 0  # carry on to the end this time
    (run / "config.json").write_text(json.dumps(conf))
    ck = torch.load(run / "last.pt", weights_only=False)
    ck["train_config"].pop("compile")
    torch.save(ck, run / "last.pt")
    old_cfg = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
    assert old_cfg.compile is False
    done = train(old_cfg, run, resume=True)
    assert done["status"] == "done" and done["global_step"] > 2
    assert [e["resumed_at"] for e in events(run) if e["type"] == "start"] == [0, 2]


def test_a_full_disk_at_a_checkpoint_is_one_clear_error_and_resume_goes_on(tmp_path: Path) -> None:
    """A write limit (RLIMIT_FSIZE, the kernel's own refusal, as a full disk refuses) that best.pt fits
    under but last.pt (with Adam's moments) does not: the CLI says what failed and how to go on, leaves
    no partial file, and `train --resume` finishes the run once the limit is gone."""
    import resource
    import signal
    import subprocess
    import sys

    data = tmp_path / "data"
    make_synthetic_dataset(data / "datasets" / "tiny", n=20, seed=1)
    probe = train(cfg(data / "datasets" / "tiny", epochs=1), tmp_path / "probe")
    assert probe["status"] == "done"
    best, last = ((tmp_path / "probe" / n).stat().st_size for n in ("best.pt", "last.pt"))
    assert last > best * 2
    limit = (best + last) // 2

    def limited() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    cmd = [sys.executable, "-m", "server.cli", "train", "--dataset", "tiny", "--model", "netgated", "--preset", "tiny",
           "--epochs", "1", "--run-id", "full", "--data-dir", str(data)]
    res = subprocess.run(cmd, capture_output=True, text=True, preexec_fn=limited, timeout=600)
    assert res.returncode != 0
    assert "could not write" in res.stderr and "last.pt" in res.stderr and "steerlab train --resume full" in res.stderr
    assert "Traceback" not in res.stderr, res.stderr[-2000:]
    run = data / "runs" / "full"
    assert (run / "best.pt").exists() and not (run / "last.pt").exists() and not list(run.glob("*.tmp"))
    res = subprocess.run([sys.executable, "-m", "server.cli", "train", "--resume", "full", "--data-dir", str(data)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads((run / "train_summary.json").read_text())["status"] == "done"
