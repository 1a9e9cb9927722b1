"""The serial drive against a pseudo-terminal peer that plays the Arduino firmware's protocol."""

from __future__ import annotations

import math
import os
import pty
import select
import threading
import time
import tty
from pathlib import Path

import pytest

from robot_agent.backends.serial_drive import SerialDrive
from robot_agent.backends.serial_protocol import LineError, Odometry, parse_reply, steps_per_metre, wheel_speeds



class FakeArduino(threading.Thread):
    """Speaks the documented line protocol on a pty master, like firmware/arduino/steerlab_drive.

    Step counters advance by ``steps_s * 0.05`` per V (a fixed 50 ms per tick) so that
    odometry is deterministic. The watchdog runs on this side, as on the real board.
    """

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.lines: list[str] = []
        self.got = threading.Condition()
        self.drop_acks = False
        self.steps_per_m = 0
        self.max_steps_s = 0
        self.watchdog_ms = 300
        self.speed = [0, 0]
        self.pos = [0, 0]
        self.last_feed = time.monotonic()
        self.tripped = False
        self.running = True
        self.start()

    def send(self, text: str) -> None:
        os.write(self.master, text.encode() + b"\n")

    def wait_line(self, pred, timeout: float = 2.0) -> str:
        with self.got:
            ok = self.got.wait_for(lambda: any(pred(ln) for ln in self.lines), timeout)
            assert ok, f"no matching line; got {self.lines[-5:]}"
            return next(ln for ln in self.lines if pred(ln))

    def run(self) -> None:
        buf = b""
        while self.running:
            try:
                ready, _, _ = select.select([self.master], [], [], 0.01)
                chunk = os.read(self.master, 256) if ready else b""
            except OSError:
                return
            buf += chunk
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                self.handle(raw.decode().strip())
            if self.speed == [0, 0]:
                self.last_feed = time.monotonic()  # at rest: nothing to stop
            elif self.steps_per_m and not self.tripped and time.monotonic() - self.last_feed > self.watchdog_ms / 1000:
                self.speed = [0, 0]
                self.tripped = True
                self.send("W TIMEOUT")

    def handle(self, line: str) -> None:
        with self.got:
            self.lines.append(line)
            self.got.notify_all()
        f = line.split()
        seq = f[-1]
        if f[0] == "P":
            reply = f"A {seq} steerlab 1"
        elif f[0] == "C":
            self.steps_per_m, self.max_steps_s, _, self.watchdog_ms = map(int, f[1:5])
            self.last_feed, self.tripped = time.monotonic(), False
            reply = f"A {seq}"
        elif f[0] == "V":
            if not self.steps_per_m:
                self.send(f"E {seq} UNCONFIGURED")
                return
            if max(abs(int(v)) for v in f[1:3]) * self.steps_per_m / 1000 > self.max_steps_s:
                self.send(f"E {seq} RANGE")
                return
            self.last_feed, self.tripped = time.monotonic(), False
            self.speed = [round(int(v) * self.steps_per_m / 1000) for v in f[1:3]]
            self.pos = [p + round(s * 0.05) for p, s in zip(self.pos, self.speed)]
            reply = f"A {seq} {self.speed[0]} {self.speed[1]} {self.pos[0]} {self.pos[1]}"
        elif f[0] == "S":
            self.speed = [0, 0]
            reply = f"A {seq} 0 0 {self.pos[0]} {self.pos[1]}"
        else:
            reply = f"E {seq} UNKNOWN"
        if not self.drop_acks:
            self.send(reply)

    def unplug(self) -> None:
        self.running = False
        self.join(1)
        os.close(self.master)
        os.close(self.slave)


@pytest.fixture
def arduino():
    fake = FakeArduino()
    yield fake
    if fake.running:
        fake.unplug()


def _drive(port: str, **kw) -> SerialDrive:
    kw.setdefault("watchdog_ms", 150)
    return SerialDrive(port=port, wheel_base_m=0.2, wheel_radius_m=0.05, steps_per_rev=200, microsteps=16, boot_timeout_s=2.0, **kw)


def test_kinematics() -> None:
    assert wheel_speeds(0.1, 0.0, 0.2) == (0.1, 0.1)
    left, right = wheel_speeds(0.1, 0.3, 0.2)
    assert left == pytest.approx(0.07) and right == pytest.approx(0.13)  # angular > 0: turn left
    assert steps_per_metre(0.05, 200, 16) == pytest.approx(3200 / (2 * math.pi * 0.05))
    odo = Odometry(1000.0, 0.2)
    odo.update(0, 0)
    odo.update(-100, 100)  # spin in place: 0.2 m of arc difference over a 0.2 m base = 1 rad
    assert odo.pose == pytest.approx((0.0, 0.0, 1.0))
    odo.reset_counters()  # controller rebooted: counters restart, pose stays
    odo.update(2**31 - 10, 2**31 - 10)
    odo.update(-(2**31) + 10, -(2**31) + 10)  # int32 wrap-around: +20 steps each
    x, y, yaw = odo.pose
    assert yaw == pytest.approx(1.0)
    assert math.hypot(x, y) == pytest.approx(0.02)


def test_parse_reply_rejects_garbage() -> None:
    assert parse_reply(b"A 7 1 2 3 4\n").fields == ("1", "2", "3", "4")
    assert parse_reply(b"W TIMEOUT\r\n").kind == "W"
    for bad in (b"", b"A x", b"Q 1", b"\xff\xfe", b"A " + b"9" * 80):
        with pytest.raises(LineError):
            parse_reply(bad)


def test_handshake_speeds_ack_and_odometry(arduino: FakeArduino) -> None:
    drive = _drive(arduino.path)
    drive.start()
    conf = arduino.wait_line(lambda ln: ln.startswith("C "))
    assert int(conf.split()[1]) == round(3200 / (2 * math.pi * 0.05))
    assert int(conf.split()[4]) == 150
    for _ in range(10):
        drive.apply(0.1, 0.3)
    assert arduino.wait_line(lambda ln: ln.startswith("V ")).split()[1:3] == ["70", "130"]
    assert drive.wait_for(lambda s: s["acks"] >= 12, 2.0)  # ping + config + 10 V
    st = drive.status()
    assert st.extra["ack_timeouts"] == 0 and st.extra["errors"] == 0 and st.extra["rtt_ms"] is not None
    assert st.extra["wheel_steps_s"] == [round(70 * arduino.steps_per_m / 1000), round(130 * arduino.steps_per_m / 1000)]
    x, y, yaw = st.pose
    assert x > 0 and yaw > 0  # moved forward while turning left
    # 9 intervals of 50 ms at w = 0.3 rad/s, to within the step rounding.
    assert yaw == pytest.approx(9 * 0.05 * 0.3, rel=0.02)
    drive.close()
    assert arduino.wait_line(lambda ln: ln.startswith("S "))


def test_missing_acks_are_counted(arduino: FakeArduino) -> None:
    drive = _drive(arduino.path, ack_timeout_s=0.05)
    drive.start()
    arduino.drop_acks = True
    drive.apply(0.1, 0.0)
    drive.apply(0.1, 0.0)
    assert drive.wait_for(lambda s: s["ack_timeouts"] == 2, 2.0)
    assert drive.status().extra["pending"] == 0
    drive.close()


def test_error_reply_and_watchdog_trip(arduino: FakeArduino) -> None:
    drive = _drive(arduino.path)
    drive.start()
    drive.apply(5.0, 0.0)  # 5000 mm/s: the controller refuses it
    assert drive.wait_for(lambda s: s["errors"] == 1, 2.0)
    assert drive.status().extra["last_error"].endswith("RANGE")
    trips = drive.status().extra["watchdog_trips"]
    drive.apply(0.1, 0.0)
    assert drive.wait_for(lambda s: s["wheel_steps_s"][0] > 0, 2.0)  # moving
    # Then the agent goes quiet: the controller's watchdog stops the motors and says so.
    assert drive.wait_for(lambda s: s["watchdog_trips"] == trips + 1, 2.0)
    assert arduino.speed == [0, 0]
    drive.close()


def test_controller_reset_triggers_reconfiguration(arduino: FakeArduino) -> None:
    drive = _drive(arduino.path)
    drive.start()
    arduino.send("R steerlab 1")
    assert drive.wait_for(lambda s: s["resets"] == 1, 2.0)
    arduino.steps_per_m = 0  # a rebooted board has forgotten its configuration
    drive.apply(0.1, 0.0)
    assert len([ln for ln in arduino.lines if ln.startswith("C ")]) == 2
    drive.apply(0.1, 0.0)
    assert drive.wait_for(lambda s: s["errors"] == 0 and s["acks"] >= 5, 2.0)
    drive.close()


def test_unplug_and_replug_reconnects(arduino: FakeArduino, tmp_path: Path) -> None:
    link = tmp_path / "arduino"  # like a udev symlink /dev/arduino
    link.symlink_to(arduino.path)
    drive = _drive(str(link), reconnect_s=0.0)
    drive.start()
    arduino.unplug()
    assert drive.wait_for(lambda s: not s["connected"], 2.0)
    drive.apply(0.1, 0.0)  # no device: nothing sent, no exception, still disconnected
    assert not drive.status().extra["connected"]
    second = FakeArduino()
    try:
        link.unlink()
        link.symlink_to(second.path)
        drive.apply(0.1, 0.0)  # reconnects (ping + configure) ...
        drive.apply(0.1, 0.0)  # ... and drives again
        assert second.wait_line(lambda ln: ln.startswith("V "))
        assert drive.status().extra["reconnects"] == 1
        drive.close()
    finally:
        second.unplug()
