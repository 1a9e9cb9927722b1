"""``steerlab sessions``: list/show on a real catalog, and unattended recording over real Zenoh."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from click.testing import CliRunner
from mcap.reader import make_reader

from robot_agent.protocol import Mode
from server.catalog import Catalog
from server.catalog import sessions as db
from server.cli import main
from server.recording import RecordingManager
from server.recording import ros2msgs as m
from server.recording.collect import CollectConfig, collect
from server.recording.summary import scan
from server.synthetic.framesets import framesets
from server.settings import DataDir


def record_some(data_dir: Path, robots: list[str]) -> list[str]:
    paths = DataDir(data_dir).ensure()
    catalog = Catalog(paths.catalog)
    rec = RecordingManager(paths, catalog)
    ids = []
    for i, robot in enumerate(robots):
        ids.append(rec.start(robot, {"world": "office", "operator": "ada", "seed": i}))
        for fs in framesets(3 + i):
            rec.on_frameset(robot, fs, 0)
        rec.stop(robot)
    catalog.close()
    return ids


def test_list_and_show(data_dir: Path) -> None:
    ids = record_some(data_dir, ["sim1", "sim2"])
    run = CliRunner().invoke
    res = run(main, ["sessions", "list", "--data-dir", str(data_dir)])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert lines[0].split()[:4] == ["ID", "STATUS", "FRAMES", "LOST"]
    assert [ln.split()[0] for ln in lines[1:]] == sorted(ids, reverse=True)  # newest first
    assert lines[1].split()[1:3] == ["complete", "4"]

    res = run(main, ["sessions", "list", "--data-dir", str(data_dir), "--robot-id", "sim1", "--json"])
    rows = json.loads(res.output)
    assert [r["id"] for r in rows] == [ids[0]] and rows[0]["frames"] == 3 and rows[0]["lost"] == 0

    res = run(main, ["sessions", "show", "--data-dir", str(data_dir), ids[1][:-2]])  # a unique prefix
    assert res.exit_code == 0, res.output
    assert f"session      {ids[1]}" in res.output and "frames       4" in res.output
    assert str(data_dir / "recordings" / f"{ids[1]}.mcap") in res.output
    res = run(main, ["sessions", "show", "--data-dir", str(data_dir), "--json", ids[0]])
    assert json.loads(res.output)["seed"] == 0

    assert run(main, ["sessions", "show", "--data-dir", str(data_dir), "nope"]).exit_code != 0
    common = ids[0][: min(i for i in range(len(ids[0])) if ids[0][i] != ids[1][i])]
    res = run(main, ["sessions", "show", "--data-dir", str(data_dir), common])
    assert res.exit_code != 0 and "matches 2 sessions" in res.output


class Circle:
    """A command source that always turns left: enough to drive the sim without the expert."""

    name = "circle"

    def propose(self, frame: Any, now_ns: int) -> tuple[float, float, Mode]:
        return 0.1, 0.2, Mode.TELEOP


def test_collect_over_zenoh_with_the_sim(data_dir: Path) -> None:
    from robot_agent.sim import build_sim

    def build(cfg: CollectConfig) -> tuple[Any, Any, Any, Any]:
        camera, drive, world = build_sim(cfg.world, cfg.seed, realtime=False, camera_hz=cfg.rate_hz)
        return camera, drive, world, Circle()

    paths = DataDir(data_dir).ensure()
    catalog = Catalog(paths.catalog)
    rec = RecordingManager(paths, catalog)
    seen: list[dict] = []
    cfg = CollectConfig(seconds=1.5, world="empty_room", seed=2, speed=0, rate_hz=30)
    summary = collect(rec, cfg, progress=seen.append, build=build)
    assert summary is not None and summary["status"] == "complete"
    # Faster than real time: exactly seconds x rate frames, from seq 1, none lost.
    assert summary["frames"] == 45 and summary["lost_overflow"] == 0 and summary["lost_gap"] == 0
    facts = scan(paths.root / summary["path"])
    assert facts.frames == 45 and (facts.first_seq, facts.last_seq) == (1, 45)
    assert summary["label_histogram"]["0.2"] >= summary["frames"] - 3  # the applied command, as labels
    assert seen and seen[-1]["session_id"] == summary["id"]
    row = db.get(catalog, summary["id"])
    assert (row.world, row.seed, row.operator, row.metadata["collector"]) == ("empty_room", 2, "expert", "steerlab sessions record")
    assert row.metadata["expert_view"] == "full"  # what the expert perceived is part of the record
    with open(paths.root / row.path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
        counts = {ch.topic: stats.channel_message_counts[cid] for cid, ch in make_reader(f).get_summary().channels.items()}
    assert counts[m.TOPIC_COLOR] == counts[m.TOPIC_DEPTH] == row.frames
    assert counts[m.TOPIC_STATE] >= 10  # states over Zenoh, ~10 Hz
    catalog.close()


def test_record_command_with_the_expert(data_dir: Path) -> None:
    res = CliRunner().invoke(
        main,
        ["sessions", "record", "--data-dir", str(data_dir), "--minutes", "0.02", "--world", "empty_room",
         "--speed", "0", "--seed", "1"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "status       complete" in res.output and "labels       -0.3:" in res.output
    assert "recording empty_room [" in res.stderr and "36/36 frames 100%" in res.stderr
    assert res.stderr.splitlines()[-1].startswith("recorded ") and ": 36 frames, " in res.stderr.splitlines()[-1]
    catalog = Catalog(data_dir / "catalog.db")
    (row,) = db.list_sessions(catalog)
    assert row.world == "empty_room" and row.metadata["speed"] == 0.0
    facts = scan(data_dir / row.path)
    assert facts.frames == row.frames == 36 and (facts.first_seq, facts.last_seq) == (1, 36)  # 1.2 s at 30 Hz
    catalog.close()


def test_the_group_includes_the_curation_commands(data_dir: Path) -> None:
    res = CliRunner().invoke(main, ["sessions", "--help"])
    assert res.exit_code == 0
    listed = {ln.split()[0] for ln in res.output.split("Commands:")[1].splitlines() if ln.strip()}
    assert {"record", "list", "show", "export", "delete", "edit"} <= listed
    res = CliRunner().invoke(main, ["sessions", "delete", "--data-dir", str(data_dir), "zzz"])
    assert res.exit_code != 0 and "no session" in res.output


def test_the_expert_view_reaches_the_expert_that_drives_the_collection() -> None:
    from server.recording.collect import build_sim_with_expert

    camera, drive, world, source = build_sim_with_expert(CollectConfig(seconds=1.0, world="empty_room", expert_view="camera"))
    try:
        assert source.expert.view == "camera"
    finally:
        world.close()
