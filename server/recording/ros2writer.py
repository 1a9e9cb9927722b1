"""An MCAP writer for ROS 2 (CDR) messages whose header names steerlab and its version.

``mcap_ros2``'s own ``Writer`` starts the file itself and names only the libraries under it;
this one starts the same ``ros2`` profile with ``library = "steerlab <version>; mcap ..."``, so
a file says which steerlab wrote it. Messages are encoded by ``mcap_ros2``'s dynamic CDR
encoder from the registered ``.msg`` text, as with ``mcap_ros2``'s writer.
"""

from __future__ import annotations

from typing import IO, Any, Protocol, cast

from mcap.records import Schema
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType
from mcap.writer import Writer as McapWriter


def library_string(tool: str = "") -> str:
    """``steerlab <version>[ <tool>]; <mcap library>``: what the MCAP header's library field holds."""
    from robot_agent import software_version

    return f"steerlab {software_version()}{' ' + tool if tool else ''}; {LIBRARY_IDENTIFIER}"


def cdr_encoder(name: str, msgdef: str) -> Any:
    """A function dict -> CDR bytes for ROS 2 type ``name`` (``pkg/msg/Type``) defined by ``msgdef``."""
    from mcap_ros2._dynamic import serialize_dynamic

    encoders = serialize_dynamic(name, msgdef)
    if name not in encoders:
        raise ValueError(f"cannot build a CDR encoder for {name!r}")
    return encoders[name]


class Output(Protocol):
    """What ``mcap.writer.Writer`` uses of a stream it is given: a binary file, or the recorder's
    unbuffered :class:`server.recording.writer.FileSink`."""

    def write(self, data: bytes, /) -> int: ...

    def tell(self) -> int: ...

    def flush(self) -> None: ...


class Ros2Writer:
    """Schemas, channels and CDR messages on top of ``mcap.writer.Writer`` (profile ``ros2``)."""

    def __init__(self, output: Output, chunk_size: int, compression: CompressionType = CompressionType.ZSTD,
                 tool: str = "") -> None:  # fmt: skip
        # mcap types its output as a file; it only writes, tells and flushes it (``Output``).
        self.mcap = McapWriter(cast(IO[Any], output), chunk_size=chunk_size, compression=compression)
        self.mcap.start(profile="ros2", library=library_string(tool))
        self._encoders: dict[int, Any] = {}
        self._channels: dict[str, int] = {}
        self._finished = False

    def register_msgdef(self, name: str, msgdef: str) -> Schema:
        sid = self.mcap.register_schema(name=name, encoding="ros2msg", data=msgdef.encode())
        self._encoders[sid] = cdr_encoder(name, msgdef)
        return Schema(id=sid, name=name, encoding="ros2msg", data=msgdef.encode())

    def write_message(self, topic: str, schema: Schema, message: dict[str, Any], log_time: int,
                      publish_time: int) -> None:  # fmt: skip
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self.mcap.register_channel(topic=topic, message_encoding="cdr",
                                                                    schema_id=schema.id)  # fmt: skip
        self.mcap.add_message(channel_id=ch, log_time=log_time, publish_time=publish_time, sequence=0,
                              data=self._encoders[schema.id](message))  # fmt: skip

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self.mcap.add_metadata(name, data)

    def flush(self) -> None:
        """Close the open chunk (between framesets)."""
        self.mcap.flush()

    def finish(self) -> None:
        if not self._finished:
            self.mcap.finish()
            self._finished = True
