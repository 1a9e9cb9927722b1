"""Center-crop and resize RGB-D images to the agent's square size, keeping intrinsics exact.

Every real camera delivers some other size than the 240x240 the models are trained on
(a D415 gives 640x480 or 848x480, a ROS camera whatever it is set to). Cropping the
centre to the target aspect ratio and then scaling keeps the pinhole model valid, but
the principal point and focal lengths must follow; :func:`crop_resize_intrinsics` does
that arithmetic as a pure function so it can be tested on its own.

Pixel convention: integer pixel ``u`` covers ``[u - 0.5, u + 0.5]`` and its centre is at
``u`` (OpenCV's). Cropping at column ``x0`` shifts ``cx`` by ``-x0``; scaling by ``s``
maps a continuous coordinate ``u`` to ``(u + 0.5) * s - 0.5``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from robot_agent.protocol import Intrinsics

OUT_SIZE = 240


@dataclass(frozen=True)
class CropBox:
    """The source rectangle kept by a centre crop: columns x0..x0+w, rows y0..y0+h."""

    x0: int
    y0: int
    w: int
    h: int


def center_crop_box(src_w: int, src_h: int, out_w: int = OUT_SIZE, out_h: int = OUT_SIZE) -> CropBox:
    """The largest centred rectangle of the output's aspect ratio inside the source."""
    if min(src_w, src_h, out_w, out_h) <= 0:
        raise ValueError("sizes must be positive")
    # Compare src_w/src_h with out_w/out_h without floating point.
    if src_w * out_h > src_h * out_w:
        h = src_h
        w = (src_h * out_w) // out_h
    else:
        w = src_w
        h = (src_w * out_h) // out_w
    return CropBox((src_w - w) // 2, (src_h - h) // 2, w, h)


def crop_resize_intrinsics(
    intr: Intrinsics, out_w: int = OUT_SIZE, out_h: int = OUT_SIZE
) -> tuple[Intrinsics, CropBox]:
    """Intrinsics after a centre crop of ``intr``'s image to the output aspect, then a resize.

    Returns the new intrinsics and the crop box to apply to the pixels.
    """
    box = center_crop_box(intr.width, intr.height, out_w, out_h)
    sx = out_w / box.w
    sy = out_h / box.h
    return (
        replace(
            intr,
            width=out_w,
            height=out_h,
            fx=intr.fx * sx,
            fy=intr.fy * sy,
            cx=(intr.cx - box.x0 + 0.5) * sx - 0.5,
            cy=(intr.cy - box.y0 + 0.5) * sy - 0.5,
        ),
        box,
    )


def crop_resize_color(color: np.ndarray, box: CropBox, out_w: int = OUT_SIZE, out_h: int = OUT_SIZE) -> np.ndarray:
    """Crop and resize an HxWx3 uint8 image; area averaging avoids aliasing when shrinking."""
    import cv2

    roi = color[box.y0 : box.y0 + box.h, box.x0 : box.x0 + box.w]
    if roi.shape[1] == out_w and roi.shape[0] == out_h:
        return np.ascontiguousarray(roi)
    interp = cv2.INTER_AREA if box.w >= out_w else cv2.INTER_LINEAR
    return cv2.resize(roi, (out_w, out_h), interpolation=interp)


def crop_resize_depth(depth: np.ndarray, box: CropBox, out_w: int = OUT_SIZE, out_h: int = OUT_SIZE) -> np.ndarray:
    """Crop and resize an HxW depth image with nearest-neighbour sampling.

    Averaging depth would invent distances between a near edge and the far background,
    and would mix the invalid value 0 into valid neighbours; nearest sampling does neither.
    """
    import cv2

    roi = depth[box.y0 : box.y0 + box.h, box.x0 : box.x0 + box.w]
    if roi.shape[1] == out_w and roi.shape[0] == out_h:
        return np.ascontiguousarray(roi)
    return cv2.resize(roi, (out_w, out_h), interpolation=cv2.INTER_NEAREST)


def depth_to_mm(depth: np.ndarray, metres_per_unit: float) -> np.ndarray:
    """Convert raw depth units (or float metres, with ``metres_per_unit=1``) to uint16 mm.

    NaN, infinities, negatives and values past 65.535 m become 0 (invalid).
    """
    if depth.dtype == np.uint16 and abs(metres_per_unit - 0.001) < 1e-9:
        return depth
    mm = depth.astype(np.float64) * (metres_per_unit * 1000.0)
    bad = ~np.isfinite(mm) | (mm < 0) | (mm > 65535)
    mm[bad] = 0
    return np.rint(mm).astype(np.uint16)
