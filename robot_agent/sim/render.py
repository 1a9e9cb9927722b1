"""Offscreen RGB-D rendering of the robot's camera: one render pass gives color and depth.

``mujoco.Renderer`` renders the scene twice for color plus depth (a second pass with
segmentation flags for depth), which halves the frame rate on a software renderer. Here
one ``mjr_render`` is read back as both color and depth buffers, and the depth buffer is
converted to metres with the same reversed-Z formula ``mujoco.Renderer`` uses. The result
is z-depth: distance along the optical axis, not along the pixel's ray, which is what a
RealSense reports. ``tests/test_sim.py`` checks the depth against
``mujoco.Renderer(...).enable_depth_rendering()`` pixel for pixel.
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType
from typing import Any

import numpy as np


def load_mujoco() -> ModuleType:
    """Import mujoco with headless EGL rendering unless the user chose a GL backend.

    MuJoCo picks its GL backend when it is first imported, so this must run before any
    other ``import mujoco`` in the process; every sim module imports mujoco through here.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    # Mesa's software rasterizer (llvmpipe) splits each frame across one thread per core by
    # default; on a busy 2-core machine those threads wait for the scheduler and a 2 ms render
    # now and then takes 50-100 ms. Rendering 240x240 on the calling thread keeps the p99
    # near the median. GPU drivers ignore the variable.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    return importlib.import_module("mujoco")


def _gl_context_class(mj: ModuleType) -> Any:
    """The GL context class to render with.

    Normally MuJoCo's own choice. If mujoco was imported elsewhere before
    :func:`load_mujoco` ran and picked GLFW on a machine without a display, fall back
    to EGL, then OSMesa, rather than fail.
    """
    cls = mj.GLContext
    if cls is not None and not (cls.__module__.startswith("mujoco.glfw") and not os.environ.get("DISPLAY")):
        return cls
    try:
        from mujoco.egl import GLContext as egl_context

        return egl_context
    except ImportError:
        from mujoco.osmesa import GLContext as osmesa_context

        return osmesa_context


class RGBDRenderer:
    """Renders one named camera of a model into uint8 RGB and float32 z-depth (m)."""

    def __init__(self, model: Any, camera: str, width: int, height: int) -> None:
        mj = load_mujoco()
        self._mj, self.model, self.width, self.height = mj, model, width, height
        self._ctx = _gl_context_class(mj)(width, height)
        self._ctx.make_current()
        self._con = mj.MjrContext(model, mj.mjtFontScale.mjFONTSCALE_100.value)
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        self._con.readDepthMap = mj.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mj.MjvScene(model, maxgeom=max(100, 4 * model.ngeom))
        self._opt = mj.MjvOption()
        self._cam = mj.MjvCamera()
        self._cam.type = mj.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, camera)
        if self._cam.fixedcamid < 0:
            raise ValueError(f"no camera named {camera!r} in the model")
        self._rect = mj.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), np.uint8)
        self._depth = np.empty((height, width), np.float32)
        near = model.vis.map.znear * model.stat.extent
        far = model.vis.map.zfar * model.stat.extent
        # Reversed-Z perspective: z = d / (buffer + c); buffer 1 is the near plane, 0 the far.
        c = -(np.float32(far) + np.float32(near)) / (np.float32(far) - np.float32(near))
        d = -(np.float32(2) * np.float32(far) * np.float32(near)) / (np.float32(far) - np.float32(near))
        self._c = np.float32(-0.5) * c - np.float32(0.5)
        self._d = np.float32(-0.5) * d
        self.far_m = float(far)

    def render(self, data: Any) -> tuple[np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8 and z-depth (H, W) float32 metres; ``far_m`` where empty."""
        mj = self._mj
        self._ctx.make_current()
        mj.mjv_updateScene(self.model, data, self._opt, None, self._cam, mj.mjtCatBit.mjCAT_ALL.value, self._scene)
        mj.mjr_render(self._rect, self._scene, self._con)
        mj.mjr_readPixels(self._rgb, self._depth, self._rect, self._con)
        # OpenGL's origin is bottom-left: flip rows.
        rgb = self._rgb[::-1].copy()
        z = self._d / (self._depth[::-1] + self._c)
        return rgb, z

    def close(self) -> None:
        """Free the GL resources; safe to call twice."""
        if self._con is not None:
            self._ctx.make_current()
            self._con.free()
            self._con = None
            self._ctx.free()
