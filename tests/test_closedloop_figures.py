"""The closed-loop report's and the DAgger curve's figures are matplotlib figures: inlined in the
HTML, saved as SVG, PDF and 300 dpi PNG, zipped, with axis labels, the world and the markers."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from server.closedloop.curve import curve_svg, write_curve_report
from server.closedloop.episodes import EpisodeResult, Tick
from server.closedloop.figures import closedloop_figures, curve_figure
from server.closedloop.metrics import aggregate, episode_metrics
from server.closedloop.report import FIGURES_ZIP, write_report


def _episode(driver: str, collide: bool) -> EpisodeResult:
    """2 m straight in empty_room; optionally a collision at tick 6 and a take-over after it."""
    ep = EpisodeResult(driver, "empty_room", 0, 4.0)
    for i in range(21):
        who = "safety" if collide and 7 <= i <= 9 else driver
        ep.ticks.append(Tick(i * 0.2, -1.0 + 0.1 * i, 0.05 * i, 0.0, 0.0, who, 1 if collide and i >= 6 else 0, False, False))
    if collide:
        ep.interventions.append({"t": 1.4, "x": -0.3, "y": 0.35, "cause": "collision"})
    return ep


@pytest.fixture
def drove() -> tuple[dict, dict]:
    episodes = {"m1": [_episode("model", True)], "expert": [_episode("expert", False)]}
    drivers = {}
    for name, eps in episodes.items():
        per = [episode_metrics(e) for e in eps]
        drivers[name] = {"model": None, "aggregate": aggregate(per), "episodes": per}
    summary = {"settings": {"episodes": 1, "seconds": 4.0, "worlds": ["empty_room"], "seed0": 0, "delay_ticks": 1, "rate_hz": 5.0,
                            "takeover_s": 3.0, "workers": 1},
               "drivers": drivers, "differ_from_expert": {}, "intervals": {}, "suite": None}
    return summary, episodes


def test_the_report_inlines_matplotlib_figures_and_offers_them_for_download(drove: tuple[dict, dict], tmp_path: Path) -> None:
    summary, episodes = drove
    html = write_report(tmp_path, summary, episodes).read_text()
    manifest = json.loads((tmp_path / "figures" / "figures.json").read_text())
    assert [f["name"] for f in manifest] == ["steering-levels", "episode-00-empty_room-0"]
    assert html.count("<svg") == 2 and html.count("Matplotlib") >= 2 and "<polyline" not in html
    for label in ("x (m)", "y (m)", "share of driving time (%)", "steering level, angular velocity (rad/s)", "collision",
                  "take-over", "driver under test", "safety operator (take-over)"):
        assert label in html, label
    assert f'href="{FIGURES_ZIP}"' in html
    names = set(zipfile.ZipFile(tmp_path / FIGURES_ZIP).namelist())
    assert {f"{tmp_path.name}-figures/{f['name']}.{x}" for f in manifest for x in ("svg", "pdf", "png")} == names
    from matplotlib.image import imread

    png = imread(io.BytesIO((tmp_path / "figures" / "episode-00-empty_room-0.png").read_bytes()))
    assert png.shape[1] >= 2 * 3.4 * 300 - 2 and float(png[0, 0, :3].min()) == 1.0  # two panels at 300 dpi, white
    assert (tmp_path / "figures" / "steering-levels.pdf").read_bytes().startswith(b"%PDF")


def test_an_episode_panel_shows_the_world_the_path_and_the_markers(drove: tuple[dict, dict]) -> None:
    summary, episodes = drove
    fig = closedloop_figures(summary, episodes)[1]
    model_ax, expert_ax = fig.figure.axes
    assert len(model_ax.patches) >= 4  # the room's walls as outlines
    marks = {ln.get_marker(): len(ln.get_xdata()) for ln in model_ax.lines if ln.get_linestyle() == "None"}
    assert marks == {"o": 1, "^": 1, "x": 1}  # start, one take-over, one collision
    assert {ln.get_color() for ln in model_ax.lines if ln.get_linestyle() != "None"} == {"#1f77b4", "#ff7f0e"}
    assert "x" not in {ln.get_marker() for ln in expert_ax.lines}
    assert model_ax.get_xlim() == expert_ax.get_xlim() and model_ax.get_aspect() == 1.0


def test_the_dagger_curve_has_error_bars_and_the_expert_band(tmp_path: Path) -> None:
    def ci(v: float, lo: float, hi: float) -> dict:
        return {"value": v, "lo": lo, "hi": hi}

    points = [{"iteration": 0, "run": "r0", "beta": None, "distance_m": 30.0, "collisions_per_100m": ci(10.0, 4.0, 20.0),
               "interventions_per_100m": ci(12.0, 5.0, 22.0), "collision_free_share": ci(0.3, 0.1, 0.6)},
              {"iteration": 1, "run": "r1", "beta": 0.5, "distance_m": 31.0, "collisions_per_100m": ci(3.0, 0.6, 9.0),
               "interventions_per_100m": ci(3.0, 0.6, 9.0), "collision_free_share": ci(0.6, 0.3, 0.8)},
              {"iteration": 2, "run": "r2", "beta": 0.25, "distance_m": 0.0,
               "collisions_per_100m": ci(float("nan"), float("nan"), float("nan")),
               "interventions_per_100m": ci(float("nan"), float("nan"), float("nan")), "collision_free_share": None}]
    expert = {"collisions_per_100m": ci(0.0, 0.0, 3.7), "distance_m": 99.0}
    fig = curve_figure(points, expert)
    (ax,) = fig.figure.axes
    bars = [c for c in ax.containers if type(c).__name__ == "ErrorbarContainer"]
    assert len(bars) == 1
    line, _, (segments,) = bars[0]
    assert list(line.get_xdata()) == [0, 1]  # the iteration with nothing measured is left out
    assert np.allclose(segments.get_segments()[1], [[1, 0.6], [1, 9.0]])  # its interval, not a symmetric guess
    assert ax.get_xlabel().startswith("DAgger iteration") and ax.get_ylabel() == "collisions per 100 m"
    assert "expert, 95% interval" in [t.get_text() for t in ax.get_legend().get_texts()]
    svg = curve_svg(points, expert)
    assert svg.lstrip().startswith("<?xml") and "DAgger iteration" in svg and "Matplotlib" in svg
    state = {"id": "dagger-x", "status": "done", "expert": expert, "iterations": [{**p, "point": p, "dataset": None, "sessions": []}
                                                                                 for p in points],
             "config": {"from_run": "r0", "iterations": 2, "rollouts": 1, "seconds": 4.0, "worlds": [], "epochs": 1},
             "suite": {"tag": "quick@v1", "description": "d", "worlds": ["office"]}, "beta_schedule": "beta"}
    write_curve_report(state, tmp_path / "report.html")
    html = (tmp_path / "report.html").read_text()
    assert html.count("<svg") == 1 and "error bars" in html
    assert (tmp_path / "figures" / "dagger-curve.pdf").read_bytes().startswith(b"%PDF")


def test_a_run_of_a_chain_has_the_curve_among_its_report_figures(tmp_path: Path) -> None:
    from server.learn import report
    from server.synthetic.dataset import make_evaluated_run

    run = make_evaluated_run(tmp_path / "runs" / "it1", "netgated", epochs=2, n_test=20)
    curve = [{"iteration": 0, "run": "a", "collisions_per_100m": {"value": 5.0, "lo": 1.0, "hi": 12.0}}]
    (run / "dagger.json").write_text(json.dumps({"id": "d", "curve": curve, "expert": None}))
    report.write_report(run)
    manifest = json.loads((run / "plots" / "figures.json").read_text())
    assert manifest[-1]["name"] == "dagger-curve" and (run / "plots" / "dagger-curve.png").exists()
    assert "DAgger: collisions per 100 m per iteration" in (run / "report.html").read_text()
