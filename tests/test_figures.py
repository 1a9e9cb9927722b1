"""Report and paper figures (matplotlib): every format written and readable, the light theme,
jitter on quantized scatter plots, comparison overlays, figure zips, and the report CLI."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from server.learn import figures as F
from server.learn import report
from server.synthetic.dataset import make_evaluated_run


@pytest.fixture
def runs(tmp_path: Path) -> list[Path]:
    return [make_evaluated_run(tmp_path / "runs" / "a", "netconemb", seed=1),
            make_evaluated_run(tmp_path / "runs" / "b", "netgated", seed=2)]


def test_report_writes_every_figure_in_svg_pdf_and_300_dpi_png(runs: list[Path]) -> None:
    html = report.write_report(runs[1]).read_text()
    plots = runs[1] / "plots"
    manifest = json.loads((plots / "figures.json").read_text())
    assert [f["name"] for f in manifest] == ["loss", "gates", "scatter", "residuals", "confusion", "ablation", "per-level"]
    for f in manifest:
        svg = (plots / f"{f['name']}.svg").read_text()
        assert svg.lstrip().startswith("<?xml") and "<svg" in svg
        assert (plots / f"{f['name']}.pdf").read_bytes().startswith(b"%PDF")
        png = (plots / f"{f['name']}.png").read_bytes()
        assert png.startswith(b"\x89PNG")
        from matplotlib.image import imread

        img = imread(io.BytesIO(png))
        assert img.shape[1] >= 4 * 300 and float(img[0, 0, :3].min()) == 1.0  # >= 4 in at 300 dpi, white background
    assert html.count("<svg") == len(manifest) and "jitter" in html and "(rad/s)" in html
    scatter = (plots / "scatter.svg").read_text()
    assert "true angular velocity (rad/s)" in scatter and "predicted angular velocity (rad/s)" in scatter
    assert "Huber loss ((rad/s)²)" in (plots / "loss.svg").read_text()


def test_scatter_points_are_jittered_and_transparent(runs: list[Path]) -> None:
    d = report.collect(runs[0])
    fig = next(f for f in F.run_figures(d) if f.name == "scatter")
    pts = fig.figure.axes[0].collections[0]
    xy = pts.get_offsets()
    y = d["predictions"]["y_true"]
    assert len(np.unique(np.round(xy[:, 0], 6))) > 7 * 5  # spread out, not 7 columns
    assert np.max(np.abs(xy[:, 0] - y)) <= F.JITTER and pts.get_alpha() < 1
    assert "jitter" in fig.caption and "opacity" in fig.caption


def test_compare_overlays_loss_and_puts_scatter_side_by_side_on_shared_axes(runs: list[Path], tmp_path: Path) -> None:
    res = report.compare(runs, tmp_path / "cmp", name="cmp")
    assert [f["name"] for f in res["figures"]] == ["loss", "scatter", "residuals", "ablation"]
    figs = F.compare_figures([report.collect(r) for r in runs])
    loss = figs[0].figure.axes[0]
    assert len(loss.get_lines()) == 4  # two runs x (train, validation) on one axes
    for f in figs[1:3]:  # scatter, residuals
        a, b = f.figure.axes
        assert a.get_shared_x_axes().joined(a, b) and a.get_shared_y_axes().joined(a, b)
    html = Path(res["html"]).read_text()
    assert html.count("<svg") == 4 and "shared axes" in html
    assert (tmp_path / "cmp" / "cmp-figures" / "scatter.pdf").exists()
    md = Path(res["markdown"]).read_text()
    assert md.startswith("### Table 2") and "| NetGated | paper | 6.11 |" in md


def test_report_cli_writes_figures_in_the_asked_formats(runs: list[Path], tmp_path: Path) -> None:
    from server.cli import learn as cli

    data = runs[0].parent.parent
    out = tmp_path / "figs"
    res = CliRunner().invoke(cli.report, ["a", "--figures", str(out), "--format", "pdf,png", "--data-dir", str(data)])
    assert res.exit_code == 0, res.output + res.stderr
    names = sorted(p.name for p in out.iterdir())
    assert "scatter.pdf" in names and "scatter.png" in names and not any(n.endswith(".svg") for n in names)
    assert "wrote" in res.stdout.splitlines()[-1] or "wrote" in res.stderr
    bad = CliRunner().invoke(cli.report, ["a", "--figures", str(out), "--format", "jpg", "--data-dir", str(data)])
    assert bad.exit_code == 2 and "svg, pdf, png" in bad.stderr and "Traceback" not in bad.stderr
    (tmp_path / "a-file").write_text("x")
    for where, said in ((tmp_path / "a-file", "is a file"), (tmp_path / "a-file" / "sub", "cannot create the folder")):
        bad = CliRunner().invoke(cli.report, ["a", "--figures", str(where), "--data-dir", str(data)])
        assert bad.exit_code == 1 and said in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


def test_figure_zip_holds_every_file(runs: list[Path]) -> None:
    report.write_report(runs[0])
    paths = sorted((runs[0] / "plots").glob("*.png"))
    with zipfile.ZipFile(io.BytesIO(F.zip_files(paths, "a-figures"))) as z:
        assert sorted(z.namelist()) == sorted(f"a-figures/{p.name}" for p in paths)


def test_parse_formats() -> None:
    assert F.parse_formats(" PDF,png,pdf ") == ("pdf", "png")
    with pytest.raises(ValueError, match="svg, pdf, png"):
        F.parse_formats("eps")


def test_compare_reads_back_an_unchanged_comparison_and_redraws_a_changed_one(runs: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    svg = report.compare(runs, out, name="c", formats=("svg",))
    assert [f["files"] for f in svg["figures"]][0] == ["loss.svg"] and not list((out / "c-figures").glob("*.pdf"))
    written = (out / "c.json").stat().st_mtime_ns
    assert report.compare(runs, out, name="c", formats=("svg",)) == svg and (out / "c.json").stat().st_mtime_ns == written
    full = report.compare(runs, out, name="c")  # more formats than were drawn: drawn again
    assert (out / "c-figures" / "scatter.pdf").exists() and full["figures"][0]["files"] == ["loss.svg", "loss.pdf", "loss.png"]
    assert report.compare(runs, out, name="c", formats=("svg",)) == full  # a subset of what exists: read back
    metrics = runs[0] / "metrics.json"
    m = json.loads(metrics.read_text())
    m["modes"]["both"]["mae"] = 0.5
    metrics.write_text(json.dumps(m))
    again = report.compare(runs, out, name="c", formats=("svg",))
    assert again["table2"]["rows"][0][1] == 500.0 and (out / "c.json").stat().st_mtime_ns != written
