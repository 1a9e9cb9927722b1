"""Zenoh session configuration with safe defaults: loopback endpoints, no multicast.

Zenoh's stock configuration announces itself by UDP multicast on every interface. A robot
that can be driven must not be discoverable by anyone on the Wi-Fi, so steerlab's defaults
are explicit loopback endpoints with multicast scouting off. Crossing machines is always an
explicit act: ``--connect``/``--listen`` endpoints, or a Zenoh config file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# Batches (64 KiB each) queued per link for the ``data`` priority, which frames use. Zenoh's
# default of 2 is less than one 240x240 frameset (~150 KiB in 3 fragments), so a frame
# published while the previous one is still leaving had to wait for room and, with
# ``CongestionControl.DROP``, was dropped after a CPU hiccup of a few ms (the soak lost 1 in
# 13,000 that way). 16 batches hold ~6 framesets: a burst is absorbed, while a link that is
# really too slow still drops, so latency stays bounded.
DATA_TX_QUEUE_BATCHES = 16
# How long a DROP publisher waits for room in a full queue before dropping (µs; Zenoh's default).
WAIT_BEFORE_DROP_US = 1000


@dataclass
class ZenohSettings:
    """What a steerlab process needs to open its Zenoh session.

    ``config_file`` is a full Zenoh JSON5 config; when given, it is the base and the other
    fields only add to it; multicast scouting stays as that file says unless set here.
    ``shared_memory`` is off by default so that one-host numbers
    stand for a real network link.
    """

    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    mode: str = "peer"
    multicast_scouting: bool | None = None
    shared_memory: bool = False
    config_file: Path | None = None

    def to_config(self) -> Any:
        """Build a ``zenoh.Config``."""
        import zenoh

        conf = zenoh.Config.from_file(str(self.config_file)) if self.config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        elif not self.config_file:
            conf.insert_json5("listen/endpoints", "[]")
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        if self.multicast_scouting is not None or not self.config_file:
            # Off unless asked for here, or in the user's own config file.
            conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(self.multicast_scouting)))
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(self.shared_memory))
        if not self.config_file:
            conf.insert_json5("transport/link/tx/queue/size/data", str(DATA_TX_QUEUE_BATCHES))
            conf.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", str(WAIT_BEFORE_DROP_US))
        return conf

    def open(self) -> Any:
        """Open a ``zenoh.Session``. The caller must close it."""
        import zenoh

        return zenoh.open(self.to_config())


def listener(endpoint: str = DEFAULT_ENDPOINT) -> ZenohSettings:
    """Settings for the process that listens (the server, or ``demo``'s embedded peer)."""
    return ZenohSettings(listen=[endpoint])


def connector(endpoint: str = DEFAULT_ENDPOINT) -> ZenohSettings:
    """Settings for a process that connects to a listener (an agent, a test client)."""
    return ZenohSettings(connect=[endpoint])


def free_tcp_endpoint() -> str:
    """A loopback endpoint on a port that is free right now (for tests and benchmarks)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"tcp/127.0.0.1:{port}"
