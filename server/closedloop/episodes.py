"""One closed-loop episode: the real agent drives a seeded sim world, faster than real time.

The agent (``robot_agent.agent.Agent``) runs in-process on the MuJoCo sim with ``realtime=False``
(the loop steps the sim as fast as it can; all timing is sim time). The driver under test is
either a model (:class:`SyncAutopilot`, run inline each tick so that results do not depend on
how fast this machine is) or the privileged-geometry expert, for reference. A scripted
:class:`SafetyOperator` is the agent's local command source: it sends autopilot-mode commands
(the heartbeat a server would send) or, for the expert, the expert's teleop commands, and it
takes over when the robot collides or gets stuck (an *intervention*, see docs/deploy.md): it
turns in place towards open space until the way ahead is clear (at most ``MAX_TURN_S``), then
drives on with the expert's steering for ``takeover_s`` and hands back. Every tick is logged to a trace for the metrics and the plot.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from robot_agent.hardware.base import CameraFrame
from robot_agent.protocol import Mode
from robot_agent.safety import LINEAR_SPEED, quantize_angular
from server.closedloop import contacts

log = logging.getLogger(__name__)

RATE_HZ = 30.0
TAKEOVER_S = 3.0
MAX_TURN_S = 10.0
TURN_RATE = 0.3
CLEAR_AHEAD_M = 0.8
CLEARANCE_M = 0.17
"""Disc radius for the free-space checks: just under the chassis radius (0.177 m), so a robot
touching an obstacle still sees the free directions away from it."""


EventSink = Callable[[dict[str, Any], int], None]
"""Gets each take-over and hand-back as an event, with the agent's clock (sim time as wall ns)."""


class Mixing:
    """DAgger's β-mixing of expert and policy, drawn per segment of ``segment_s`` sim seconds.

    At the start of each segment the expert takes the wheel with probability ``beta`` (a
    seeded draw), else the policy drives it. Segments rather than single ticks let the policy
    reach the states its own mistakes lead to, which is what DAgger needs labelled.
    """

    def __init__(self, beta: float, seed: int, segment_s: float = 1.0) -> None:
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {beta}")
        self.beta, self.segment_s = beta, segment_s
        self._rng = np.random.default_rng([seed, 7919])
        self._segment = -1
        self._expert = False

    def expert_drives(self, t: float) -> bool:
        seg = int(t // self.segment_s)
        while self._segment < seg:  # one draw per segment, also for segments a take-over skipped
            self._segment += 1
            self._expert = bool(self._rng.random() < self.beta)
        return self._expert


@dataclass
class Tick:
    """One loop tick as the safety operator saw it (sim time, pose, what drove)."""

    t: float
    x: float
    y: float
    yaw: float
    angular: float  # the angular velocity commanded for this tick (after quantization)
    driver: str  # "model" (or "expert" in reference runs) | "mix" (expert by β-mixing) | "safety" (intervention)
    collisions: int
    in_collision: bool
    stuck: bool


@dataclass
class EpisodeResult:
    """An episode's identity, its per-tick trace and its intervention starts."""

    driver: str
    preset: str
    seed: int
    seconds: float
    ticks: list[Tick] = field(default_factory=list)
    interventions: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0
    model_ms: float | None = None
    session_id: str | None = None  # the recorded session, when the episode was recorded
    contacts: list[dict[str, Any]] = field(default_factory=list)  # each collision onset: server.closedloop.contacts


class SyncAutopilot:
    """A Predictor as the agent's autopilot, run inline: deterministic in sim time.

    ``delay_ticks`` holds each output back that many ticks, to stand for the latency the
    threaded autopilot has on a robot (1 tick = 33 ms at 30 Hz).
    """

    name = "autopilot"

    def __init__(self, predictor: Any, info: Any = None, delay_ticks: int = 1) -> None:
        self.predictor, self.info = predictor, info
        self._out: deque[float] = deque()
        self.delay_ticks = delay_ticks
        self.last: float | None = None
        self.last_gates: Any = None
        self.ms: list[float] = []

    def propose(self, frame: CameraFrame, now_ns: int) -> tuple[float, float, Mode] | None:
        t0 = time.perf_counter()
        omega, self.last_gates = self.predictor.predict(frame.color, frame.depth_mm)
        self.ms.append((time.perf_counter() - t0) * 1e3)
        self._out.append(float(omega))
        if len(self._out) <= self.delay_ticks:
            return None
        self.last = self._out.popleft()
        return LINEAR_SPEED, self.last, Mode.AUTOPILOT

    def status(self) -> dict[str, Any]:
        return {"raw": self.last, "gates": None if self.last_gates is None else list(self.last_gates),
                **(self.info.summary() if self.info is not None else {})}


class SafetyOperator:
    """The agent's local command source in an evaluation: driver commands, interventions, the clock."""

    name = "safety-operator"

    def __init__(self, world: Any, drive: Any, expert: Any, result: EpisodeResult, *, model: SyncAutopilot | None,
                 seconds: float, takeover_s: float = TAKEOVER_S, mixing: Mixing | None = None,
                 on_event: EventSink | None = None, on_end: Callable[[int], None] | None = None) -> None:
        self.world, self.drive, self.expert, self.model = world, drive, expert, model
        self.result, self.seconds, self.takeover_s = result, seconds, takeover_s
        self.mixing, self.on_event, self.on_end = mixing, on_event, on_end
        self.done = threading.Event()
        self._t0: int | None = None
        self._phase: str | None = None  # None (driver in control) | "turn" | "drive"
        self._phase_until = -math.inf
        self._last_collisions = 0
        self._turn = 0.0

    def propose(self, frame: CameraFrame, now_ns: int) -> tuple[float, float, Mode]:
        if self._t0 is None:
            self._t0 = now_ns
        t = (now_ns - self._t0) / 1e9
        status = self.drive.status()
        x, y, yaw = status.pose
        stuck = bool(self.world.stuck)
        new_hit = status.collisions > self._last_collisions
        self._last_collisions = status.collisions
        collision = getattr(self.world, "last_collision", None)
        if new_hit and collision is not None:
            drove = self.result.ticks[-1].driver if self.result.ticks else ("expert" if self.model is None else "model")
            self.result.contacts.append(contacts.describe(collision, drove, t, self.result.ticks,
                                                          layout=getattr(self.world, "layout", None)))
        # The expert plans once per sim time: the frame's expert label (the agent's labeler) and
        # this decision read the same plan, so labelling does not change how the expert drives.
        expert_w = float(self.expert.decide(float(getattr(self.world, "sim_time", t))))
        if t >= self.seconds:
            if not self.done.is_set():
                if self.on_end is not None:
                    self.on_end(now_ns)  # the episode's last tick: its frame is the recording's last
                self.done.set()
            return 0.0, 0.0, Mode.STOP
        if self._phase is None and (new_hit or stuck):
            self._phase, self._phase_until = "turn", t + MAX_TURN_S
            self._turn = self._open_side(x, y, yaw)
            cause = "collision" if new_hit else "stuck"
            self.result.interventions.append({"t": round(t, 3), "x": x, "y": y, "cause": cause})
            self._event({"type": "takeover", "cause": cause, "t_s": round(t, 3)}, now_ns)
        if self._phase == "turn":
            ahead = self.world.layout.ray_free_length(x, y, yaw, CLEARANCE_M, CLEAR_AHEAD_M + 0.1)
            if ahead >= CLEAR_AHEAD_M or t >= self._phase_until:
                self._phase, self._phase_until = "drive", t + self.takeover_s
        if self._phase == "drive" and t >= self._phase_until:
            self._phase = None  # hand back
            self._event({"type": "handback", "t_s": round(t, 3)}, now_ns)
        if self._phase is not None:
            linear, angular = (0.0, self._turn) if self._phase == "turn" else (LINEAR_SPEED, expert_w)
            self._log(t, x, y, yaw, angular, "safety", status, stuck)
            return linear, angular, Mode.TELEOP
        if self.model is None:
            self._log(t, x, y, yaw, expert_w, "expert", status, stuck)
            return LINEAR_SPEED, expert_w, Mode.TELEOP
        if self.mixing is not None and self.mixing.expert_drives(t):
            self._log(t, x, y, yaw, expert_w, "mix", status, stuck)
            return LINEAR_SPEED, expert_w, Mode.TELEOP
        # The model's newest output is what the agent applies in autopilot mode this tick.
        w = 0.0 if self.model.last is None else quantize_angular(self.model.last)
        self._log(t, x, y, yaw, w, "model", status, stuck)
        return LINEAR_SPEED, 0.0, Mode.AUTOPILOT

    def _event(self, event: dict[str, Any], now_ns: int) -> None:
        if self.on_event is not None:
            self.on_event(event, now_ns)

    def _open_side(self, x: float, y: float, yaw: float) -> float:
        """Turn towards the side with more free space (left is positive angular)."""
        lay = self.world.layout
        left = max(lay.ray_free_length(x, y, yaw + a, CLEARANCE_M, 3.0) for a in (0.6, 1.2, 1.8))
        right = max(lay.ray_free_length(x, y, yaw - a, CLEARANCE_M, 3.0) for a in (0.6, 1.2, 1.8))
        return TURN_RATE if left >= right else -TURN_RATE

    def _log(self, t: float, x: float, y: float, yaw: float, angular: float, driver: str, status: Any, stuck: bool) -> None:
        self.result.ticks.append(Tick(round(t, 4), x, y, yaw, angular, driver, status.collisions, status.in_collision, stuck))


def run_episode(preset: str, seed: int, seconds: float, *, predictor: Any = None, info: Any = None, delay_ticks: int = 1,
                expert_delay_s: float = 0.25, expert_noise: float = 0.1, expert_view: str = "full", noise: bool = True,
                takeover_s: float = TAKEOVER_S, rate_hz: float = RATE_HZ, timeout_s: float | None = None,
                mixing: Mixing | None = None, recording: Any = None, robot_id: str | None = None) -> EpisodeResult:
    """Drive ``seconds`` of sim time in ``preset``/``seed`` with the model (or the expert if None).

    ``mixing`` lets the expert drive segments of a model's episode (DAgger roll-outs);
    ``recording`` (a :class:`server.closedloop.record.EpisodeRecording`) records it as a session.
    ``expert_view`` is what the expert (driver, take-over driver and labeler) perceives.
    """
    from robot_agent.agent import Agent, AgentConfig
    from robot_agent.sim import build_sim
    from robot_agent.sim.expert import ExpertDriver
    from robot_agent.sources import ExpertSource
    from robot_agent.zenoh_config import ZenohSettings

    cam, drive, world = build_sim(preset, seed, realtime=False, noise=noise, camera_hz=rate_hz)
    expert = ExpertDriver(world, reaction_delay_s=expert_delay_s, noise=expert_noise, seed=seed, view=expert_view)
    result = EpisodeResult("model" if predictor is not None else "expert", preset, seed, seconds)
    model = SyncAutopilot(predictor, info, delay_ticks) if predictor is not None else None
    operator = SafetyOperator(world, drive, expert, result, model=model, seconds=seconds, takeover_s=takeover_s,
                              mixing=mixing, on_event=recording.on_event if recording is not None else None,
                              on_end=recording.cut if recording is not None else None)
    # A lonely Zenoh peer (no endpoints, no scouting): the agent is complete, nothing leaves the process.
    zenoh: Any = ZenohSettings() if recording is None else recording.zenoh(ZenohSettings())
    rid = robot_id or f"eval-{preset}-{seed}".replace("_", "-")[:64]
    cfg = AgentConfig(robot_id=rid, rate_hz=rate_hz, realtime=False, speed=0.0, cmd_timeout=0.3, max_cmd_age=None)
    agent = Agent(cfg, camera=cam, drive=drive, zenoh=zenoh, world=world, source=operator, autopilot=model,
                  labeler=ExpertSource(expert))
    t0 = time.perf_counter()
    if recording is not None:
        result.session_id = recording.start()
    try:
        agent.start()
        budget = timeout_s if timeout_s is not None else max(60.0, seconds * 20)
        if not operator.done.wait(budget):
            raise TimeoutError(f"episode {preset}/{seed} did not finish {seconds} s of sim time in {budget:.0f} s")
    finally:
        try:
            if recording is not None:
                recording.end()
        finally:
            try:
                agent.stop()
            except Exception:  # noqa: BLE001 - a renderer that fails to close must not lose the episode
                log.exception("agent.stop failed after an episode")
    result.wall_s = time.perf_counter() - t0
    if model is not None and model.ms:
        result.model_ms = float(np.median(model.ms))
    return result
