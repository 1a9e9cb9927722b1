"""The allocator tuning that keeps the server's memory flat (server/memory.py), and the Zenoh
defaults that keep frames from being dropped on a busy machine (robot_agent/zenoh_config.py)."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest

from robot_agent.zenoh_config import DATA_TX_QUEUE_BATCHES, ZenohSettings, listener
from server import memory

glibc = pytest.mark.skipif(memory.glibc() is None, reason="malloc_trim and mallopt are glibc's")


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@glibc
def test_trim_returns_memory_a_thread_freed_but_glibc_kept() -> None:
    """The soak's pattern: a thread allocates frame-sized buffers and frees most of them, a few
    stay alive in between, so the free memory cannot be trimmed from the top of the arena."""
    kept: list[bytes] = []

    def churn() -> None:
        blocks = [b"\x01" * 100_000 for _ in range(600)]  # 60 MB, written, below the mmap threshold
        kept.extend(blocks[9::10])  # every tenth stays: the arena cannot shrink from its top
        blocks.clear()

    memory.trim()
    t = threading.Thread(target=churn)
    t.start()
    t.join()
    before = _rss_mb()
    assert memory.trim() is True
    after = _rss_mb()
    assert before - after > 20, (before, after)
    assert len(kept) == 60


@glibc
def test_arena_cap_applies_and_zero_leaves_the_default() -> None:
    assert memory.tune_allocator(0) is False
    assert memory.tune_allocator(memory.DEFAULT_ARENA_MAX) is True


@glibc
def test_trimmer_runs_until_stopped() -> None:
    t = memory.Trimmer(period_s=0.01).start()
    try:
        for _ in range(3):
            assert t.trimmed.wait(10), "no trim within 10 s"
            t.trimmed.clear()
        assert t.trims >= 3
    finally:
        t.stop()
    n = t.trims
    assert not t._thread.is_alive()
    assert t.trims == n


def test_frames_get_a_deeper_tx_queue_unless_a_config_file_says_otherwise(tmp_path: Path) -> None:
    sizes = json.loads(listener("tcp/127.0.0.1:7447").to_config().get_json("transport/link/tx/queue/size"))
    assert sizes["data"] == DATA_TX_QUEUE_BATCHES > 2
    assert sizes["data_high"] == 2  # state and commands keep Zenoh's default
    own = tmp_path / "z.json5"
    own.write_text('{mode: "peer", scouting: {multicast: {enabled: false}}, '
                   'transport: {link: {tx: {queue: {size: {data: 3}}}}}}')
    sizes = json.loads(ZenohSettings(config_file=own).to_config().get_json("transport/link/tx/queue/size"))
    assert sizes["data"] == 3
