"""The closed-loop suite: held-out versioned episodes, intervals, determinism, recorded sessions, expert labels."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from server.closedloop.intervals import (
    differ,
    poisson_interval,
    rate_per_100m,
    wilson_interval,
)
from server.closedloop.suite import HELD_OUT_SEED0, SUITES, check_held_out, get_suite


def test_suites_are_held_out_and_long_enough() -> None:
    std, quick = get_suite("standard"), get_suite("quick")
    for s in (std, quick):
        assert all(seed >= HELD_OUT_SEED0 for _, seed in s.pairs) and len(set(s.pairs)) == len(s.pairs)
        assert {"crowd", "dark_hall"} <= set(s.worlds) and len(s.worlds) >= 3  # moving people, and a dark world
    assert std.nominal_m() >= 300 and std.tag == "standard@v1"
    with pytest.raises(ValueError, match="unknown suite"):
        get_suite("nope")
    with pytest.raises(ValueError, match="not held out"):
        check_held_out(quick, {quick.pairs[0]})
    assert set(SUITES) == {"standard", "quick"}


def test_exact_poisson_and_wilson_intervals() -> None:
    # Reference values: SciPy's chi2.ppf(0.025, 2k) / 2 and chi2.ppf(0.975, 2k + 2) / 2.
    for k, lo, hi in ((0, 0.0, 3.688879454), (1, 0.025317808, 5.571643391), (5, 1.623486390, 11.668332079),
                      (40, 28.576586442, 54.468646964)):
        got = poisson_interval(k)
        assert got[0] == pytest.approx(lo, abs=1e-6) and got[1] == pytest.approx(hi, abs=1e-6)
    r = rate_per_100m(2, 50.0)  # 2 collisions in 50 m: 4 per 100 m
    assert r["value"] == pytest.approx(4.0) and r["lo"] < 4.0 < r["hi"] and "Poisson" in r["method"]
    assert math.isnan(rate_per_100m(0, 0.0)["value"])
    w = wilson_interval(3, 10)
    assert w["value"] == 0.3 and w["lo"] == pytest.approx(0.10779, abs=1e-4) and w["hi"] == pytest.approx(0.60322, abs=1e-4)
    assert differ(rate_per_100m(0, 300.0), rate_per_100m(40, 300.0))  # 0 vs 13 per 100 m over 300 m: apart
    assert not differ(rate_per_100m(0, 6.0), rate_per_100m(2, 6.0))  # 6 m of driving tells nothing apart


@pytest.mark.timeout(600)
def test_the_expert_drives_the_same_episodes_every_time(tmp_path: Path) -> None:
    """Determinism: the quick suite's expert, recorded in two processes, then inline unrecorded."""
    from server.closedloop.runner import run_closed_loop

    a = run_closed_loop([], data_dir=tmp_path / "a", suite="quick", workers=2, out=tmp_path / "a" / "cl")
    b = run_closed_loop([], data_dir=tmp_path / "b", suite="quick", workers=1, record=False, out=tmp_path / "b" / "cl")
    ea, eb = a["drivers"]["expert"]["episodes"], b["drivers"]["expert"]["episodes"]
    assert [(e["preset"], e["seed"]) for e in ea] == [tuple(p) for p in get_suite("quick").pairs]
    for x, y in zip(ea, eb):
        for k in ("ticks", "distance_m", "driving_collisions", "interventions", "level_share", "time_stuck_s"):
            assert x[k] == y[k], k
    assert all(e["session_id"] for e in ea) and not any(e["session_id"] for e in eb)
    assert a["suite"]["tag"] == "quick@v1" and "Poisson" in a["intervals"]["rate"]
    # Per world kind: the quick suite's three kinds, which add up to the whole; a figure and a table.
    worlds = a["drivers"]["expert"]["by_world"]
    assert list(worlds) == ["office", "crowd", "dark_hall"] and all(w["episodes"] == 1 for w in worlds.values())
    assert sum(w["driving_distance_m"] for w in worlds.values()) == pytest.approx(a["drivers"]["expert"]["aggregate"]["driving_distance_m"])
    manifest = json.loads((tmp_path / "a" / "cl" / "figures" / "figures.json").read_text())
    assert [f["name"] for f in manifest][:3] == ["rates", "rates-by-world", "steering-levels"]
    assert "By world kind" in (tmp_path / "a" / "cl" / "report.html").read_text()

    # Resume: run again into b's folder with one kept episode gone; only that one is driven again.
    kept = sorted((tmp_path / "b" / "cl" / "episodes").glob("*.json"))
    assert len(kept) == 3
    untouched = {p: p.stat().st_mtime_ns for p in (kept[0], kept[2])}
    kept[1].unlink()
    events: list[dict] = []
    c = run_closed_loop([], data_dir=tmp_path / "b", suite="quick", workers=1, record=False, out=tmp_path / "b" / "cl",
                        progress=events.append)
    assert events[0]["type"] == "start" and events[0]["resumed"] == 2 and c["resumed_episodes"] == 2
    assert [(e["preset"], e["seed"]) for e in events if e["type"] == "episode"] == [tuple(get_suite("quick").pairs[1])]
    for x, y in zip(eb, c["drivers"]["expert"]["episodes"]):
        for k in ("ticks", "distance_m", "driving_collisions", "interventions", "level_share", "time_stuck_s"):
            assert x[k] == y[k], k
    # The two kept episodes were read, not written again; the driven one was kept anew.
    assert {p: p.stat().st_mtime_ns for p in untouched} == untouched and kept[1].exists()
    assert "kept from an earlier run" in (tmp_path / "b" / "cl" / "report.html").read_text()


def test_a_kept_episode_is_reused_only_with_the_same_settings(tmp_path: Path) -> None:
    from server.closedloop import episode_store
    from server.closedloop.episodes import EpisodeResult, Tick
    from server.closedloop.pool import EpisodeTask

    export = tmp_path / "run-a" / "export"
    export.mkdir(parents=True)
    card = {"run": "run-a", "arch": "netgated", "params": 10, "checkpoint_epoch": 3, "best_val_loss": 0.01}
    (export / "model_card.json").write_text(json.dumps(card))
    task = EpisodeTask(driver="run-a", preset="office", seed=1000, seconds=10.0, export=str(export), backend="onnx")
    ep = EpisodeResult("model", "office", 1000, 10.0, ticks=[Tick(0.0, 1.0, 2.0, 0.5, 0.1, "model", 0, False, False)],
                       interventions=[{"t": 1.0, "x": 1.0, "y": 2.0, "cause": "collision"}], wall_s=3.5, model_ms=2.0,
                       session_id="s1")
    episode_store.save(tmp_path, 4, task, ep)
    assert episode_store.load(tmp_path, 4, task) == ep
    assert episode_store.load(tmp_path, 5, task) is None  # another episode of the plan
    for change in ({"backend": "openvino"}, {"seconds": 20.0}, {"noise": False}, {"beta": 0.5}, {"export": "/y/export"}):
        assert episode_store.load(tmp_path, 4, EpisodeTask(**{**task.__dict__, **change})) is None, change
    (export / "model_card.json").write_text(json.dumps({**card, "run": "run-a", "tool": "re-exported"}))
    assert episode_store.load(tmp_path, 4, task) == ep  # the same weights exported again
    (export / "model_card.json").write_text(json.dumps({**card, "checkpoint_epoch": 9, "best_val_loss": 0.005}))
    assert episode_store.load(tmp_path, 4, task) is None  # retrained: driven again
    episode_store.path_for(tmp_path, 4, task).write_text("{not json")
    assert episode_store.load(tmp_path, 4, task) is None  # unreadable: driven again, not a crash


def test_episodes_are_sessions_with_expert_labels_and_take_over_markers(tmp_path: Path) -> None:
    """A model that never steers hits an obstacle; its episode is a session the viewer and the builder use."""
    from server.catalog import Catalog
    from server.catalog import sessions as S
    from server.closedloop.runner import run_closed_loop
    from server.synthetic.run import make_run
    from server.curate.library import Library
    from server.synthetic.session import record_session
    from server.datasets.build import BuildConfig, BuildError, build_dataset
    from server.settings import DataDir

    make_run(tmp_path / "runs" / "straight", "netgated", "tiny", omega=0.0)
    # office seed 1018 spawns the robot 1.55 m in front of an obstacle: a collision at about 14 s, a take-over
    # (turn until clear, 3 s of the expert) and the hand-back before 24 s.
    s = run_closed_loop(["straight"], episodes=1, seconds=24.0, data_dir=tmp_path, worlds=["office"], seed0=1018,
                        out=tmp_path / "cl", noise=False, rate_hz=10, expert=False, workers=1, tags={"purpose": "test"})
    ep = s["drivers"]["straight"]["episodes"][0]
    assert ep["driving_collisions"] >= 1 and ep["interventions"] >= 1
    paths = DataDir(tmp_path).ensure()
    cat = Catalog(paths.catalog)
    row = S.get(cat, ep["session_id"])
    assert row.status == "complete" and row.world == "office" and row.seed == 1018
    assert {k: row.metadata[k] for k in ("suite", "driver", "episode", "purpose")} == {
        "suite": "custom@v0", "driver": "straight", "episode": 0, "purpose": "test"}
    assert row.frames == ep["ticks"] + 1  # every tick's frame, none lost (plus the one after the last tick)
    lib = Library(paths, cat)
    idx = lib.index(row)
    expert = idx.arrays["expert_angular"]
    assert np.isfinite(expert).all() and np.abs(expert).max() > 0  # the expert would have steered ...
    auto = idx.mode == 2
    assert auto.any() and np.all(idx.angular[auto] == 0.0)  # ... while the model drove straight on
    assert [d["id"] for d in lib.list_view(q="custom@v0 straight")] == [row.id]  # the Sessions page's search
    marks = lib.timeline(row)["markers"]
    kinds = [m["type"] for m in marks]
    assert "collision" in kinds and "takeover" in kinds and "handback" in kinds
    takeover = next(m for m in marks if m["type"] == "takeover")
    assert takeover["detail"]["cause"] == "collision" and 12.0 < takeover["t_s"] < 16.0  # on the sim's clock
    # The builder labels with the expert's actions, autopilot frames included, and records it.
    ds = build_dataset(lib, BuildConfig(sessions=[row.id], label="expert", split="random"))
    frames = np.load(paths.datasets / ds.id / "frames.npz")["frame"]
    assert np.load(paths.datasets / ds.id / "labels.npy") == pytest.approx(expert[frames].astype(np.float32))
    assert ds.card["label"] == "expert" and ds.card["build_config"]["label"] == "expert"
    assert set(ds.card["frames_kept"]["modes"]) == {"teleop", "autopilot"} and auto[frames].any()
    plain = record_session(paths, cat, 30, seed=4)  # recorded without a sim expert
    with pytest.raises(BuildError, match="carries no expert labels"):
        build_dataset(lib, BuildConfig(sessions=[row.id, plain], label="expert"))
    with pytest.raises(BuildError, match="unknown label"):
        build_dataset(lib, BuildConfig(sessions=[row.id], label="oracle"))
    html = (tmp_path / "cl" / "report.html").read_text()
    assert "95% CI" in html and ep["session_id"] in html


def test_an_episode_kept_with_one_expert_view_is_not_reused_for_another() -> None:
    from server.closedloop.episode_store import identity
    from server.closedloop.pool import EpisodeTask

    full = EpisodeTask(driver="expert", preset="office", seed=1000, seconds=10.0)
    camera = EpisodeTask(driver="expert", preset="office", seed=1000, seconds=10.0, expert_view="camera")
    assert identity(full) != identity(camera)
    assert "expert_view" not in identity(full)  # episodes kept before the option existed still match
