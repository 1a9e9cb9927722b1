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
    assert [f["name"] for f in manifest] == ["rates", "steering-levels", "episode-00-empty_room-0"]
    assert html.count("<svg") == 3 and html.count("Matplotlib") >= 3 and "<polyline" not in html
    for label in ("x (m)", "y (m)", "share of driving time (%)", "steering level, angular velocity (rad/s)", "collision",
                  "take-over", "driver under test", "safety operator (take-over)", "collisions per 100 m",
                  "interventions per 100 m", "collision-free episodes (%)"):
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
    fig = closedloop_figures(summary, episodes)[2]
    model_ax, expert_ax = fig.figure.axes
    assert len(model_ax.patches) >= 4  # the room's walls as outlines
    marks = {ln.get_marker(): len(ln.get_xdata()) for ln in model_ax.lines if ln.get_linestyle() == "None"}
    assert marks == {"o": 1, "^": 1, "x": 1}  # start, one take-over, one collision
    assert {ln.get_color() for ln in model_ax.lines if ln.get_linestyle() != "None"} == {"#1f77b4", "#ff7f0e"}
    assert "x" not in {ln.get_marker() for ln in expert_ax.lines}
    assert model_ax.get_xlim() == expert_ax.get_xlim() and model_ax.get_aspect() == 1.0


def test_the_rates_figure_has_each_drivers_interval_as_error_bars(drove: tuple[dict, dict]) -> None:
    summary, episodes = drove
    fig = closedloop_figures(summary, episodes)[0]
    assert fig.name == "rates"
    coll, _, share = fig.figure.axes
    assert [t.get_text() for t in coll.get_yticklabels()] == ["m1", "expert"]
    bars = [c for c in coll.containers if type(c).__name__ == "ErrorbarContainer"]
    a = summary["drivers"]["m1"]["aggregate"]["collisions_per_100m_ci"]
    (segments,) = bars[0][2]
    assert np.allclose(segments.get_segments()[0], [[a["lo"], 0], [a["hi"], 0]])  # the exact interval, not a guess
    assert coll.get_xlabel() == "collisions per 100 m" and share.get_xlabel() == "collision-free episodes (%)"
    s = summary["drivers"]["expert"]["aggregate"]["collision_free_share_ci"]
    (segments,) = [c for c in share.containers if type(c).__name__ == "ErrorbarContainer"][1][2]
    assert np.allclose(segments.get_segments()[0], [[100 * s["lo"], 1], [100 * s["hi"], 1]])


def _valid_figure_files(files: list[Path], formats: tuple[str, ...]) -> None:
    """Every file parses as what its suffix says: SVG (XML with an svg root), PDF, PNG at 300 dpi."""
    import xml.etree.ElementTree as ET

    from PIL import Image

    assert files and {p.suffix.lstrip(".") for p in files} == set(formats)
    for p in files:
        data = p.read_bytes()
        if p.suffix == ".svg":
            assert ET.fromstring(data).tag == "{http://www.w3.org/2000/svg}svg", p
        elif p.suffix == ".pdf":
            assert data.startswith(b"%PDF-") and b"%%EOF" in data[-64:], p
        else:
            with Image.open(p) as im:
                im.verify()
                assert im.format == "PNG" and round(im.info["dpi"][0]) == 300, (p, im.info)


def test_closedloop_cli_writes_the_figures_to_a_folder_and_refuses_a_bad_one(tmp_path: Path) -> None:
    """``steerlab closedloop --figures DIR``: the report's figures land in DIR and are printed; a
    bad DIR is one line, before any episode is driven."""
    from click.testing import CliRunner

    from server.cli import main

    drive = ["closedloop", "--episodes", "1", "--seconds", "2", "--worlds", "empty_room", "--no-record", "--workers", "1",
             "--data-dir", str(tmp_path / "data")]
    (tmp_path / "a-file").write_text("x")
    for bad, said in ((tmp_path / "a-file", "is a file"), (tmp_path / "a-file" / "sub", "cannot create the folder")):
        res = CliRunner().invoke(main, [*drive, "--figures", str(bad)])
        assert res.exit_code == 1 and said in res.output and len(res.output.strip().splitlines()) == 1, res.output
        assert "Traceback" not in res.output
    assert not (tmp_path / "data" / "closedloop").exists()  # refused before driving
    res = CliRunner().invoke(main, [*drive, "--format", "pdf,gif", "--figures", str(tmp_path / "f")])
    assert res.exit_code == 2 and "unknown figure format gif" in res.output

    res = CliRunner().invoke(main, [*drive, "--figures", str(tmp_path / "paper" / "figs")])
    assert res.exit_code == 0, res.output
    printed = [Path(line.split(": ", 1)[1]) for line in res.stdout.splitlines() if line.startswith("figure: ")]
    out = tmp_path / "paper" / "figs"
    assert sorted(printed) == sorted(out.iterdir()) and len(printed) == 3 * 3  # rates, levels, one episode
    assert {p.stem for p in printed} == {"rates", "steering-levels", "episode-00-empty_room-1000"}
    _valid_figure_files(printed, ("svg", "pdf", "png"))
    assert res.stderr.splitlines()[-1].endswith(f"; 9 figure files in {out}")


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


def test_a_runs_report_draws_its_closed_loop_rates_beside_the_table(drove: tuple[dict, dict], tmp_path: Path) -> None:
    from server.learn import report
    from server.synthetic.dataset import make_evaluated_run

    summary, _ = drove
    run = make_evaluated_run(tmp_path / "runs" / "m1", "netgated", epochs=2, n_test=20)
    (run / "closedloop.json").write_text(json.dumps({**summary["drivers"]["m1"], "expert": summary["drivers"]["expert"]["aggregate"],
                                                     "report": str(tmp_path / "cl" / "report.html")}))
    html = report.write_report(run).read_text()
    manifest = json.loads((run / "plots" / "figures.json").read_text())
    assert "closedloop-rates" in [f["name"] for f in manifest] and (run / "plots" / "closedloop-rates.pdf").exists()
    section = html[html.index("<h2>Closed loop"):]
    assert "collisions per 100 m" in section and "<svg" in section and "collision-free episodes (%)" in section
