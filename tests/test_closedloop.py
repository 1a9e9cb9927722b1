"""Closed-loop evaluation: models and the expert drive the same held-out sim episodes; metrics and report."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from server.closedloop.runner import episode_plan, run_closed_loop
from server.closedloop.episodes import EpisodeResult, Tick
from server.closedloop.metrics import aggregate, episode_metrics


def test_metrics_on_a_hand_made_trace() -> None:
    ep = EpisodeResult("model", "empty_room", 0, 4.0)
    # 1 m straight in 10 s at 0.1 m/s; a collision at t=5 (seen one tick after), then a take-over.
    for i in range(11):
        driver = "safety" if 6 <= i <= 7 else "model"
        ep.ticks.append(Tick(float(i), 0.1 * i, 0.0, 0.0, 0.1 if i < 3 else 0.0, driver, 1 if i >= 6 else 0, i == 6, i == 9))
    ep.interventions.append({"t": 6.0, "x": 0.6, "y": 0.0, "cause": "collision"})
    m = episode_metrics(ep)
    assert m["distance_m"] == pytest.approx(1.0) and m["driving_distance_m"] == pytest.approx(0.8)
    assert m["driving_collisions"] == 1 and m["interventions"] == 1 and m["time_stuck_s"] == pytest.approx(1.0)
    assert m["takeover_s"] == pytest.approx(2.0) and m["driving_s"] == pytest.approx(8.0)
    assert m["level_share"]["+0.1"] == pytest.approx(3 / 8) and m["level_share"]["+0.0"] == pytest.approx(5 / 8)
    a = aggregate([m, m])
    assert a["collisions_per_100m"] == pytest.approx(125.0)
    assert a["mean_distance_between_collisions_m"] == {"value": pytest.approx(0.8), "lower_bound": False}
    clean = aggregate([{**m, "driving_collisions": 0, "interventions": 0}])
    assert clean["collisions_per_100m"] == 0 and clean["mean_distance_between_interventions_m"]["lower_bound"]


def test_plan_skips_training_pairs() -> None:
    plan = episode_plan(["office", "corridor"], 4, 1000, {("corridor", 1001)})
    assert plan == [("office", 1000), ("corridor", 1002), ("office", 1003), ("corridor", 1004)]


def test_straight_model_and_expert_on_two_episodes(tmp_path: Path) -> None:
    from server.synthetic.run import make_run

    from robot_agent.safety import LINEAR_SPEED
    from robot_agent.sim.robot import CHASSIS_RADIUS
    from robot_agent.sim.world import SimWorld

    make_run(tmp_path / "runs" / "straight", "netgated", "tiny", omega=0.0)  # never steers: it must hit something
    # How far the chassis gets straight ahead from office seed 1018's spawn before it touches something.
    world = SimWorld("office", 1018)
    try:
        free = world.layout.ray_free_length(*world.pose(), CHASSIS_RADIUS)
    finally:
        world.close()
    assert free < 4.0  # an obstacle ahead, reached within the episode below
    s = run_closed_loop(["straight"], episodes=2, seconds=free / LINEAR_SPEED + 2.0, data_dir=tmp_path, worlds=["office"],
                        seed0=1018, out=tmp_path / "cl", noise=False, rate_hz=10)
    assert s["settings"]["plan"] == [("office", 1018), ("office", 1019)]
    model, expert = s["drivers"]["straight"], s["drivers"]["expert"]
    assert [e["seed"] for e in model["episodes"]] == [e["seed"] for e in expert["episodes"]] == [1018, 1019]
    first = model["episodes"][0]
    assert first["driving_collisions"] >= 1 and first["interventions"] >= 1 and first["takeover_s"] > 0
    assert first["level_share"]["+0.0"] == pytest.approx(1.0)
    a = model["aggregate"]
    assert a["collisions_per_100m"] > 0 and not a["mean_distance_between_collisions_m"]["lower_bound"]
    assert first["driving_distance_m"] == pytest.approx(free, abs=0.1)  # drove straight into it (0.05 m ray steps)
    e = expert["aggregate"]  # the expert on the same episodes avoids it
    assert e["collisions"] == 0 and e["interventions"] == 0 and e["driving_distance_m"] > 3.0
    assert e["level_share"]["+0.0"] < 1.0
    assert all(ep["speedup"] > 1.0 for ep in model["episodes"] + expert["episodes"])  # faster than real time
    html = (tmp_path / "cl" / "report.html").read_text()
    # Each collision the straight driver drove into is kept with where it touched the chassis.
    touched = [c for ep in s_episodes(tmp_path) for c in ep["contacts"] if c["driver"] == "model"]
    assert model["contacts"]["contacts"] == len(touched) == a["collisions"] >= 1
    assert all(-180.0 <= c["bearing_deg"] <= 180.0 and c["hit"] for c in touched)
    assert expert["contacts"]["contacts"] == 0
    # the rates, levels and contact-bearing charts and one figure per episode with both drivers side by side
    # (matplotlib, tests/test_closedloop_figures.py)
    assert html.count("<svg") == 5 and "collision" in html and "expert" in html
    assert "Where collisions touched the robot" in html and "with walls and obstacles" in html
    assert (tmp_path / "cl" / "figures" / "episode-00-office-1018.pdf").exists() and (tmp_path / "cl" / "figures.zip").exists()
    saved = json.loads((tmp_path / "cl" / "summary.json").read_text())
    assert saved["drivers"]["straight"]["aggregate"]["collisions"] == a["collisions"]
    assert json.loads((tmp_path / "runs" / "straight" / "closedloop.json").read_text())["report"].endswith("report.html")
    events = [json.loads(x) for x in (tmp_path / "cl" / "progress.jsonl").read_text().splitlines()]
    assert [ev["type"] for ev in events] == ["start"] + ["episode"] * 4 + ["end"]
    assert not math.isnan(a["speedup"])


def s_episodes(data_dir: Path) -> list[dict]:
    """The results of the episodes a suite kept under ``data_dir`` (server.closedloop.episode_store)."""
    return [json.loads(p.read_text())["result"] for p in sorted((data_dir / "cl" / "episodes").glob("*.json"))]


def test_an_episode_is_reproducible(tmp_path: Path) -> None:
    from robot_agent.autopilot import load_model
    from server.closedloop.episodes import run_episode
    from server.synthetic.run import make_run

    make_run(tmp_path / "r", "netconemb", "tiny", seed=2)  # random weights: steering depends on the images
    predictor = load_model(tmp_path / "r" / "export")
    a, b = (run_episode("office", 1003, 2.0, predictor=predictor, rate_hz=10) for _ in range(2))
    assert len(a.ticks) == len(b.ticks) > 15
    assert [(t.x, t.y, t.yaw, t.angular) for t in a.ticks] == [(t.x, t.y, t.yaw, t.angular) for t in b.ticks]


def test_eval_cli_closed_loop(tmp_path: Path) -> None:
    """``steerlab eval RUN --closed-loop`` drives the model and the expert and names the report."""
    from click.testing import CliRunner

    from server.cli import main
    from server.synthetic.run import make_run

    make_run(tmp_path / "runs" / "straight", "netgated", "tiny", omega=0.0)
    res = CliRunner().invoke(main, ["eval", "straight", "--closed-loop", "--episodes", "1", "--seconds", "3",
                                    "--worlds", "office", "--json", "--data-dir", str(tmp_path), "--backend", "openvino",
                                    "--figures", str(tmp_path / "figs"), "--format", "pdf"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)  # progress and the summary line are on stderr
    assert sorted(Path(p).name for p in summary["figure_files"]) == ["episode-00-office-1000.pdf", "rates.pdf",
                                                                     "steering-levels.pdf"]
    assert all(Path(p).read_bytes().startswith(b"%PDF-") for p in summary["figure_files"])
    assert set(summary["drivers"]) == {"straight", "expert"}
    assert summary["settings"]["backend"] == "openvino"
    assert "episodes [" in res.stderr and "episodes/s  ETA" in res.stderr
    assert res.stderr.splitlines()[-1].startswith("drove 2 episodes (2 driver(s)) in ")
    assert Path(summary["report"]).exists()
    missing = CliRunner().invoke(main, ["eval", "nope", "--closed-loop", "--data-dir", str(tmp_path)])
    assert missing.exit_code != 0 and "no run 'nope'" in missing.output
    two = CliRunner().invoke(main, ["eval", "a", "b", "--data-dir", str(tmp_path)])
    assert two.exit_code != 0 and "one RUN" in two.output


def test_extra_reference_experts_drive_the_same_episodes_seeing_only_their_view(tmp_path: Path) -> None:
    """``steerlab closedloop --expert-view camera-memory``: the full-view expert and one that sees only
    the camera's view and its last 5 s drive the same episode; kept episodes tell the two apart."""
    from click.testing import CliRunner

    from server.cli import main

    args = ["closedloop", "--episodes", "1", "--seconds", "3", "--worlds", "office", "--rate", "10", "--no-record",
            "--expert-view", "camera-memory", "--json", "--data-dir", str(tmp_path), "--out", str(tmp_path / "cl")]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert list(summary["drivers"]) == ["expert", "expert-camera-memory"]
    full, memory = (summary["drivers"][n]["episodes"][0] for n in ("expert", "expert-camera-memory"))
    assert (full["preset"], full["seed"]) == (memory["preset"], memory["seed"]) == ("office", 1000)
    assert memory["driving_distance_m"] > 0.2
    assert "expert-camera-memory" in summary["differ_from_expert"]
    kept = sorted(p.name for p in (tmp_path / "cl" / "episodes").glob("*.json"))
    assert kept == ["0000-expert-office-1000.json", "0001-expert-camera-memory-office-1000.json"]
    assert json.loads((tmp_path / "cl" / "episodes" / kept[1]).read_text())["identity"]["expert_view"] == "camera-memory"
    bad = CliRunner().invoke(main, ["closedloop", "--expert-view", "xray", "--data-dir", str(tmp_path)])
    assert bad.exit_code != 0 and "xray" in bad.output
    with pytest.raises(ValueError, match="extra reference experts"):
        run_closed_loop([], episodes=1, seconds=1.0, data_dir=tmp_path, worlds=["office"], expert_views=("full",))
