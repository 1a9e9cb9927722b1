"""Autopilot: an exported model drives the MuJoCo sim through the real agent; the operator takes over."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import pytest

from robot_agent.autopilot import AutopilotSource, autopilot_from_path, load_model
from robot_agent.hardware.base import CameraFrame
from robot_agent.protocol import Command, Frameset, Intrinsics, Keys, Mode, State
from robot_agent.zenoh_config import connector, listener


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from server.synthetic.run import make_run

    d = tmp_path_factory.mktemp("runs") / "left"
    make_run(d, "netgated", "tiny", omega=0.2)  # always steers left at 0.2 rad/s
    return d / "export"


def frame(seed: int = 0) -> CameraFrame:
    rng = np.random.default_rng(seed)
    return CameraFrame(rng.integers(0, 256, (240, 240, 3), dtype=np.uint8),
                       rng.integers(0, 5000, (240, 240)).astype(np.uint16), time.time_ns(),
                       Intrinsics(240, 240, 200.0, 200.0, 119.5, 119.5))


def test_onnx_and_torchscript_agree(tmp_path: Path) -> None:
    from server.synthetic.run import make_run

    make_run(tmp_path / "rand", "netconemb", "tiny", seed=4)  # random weights: a real function of the image
    onnx, ts = load_model(tmp_path / "rand" / "export", "onnx"), load_model(tmp_path / "rand" / "export", "torchscript")
    assert (onnx.backend, ts.backend) == ("onnx", "torchscript")
    outs = []
    for s in range(3):
        f = frame(s)
        a, ga = onnx.predict(f.color, f.depth_mm)
        b, gb = ts.predict(f.color, f.depth_mm)
        assert abs(a - b) < 1e-4 and ga is None and gb is None
        outs.append(a)
    assert np.ptp(outs) > 0  # the output depends on the frame


def test_openvino_bf16_runs_model_onnx_close_to_fp32(tmp_path: Path) -> None:
    """The openvino-bf16 variant as the agent loads it (a pushed card naming OpenVINO): close to ONNX Runtime fp32."""
    from server.synthetic.run import make_run

    make_run(tmp_path / "rand", "netgated", "tiny", seed=4)
    export = tmp_path / "rand" / "export"
    fp32 = load_model(export, "onnx")
    pushed_card = {"precision": "openvino-bf16", "variant": {"runtime": "openvino", "precision_hint": "bf16"}}
    ov = load_model(export / "model.onnx", card=pushed_card)
    assert (ov.backend, ov.path.name) == ("openvino", "model.onnx") and ov.precision in ("bf16", "f32")
    assert load_model(export, "openvino", threads=1).backend == "openvino"
    for s in range(3):
        f = frame(s)
        a, ga = fp32.predict(f.color, f.depth_mm)
        b, gb = ov.predict(f.color, f.depth_mm)
        # bf16 keeps 8 bits of mantissa: a few parts in a thousand of the output, accumulated in fp32
        assert abs(a - b) <= 0.02 * abs(a) + 1e-3, (a, b)
        assert ga is not None and gb is not None and np.allclose(ga, gb, rtol=0.02, atol=1e-3)


def test_without_openvino_the_variant_runs_on_onnx_runtime(export_dir: Path, monkeypatch: pytest.MonkeyPatch,
                                                          caplog: pytest.LogCaptureFixture) -> None:
    import robot_agent.runtimes

    monkeypatch.setattr(robot_agent.runtimes, "has_openvino", lambda: False)
    card = {"variant": {"runtime": "openvino", "precision_hint": "bf16"}}
    with caplog.at_level("WARNING", logger="steerlab.autopilot"):
        p = load_model(export_dir / "model.onnx", card=card)
    assert p.backend == "onnx" and "OpenVINO is not installed" in caplog.text and "ONNX Runtime in fp32" in caplog.text
    f = frame()
    assert p.predict(f.color, f.depth_mm)[0] == pytest.approx(0.2, abs=1e-4)


class Gated:
    """A model that computes only when the test lets it: ``started`` counts predictions begun,
    each ``go`` permit lets one finish. It stands for a model slower than the loop."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.path = inner, inner.path
        self.started, self.go = threading.Semaphore(0), threading.Semaphore(0)

    def __getattr__(self, name: str) -> Any:  # backend, threads, sha256...: the real model's
        return getattr(self.inner, name)

    def predict(self, rgb: np.ndarray, depth: np.ndarray) -> tuple[float, Any]:
        self.started.release()
        self.go.acquire()
        return self.inner.predict(rgb, depth)


def test_a_slow_model_lowers_the_autopilot_rate_not_the_loop(export_dir: Path) -> None:
    """The agent loop never waits for inference: frames offered while the model computes are
    skipped (the newest is kept). Rates and latencies are measured by bench/bench_autopilot.py."""
    model = Gated(load_model(export_dir))
    src = AutopilotSource(model, warmup=False)
    try:
        f = frame()
        assert src.propose(f, time.time_ns()) is None  # nothing predicted yet; the model takes this frame
        assert model.started.acquire(timeout=10)  # ... and is busy with it
        for _ in range(10):  # ten loop ticks while the model computes: none waits for it
            assert src.propose(f, time.time_ns()) is None
        st = src.status()
        assert st["predictions"] == 0 and st["skipped_frames"] == 9  # the newest of the ten waits
        model.go.release()  # the first prediction ends; the model starts on the newest frame
        assert model.started.acquire(timeout=10)
        out = src.propose(f, time.time_ns())
        assert out is not None and out[2] == Mode.AUTOPILOT and abs(out[1] - 0.2) < 1e-5
        st = src.status()
        assert st["predictions"] == 1 and st["raw"] == pytest.approx(0.2) and len(st["gates"]) == 2
        assert len(st["sha256"]) == 64
    finally:
        for _ in range(3):
            model.go.release()
        src.close()


class Operator:
    """The server's side of the link: a 20 Hz command heartbeat, and the agent's states and frames."""

    def __init__(self, endpoint: str, robot_id: str) -> None:
        self.session = listener(endpoint).open()
        k = Keys(robot_id)
        self.pub = self.session.declare_publisher(k.cmd)
        self.cond = threading.Condition()
        self.states: list[State] = []
        self.frames: list[Frameset] = []
        self.subs = [self.session.declare_subscriber(k.state, self._on_state),
                     self.session.declare_subscriber(k.frames, self._on_frame)]
        self.command: tuple[float, float, Mode] | None = None
        self._seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self._thread.start()

    def _on_state(self, sample: Any) -> None:
        with self.cond:
            self.states.append(State.decode(sample.payload.to_bytes()))
            self.cond.notify_all()

    def _on_frame(self, sample: Any) -> None:
        with self.cond:
            self.frames.append(Frameset.decode(sample.payload.to_bytes()))

    def _beat(self) -> None:
        while not self._stop.wait(0.05):
            if self.command is not None:
                self._seq += 1
                lin, ang, mode = self.command
                self.pub.put(Command(self._seq, time.time_ns(), lin, ang, mode, "test-operator").encode())

    def wait_state(self, pred: Callable[[State], bool], timeout: float = 10.0) -> State:
        with self.cond:
            ok = self.cond.wait_for(lambda: self.states and pred(self.states[-1]), timeout)
            assert ok, f"no matching state in {timeout} s; last: {self.states[-1] if self.states else None}"
            return self.states[-1]

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        for s in self.subs:
            s.undeclare()
        self.pub.undeclare()
        self.session.close()


@pytest.fixture
def sim_agent(zenoh_endpoint: str, export_dir: Path) -> Iterator[tuple[Any, Operator]]:
    from robot_agent.agent import Agent, AgentConfig
    from robot_agent.sim import build_sim

    op = Operator(zenoh_endpoint, "ap1")
    cam, drive, world = build_sim("empty_room", seed=0, noise=False)
    agent = Agent(AgentConfig(robot_id="ap1", rate_hz=30, cmd_timeout=0.3, realtime=True), camera=cam, drive=drive,
                  zenoh=connector(zenoh_endpoint), world=world, autopilot=autopilot_from_path(export_dir))
    agent.start()
    try:
        yield agent, op
    finally:
        agent.stop()
        op.close()


def test_model_drives_the_sim_and_the_operator_takes_over(sim_agent: tuple[Any, Operator]) -> None:
    agent, op = sim_agent
    op.command = (0.1, 0.0, Mode.AUTOPILOT)  # the server's autopilot heartbeat: steering comes from the model
    st = op.wait_state(lambda s: s.mode == "autopilot" and s.stop_reason is None and s.applied["angular"] == 0.2)
    ap = st.extra["autopilot"]
    assert ap["raw"] == pytest.approx(0.2) and ap["backend"] == "onnx" and len(ap["gates"]) == 2
    assert ap["inference_ms"] > 0 and len(ap["sha256"]) == 64
    yaw0 = st.pose[2]
    st = op.wait_state(lambda s: s.pose[2] - yaw0 > 0.12)  # it really turns left, as the model says
    assert st.applied["linear"] == pytest.approx(0.1)

    op.command = (0.1, -0.1, Mode.TELEOP)  # take-over: the operator's command wins at once
    st = op.wait_state(lambda s: s.mode == "teleop" and s.applied["angular"] == -0.1, timeout=3)
    with op.cond:
        assert op.cond.wait_for(lambda: any(f.applied.mode == Mode.TELEOP for f in op.frames), 3)
        labels = [(f.applied.mode, f.applied.angular) for f in op.frames]
    # Frames during take-over carry the operator's command as their label (DAgger data).
    assert (Mode.AUTOPILOT, 0.2) in labels and labels[-1] == (Mode.TELEOP, -0.1)

    agent.set_autopilot(None)  # no model: autopilot mode stops the robot and says why
    op.command = (0.1, 0.0, Mode.AUTOPILOT)
    op.wait_state(lambda s: s.stop_reason == "no_model" and s.applied["linear"] == 0.0)
    op.command = None  # the server goes quiet: the watchdog stops it
    op.wait_state(lambda s: s.stop_reason == "cmd_timeout")


def test_a_stuck_model_offers_nothing_rather_than_an_old_angle(export_dir: Path) -> None:
    inner = load_model(export_dir)
    release, first_done = threading.Event(), threading.Event()

    class Stuck:
        backend, path = "stuck", inner.path

        def __init__(self) -> None:
            self.calls = 0

        def predict(self, rgb: np.ndarray, depth: np.ndarray) -> tuple[float, Any]:
            self.calls += 1
            if self.calls > 1:
                release.wait(10)  # hangs until the test ends
            out = inner.predict(rgb, depth)
            first_done.set()
            return out

    src = AutopilotSource(Stuck(), warmup=False, max_age_s=0.1)
    try:
        src.propose(frame(), time.time_ns())
        assert first_done.wait(5)
        assert src.propose(frame(), time.time_ns()) is not None  # fresh: served
        release.wait(0.15)  # let the prediction age past max_age_s while the model hangs
        assert src.propose(frame(), time.time_ns()) is None and src.status()["stale"] == 1
    finally:
        release.set()
        src.close()
