"""Training-time augmentation: mirrored frames carry negated labels, photometric jitter leaves depth
and labels alone, draws are reproducible (so resume is exact), and bad names are refused everywhere."""

import json
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from server.cli import main
from server.learn import data as D
from server.learn.augment import augment_batch, step_generator
from server.learn.config import TrainConfig
from server.learn.train import load_checkpoint, train
from server.synthetic.dataset import make_synthetic_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "tiny", n=20, seed=1)


def raw_batch(n: int = 64) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(5)
    rgb = torch.randint(0, 256, (n, 8, 12, 3), dtype=torch.uint8, generator=g)
    depth = torch.randint(0, 4000, (n, 8, 12), dtype=torch.int32, generator=g)
    y = (torch.randint(-3, 4, (n,), generator=g) / 10).float()
    return rgb, depth, y


def test_mirror_flips_both_images_and_negates_the_label() -> None:
    rgb, depth, y = raw_batch()
    before = (rgb.clone(), depth.clone(), y.clone())
    a_rgb, a_depth, a_y = augment_batch(rgb, depth, y, ["mirror"], step_generator(0, 0, 0))
    assert all(torch.equal(t, b) for t, b in zip((rgb, depth, y), before))  # the inputs are untouched
    flipped = a_y != y
    kept = ~flipped & (y != 0)
    assert 16 < int(flipped.sum()) < 48  # about half of 64
    assert torch.equal(a_y[flipped], -y[flipped])
    assert torch.equal(a_rgb[flipped], rgb[flipped].flip(2)) and torch.equal(a_depth[flipped], depth[flipped].flip(2))
    assert torch.equal(a_rgb[kept], rgb[kept]) and torch.equal(a_depth[kept], depth[kept])
    assert a_rgb.dtype == torch.uint8 and a_depth.dtype == torch.int32
    # every label stays on a steering level
    assert torch.allclose(a_y * 10, (a_y * 10).round(), atol=1e-5) and float(a_y.abs().max()) <= 0.3 + 1e-6


def test_photometric_changes_colour_alone_within_range() -> None:
    rgb, depth, y = raw_batch()
    a_rgb, a_depth, a_y = augment_batch(rgb, depth, y, ["photometric"], step_generator(0, 0, 0))
    assert torch.equal(a_depth, depth) and torch.equal(a_y, y)
    assert a_rgb.dtype == torch.float32 and float(a_rgb.min()) >= 0 and float(a_rgb.max()) <= 255
    assert float((a_rgb - rgb.float()).abs().mean()) > 5  # it changed something
    means = a_rgb.mean(dim=(1, 2, 3)) / rgb.float().mean(dim=(1, 2, 3))
    assert float(means.std()) > 0.05  # gains drawn per sample, not one for the batch


def test_draws_are_a_function_of_seed_epoch_and_step() -> None:
    rgb, depth, y = raw_batch()
    names = ["mirror", "photometric"]
    one = augment_batch(rgb, depth, y, names, step_generator(3, 1, 7))
    two = augment_batch(rgb, depth, y, names, step_generator(3, 1, 7))
    other = augment_batch(rgb, depth, y, names, step_generator(3, 1, 8))
    assert all(torch.equal(a, b) for a, b in zip(one, two))
    assert not torch.equal(one[0], other[0])
    assert augment_batch(rgb, depth, y, [], step_generator(0, 0, 0)) == (rgb, depth, y)


def test_names_are_checked_and_put_in_order(dataset: Path) -> None:
    assert TrainConfig(dataset=str(dataset), augment=["photometric", "mirror", "mirror"]).augment == ["mirror", "photometric"]
    with pytest.raises(ValueError, match="unknown augmentation 'rotate'"):
        TrainConfig(dataset=str(dataset), augment=["rotate"])
    with pytest.raises(ValueError, match="list of names"):
        TrainConfig(dataset=str(dataset), augment="mirror")  # type: ignore[arg-type]
    assert TrainConfig.from_dict({"dataset": "x"}).augment == []  # a run from before the option trains as it did


def cfg(dataset: Path, **kw) -> TrainConfig:
    base = dict(dataset=str(dataset), model="netgated", preset="tiny", epochs=2, lr=1e-3, seed=3, amp="off",
                augment=["mirror", "photometric"])
    return TrainConfig(**{**base, **kw})


def test_an_augmented_run_resumes_exactly_and_differs_from_a_plain_one(dataset: Path, tmp_path: Path) -> None:
    straight = train(cfg(dataset), tmp_path / "straight")
    first = train(cfg(dataset, max_steps=3), tmp_path / "resumed")
    assert first["status"] == "stopped"
    second = train(cfg(dataset), tmp_path / "resumed", resume=True)
    assert second["global_step"] == straight["global_step"]
    assert train(cfg(dataset, augment=[]), tmp_path / "plain")["status"] == "done"
    a, _ = load_checkpoint(tmp_path / "straight" / "last.pt")
    b, _ = load_checkpoint(tmp_path / "resumed" / "last.pt")
    c, _ = load_checkpoint(tmp_path / "plain" / "last.pt")
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k
    assert any(not torch.equal(va, vc) for va, vc in zip(a.state_dict().values(), c.state_dict().values()))
    assert json.loads((tmp_path / "straight" / "config.json").read_text())["augment"] == ["mirror", "photometric"]
    # validation sees frames as recorded: the same weights give the same val loss with or without the option
    from server.learn.device import choose_device
    from server.learn.train import validate

    ds = D.open_dataset(dataset)
    norm = D.Normalizer(ds.stats)
    dev = choose_device("cpu", "off")
    assert validate(a, ds, norm, dev, cfg(dataset))[0] == validate(a, ds, norm, dev, cfg(dataset, augment=[]))[0]


def test_the_cli_and_the_api_refuse_an_unknown_name(tmp_path: Path) -> None:
    data = tmp_path / "data"
    make_synthetic_dataset(data / "datasets" / "tiny", n=20, seed=1)
    res = CliRunner().invoke(main, ["train", "--dataset", "tiny", "--preset", "tiny", "--augment", "mirror,rotate",
                                    "--data-dir", str(data), "--queue"])
    assert res.exit_code != 0 and "unknown augmentation 'rotate'" in res.output and "Traceback" not in res.output
    res = CliRunner().invoke(main, ["train", "--dataset", "tiny", "--preset", "tiny", "--augment", "mirror",
                                    "--data-dir", str(data), "--queue"])
    assert res.exit_code == 0, res.output
    run_id = json.loads(res.output.strip().splitlines()[-1])["run_id"]
    assert json.loads((data / "runs" / run_id / "config.json").read_text())["augment"] == ["mirror"]
