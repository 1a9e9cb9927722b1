"""The CPU ``--amp bf16`` training path: it trains, it stays near fp32, and keeping freed host memory changes no number."""

import gc
import json
import os
import statistics
from pathlib import Path

import pytest
import torch

from server.learn import data as D, host_memory
from server.learn.device import choose_device
from server.learn.models import build_model, make_config
from server.learn.train import TrainConfig, _prepare, keeps_host_memory, make_optimizer, train, train_step
from server.synthetic.dataset import make_synthetic_dataset

glibc = pytest.mark.skipif(host_memory.glibc() is None, reason="mallopt is glibc's; elsewhere the context does nothing")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "tiny", n=20, seed=1)


def rss_bytes() -> int:
    return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def steps(dataset: Path, amp: str, n: int, keep: bool, lr: float = 1e-3) -> tuple[torch.nn.Module, list[float]]:
    """``n`` product train steps of the tiny NetGated on one batch of 4, with or without kept host memory."""
    c = TrainConfig(dataset=str(dataset), model="netgated", preset="tiny", lr=lr, amp=amp)
    dev = choose_device("cpu", amp)
    ds = D.open_dataset(dataset)
    norm = D.Normalizer(ds.stats)
    torch.manual_seed(0)
    model = build_model("netgated", make_config("netgated", "tiny")).to(memory_format=torch.channels_last)
    opt = make_optimizer(model, c, dev)
    rgb, depth, y = _prepare(dev, norm, D.gather(ds, ds.splits["train"][:4]))
    losses = []
    with host_memory.reuse_freed_memory(keep):
        for _ in range(n):
            losses.append(train_step(model, opt, dev, c, rgb, depth, y).item())
    return model, losses


@pytest.mark.parametrize("amp", ["bf16", "off"])
def test_kept_host_memory_changes_no_number(dataset: Path, amp: str) -> None:
    a, la = steps(dataset, amp, 4, keep=False)
    b, lb = steps(dataset, amp, 4, keep=True)
    assert la == lb
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k


def test_bf16_trains_and_tracks_fp32(dataset: Path) -> None:
    _, l16 = steps(dataset, "bf16", 20, keep=True, lr=1e-2)
    _, l32 = steps(dataset, "off", 20, keep=False, lr=1e-2)
    # the same weights and batch: the first steps agree within bf16 rounding
    assert l16[0] == pytest.approx(l32[0], rel=0.01) and l16[1] == pytest.approx(l32[1], rel=0.02)
    # later the trajectories part (lr 1e-2 on one batch of 4), but both learn it alike. At this
    # rate both oscillate near the end (on CPUs without bf16 arithmetic one bf16 step in the last
    # three jumped back to 0.3x the first loss), so the last five steps are read by their best
    # and their median, not their worst.
    for losses in (l16, l32):
        assert min(losses[-5:]) < 0.1 * losses[0] and statistics.median(losses[-5:]) < 0.3 * losses[0], losses


@glibc
def test_freed_memory_stays_in_the_process_inside_and_goes_back_after() -> None:
    size = 256 * 2**20

    def touch_and_free() -> int:
        t = torch.ones(size // 4)  # large: outside the context malloc maps it and unmaps it on free
        del t
        gc.collect()
        return rss_bytes()

    base = touch_and_free()
    assert touch_and_free() < base + size // 2  # default malloc: freed pages go back to the kernel
    with host_memory.reuse_freed_memory() as active:
        assert active
        kept = touch_and_free()
        assert kept > base + size // 2  # freed, but still in the process for the next step
    assert rss_bytes() < kept - size // 2  # on exit the free heap is handed back


def test_cpu_runs_keep_host_memory() -> None:
    assert keeps_host_memory(choose_device("cpu", "bf16"))
    assert keeps_host_memory(choose_device("cpu", "off"))  # fp32, the reproduction, too


def test_a_bf16_run_trains_and_closes_its_memory_context(dataset: Path, tmp_path: Path) -> None:
    c = TrainConfig(dataset=str(dataset), model="netconemb", preset="tiny", epochs=2, lr=1e-3, seed=0, amp="bf16", device="cpu")
    s = train(c, tmp_path / "run")
    assert s["status"] == "done" and s["device"]["amp"] == "bfloat16"
    ev = [json.loads(x) for x in (tmp_path / "run" / "progress.jsonl").read_text().splitlines()]
    val = [e["val_loss"] for e in ev if e["type"] == "epoch"]
    train_loss = [e["train_loss"] for e in ev if e["type"] == "epoch"]
    assert train_loss[-1] < train_loss[0] and min(val) <= val[0]
    assert host_memory._depth == 0  # the run's context is closed: malloc's defaults are back


@pytest.mark.parametrize(("flags", "warned"), [({"avx2", "fma"}, True), ({"avx512f", "amx_bf16"}, False)])
def test_bf16_on_a_cpu_without_bf16_arithmetic_is_warned_about(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture,
                                                               flags: set[str], warned: bool) -> None:
    """Asked for explicitly, bf16 still runs where it is emulated, but the log says it is the slow choice there."""
    from server.learn import device

    monkeypatch.setattr(device, "cpu_flags", lambda: flags)  # the CPU's /proc/cpuinfo flags, the lowest layer
    with caplog.at_level("WARNING", logger="steerlab.learn.device"):
        choice = device.choose_device("cpu", "bf16")
    assert choice.amp_dtype == torch.bfloat16
    assert any("without bf16 arithmetic" in r.getMessage() for r in caplog.records) is warned
    assert (device.choose_device("cpu", "auto").amp_dtype is None) is warned  # auto: fp32 where bf16 is emulated
