"""The paper's two RGB-D fusion CNNs, NetConEmb and NetGated, in one readable file.

Both nets take two *normalized* float inputs (see :mod:`server.learn.data`):

- ``rgb``   (N, 3, H, W), (x - rgb_mean) / rgb_std per channel;
- ``depth`` (N, 1, H, W), (mm - depth_mean) / depth_std;

with H = W = 240 from the camera. Each modality goes through its own branch: a stack of
[3x3 conv, stride 1, same padding -> ReLU -> 2x2 max-pool] blocks, then flatten. Four blocks
take 240 -> 120 -> 60 -> 30 -> 15, so a branch ends in 15 x 15 x C_last features.

Parameter counts (paper: 83,902,001 and 22,098,691), derived in docs/learning.md:

- NetConEmb, blocks 16-32-64-64: branches 60,512 (rgb) + 60,224 (depth); FC 28,800->2,880->288->32->1
  = 83,785,889; total 83,906,625 (+0.0055 % of the paper's figure).
- NetGated, blocks 16-32-64-32: branches 42,048 + 41,760; two FC 7,200->1,440 (20,738,880),
  FC 2,880->64->2 (184,514), head 1,440->720->32->1 (1,060,625); total 22,067,827 (-0.14 %).

A checkpoint stores ``{"arch": name, "config": asdict(config), "state_dict": ...}``;
:func:`build_model` rebuilds the net from the first two.
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import nn


def branch(in_ch: int, channels: tuple[int, ...]) -> nn.Sequential:
    """[conv3x3 same -> ReLU -> maxpool2] per entry of ``channels``, then flatten.

    Computed as conv -> maxpool -> ReLU: ReLU is monotonic, so max(relu(x)) == relu(max(x))
    exactly (values and gradients), and the ReLU then touches a 4x smaller tensor. The
    parameter names (0, 3, 6, 9 ... for the convs) are the same either way.
    """
    layers: list[nn.Module] = []
    for out_ch in channels:
        layers += [nn.Conv2d(in_ch, out_ch, kernel_size=3, stride=1, padding=1), nn.MaxPool2d(2), nn.ReLU(inplace=True)]
        in_ch = out_ch
    layers.append(nn.Flatten())
    return nn.Sequential(*layers)


def flat_size(image_size: int, channels: tuple[int, ...]) -> int:
    """Features per branch after flatten: (H / 2^blocks)^2 * C_last (floor pooling, like MaxPool2d)."""
    side = image_size
    for _ in channels:
        side //= 2
    return side * side * channels[-1]


def fc_region(x: torch.Tensor) -> Any:
    """Run the fully connected part in fp32 even under autocast.

    At batch 10 the big FC layers are memory-bound: casting their weights to bf16 on every step
    (83M parameters for NetConEmb) costs more than bf16 saves, while the convolutions are
    compute-bound and gain from bf16 (AMX / tensor cores). Measured in bench/bench_train.py
    (``bf16`` against the ``bf16+fc-autocast`` experiment, which bypasses this region).
    """
    if torch.is_autocast_enabled(x.device.type):
        return torch.autocast(x.device.type, enabled=False)
    return contextlib.nullcontext()


def mlp(sizes: list[int], last_relu: bool = False) -> nn.Sequential:
    """Linear layers sizes[0] -> sizes[1] -> ... with ReLU between them (and after the last if asked)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_relu:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


# ----------------------------------------------------------------------------------------------
# NetConEmb: concatenate the two flattened branches, then a plain MLP.


@dataclass
class NetConEmbConfig:
    image_size: int = 240
    channels: tuple[int, ...] = (16, 32, 64, 64)
    fc: tuple[int, ...] = (2880, 288, 32)  # hidden widths; the output layer (-> 1) is added


class NetConEmb(nn.Module):
    def __init__(self, config: NetConEmbConfig) -> None:
        super().__init__()
        self.config = config
        self.rgb_branch = branch(3, config.channels)
        self.depth_branch = branch(1, config.channels)
        flat = flat_size(config.image_size, config.channels)
        self.head = mlp([2 * flat, *config.fc, 1])

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        f_rgb = self.rgb_branch(rgb)  # (N, 3, 240, 240) -> (N, 14400)
        f_depth = self.depth_branch(depth)  # (N, 1, 240, 240) -> (N, 14400)
        with fc_region(f_rgb):
            fused = torch.cat([f_rgb.float(), f_depth.float()], dim=1)  # (N, 28800)
            omega: torch.Tensor = self.head(fused).squeeze(1)  # (N,) angular velocity, rad/s
            return omega


# ----------------------------------------------------------------------------------------------
# NetGated: project each branch to an embedding, predict two scalar gates from both embeddings,
# and feed the gated sum w_rgb * E_rgb + w_depth * E_depth to the head.

GATE_ACTIVATIONS = ("sigmoid", "softplus", "none")


@dataclass
class NetGatedConfig:
    image_size: int = 240
    channels: tuple[int, ...] = (16, 32, 64, 32)
    embed: int = 1440
    gate_hidden: int = 64
    head: tuple[int, ...] = (720, 32)
    # The paper's Algorithm 1 does not name an activation on FC-2; its Fig. 6 shows both weights
    # positive and growing. Sigmoid keeps each gate in (0, 1) independently (not a softmax, so both
    # can grow together) and starts both near 0.5. See docs/learning.md.
    gate_activation: str = "sigmoid"


class NetGated(nn.Module):
    def __init__(self, config: NetGatedConfig) -> None:
        super().__init__()
        if config.gate_activation not in GATE_ACTIVATIONS:
            raise ValueError(f"gate_activation must be one of {GATE_ACTIVATIONS}, not {config.gate_activation!r}")
        self.config = config
        self.rgb_branch = branch(3, config.channels)
        self.depth_branch = branch(1, config.channels)
        flat = flat_size(config.image_size, config.channels)
        self.rgb_embed = nn.Linear(flat, config.embed)
        self.depth_embed = nn.Linear(flat, config.embed)
        self.gate = nn.Sequential(nn.Linear(2 * config.embed, config.gate_hidden), nn.ReLU(inplace=True), nn.Linear(config.gate_hidden, 2))
        self.head = mlp([config.embed, *config.head, 1])

    def gates(self, logits: torch.Tensor) -> torch.Tensor:
        act = self.config.gate_activation
        if act == "sigmoid":
            return torch.sigmoid(logits)
        if act == "softplus":
            return F.softplus(logits)
        return logits

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f_rgb = self.rgb_branch(rgb)  # (N, 3, 240, 240) -> (N, 7200)
        f_depth = self.depth_branch(depth)  # (N, 1, 240, 240) -> (N, 7200)
        with fc_region(f_rgb):
            e_rgb = F.relu(self.rgb_embed(f_rgb.float()))  # (N, 7200) -> (N, 1440)
            e_depth = F.relu(self.depth_embed(f_depth.float()))  # (N, 7200) -> (N, 1440)
            w = self.gates(self.gate(torch.cat([e_rgb, e_depth], dim=1)))  # (N, 2880) -> (N, 64) -> (N, 2)
            gated = w[:, 0:1] * e_rgb + w[:, 1:2] * e_depth  # (N, 1440)
            omega = self.head(gated).squeeze(1)  # (N, 1440) -> 720 -> 32 -> (N,)
            return omega, w  # w[:, 0] = w_rgb, w[:, 1] = w_depth


# ----------------------------------------------------------------------------------------------
# Registry, presets, rebuilding from a checkpoint.

ARCHS: dict[str, tuple[type[nn.Module], type]] = {"netconemb": (NetConEmb, NetConEmbConfig), "netgated": (NetGated, NetGatedConfig)}

# "paper" is the full size; "tiny" keeps the topology with narrow layers, for tests and smoke runs.
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {"netconemb": {}, "netgated": {}},
    "tiny": {
        "netconemb": {"channels": (4, 4, 8, 8), "fc": (32, 16, 8)},
        "netgated": {"channels": (4, 4, 8, 8), "embed": 32, "gate_hidden": 16, "head": (16, 8)},
    },
}

PAPER_PARAMS = {"netconemb": 83_902_001, "netgated": 22_098_691}


def make_config(arch: str, preset: str = "paper", **overrides: Any) -> Any:
    """The config dataclass of ``arch`` with a preset's values and any overrides applied."""
    if arch not in ARCHS:
        raise ValueError(f"unknown model {arch!r}; choose one of {sorted(ARCHS)}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    values = {**PRESETS[preset][arch], **overrides}
    return ARCHS[arch][1](**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def build_model(arch: str, config: Any | dict[str, Any] | None = None) -> nn.Module:
    """A fresh model of ``arch`` from a config dataclass or its ``asdict`` form (as in a checkpoint)."""
    if config is None:
        config = make_config(arch)
    elif isinstance(config, dict):
        config = make_config(arch, "paper", **config)
    return ARCHS[arch][0](config)


def config_dict(model: nn.Module) -> dict[str, Any]:
    """The JSON-able config of a model (tuples become lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cast("NetConEmbConfig | NetGatedConfig", model.config)).items()}


def arch_of(model: nn.Module) -> str:
    for name, (cls, _) in ARCHS.items():
        if type(model) is cls:
            return name
    raise TypeError(f"not a steerlab model: {type(model).__name__}")


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def forward(model: nn.Module, rgb: torch.Tensor, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Uniform call for both nets: (prediction (N,), gates (N, 2) or None)."""
    out = model(rgb, depth)
    if isinstance(out, tuple):
        return out[0], out[1]
    return out, None


__all__ = [
    "NetConEmb",
    "NetConEmbConfig",
    "NetGated",
    "NetGatedConfig",
    "ARCHS",
    "PRESETS",
    "PAPER_PARAMS",
    "make_config",
    "build_model",
    "config_dict",
    "arch_of",
    "count_params",
    "forward",
]
