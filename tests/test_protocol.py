"""Wire protocol: round trips, and decoders that reject bad bytes with a typed error only."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_agent import codec
from robot_agent.protocol import (
    MAX_COMMAND_BYTES,
    AppliedCommand,
    BadMagic,
    Command,
    Frameset,
    Intrinsics,
    Keys,
    MalformedField,
    Mode,
    OversizedMessage,
    ProtocolError,
    State,
    TruncatedMessage,
    UnsupportedVersion,
    WrongMessageType,
    decode_any,
    robot_id_from_key,
)

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
u64 = st.integers(0, 2**64 - 1)
i64 = st.integers(-(2**63), 2**63 - 1)
modes = st.sampled_from(list(Mode))

commands = st.builds(Command, u64, i64, finite, finite, modes, st.text(max_size=16))
intrinsics = st.builds(
    Intrinsics, st.integers(1, 4096), st.integers(1, 4096), finite, finite, finite, finite, finite
)
framesets = st.builds(
    Frameset,
    u64,
    u64,
    intrinsics,
    st.builds(AppliedCommand, u64, finite, finite, modes),
    st.binary(max_size=512),
    st.binary(max_size=512),
    st.none() | finite,
)


@given(commands)
def test_command_round_trip(cmd: Command) -> None:
    assert Command.decode(cmd.encode()) == cmd


@given(framesets)
def test_frameset_round_trip(fs: Frameset) -> None:
    assert Frameset.decode(fs.encode()) == fs


def test_frameset_extensions() -> None:
    """The expert label rides in an optional extension; unknown extensions are skipped."""
    fs = Frameset(7, 9, Intrinsics(2, 2, 1.0, 1.0, 1.0, 1.0, 0.001), AppliedCommand(3, 0.1, 0.2, Mode.TELEOP),
                  b"jpg", b"png", expert_angular=-0.3)
    raw = fs.encode()
    assert Frameset.decode(raw).expert_angular == -0.3
    plain = Frameset.decode(Frameset(**{**fs.__dict__, "expert_angular": None}).encode())
    assert plain.expert_angular is None
    assert Frameset.decode(raw[: len(raw) - 11]) == plain  # cut before the extension: a whole frameset without it
    unknown = raw + struct.pack("<BH", 200, 3) + b"abc"
    assert Frameset.decode(unknown) == fs
    with pytest.raises(TruncatedMessage):
        Frameset.decode(raw + struct.pack("<BH", 200, 9) + b"abc")
    with pytest.raises(MalformedField):
        Frameset.decode(raw[: -11] + struct.pack("<BH", 1, 4) + b"abcd")
    with pytest.raises(MalformedField):
        Frameset.decode(raw[: -8] + struct.pack("<d", float("nan")))


@given(st.binary(max_size=4096))
@settings(max_examples=400)
def test_random_bytes_never_crash_a_decoder(data: bytes) -> None:
    for decoder in (Command.decode, Frameset.decode, State.decode, decode_any):
        try:
            decoder(data)
        except ProtocolError:
            pass


@given(framesets, st.data())
def test_truncated_or_mutated_frameset_raises_typed_error(fs: Frameset, data: st.DataObject) -> None:
    raw = bytearray(fs.encode())
    cut = data.draw(st.integers(0, len(raw) - 1))
    # Extensions are optional and trailing: cut exactly before one, the rest is a whole frameset
    # without it. Any other cut is an error.
    bare = Frameset(**{**fs.__dict__, "expert_angular": None})
    if fs.expert_angular is not None and cut == len(bare.encode()):
        assert Frameset.decode(bytes(raw[:cut])) == bare
    else:
        with pytest.raises(ProtocolError):
            Frameset.decode(bytes(raw[:cut]))
    i = data.draw(st.integers(0, len(raw) - 1))
    raw[i] ^= data.draw(st.integers(1, 255))
    try:
        Frameset.decode(bytes(raw))
    except ProtocolError:
        pass


def test_specific_errors() -> None:
    cmd = Command(1, 2, 0.1, 0.2, Mode.TELEOP, "server").encode()
    with pytest.raises(TruncatedMessage):
        Command.decode(cmd[:3])
    with pytest.raises(BadMagic):
        Command.decode(b"XXX" + cmd[3:])
    with pytest.raises(UnsupportedVersion):
        Command.decode(cmd[:3] + bytes([99]) + cmd[4:])
    with pytest.raises(WrongMessageType):
        Frameset.decode(cmd)
    with pytest.raises(OversizedMessage):
        Command.decode(cmd + b"\0" * MAX_COMMAND_BYTES)
    with pytest.raises(MalformedField):
        Command.decode(cmd + b"\0")  # trailing bytes
    nan = cmd[:5] + struct.pack("<Qqdd", 1, 2, float("nan"), 0.0) + cmd[5 + 24 + 8 :]
    with pytest.raises(MalformedField):
        Command.decode(nan)
    bad_mode = bytearray(cmd)
    bad_mode[5 + 32] = 7
    with pytest.raises(MalformedField):
        Command.decode(bytes(bad_mode))


def test_state_round_trip_and_validation() -> None:
    s = State(robot_id="r1", stamp_ns=5, mode="teleop", applied={"seq": 1}, pose=[1.0, 2.0, 0.5], stop_reason=None)
    assert State.decode(s.encode()) == s
    header = s.encode()[:5]
    for body in (b"[]", b'{"robot_id": 1}', b"\xff\xfe", b'{"robot_id":"r","stamp_ns":true,"mode":"x","applied":{}}'):
        with pytest.raises(MalformedField):
            State.decode(header + body)


def test_keys_and_robot_ids() -> None:
    k = Keys("sim1")
    assert (k.cmd, k.frames, k.state, k.alive) == (
        "steerlab/sim1/cmd",
        "steerlab/sim1/frames",
        "steerlab/sim1/state",
        "steerlab/sim1/alive",
    )
    assert robot_id_from_key("steerlab/sim1/state") == "sim1"
    for bad in ("", "a/b", "a*", "x" * 65, "$*"):
        with pytest.raises(ValueError):
            Keys(bad)


def test_image_codecs_round_trip() -> None:
    rng = np.random.default_rng(0)
    depth = rng.integers(0, 10000, size=(240, 240), dtype=np.uint16)
    assert np.array_equal(codec.decode_depth(codec.encode_depth(depth)), depth)
    rgb = np.zeros((240, 240, 3), np.uint8)
    rgb[:, :120] = (200, 30, 10)
    out = codec.decode_color(codec.encode_color(rgb, 95))
    assert out.shape == rgb.shape and np.abs(out.astype(int) - rgb).mean() < 3
    with pytest.raises(MalformedField):
        codec.decode_color(b"not a jpeg")
    with pytest.raises(MalformedField):
        codec.decode_depth(codec.encode_color(rgb))
