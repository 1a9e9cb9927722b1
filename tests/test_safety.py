"""Safety on the agent: quantization, limits, ordering and the watchdog."""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from robot_agent.protocol import Command, Mode
from robot_agent.safety import STEERING_LEVELS, CommandGate, quantize_angular, quantize_linear

MS = 1_000_000


@given(st.floats())
def test_quantize_angular_always_a_level(w: float) -> None:
    q = quantize_angular(w)
    assert q in STEERING_LEVELS
    if math.isfinite(w) and abs(w) <= 0.3:
        assert abs(q - w) <= 0.05 + 1e-9


@given(st.floats())
def test_quantize_linear_is_zero_or_cruise(v: float) -> None:
    assert quantize_linear(v) in (0.0, 0.1)


def test_examples() -> None:
    assert quantize_angular(0.26) == 0.3 and quantize_angular(-7) == -0.3 and quantize_angular(0.04) == 0.0
    assert quantize_linear(-1) == 0.0 and quantize_linear(5) == 0.1


def cmd(seq: int, t_ms: int, w: float = 0.2, mode: Mode = Mode.TELEOP, sender: str = "s") -> Command:
    return Command(seq, t_ms * MS, 0.5, w, mode, sender)


def test_gate_orders_and_times_out() -> None:
    g = CommandGate(cmd_timeout_s=0.3, max_age_s=1.0)
    assert g.decide(0).stop_reason == "no_command"
    assert g.offer(cmd(1, 0, 0.24), 0)
    d = g.decide(100 * MS)
    assert d.stop_reason is None and d.applied.angular == 0.2 and d.applied.linear == 0.1
    assert not g.offer(cmd(1, 10), 10 * MS)  # duplicate
    assert not g.offer(cmd(0, 20), 20 * MS)  # out of order
    assert g.rejected_order == 2
    assert not g.offer(cmd(5, 0), 2000 * MS)  # stale: sent 2 s ago
    assert g.rejected_stale == 1
    assert g.decide(301 * MS).stop_reason == "cmd_timeout"
    assert g.offer(cmd(2, 400), 400 * MS)
    assert g.decide(400 * MS).stop_reason is None


def test_gate_stop_mode_and_sender_restart() -> None:
    g = CommandGate(cmd_timeout_s=0.3, max_age_s=None)
    g.offer(cmd(10, 0), 0)
    assert g.offer(cmd(11, 50, mode=Mode.STOP), 50 * MS)
    d = g.decide(60 * MS)
    assert d.stop_reason == "stop_command" and d.applied.linear == 0 and d.applied.angular == 0
    # The sender restarts with seq 1 after a silence longer than cmd_timeout: accepted again.
    assert g.offer(cmd(1, 1000), 1000 * MS)
    # Another sender has its own sequence.
    assert g.offer(cmd(1, 1010, sender="other"), 1010 * MS)
