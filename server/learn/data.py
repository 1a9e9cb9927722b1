"""Reading a built dataset (memory-mapped) and turning index batches into model inputs.

Batches are gathered straight from the ``np.load(mmap_mode="r")`` arrays as uint8 / uint16 and
only converted to float and normalized on the training device by :class:`Normalizer`, the same
module the exported models embed, so training and deployment normalize identically.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from server.datasets.files import require_files
import torch
from torch import nn


@dataclass
class DatasetFiles:
    """One dataset folder opened read-only: arrays are memory maps, nothing is loaded yet."""

    path: Path
    color: np.ndarray  # uint8 (N, H, W, 3)
    depth: np.ndarray  # uint16 (N, H, W) mm, 0 = invalid
    labels: np.ndarray  # float32 (N,)
    splits: dict[str, np.ndarray]
    stats: dict[str, object]
    card: dict[str, object]

    @property
    def id(self) -> str:
        return str(self.card.get("id", self.path.name))

    @property
    def hash(self) -> str:
        return str(self.card.get("hash", ""))

    @property
    def image_size(self) -> int:
        return int(self.color.shape[1])


def open_dataset(path: str | Path) -> DatasetFiles:
    """Open ``<data>/datasets/<id>/``; raise FileNotFoundError naming the missing file."""
    path = Path(path)
    require_files(path, ("color.npy", "depth.npy", "labels.npy", "splits.npz", "stats.json"))
    with np.load(path / "splits.npz") as z:
        splits = {k: np.asarray(z[k], dtype=np.int64) for k in ("train", "val", "test")}
    card_path = path / "card.json"
    return DatasetFiles(
        path=path,
        color=np.load(path / "color.npy", mmap_mode="r"),
        depth=np.load(path / "depth.npy", mmap_mode="r"),
        labels=np.load(path / "labels.npy", mmap_mode="r"),
        splits=splits,
        stats=json.loads((path / "stats.json").read_text()),
        card=json.loads(card_path.read_text()) if card_path.exists() else {},
    )


class Normalizer(nn.Module):
    """Raw camera values -> normalized network inputs, with the dataset statistics as buffers.

    rgb:   uint8 or float (N, H, W, 3) *or* (N, 3, H, W), values 0..255  -> (N, 3, H, W)
    depth: any numeric (N, H, W) or (N, 1, H, W), millimetres              -> (N, 1, H, W)
    Output is (x - mean) / std per channel, float32.
    """

    # registered as buffers in __init__ (nn.Module's __getattr__ finds them)
    rgb_mean: torch.Tensor
    rgb_std: torch.Tensor
    depth_mean: torch.Tensor
    depth_std: torch.Tensor

    def __init__(self, stats: dict[str, object]) -> None:
        super().__init__()
        self.register_buffer("rgb_mean", torch.tensor(stats["rgb_mean"], dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("rgb_std", torch.tensor(stats["rgb_std"], dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("depth_mean", torch.tensor(float(stats["depth_mean"]), dtype=torch.float32))  # type: ignore[arg-type]
        self.register_buffer("depth_std", torch.tensor(float(stats["depth_std"]), dtype=torch.float32))  # type: ignore[arg-type]

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if rgb.shape[-1] == 3:
            rgb = rgb.permute(0, 3, 1, 2)  # NHWC -> NCHW (a view; channels_last in memory)
        if depth.dim() == 3:
            depth = depth.unsqueeze(1)
        rgb = (rgb.float() - self.rgb_mean) / self.rgb_std
        depth = (depth.float() - self.depth_mean) / self.depth_std
        return rgb, depth


def gather(ds: DatasetFiles, idx: Sequence[int] | np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Raw batch for indices: rgb uint8 (B,H,W,3), depth int32 (B,H,W) mm, labels float32 (B,)."""
    order = np.asarray(idx, dtype=np.int64)
    # Reading the memory map in ascending order is kinder to the page cache; undo it afterwards.
    sort = np.argsort(order, kind="stable")
    inv = np.empty_like(sort)
    inv[sort] = np.arange(len(sort))
    s = order[sort]
    rgb = np.ascontiguousarray(ds.color[s][inv])
    depth = ds.depth[s][inv].astype(np.int32)  # torch has few uint16 kernels
    labels = np.asarray(ds.labels[s][inv], dtype=np.float32)
    return torch.from_numpy(rgb), torch.from_numpy(depth), torch.from_numpy(labels)


def epoch_batches(indices: np.ndarray, batch_size: int, seed: int, epoch: int, shuffle: bool, rank: int = 0, world: int = 1) -> list[np.ndarray]:
    """This rank's batches for one epoch, deterministic in (seed, epoch).

    Shuffles like ``DistributedSampler`` (one permutation per epoch from ``seed + epoch``, padded
    to a multiple of ``world`` and strided by rank) so that resuming mid-epoch can skip the
    batches already done, and so one process and N processes see the same global order.
    """
    n = len(indices)
    if shuffle:
        g = torch.Generator()
        g.manual_seed(seed + epoch)
        perm = torch.randperm(n, generator=g).numpy()
    else:
        perm = np.arange(n)
    if world > 1:
        total = -(-n // world) * world
        perm = np.concatenate([perm, perm[: total - n]]) if total > n else perm
        perm = perm[rank:total:world]
    chosen = indices[perm]
    return [chosen[i : i + batch_size] for i in range(0, len(chosen), batch_size)]


class BatchList(torch.utils.data.Dataset[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]):
    """A list of index batches as a map-style dataset, so a DataLoader can prefetch in workers."""

    def __init__(self, ds: DatasetFiles, batches: list[np.ndarray]) -> None:
        self.ds, self.batches = ds, batches

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return gather(self.ds, self.batches[i])


def iterate(ds: DatasetFiles, batches: list[np.ndarray], num_workers: int = 0) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Yield raw batches, in order, optionally prefetched by worker processes."""
    if num_workers <= 0:
        for b in batches:
            yield gather(ds, b)
        return
    loader = torch.utils.data.DataLoader(
        BatchList(ds, batches), batch_size=None, shuffle=False, num_workers=num_workers, prefetch_factor=4, persistent_workers=False
    )
    yield from loader


ABLATION_SPACES = ("normalized", "raw")


def ablate(rgb: torch.Tensor, depth: torch.Tensor, mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero one modality for Table 3, on whatever tensors it is given.

    On normalized inputs (the default, after :class:`Normalizer`) zero is the train-split mean;
    on raw inputs (before it) zero is a black image (RGB 0) or invalid depth everywhere (0 mm).
    mode: "both" (no change), "color" (colour only: depth zeroed), "depth" (depth only: rgb zeroed).
    """
    if mode == "both":
        return rgb, depth
    if mode == "color":
        return rgb, torch.zeros_like(depth)
    if mode == "depth":
        return torch.zeros_like(rgb), depth
    raise ValueError(f"ablation mode must be both, color or depth, not {mode!r}")
