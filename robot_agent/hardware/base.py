"""Small base classes for robot hardware, and a registry keyed by backend type.

The agent loop only ever talks to a :class:`Camera` and a :class:`Drive`. The MuJoCo
simulator, a RealSense, an Arduino on a serial port or a ROS 2 robot are all just
implementations registered under a type name, so the loop has no special cases.
"""

from __future__ import annotations

import abc
import threading
from dataclasses import dataclass, field
from typing import Any, Callable, TypeVar

import numpy as np

from robot_agent.protocol import Intrinsics


class CameraFrame:
    """One synchronized RGB-D capture.

    ``color`` is HxWx3 uint8 RGB, ``depth_mm`` is HxW uint16 millimetres with 0 meaning
    invalid, and ``capture_ns`` is the capture time on the wall clock (the camera's own
    clock already mapped to wall time by the backend).

    A camera with work left to do on a capture (the sim's sensor noise model) may hand out a
    frame whose images are still to be finished: :meth:`deferred` takes a function per image,
    and the first thread that reads ``color`` (or ``depth_mm``) runs it, once; others wait for
    its result. The agent's encoder threads are then where that work runs, not its loop.
    """

    __slots__ = ("capture_ns", "intrinsics", "_color", "_depth")

    def __init__(self, color: np.ndarray, depth_mm: np.ndarray, capture_ns: int, intrinsics: Intrinsics) -> None:
        self.capture_ns = capture_ns
        self.intrinsics = intrinsics
        self._color: _Once = _Once.done(color)
        self._depth: _Once = _Once.done(depth_mm)

    @classmethod
    def deferred(cls, color: Callable[[], np.ndarray], depth_mm: Callable[[], np.ndarray], capture_ns: int,
                 intrinsics: Intrinsics) -> "CameraFrame":
        """A frame whose images are made by ``color()`` and ``depth_mm()`` on first read."""
        frame = cls.__new__(cls)
        frame.capture_ns, frame.intrinsics = capture_ns, intrinsics
        frame._color, frame._depth = _Once(color), _Once(depth_mm)
        return frame

    @property
    def color(self) -> np.ndarray:
        return self._color.get()

    @property
    def depth_mm(self) -> np.ndarray:
        return self._depth.get()

    def __repr__(self) -> str:
        return f"CameraFrame(capture_ns={self.capture_ns}, intrinsics={self.intrinsics})"


class _Once:
    """A value made by a function on first use, by exactly one thread, then kept."""

    __slots__ = ("_fn", "_value", "_lock")

    def __init__(self, fn: Callable[[], np.ndarray] | None) -> None:
        self._fn = fn
        self._value: np.ndarray | None = None
        self._lock = threading.Lock()

    @classmethod
    def done(cls, value: np.ndarray) -> "_Once":
        once = cls(None)
        once._value = value
        return once

    def get(self) -> np.ndarray:
        value = self._value
        if value is not None:
            return value
        with self._lock:
            value = self._value
            if value is None:
                assert self._fn is not None, "a deferred image without a function"
                value = self._value = self._fn()
                self._fn = None
            return value


@dataclass
class DriveStatus:
    """What a drive knows about the robot's body.

    ``pose`` is (x, y, yaw) in metres and radians where the backend knows it (the sim does,
    a stepper drive only by odometry), else None. ``collisions`` counts collision onsets
    since start; ``in_collision`` is true while touching something.
    """

    pose: tuple[float, float, float] | None = None
    collisions: int = 0
    in_collision: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


class Camera(abc.ABC):
    """An RGB-D camera that yields 240x240 color + aligned depth."""

    @property
    @abc.abstractmethod
    def intrinsics(self) -> Intrinsics:
        """Pinhole intrinsics of the frames this camera returns."""

    def start(self) -> None:
        """Open the device. Called once before the first capture."""

    @abc.abstractmethod
    def capture(self) -> CameraFrame:
        """Return the newest synchronized frame, blocking at most about one frame period."""

    def capture_deferred(self) -> CameraFrame:
        """As :meth:`capture`, but the frame's images may be finished later, on whichever thread
        first reads them (:meth:`CameraFrame.deferred`). Same images as :meth:`capture` would
        give; a camera with no work to defer (the default) just captures."""
        return self.capture()

    def close(self) -> None:
        """Release the device. Must be safe to call twice."""


class Drive(abc.ABC):
    """A differential drive taking (linear m/s, angular rad/s) commands.

    The agent has already quantized and clamped what it passes here; a drive applies it.
    """

    def start(self) -> None:
        """Open the device. Called once before the first command."""

    @abc.abstractmethod
    def apply(self, linear: float, angular: float) -> None:
        """Set the wheel velocities for (linear, angular)."""

    def stop(self) -> None:
        """Bring the robot to a halt. The default applies zero velocity."""
        self.apply(0.0, 0.0)

    def advance(self, dt: float) -> None:
        """Let the world move on by ``dt`` seconds. Real hardware does nothing; a sim steps."""

    def status(self) -> DriveStatus:
        """Pose and collision information, where the backend has any."""
        return DriveStatus()

    def close(self) -> None:
        """Stop and release the device. Must be safe to call twice."""


C = TypeVar("C", bound=type)

CAMERAS: dict[str, Callable[..., Camera]] = {}
DRIVES: dict[str, Callable[..., Drive]] = {}


def register_camera(name: str) -> Callable[[C], C]:
    """Class decorator: make a Camera implementation available under ``name``."""

    def deco(cls: C) -> C:
        CAMERAS[name] = cls
        return cls

    return deco


def register_drive(name: str) -> Callable[[C], C]:
    """Class decorator: make a Drive implementation available under ``name``."""

    def deco(cls: C) -> C:
        DRIVES[name] = cls
        return cls

    return deco


class UnknownBackend(KeyError):
    """Raised when a camera or drive type is not registered."""


def make_camera(kind: str, **options: Any) -> Camera:
    """Build a registered camera by type name."""
    _load_builtin_backends()
    try:
        factory = CAMERAS[kind]
    except KeyError:
        raise UnknownBackend(f"unknown camera type {kind!r}; known: {sorted(CAMERAS)}") from None
    return factory(**options)


def make_drive(kind: str, **options: Any) -> Drive:
    """Build a registered drive by type name."""
    _load_builtin_backends()
    try:
        factory = DRIVES[kind]
    except KeyError:
        raise UnknownBackend(f"unknown drive type {kind!r}; known: {sorted(DRIVES)}") from None
    return factory(**options)


BUILTIN_BACKEND_MODULES: tuple[str, ...] = (
    "robot_agent.sim.backend",
    "robot_agent.backends.realsense",
    "robot_agent.backends.serial_drive",
    "robot_agent.backends.ros2",
)


def _load_builtin_backends() -> None:
    """Import the modules of built-in backends so that they register themselves.

    Done lazily so that importing the agent never imports MuJoCo, pyrealsense2 or pyserial;
    a backend whose optional dependency is missing is skipped here and reported by
    ``make_*`` as unknown.
    """
    import importlib

    for mod in BUILTIN_BACKEND_MODULES:
        try:
            importlib.import_module(mod)
        except ImportError:
            continue
