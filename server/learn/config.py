"""The training configuration of a run, torch-free so the web process can create runs."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

MODELS = ("netconemb", "netgated")
PRESETS = ("paper", "tiny")
AUGMENTATIONS = ("mirror", "photometric")  # what each does: server/learn/augment.py


def check_augment(names: Iterable[str]) -> list[str]:
    """The augmentation names in canonical order, duplicates removed; ValueError naming an unknown one."""
    given = list(names)
    unknown = [n for n in given if n not in AUGMENTATIONS]
    if unknown:
        raise ValueError(f"unknown augmentation {unknown[0]!r}: choose from {', '.join(AUGMENTATIONS)}")
    return [n for n in AUGMENTATIONS if n in given]


@dataclass
class TrainConfig:
    """Everything a run is trained with; stored as the run's config.json."""

    dataset: str  # path of the dataset folder
    model: str = "netconemb"
    preset: str = "paper"  # "paper" (full size) or "tiny" (narrow layers, for tests and smoke runs)
    model_overrides: dict[str, Any] = field(default_factory=dict)
    epochs: int = 200
    lr: float = 1e-4
    seed: int = 0
    batch_train: int = 10
    batch_val: int = 5
    batch_test: int = 5
    huber_delta: float = 1.0
    patience: int = 0  # early stopping after this many epochs without val improvement; 0 = off
    device: str = "auto"
    amp: str = "off"  # training precision: off = fp32 (the default: the paper's numbers are reproduced in fp32) | bf16 | fp16 | auto
    num_workers: int = 0  # DataLoader worker processes for prefetch; 0 = in the training loop
    log_every: int = 1  # steps between step events
    max_steps: int = 0  # stop (resumably) after this many global steps; 0 = no limit
    init_from: str = ""  # warm start: a checkpoint (e.g. a parent run's best.pt) whose weights start training
    compile: bool = False  # torch.compile the training step's model (opt-in: kernels may round differently)
    augment: list[str] = field(default_factory=list)  # training-time augmentation: mirror, photometric (none by default)

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, not {self.model!r}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {PRESETS}, not {self.preset!r}")
        if self.epochs < 1 or self.lr < 0 or min(self.batch_train, self.batch_val, self.batch_test) < 1:
            raise ValueError("epochs and batch sizes must be >= 1 and lr >= 0")
        if isinstance(self.augment, str):
            raise ValueError("augment is a list of names, e.g. [\"mirror\"]")
        self.augment = check_augment(self.augment)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in known})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
