"""The reproduction's Markdown tables put each run beside the paper's row, in the paper's units."""

from __future__ import annotations

from typing import Any

from server.learn import paper_tables as P


def _row(mae: float, vs: float) -> dict[str, Any]:
    return {"mae": mae, "rmse": 2 * mae, "medae": mae / 2, "vs_r2": vs, "explained_variance": vs + 0.01, "n": 10,
            "precision": "fp32"}


def _metrics(arch: str, mae: float) -> dict[str, Any]:
    both = _row(mae, 0.9)
    blocks = {space: {"note": space, "color": _row(2 * mae, 0.8), "depth": _row(3 * mae, -0.1)} for space in ("normalized", "raw")}
    return {"arch": arch, "scoring": {"version": 2}, "modes": {"both": both, "color": blocks["normalized"]["color"],
                                                               "depth": blocks["normalized"]["depth"]},
            "ablation": blocks, "inference": {"name": "Intel Xeon", "precision": "fp32", "forward": {"mean_ms": 31.54}}}


def test_table2_puts_each_run_under_the_papers_row_of_its_net() -> None:
    md = P.table2_markdown([("NetGated (g)", _metrics("netgated", 0.012)), ("NetConEmb (c)", _metrics("netconemb", 0.01))])
    lines = md.splitlines()
    assert lines[0].startswith("| Net | source | MAE ×10³")
    paper_ce = lines.index("| NetConEmb | paper | 5.13 | 24.16 | 0.06 | 0.93 | 34.5 (paper's hardware) |")
    assert lines[paper_ce + 1] == "| NetConEmb | NetConEmb (c) | 10.00 | 20.00 | 5.00 | 0.900 | 31.5 (Intel Xeon, fp32) |"
    paper_g = lines.index("| NetGated | paper | 6.11 | 25.49 | 0.08 | 0.92 | 41.5 (paper's hardware) |")
    assert lines[paper_g + 1].startswith("| NetGated | NetGated (g) | 12.00 | 24.00 | 6.00 | 0.900 |")


def test_table3_has_both_zeroing_spaces_and_negative_r2() -> None:
    md = P.table3_markdown([("NetGated (g)", _metrics("netgated", 0.01))])
    assert "| NetGated | Depth images | paper | – | 12.25 | 45.16 | 0.18 | 0.75 |" in md
    assert "| NetGated | Depth images | NetGated (g) | raw | 30.00 | 60.00 | 15.00 | -0.100 |" in md
    assert "| NetGated | Color images | NetGated (g) | normalized | 20.00 | 40.00 | 10.00 | 0.800 |" in md
    assert "NetConEmb | Color images | NetGated" not in md  # a run appears under its own net only


def test_old_scoring_says_rescore_instead_of_a_variance_score() -> None:
    old = _metrics("netconemb", 0.01)
    old["scoring"] = {"version": 1}
    md = P.side_by_side_markdown([("NetConEmb (old)", old)])
    assert "| NetConEmb | NetConEmb (old) | 10.00 | 20.00 | 5.00 | rescore |" in md
    assert md.startswith("### Table 2") and "### Table 3" in md
