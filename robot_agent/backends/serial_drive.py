"""The ``"serial"`` drive: an Arduino driving two stepper motors over USB serial (pyserial).

The protocol is in :mod:`robot_agent.backends.serial_protocol` and ``docs/real_robot.md``;
the example firmware is ``firmware/arduino/steerlab_drive``. The host computes wheel
speeds from (v, w) and pushes its geometry (steps per metre) to the controller on
connect, so the geometry is configured in one place only. ``apply`` never waits for the
reply: a reader thread matches acknowledgements to sequence numbers, counts the ones that
are late, integrates odometry from the reported step counters, and notices a controller
reset (its ``R`` banner) to re-send the configuration.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable

from robot_agent.backends.serial_protocol import LineError, Odometry, Reply, fmt, parse_reply, steps_per_metre, wheel_speeds
from robot_agent.hardware.base import Drive, DriveStatus, register_drive

log = logging.getLogger(__name__)


@register_drive("serial")
class SerialDrive(Drive):
    """Differential drive behind a serial line. Defaults fit the paper's robot (NEMA 17, 1/16 steps)."""

    def __init__(
        self,
        port: str = "/dev/ttyACM0",
        baudrate: int = 115200,
        wheel_base_m: float = 0.23,
        wheel_radius_m: float = 0.035,
        steps_per_rev: int = 200,
        microsteps: int = 16,
        max_wheel_speed_m_s: float = 0.5,
        accel_m_s2: float = 0.5,
        watchdog_ms: int = 300,
        ack_timeout_s: float = 0.1,
        boot_timeout_s: float = 3.0,
        reconnect_s: float = 1.0,
    ) -> None:
        self.port = port
        self.baudrate = baudrate
        self.wheel_base_m = wheel_base_m
        self.steps_per_m = steps_per_metre(wheel_radius_m, steps_per_rev, microsteps)
        self.max_steps_s = int(max_wheel_speed_m_s * self.steps_per_m)
        self.accel_steps_s2 = int(accel_m_s2 * self.steps_per_m)
        self.watchdog_ms = int(watchdog_ms)
        self.ack_timeout_s = ack_timeout_s
        self.boot_timeout_s = boot_timeout_s
        self.reconnect_s = reconnect_s
        self._ser: Any = None
        self._write_lock = threading.Lock()
        self._cond = threading.Condition()
        self._seq = 0
        self._pending: dict[int, tuple[float, str]] = {}
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        self._configured = False
        self._acked_last = -1
        self._next_reconnect = 0.0
        self.odometry = Odometry(self.steps_per_m, wheel_base_m)
        self.stats: dict[str, Any] = {
            "connected": False, "acks": 0, "ack_timeouts": 0, "late_acks": 0, "errors": 0, "last_error": None,
            "watchdog_trips": 0, "resets": 0, "reconnects": 0, "rtt_ms": None, "wheel_steps_s": [0, 0],
        }

    # --- connection

    def start(self) -> None:
        """Open the port, wait for the controller to answer a ping (it may be rebooting), configure it."""
        self._open()
        deadline = time.monotonic() + self.boot_timeout_s
        while not self._request("P", timeout=0.2):
            if time.monotonic() > deadline:
                self._close_port()
                raise TimeoutError(f"no reply to ping on {self.port} within {self.boot_timeout_s} s")
        self._configure()

    def _open(self) -> None:
        import serial  # pyserial, optional: pip install steerlab[serial]

        # serial_for_url also takes URLs such as socket://host:port (ser2net, an ESP32 bridge).
        self._ser = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=0.02, write_timeout=0.2)
        self._ser.reset_input_buffer()
        self._stop.clear()
        self._set("connected", True)
        self._reader = threading.Thread(target=self._read_loop, name=f"serial-{self.port}", daemon=True)
        self._reader.start()

    def _configure(self) -> None:
        ok = self._request("C", int(round(self.steps_per_m)), self.max_steps_s, self.accel_steps_s2, self.watchdog_ms, timeout=0.5)
        if not ok:
            raise TimeoutError(f"controller on {self.port} did not acknowledge the configuration")
        self._configured = True

    def _close_port(self) -> None:
        self._stop.set()
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=1.0)
        self._reader = None
        if self._ser is not None:
            try:
                self._ser.close()
            except OSError:
                pass
        self._ser = None
        self._configured = False
        self._set("connected", False)

    def _lost(self, exc: BaseException) -> None:
        log.warning("serial link %s lost: %s", self.port, exc)
        self._note_error(f"link lost: {exc}")
        self._stop.set()
        self._set("connected", False)
        self._next_reconnect = time.monotonic() + self.reconnect_s

    def _reconnect(self) -> bool:
        """Try to reopen after a loss, at most once per ``reconnect_s``."""
        if time.monotonic() < self._next_reconnect:
            return False
        self._next_reconnect = time.monotonic() + self.reconnect_s
        self._close_port()
        try:
            self.start()
        except (OSError, TimeoutError) as exc:  # SerialException is an OSError
            self._note_error(f"reconnect failed: {exc}")
            self._close_port()
            return False
        with self._cond:
            self.stats["reconnects"] += 1
        return True

    # --- sending

    def _send(self, cmd: str, *args: int) -> int:
        with self._cond:
            self._seq = self._seq % (2**31 - 1) + 1
            seq = self._seq
            self._pending[seq] = (time.monotonic(), cmd)
        line = fmt(cmd, *args, seq) if cmd in ("C", "V") else fmt(cmd, seq)
        with self._write_lock:
            self._ser.write(line)
        return seq

    def _request(self, cmd: str, *args: int, timeout: float) -> bool:
        """Send and wait for the ack (used only while connecting, never per tick)."""
        seq = self._send(cmd, *args)
        with self._cond:
            return self._cond.wait_for(lambda: seq not in self._pending, timeout) and self._acked_last == seq

    def apply(self, linear: float, angular: float) -> None:
        """Send the wheel speeds for (linear m/s, angular rad/s); returns without waiting for the ack."""
        if not self.stats["connected"]:
            if not self._reconnect():
                return
        elif not self._configured:
            try:
                self._configure()  # the controller rebooted: it lost its geometry and watchdog
            except TimeoutError as exc:
                self._note_error(str(exc))
                return
        left, right = wheel_speeds(linear, angular, self.wheel_base_m)
        try:
            self._send("V", int(round(left * 1000)), int(round(right * 1000)))
        except OSError as exc:
            self._lost(exc)

    def stop(self) -> None:
        if self._ser is not None and self.stats["connected"]:
            try:
                self._send("S")
            except OSError as exc:
                self._lost(exc)

    # --- receiving

    def _read_loop(self) -> None:
        ser = self._ser
        while not self._stop.is_set():
            try:
                line = ser.readline()
            except (OSError, TypeError, AttributeError) as exc:  # closed under us, or unplugged
                if not self._stop.is_set():
                    self._lost(exc)
                return
            if line:
                self._on_line(line)
            self._sweep()

    def _on_line(self, line: bytes) -> None:
        try:
            rep = parse_reply(line)
        except LineError as exc:
            self._note_error(str(exc))
            return
        with self._cond:
            if rep.kind == "A":
                self._on_ack(rep)
            elif rep.kind == "E":
                self._pending.pop(rep.seq, None)
                self.stats["errors"] += 1
                self.stats["last_error"] = " ".join(("E", str(rep.seq), *rep.fields))
            elif rep.kind == "W":
                self.stats["watchdog_trips"] += 1
            elif rep.kind == "R":
                # The controller rebooted (brown-out when motors start, or a DTR reset).
                self.stats["resets"] += 1
                self._configured = False
                self.odometry.reset_counters()
            self._cond.notify_all()

    def _on_ack(self, rep: Reply) -> None:
        sent = self._pending.pop(rep.seq, None)
        if sent is None:
            self.stats["late_acks"] += 1
            return
        t0, cmd = sent
        self._acked_last = rep.seq
        self.stats["acks"] += 1
        self.stats["rtt_ms"] = round((time.monotonic() - t0) * 1000.0, 3)
        if cmd in ("V", "S") and len(rep.fields) >= 4:
            try:
                ls, rs, lp, rp = (int(f) for f in rep.fields[:4])
            except ValueError:
                self._note_error_locked(f"bad ack fields {rep.fields}")
                return
            self.stats["wheel_steps_s"] = [ls, rs]
            self.odometry.update(lp, rp)

    def _sweep(self) -> None:
        """Count requests whose ack is overdue, and forget them (a late one is counted apart)."""
        now = time.monotonic()
        with self._cond:
            overdue = [s for s, (t0, _) in self._pending.items() if now - t0 > self.ack_timeout_s]
            for s in overdue:
                del self._pending[s]
            if overdue:
                self.stats["ack_timeouts"] += len(overdue)
                self._cond.notify_all()

    def _note_error(self, text: str) -> None:
        with self._cond:
            self._note_error_locked(text)
            self._cond.notify_all()

    def _note_error_locked(self, text: str) -> None:
        self.stats["errors"] += 1
        self.stats["last_error"] = text

    def _set(self, key: str, value: Any) -> None:
        with self._cond:
            self.stats[key] = value
            self._cond.notify_all()

    # --- status

    def wait_for(self, predicate: Callable[[dict[str, Any]], bool], timeout: float) -> bool:
        """Block until ``predicate(stats)`` holds (for tests and tools); False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.stats), timeout)

    def status(self) -> DriveStatus:
        with self._cond:
            extra = dict(self.stats, pending=len(self._pending), configured=self._configured)
            return DriveStatus(pose=self.odometry.pose, extra=extra)

    def close(self) -> None:
        if self._ser is not None:
            self.stop()
            self._close_port()
