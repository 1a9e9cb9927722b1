"""Foxglove live against the real app and the sim robot, with a client speaking the protocol.

The client is a plain ``websockets`` client doing what the Foxglove app does: open
``/ws/foxglove/<robot>`` with the Foxglove subprotocol, read ``serverInfo`` and ``advertise``,
``subscribe``, and decode the binary ``messageData`` frames (opcode 1, u32 subscription id,
u64 timestamp, CDR payload) with ``mcap_ros2``'s decoder from the advertised schema text.
The topics and schemas it sees are compared with those of a real recording made meanwhile.
"""

from __future__ import annotations

import json
import struct
from typing import Any, Iterator

import cv2
import httpx
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2._dynamic import generate_dynamic
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from server.recording import ros2msgs as m
from server.routes.foxglove_relay import filter_advertise, filter_client

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = struct.Struct("<BIQ")


@pytest.fixture
def fox_server(server_settings: Any, start_agent: Any) -> Iterator[Any]:
    """The real app with login on and ``--foxglove`` (any free port), a sim robot ``sim1``,
    and a viewer token (``.token``) and an operator token (``.operator``)."""
    from server.cli.serve import BackgroundServer

    server_settings.auth = True
    server_settings.foxglove_port = 0
    with BackgroundServer(server_settings) as srv:
        srv.token = srv.app.state.auth.add_token("viewer", "foxglove")
        srv.operator = srv.app.state.auth.add_token("operator", "test")
        start_agent("sim1")
        bridge = srv.services.bridge
        assert bridge.wait_for(lambda: (r := bridge.robot("sim1", create=False)) is not None and r.state is not None,
                               15)
        yield srv


def _url(srv: Any, robot: str = "sim1", token: str | None = None) -> str:
    url = srv.url.replace("http://", "ws://") + f"/ws/foxglove/{robot}"
    return url if token is None else f"{url}?token={token}"


def _open(url: str, headers: dict[str, str] | None = None, subprotocol: str = SUBPROTOCOL) -> ClientConnection:
    return connect(url, subprotocols=[subprotocol], additional_headers=headers or {},  # type: ignore[list-item]
                   max_size=None, open_timeout=5)


def _status(url: str, headers: dict[str, str] | None = None) -> int:
    """101 if the handshake succeeds, else the HTTP status the server answered."""
    try:
        with _open(url, headers):
            return 101
    except InvalidStatus as exc:
        return exc.response.status_code


def _advertised(ws: ClientConnection, topics: set[str]) -> dict[str, dict[str, Any]]:
    """Read ``serverInfo`` and ``advertise`` messages until ``topics`` are all advertised."""
    info = json.loads(ws.recv(timeout=10))
    assert info["op"] == "serverInfo" and info["name"].startswith("steerlab")
    channels: dict[str, dict[str, Any]] = {}
    while not topics <= channels.keys():
        msg = json.loads(ws.recv(timeout=15))
        if msg["op"] == "advertise":
            channels.update({c["topic"]: c for c in msg["channels"]})
    return channels


def _messages(ws: ClientConnection, subs: dict[int, dict[str, Any]], want: int) -> dict[str, list[tuple[int, Any]]]:
    """Decode messageData frames until each subscribed topic has ``want`` messages."""
    decoders = {sid: generate_dynamic(c["schemaName"], c["schema"])[c["schemaName"]] for sid, c in subs.items()}
    got: dict[str, list[tuple[int, Any]]] = {c["topic"]: [] for c in subs.values()}
    while min(len(v) for v in got.values()) < want:
        frame = ws.recv(timeout=15)
        if isinstance(frame, str):
            continue  # status or advertise of a later channel
        op, sid, stamp = MESSAGE_DATA.unpack_from(frame)
        assert op == 1 and sid in subs
        got[subs[sid]["topic"]].append((stamp, decoders[sid](frame[MESSAGE_DATA.size:])))
    return got


def test_colour_depth_and_camera_info_decode_with_the_recorded_topics_and_schemas(fox_server: Any) -> None:
    srv = fox_server
    auth = {"Authorization": f"Bearer {srv.operator}"}
    status = httpx.get(f"{srv.url}/api/foxglove", headers=auth, timeout=5).json()
    assert status["enabled"] and status["path"] == "/ws/foxglove/{robot_id}"
    sid = httpx.post(f"{srv.url}/api/recording/sim1/start", json={"operator": "t"}, headers=auth,
                     timeout=10).json()["session_id"]
    wanted = {m.TOPIC_COLOR, m.TOPIC_INFO, m.TOPIC_DEPTH, m.TOPIC_DEPTH_INFO, m.TOPIC_APPLIED, m.TOPIC_STATE,
              m.TOPIC_TF_STATIC}
    with _open(_url(srv, token=srv.token)) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        channels = _advertised(ws, wanted)
        subs = {i: channels[t] for i, t in enumerate(sorted(wanted))}
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": c["id"]} for i, c in subs.items()]}))
        got = _messages(ws, subs, want=3)
    # A command, so that the recording has /cmd_vel/sent too.
    assert httpx.post(f"{srv.url}/api/control/sim1/estop", headers=auth, timeout=5).status_code == 200
    row = httpx.post(f"{srv.url}/api/recording/sim1/stop", headers=auth, timeout=20).json()
    assert row["frames"] > 0

    # Every live channel is a recorded topic, with the recording's schema and encoding.
    with open(srv.services.paths.recordings / f"{sid}.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    recorded = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    assert set(channels) == set(recorded) - {m.TOPIC_EVENTS}
    for topic, c in channels.items():
        assert c["encoding"] == "cdr" and c["schemaEncoding"] == "ros2msg" and c["metadata"] == {"robot_id": "sim1"}
        assert (c["schemaName"], c["schema"]) == (recorded[topic].name, recorded[topic].data.decode()), topic

    stamp, color = got[m.TOPIC_COLOR][-1]
    assert color.format == "jpeg" and color.header.frame_id == m.CAMERA_FRAME
    image = cv2.imdecode(np.frombuffer(bytes(color.data), np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and image.shape == (240, 240, 3) and image.std() > 0
    assert stamp == color.header.stamp.sec * 1_000_000_000 + color.header.stamp.nanosec
    for topic in (m.TOPIC_INFO, m.TOPIC_DEPTH_INFO):
        _, info = got[topic][-1]
        assert (info.width, info.height, info.distortion_model) == (240, 240, "plumb_bob")
        fx, cx, fy, cy = info.k[0], info.k[2], info.k[4], info.k[5]
        assert fx > 0 and fy > 0 and 0 < cx < 240 and 0 < cy < 240 and info.header.frame_id == m.CAMERA_FRAME
    _, depth = got[m.TOPIC_DEPTH][-1]
    assert (depth.encoding, depth.width, depth.height, depth.step) == ("16UC1", 240, 240, 480)
    assert np.frombuffer(bytes(depth.data), "<u2").max() > 0
    _, tf = got[m.TOPIC_TF_STATIC][-1]
    assert tf.transforms[0].child_frame_id == m.CAMERA_FRAME and tf.transforms[0].header.frame_id == m.BASE_FRAME
    _, state = got[m.TOPIC_STATE][-1]
    assert json.loads(state.data)["robot_id"] == "sim1"
    _, applied = got[m.TOPIC_APPLIED][-1]
    assert applied.header.frame_id == m.BASE_FRAME


def test_refused_without_a_valid_token_and_from_other_sites_without_one(fox_server: Any) -> None:
    srv = fox_server
    assert _status(_url(srv)) == 403
    assert _status(_url(srv, token="stl_nope_nope")) == 403
    assert _status(_url(srv, token=srv.token + "x")) == 403
    host = srv.url.split("//")[1]
    with httpx.Client(base_url=srv.url) as c:  # a browser session signed in by a one-time link
        c.get(f"/login?token={srv.app.state.auth.issue_link('viewer', 'v')}")
        cookie = {"Cookie": "steerlab_session=" + c.cookies["steerlab_session"]}
    assert _status(_url(srv), {**cookie, "Origin": "https://evil.example"}) == 403  # cross-site hijack
    assert _status(_url(srv), {**cookie, "Origin": f"http://{host}"}) == 101
    assert _status(_url(srv), {"Authorization": f"Bearer {srv.token}"}) == 101
    # The Foxglove web app's page, with the token it was given: accepted.
    assert _status(_url(srv, token=srv.token), {"Origin": "https://app.foxglove.dev"}) == 101
    # Query tokens are for the Foxglove socket only.
    live = srv.url.replace("http://", "ws://") + f"/ws/live/sim1?token={srv.token}"
    assert _status(live) == 403
    # Revoking the token closes an open Foxglove socket.
    kid = srv.token.split("_")[1]
    with _open(_url(srv, token=srv.token)) as ws:
        assert json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
        srv.app.state.auth.revoke(kid)
        with pytest.raises(ConnectionClosed):
            while True:
                ws.recv(timeout=10)
    assert _status(_url(srv, token=srv.token)) == 403


def test_older_subprotocol_name_and_the_socket_cap(fox_server: Any) -> None:
    srv = fox_server
    with _open(_url(srv, token=srv.token), subprotocol="foxglove.websocket.v1") as ws:
        assert ws.subprotocol == "foxglove.websocket.v1"
        assert json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
    try:  # no Foxglove subprotocol: refused at the handshake
        with connect(_url(srv, token=srv.token), open_timeout=5):
            raise AssertionError("accepted without the Foxglove subprotocol")
    except InvalidStatus as exc:
        assert exc.response.status_code == 403
    srv.settings.max_sockets_per_user = 1
    with _open(_url(srv, token=srv.token)) as first:
        assert json.loads(first.recv(timeout=10))["op"] == "serverInfo"
        with _open(_url(srv, token=srv.token)) as second:
            with pytest.raises(ConnectionClosed) as closed:
                second.recv(timeout=10)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008


def test_off_unless_asked_for(live_server: Any) -> None:
    url = live_server.url.replace("http://", "ws://") + "/ws/foxglove/sim1"
    assert _status(url) == 403
    assert httpx.get(f"{live_server.url}/api/foxglove", timeout=5).json()["enabled"] is False


def test_each_client_sees_only_its_robot_and_subscribes_only_to_what_it_was_shown() -> None:
    def chan(cid: int, robot: str) -> dict[str, Any]:
        return {"id": cid, "topic": m.TOPIC_COLOR, "encoding": "cdr", "metadata": {"robot_id": robot}}

    shown: set[int] = set()
    out = filter_advertise(json.dumps({"op": "advertise", "channels": [chan(1, "a"), chan(2, "b")]}), "a", shown)
    assert out is not None and [c["id"] for c in json.loads(out)["channels"]] == [1] and shown == {1}
    assert filter_advertise(json.dumps({"op": "advertise", "channels": [chan(3, "b")]}), "a", shown) is None
    assert json.loads(filter_advertise('{"op":"unadvertise","channelIds":[1,2]}', "a", shown) or "{}") == \
        {"op": "unadvertise", "channelIds": [1]}
    assert shown == set()
    shown = {1}
    sub = filter_client(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": 0, "channelId": 1}, {"id": 1, "channelId": 2}, {"id": 2, "channelId": [1]}]}), shown)
    assert sub is not None and json.loads(sub)["subscriptions"] == [{"id": 0, "channelId": 1}]
    for bad in ('{"op":"subscribe","subscriptions":[{"id":0,"channelId":2}]}', '{"op":"advertise","channels":[]}',
                '{"op":"setParameters"}', "not json", "[]", '{"op":"subscribe","subscriptions":7}'):
        assert filter_client(bad, shown) is None, bad
    assert filter_client('{"op":"unsubscribe","subscriptionIds":[0]}', shown) is not None


def test_cli_option_and_the_printed_url(fox_server: Any) -> None:
    from server.cli.demo import demo
    from server.cli.serve import announce_foxglove, serve

    for cmd in (serve, demo):
        assert cmd.make_context(cmd.name, []).params["foxglove"] is None
        assert cmd.make_context(cmd.name, ["--foxglove"]).params["foxglove"] == 0
        assert cmd.make_context(cmd.name, ["--foxglove", "8765"]).params["foxglove"] == 8765
        ctx = cmd.make_context(cmd.name, ["--foxglove", "--no-auth"])
        assert ctx.params["foxglove"] == 0 and ctx.params["no_auth"] is True
    lines: list[str] = []
    announce_foxglove(fox_server.app, fox_server.url, "sim1", lines.append)
    ws_url = fox_server.url.replace("http://", "ws://")
    assert lines == [f"  Foxglove: Open connection -> Foxglove WebSocket -> {ws_url}/ws/foxglove/sim1?token=<token>"]


def test_tokens_in_socket_urls_are_redacted_from_uvicorns_log() -> None:
    import logging

    from server.auth import RedactTokens

    record = logging.LogRecord("uvicorn.error", logging.INFO, __file__, 1, '%s - "WebSocket %s" [accepted]',
                               ("127.0.0.1:5000", "/ws/foxglove/sim1?token=stl_ab12cd34_secret&x=1"), None)
    assert RedactTokens().filter(record)
    assert record.getMessage() == '127.0.0.1:5000 - "WebSocket /ws/foxglove/sim1?token=<redacted>&x=1" [accepted]'


def test_redacted_access_log_lines_still_format_through_uvicorns_access_formatter() -> None:
    """uvicorn's access formatter unpacks the record's five arguments; redaction must keep them."""
    import logging

    from uvicorn.logging import AccessFormatter

    from server.auth import RedactTokens

    record = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
                               ("127.0.0.1:52572", "GET", "/login?token=o4IrwmCjpg5UTnZy", "1.1", 303), None)
    assert RedactTokens().filter(record)
    line = AccessFormatter("%(client_addr)s - \"%(request_line)s\" %(status_code)s", use_colors=False).format(record)
    assert line == '127.0.0.1:52572 - "GET /login?token=<redacted> HTTP/1.1" 303 See Other'
