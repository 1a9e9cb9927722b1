"""The reproduction recipe of docs/reproduction.md, end to end, on tiny data.

The same commands as the paper-scale run, in the same order (record in several worlds faster
than real time, build the random and the block split, train both nets with early stopping,
evaluate, compare), with a few seconds of sim time and the tiny preset, so that CI runs the
whole recipe. Recording twice gives the same dataset hash: the recipe is deterministic.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from server.catalog import Catalog
from server.catalog import datasets as D
from server.cli import main


def _run(*args: str) -> str:
    res = CliRunner().invoke(main, list(args), catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return res.stdout  # progress lines go to stderr


def _record(data: Path) -> None:
    for world in ("office", "dark_hall"):
        _run("sessions", "record", "--data-dir", str(data), "--minutes", "0.05", "--world", world, "--seed", "1",
             "--rate", "10", "--speed", "0", "--expert-noise", "0.1")


def _datasets(data: Path) -> dict[str, D.DatasetRow]:
    for split in ("random", "block"):
        _run("dataset", "build", "--data-dir", str(data), "--all-sessions", "--split", split, "--seed", "0",
             "--name", f"paper-{split}")
    catalog = Catalog(data / "catalog.db")
    try:
        return {r.name: r for r in D.list_datasets(catalog)}
    finally:
        catalog.close()


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_recipe_on_tiny_data_is_deterministic_and_scores_both_nets(tmp_path: Path) -> None:
    data = tmp_path / "repro"
    _record(data)
    built = _datasets(data)
    assert set(built) == {"paper-random", "paper-block"}
    random_ds = built["paper-random"]
    # 2 sessions x 30 frames; the first frame of each is a stop frame, the last 4 have no response yet
    assert random_ds.frames == 2 * (30 - 1 - 4)
    assert random_ds.card["latency_shift_ms"] == "auto"
    assert {s["latency_shift_ms"] for s in random_ds.card["sessions"]} == {400.0}

    again = tmp_path / "again"
    _record(again)
    rebuilt = _datasets(again)["paper-random"]
    assert rebuilt.frames == random_ds.frames
    assert rebuilt.card["label_distribution"] == random_ds.card["label_distribution"]
    assert rebuilt.hash == random_ds.hash  # same commands, same dataset

    for model in ("netconemb", "netgated"):
        _run("train", "--data-dir", str(data), "--dataset", random_ds.id, "--model", model, "--preset", "tiny",
             "--epochs", "3", "--patience", "10", "--lr", "1e-3", "--seed", "0", "--amp", "off",
             "--run-id", f"{model}-random", "--then", "eval,report")
        metrics = json.loads((data / "runs" / f"{model}-random" / "metrics.json").read_text())
        assert metrics["dataset"]["hash"] == random_ds.hash
        assert metrics["dataset"]["test_n"] > 0
    out = _run("report", "--data-dir", str(data), "netconemb-random", "netgated-random", "--compare",
               "--out", str(tmp_path / "tables"))
    html = next(line for line in out.splitlines() if line.strip().endswith(".html"))
    table = json.loads(Path(html.strip().replace(".html", ".json")).read_text())
    assert len(table["table2"]["rows"]) == 2 and len(table["table3"]["rows"]) == 4
    paper = Path(html.strip().replace(".html", ".md")).read_text()
    assert paper.count("| paper |") == 2 + 4 and "| NetGated | netgated (netgated-random) |" in paper
