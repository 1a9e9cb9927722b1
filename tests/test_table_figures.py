"""The figures of Table 3 (the ablation) and of the error per steering level: written with the
run's other figures in SVG, PDF and 300 dpi PNG, drawing exactly the numbers of metrics.json,
placed under their tables in report.html and the comparison, and served by the run and compare
routes (no 5xx for bad ids or names); the run's stamp changes when closedloop.json does."""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.learn import figures as F
from server.learn import metrics as M
from server.learn import report
from server.plots import write_figures
from server.synthetic.dataset import make_evaluated_run


@pytest.fixture
def runs(tmp_path: Path) -> list[Path]:
    """A run scored today (both zeroing spaces, R²) and one scored by an older steerlab."""
    return [make_evaluated_run(tmp_path / "runs" / "a", "netconemb", seed=1, scoring=2),
            make_evaluated_run(tmp_path / "runs" / "b", "netgated", seed=2)]


def _bars(fig: F.Fig, ylabel: str, label: str) -> list[float]:
    """Heights of the bars of series ``label`` on the axes headed ``ylabel``, NaN where none is drawn."""
    for ax in fig.figure.axes:
        for c in ax.containers if ax.get_ylabel() == ylabel else ():
            if c.get_label() == label:
                return [float(p.get_height()) for p in c.patches]
    raise AssertionError(f"no bars {label!r} on {ylabel!r}")


YLABEL = dict(F.ABLATION_METRICS)


def _metrics(run: Path) -> dict[str, Any]:
    return json.loads((run / "metrics.json").read_text())


def test_both_figures_are_written_in_every_format_at_300_dpi(runs: list[Path]) -> None:
    from PIL import Image

    html = report.write_report(runs[0]).read_text()
    plots = runs[0] / "plots"
    manifest = {f["name"]: f for f in json.loads((plots / "figures.json").read_text())}
    for name in (F.ABLATION, F.PER_LEVEL):
        assert manifest[name]["files"] == [f"{name}.svg", f"{name}.pdf", f"{name}.png"]
        svg = (plots / f"{name}.svg").read_text()
        assert svg.lstrip().startswith("<?xml") and "<svg" in svg and "(rad/s)" in svg
        assert (plots / f"{name}.pdf").read_bytes().startswith(b"%PDF")
        with Image.open(plots / f"{name}.png") as png:
            assert png.format == "PNG" and [round(v) for v in png.info["dpi"]] == [300, 300]
            assert png.width >= 6 * 300 and png.getpixel((2, 2))[:3] == (255, 255, 255)  # >= 6 in wide, white
    ablation_svg = (plots / "ablation.svg").read_text()
    assert "VS (R²)" in ablation_svg and "MedAE (rad/s)" in ablation_svg and "netconemb (a)" in ablation_svg  # legend
    assert "true steering level (rad/s)" in (plots / "per-level.svg").read_text()
    # each under its own table in report.html, and not again among the other figures
    t3, levels, first_other = html.index("Ablation (paper Table 3)"), html.index("Error per steering level</h2>"), html.index("Loss curves")
    assert t3 < html.index(manifest[F.ABLATION]["caption"][:40]) < levels < html.index(manifest[F.PER_LEVEL]["caption"][:40]) < first_other
    assert html.count("<svg") == len(manifest)


def test_ablation_figure_draws_the_metrics_of_table_3(runs: list[Path]) -> None:
    m = _metrics(runs[0])
    fig = next(f for f in F.run_figures(report.collect(runs[0])) if f.name == F.ABLATION)
    rows = [m["modes"]["both"], m["ablation"]["normalized"]["color"], m["ablation"]["normalized"]["depth"],
            m["ablation"]["raw"]["color"], m["ablation"]["raw"]["depth"]]
    for key in ("mae", "rmse", "medae", "vs_r2"):
        assert _bars(fig, YLABEL[key], "netconemb (a)") == pytest.approx([r[key] for r in rows], rel=1e-12), key
    ticks = [t.get_text() for t in fig.figure.axes[2].get_xticklabels()]
    assert ticks == ["both\ninputs", "colour only\nnormalized", "depth only\nnormalized", "colour only\nraw", "depth only\nraw"]
    assert [ax.get_ylabel() for ax in fig.figure.axes] == ["MAE (rad/s)", "RMSE (rad/s)", "MedAE (rad/s)", "VS (R²)"]
    assert "normalized input space and in raw input space" in fig.caption
    # the same rows as Table 3 shows (x10^3 there)
    t3 = report.run_tables(m)["table3"]
    mae = t3["headers"].index("MAE ×10³")
    assert [r[mae] / 1e3 for r in t3["rows"]] == pytest.approx(_bars(fig, "MAE (rad/s)", "netconemb (a)")[1:], rel=1e-12)


def test_old_scoring_draws_no_vs_and_says_why(runs: list[Path]) -> None:
    m = _metrics(runs[1])
    assert M.scoring_version(m) == 1 and "vs_r2" in m["modes"]["both"]  # present, but not R² under that scoring
    fig = F.ablation_figure([("b", m)])
    assert np.isnan(_bars(fig, "VS (R²)", "b")).all()
    assert _bars(fig, "MAE (rad/s)", "b") == pytest.approx([m["modes"][k]["mae"] for k in ("both", "color", "depth")])
    assert any("old scoring" in t.get_text() for t in fig.figure.axes[3].texts)


def test_per_level_figure_draws_the_metrics_per_level(runs: list[Path]) -> None:
    m = _metrics(runs[0])
    rows = m["per_level"]
    rows[2] = {"level": rows[2]["level"], "n": 0, "mae": None, "rmse": None, "bias": None, "accuracy": None}  # a level never seen
    fig = F.per_level_figure(rows)
    err, acc = fig.figure.axes
    nan = lambda k: [np.nan if r[k] is None else r[k] for r in rows]  # noqa: E731
    assert _bars(fig, "error (rad/s)", "MAE") == pytest.approx(nan("mae"), nan_ok=True)
    assert _bars(fig, "error (rad/s)", "RMSE") == pytest.approx(nan("rmse"), nan_ok=True)
    assert _bars(fig, acc.get_ylabel(), "quantized accuracy") == pytest.approx(nan("accuracy"), nan_ok=True)
    bias = next(line for line in err.get_lines() if line.get_label().startswith("bias"))
    assert list(bias.get_ydata()) == pytest.approx(nan("bias"), nan_ok=True)
    assert [t.get_text() for t in acc.texts] == [f"n={r['n']}" for r in rows]
    assert [t.get_text() for t in err.get_xticklabels()] == [f"{r['level']:+.1f}" for r in rows]
    assert err.get_ylabel() == "error (rad/s)" and err.get_legend() is not None


def test_compare_draws_the_ablation_of_every_run_under_table_3(runs: list[Path], tmp_path: Path) -> None:
    res = report.compare(runs, tmp_path / "cmp", name="c", formats=("svg", "png"))
    assert [f["name"] for f in res["figures"]] == ["loss", "scatter", "residuals", "ablation"]
    fig = next(f for f in F.compare_figures([report.collect(r) for r in runs]) if f.name == F.ABLATION)
    a, b = _metrics(runs[0]), _metrics(runs[1])
    assert _bars(fig, "MAE (rad/s)", "netconemb (a)")[0] == pytest.approx(a["modes"]["both"]["mae"])
    # run b has no raw-space rows: no bars there; its normalized rows sit beside a's
    mae_b = _bars(fig, "MAE (rad/s)", "netgated (b)")
    assert mae_b[:3] == pytest.approx([b["modes"][k]["mae"] for k in ("both", "color", "depth")]) and np.isnan(mae_b[3:]).all()
    html = Path(res["html"]).read_text()
    assert html.index("Ablation (Table 3)") < html.index("<svg") < html.index("Loss curves")
    assert (tmp_path / "cmp" / "c-figures" / "ablation.png").exists()


@pytest.fixture
def client(tmp_path: Path) -> Iterator[Any]:
    """The real app over two evaluated runs in the catalog; run a has the two figures written
    as its report writes them (the other figures are left out: encoding them takes seconds)."""
    from fastapi.testclient import TestClient

    from robot_agent.zenoh_config import free_tcp_endpoint, listener
    from server.app import create_app
    from server.catalog import Catalog
    from server.catalog import runs as R
    from server.settings import DataDir, Settings

    data = DataDir(tmp_path / "data").ensure()
    cat = Catalog(data.catalog)
    try:
        for run_id, arch, scoring in (("a", "netconemb", 2), ("b", "netgated", 1)):
            folder = make_evaluated_run(data.runs / run_id, arch, seed=len(arch), scoring=scoring)
            R.create_run(cat, run_id, "synthetic", None, arch, json.loads((folder / "config.json").read_text()), status="evaluated")
        figs = [f for f in F.run_figures(report.collect(data.runs / "a")) if f.name in (F.ABLATION, F.PER_LEVEL)]
        write_figures(figs, data.runs / "a" / "plots")
    finally:
        cat.close()
    settings = Settings(data_dir=data.root, zenoh=listener(free_tcp_endpoint()), auth=False)
    with TestClient(create_app(settings), base_url="http://localhost") as c:
        c.data = data
        yield c


def test_routes_serve_the_figures_and_refuse_bad_ids_without_a_5xx(client: Any) -> None:
    run = client.get("/api/runs/a").json()
    assert {F.ABLATION, F.PER_LEVEL} <= {f["name"] for f in run["figures"]} and "plots/ablation.svg" in run["files"]
    for name, media in (("ablation.svg", "image/svg+xml"), ("ablation.pdf", "application/pdf"), ("per-level.png", "image/png")):
        r = client.get(f"/api/runs/a/files/plots/{name}")
        assert r.status_code == 200 and r.headers["content-type"].startswith(media), name
    with zipfile.ZipFile(io.BytesIO(client.get("/api/runs/a/figures.zip").content)) as z:
        assert {"a-figures/ablation.pdf", "a-figures/per-level.png"} <= set(z.namelist())
    cmp = client.get("/api/runs/compare", params={"ids": "a,b"}).json()
    assert "ablation" in [f["name"] for f in cmp["figures"]]
    r = client.get("/api/runs/compare/figure/ablation.svg", params={"ids": "a,b"})
    assert r.status_code == 200 and "netgated (b)" in r.text
    with zipfile.ZipFile(io.BytesIO(client.get("/api/runs/compare/figures.zip", params={"ids": "a,b", "formats": "svg"}).content)) as z:
        assert "compare-figures/ablation.svg" in z.namelist()
    for url, params in (("/api/runs/nope/files/plots/ablation.svg", {}), ("/api/runs/a/files/plots/ablation.eps", {}),
                        ("/api/runs/a/files/plots/..%2Fmetrics.json", {}), ("/api/runs/%00/files/plots/ablation.svg", {}),
                        ("/api/runs/compare/figure/ablation.svg", {"ids": "a,nope"}),
                        ("/api/runs/compare/figure/ablation.svg", {"ids": ","}),
                        ("/api/runs/compare/figure/..%2Fx.svg", {"ids": "a,b"}),
                        ("/api/runs/compare/figures.zip", {"ids": "a,b", "formats": "eps"}),
                        ("/api/runs/" + "x" * 300 + "/figures.zip", {})):
        r = client.get(url, params=params)
        assert 400 <= r.status_code < 500, (url, params, r.status_code)


def test_the_run_stamp_changes_when_closedloop_json_does(client: Any) -> None:
    folder = client.data.runs / "a"
    (folder / "closedloop.json").write_text(json.dumps({"aggregate": {"driving_distance_m": 10.0}}))
    first = client.get("/api/runs/a").json()
    assert client.get("/api/runs/a").json()["stamp"] == first["stamp"]  # nothing changed: the same stamp
    (folder / "closedloop.json").write_text(json.dumps({"aggregate": {"driving_distance_m": 12.5}}))
    again = client.get("/api/runs/a").json()
    assert again["files"] == first["files"] and again["updated_at"] == first["updated_at"]
    assert again["stamp"] != first["stamp"]
    with open(folder / "progress.jsonl", "a", encoding="utf-8") as f:  # a training step: followed by the progress stream
        f.write(json.dumps({"type": "step", "step": 1, "loss": 0.1}) + "\n")
    assert client.get("/api/runs/a").json()["stamp"] == again["stamp"]
