"""The control hub on its own: quantization, lease rules and the resend stream (no Zenoh)."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from robot_agent.protocol import Command, Mode
from server.link.control import ControlHub, clamp_level, level_to_twist


def test_levels_quantize_to_the_paper_steering_set() -> None:
    assert [level_to_twist(lv, True)[1] for lv in range(-3, 4)] == [-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3]
    assert level_to_twist(2, True) == (0.1, 0.2, Mode.TELEOP)
    assert level_to_twist(2, False) == (0.0, 0.0, Mode.STOP)
    assert clamp_level(9) == 3 and clamp_level(-9) == -3


def _run(coro: Any) -> Any:
    return asyncio.run(coro)


def test_intents_lease_and_stream() -> None:
    async def scenario() -> tuple[list[Command], list[dict[str, Any]], list[dict[str, Any]], list[Command]]:
        sent: list[Command] = []
        want, resends = [0], asyncio.Event()

        def send(_rid: str, cmd: Command) -> None:  # on the loop, from the hub's resend task
            sent.append(cmd)
            if want[0] and len(sent) >= want[0]:
                resends.set()

        hub = ControlHub(send, rate_hz=50, operator_timeout_s=10)
        hub.start()
        a_msgs: list[dict[str, Any]] = []
        b_msgs: list[dict[str, Any]] = []
        a = hub.join("r", "alice", a_msgs.append)
        b = hub.join("r", "bob", b_msgs.append)
        for _ in range(5):
            hub.handle("r", a, {"type": "intent", "intent": "left", "cid": 1})
        hub.handle("r", a, {"type": "intent", "intent": "go", "cid": 2})
        hub.handle("r", b, {"type": "intent", "intent": "right", "cid": 7})  # a viewer: refused
        hub.handle("r", a, {"type": "intent", "intent": "sideways", "cid": 3})  # unknown: refused
        hub.handle("r", a, {"type": "intent", "intent": "level", "level": "x", "cid": 4})
        n = len(sent)
        want[0] = n + 3  # three 50 Hz resend periods
        await asyncio.wait_for(resends.wait(), 5)
        resent = sent[n:]
        hub.handle("r", b, {"type": "estop"})
        await hub.close()
        return sent, a_msgs, b_msgs, resent

    sent, a_msgs, b_msgs, resent = _run(scenario())
    seqs = [c.seq for c in sent]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert resent and all(c.angular == pytest.approx(0.3) and c.linear == 0.1 for c in resent)
    assert all(c.sender == "steerlab-server/alice" for c in resent)
    assert sent[-1].mode == Mode.STOP
    assert [m["role"] for m in a_msgs if m["type"] == "role"][0] == "operator"
    assert [m["role"] for m in b_msgs if m["type"] == "role"][-1] == "viewer"
    errors = [m for m in a_msgs if m["type"] == "error"]
    assert {e["cid"] for e in errors} == {3, 4}
    assert any(m["type"] == "error" and m["cid"] == 7 for m in b_msgs)
    final = [m for m in b_msgs if m["type"] == "control"][-1]
    assert final["going"] is False and final["stop_reason"] == "estop" and final["operator_cid"] == 2


def test_ack_reports_round_trip_when_agent_applies() -> None:
    async def scenario() -> list[dict[str, Any]]:
        sent: list[Command] = []
        hub = ControlHub(lambda _rid, cmd: sent.append(cmd), rate_hz=1, operator_timeout_s=10)
        hub.start()
        msgs: list[dict[str, Any]] = []
        acked = asyncio.Event()

        def receive(m: dict[str, Any]) -> None:
            msgs.append(m)
            if m["type"] == "ack":
                acked.set()

        c = hub.join("r", "alice", receive)
        hub.handle("r", c, {"type": "intent", "intent": "go", "cid": 5})
        seq = sent[-1].seq
        hub.on_applied("r", seq - 1, "frame")  # an older command: no ack yet
        hub.on_applied("r", seq, "frame")
        await asyncio.wait_for(acked.wait(), 5)  # acks are posted to the loop
        await hub.close()
        return msgs

    acks = [m for m in _run(scenario()) if m["type"] == "ack"]
    assert len(acks) == 1 and acks[0]["cid"] == 5 and acks[0]["rtt_ms"] >= 0 and acks[0]["via"] == "frame"
