"""Faster-than-real-time collection is deterministic, and every frame carries the expert's label.

Two collections with the same world, seed and length, over real Zenoh on loopback into real
MCAP files, must hold the same frames: the same images, byte for byte, and the same labels.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from server.catalog import Catalog
from server.curate.frames import MODES, load_index
from server.recording import RecordingManager
from server.recording import ros2msgs as m
from server.recording.collect import CollectConfig, collect
from server.settings import DataDir


def _collect(root: Path) -> tuple[dict[str, Any], Path]:
    paths = DataDir(root).ensure()
    catalog = Catalog(paths.catalog)
    try:
        cfg = CollectConfig(seconds=2.0, world="office", seed=1, speed=0, rate_hz=10, expert_noise=0.1)
        summary = collect(RecordingManager(paths, catalog), cfg)
    finally:
        catalog.close()
    assert summary is not None and summary["status"] == "complete"
    return summary, paths.root / summary["path"]


def _content(path: Path) -> tuple[list[bytes], list[bytes], list[tuple[Any, ...]]]:
    color, depth, info = [], [], []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = [(ch.topic, r) for _, ch, _, r in reader.iter_decoded_messages(topics=[m.TOPIC_COLOR, m.TOPIC_DEPTH, m.TOPIC_FRAME])]
    for topic, r in decoded:
        if topic == m.TOPIC_COLOR:
            color.append(bytes(r.data))
        elif topic == m.TOPIC_DEPTH:
            depth.append(bytes(r.data))
        else:
            info.append((r.frame_seq, r.cmd_seq, r.linear, r.angular, r.mode, r.expert_angular))
    return color, depth, info


def test_the_same_commands_record_the_same_frames_and_labels(tmp_path: Path) -> None:
    a, path_a = _collect(tmp_path / "a")
    b, path_b = _collect(tmp_path / "b")
    assert a["frames"] == b["frames"] == 20  # 2 s at 10 frames/s, exactly
    assert a["lost_gap"] == a["lost_overflow"] == b["lost_gap"] == b["lost_overflow"] == 0
    color_a, depth_a, info_a = _content(path_a)
    color_b, depth_b, info_b = _content(path_b)
    assert len(color_a) == len(depth_a) == len(info_a) == 20
    assert [i[0] for i in info_a] == list(range(1, 21))
    assert info_a == info_b
    assert color_a == color_b and depth_a == depth_b


def test_every_frame_carries_the_experts_label(tmp_path: Path) -> None:
    summary, path = _collect(tmp_path)
    idx = load_index(path, None)
    expert = idx.expert_angular
    assert idx.n == 20 and np.isfinite(expert).all()
    assert set(np.round(expert, 1)) <= {round(0.1 * k, 1) for k in range(-3, 4)}
    # The expert drives here, so what it would do and what was applied mostly agree; the
    # applied label lags (reaction delay) and carries the operator noise, so not always.
    assert (idx.mode == MODES.index("teleop")).sum() >= 18
    assert not math.isnan(float(expert[0]))
