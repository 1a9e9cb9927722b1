"""Errors that hardware backends raise to the agent loop.

The loop treats both as "no frame / no motion this tick": it keeps running, reports the
reason in ``state`` and lets the backend recover (a RealSense reconnects by itself).
"""

from __future__ import annotations


class CameraTimeout(TimeoutError):
    """No new frame arrived in time. The backend never repeats a stale frame instead."""


class DeviceUnavailable(RuntimeError):
    """The device is unplugged or failed; the backend is trying to reopen it."""
