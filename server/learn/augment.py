"""Training-time augmentation of raw batches: mirrored frames and photometric jitter.

A net trained on a few recorded trajectories learns those trajectories rather than the task
(docs/deploy.md measures it: 94.6 % on the right steering level next to its training frames,
26 % in unseen layouts). Augmentation widens what one recorded frame teaches, at no extra cost
per epoch:

- ``mirror``: with probability 1/2 per sample, colour and depth are flipped left-right and the
  label negated. A left turn away from an obstacle on the right is then also a right turn away
  from one on the left. Valid because the robot is left-right symmetric, its camera sits on the
  centre line (``robot_agent/sim/robot.py``: y = 0), and the label is the angular velocity about
  the vertical axis; the quantized levels (-0.3 .. 0.3 rad/s) are symmetric, so a mirrored label
  is still a level.
- ``photometric``: per sample, the colour image is scaled by a gain in [0.7, 1.3], offset by
  [-20, 20] (of 255) and each channel scaled again by [0.95, 1.05], then clipped to 0..255. Depth
  and the label are untouched. This stands in for lighting the training worlds did not have.

Augmentation runs on the raw batch (uint8 colour, millimetre depth), before normalization, and
only in training; validation, test and every evaluation see frames as recorded. The random draws
come from a generator seeded by (run seed, epoch, step), so a resumed run continues with exactly
the draws an uninterrupted one makes.
"""

from __future__ import annotations

import torch

from server.learn.config import AUGMENTATIONS, check_augment

__all__ = ["AUGMENTATIONS", "augment_batch", "check_augment", "step_generator"]

GAIN = (0.7, 1.3)
OFFSET = (-20.0, 20.0)
CHANNEL_GAIN = (0.95, 1.05)


def step_generator(seed: int, epoch: int, step: int) -> torch.Generator:
    """The generator of one training step's draws, a pure function of (seed, epoch, step)."""
    g = torch.Generator()
    g.manual_seed((seed * 1_000_003 + epoch) * 1_000_033 + step)
    return g


def _uniform(n: int, lo: float, hi: float, g: torch.Generator, *shape: int) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand((n, *shape), generator=g)


def augment_batch(rgb: torch.Tensor, depth: torch.Tensor, y: torch.Tensor, names: list[str],
                  g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Augmented copies of a raw batch; the inputs are not modified.

    rgb (B, H, W, 3) uint8 or float 0..255, depth (B, H, W) millimetres, y (B,) rad/s. With
    ``photometric`` the colour comes back as float32 (still 0..255, which the normalizer takes).
    """
    if not names:
        return rgb, depth, y
    n = y.shape[0]
    if "mirror" in names:
        flip = torch.rand(n, generator=g) < 0.5
        if bool(flip.any()):
            rgb, depth, y = rgb.clone(), depth.clone(), y.clone()
            rgb[flip] = rgb[flip].flip(2)
            depth[flip] = depth[flip].flip(2)
            y[flip] = -y[flip]
    if "photometric" in names:
        gain = _uniform(n, *GAIN, g, 1, 1, 1) * _uniform(n, *CHANNEL_GAIN, g, 1, 1, 3)
        offset = _uniform(n, *OFFSET, g, 1, 1, 1)
        rgb = (rgb.float() * gain + offset).clamp_(0.0, 255.0)
    return rgb, depth, y
