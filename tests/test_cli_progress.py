"""The long commands' progress lines and one-line summaries, and their one-line errors, on tiny data.

Recorded through the real recorder, built by the real builder, exported by the real exporters;
the commands run through click's test runner, which is not a terminal, so the progress shows as
a line per tenth of the work.
"""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest
from click.testing import CliRunner, Result

from server.catalog import Catalog
from server.cli import main
from server.cli.progress import Progress
from server.settings import DataDir
from server.synthetic.session import record_session

LINE = re.compile(r"\[[#-]+\] (\d+)/(\d+) frames +\d+%  [\d.,]+ frames/s  ETA \d+:\d\d:\d\d")


def _run(*args: str) -> Result:
    return CliRunner().invoke(main, list(args))


def _one_line_error(res: Result, *needles: str) -> None:
    """Exit status 1, no traceback, and the error on one line that says what to do."""
    assert res.exit_code == 1, res.output
    assert isinstance(res.exception, SystemExit), repr(res.exception)  # a ClickException, not an escaped error
    (line,) = [ln for ln in res.output.splitlines() if ln.startswith("Error:")]
    for n in needles:
        assert n in line, line


def test_the_progress_line_counts_rates_and_ends_with_the_summary() -> None:
    out = io.StringIO()
    bar = Progress("work", 50, "frames", stream=out)
    for i in range(1, 51):
        bar.update(i)
    bar.finish("did 50 frames")
    lines = out.getvalue().splitlines()
    # in a log: a line when it starts, one per tenth, then the summary
    assert [LINE.search(ln).group(1) for ln in lines[:-1]] == ["1"] + [str(5 * k) for k in range(1, 11)]  # type: ignore[union-attr]
    assert lines[-1] == "did 50 frames"


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    paths = DataDir(tmp_path_factory.mktemp("cli") / "data").ensure()
    cat = Catalog(paths.catalog)
    ids = [record_session(paths, cat, 40, seed=s) for s in (1, 2)]
    cat.close()
    return paths.root, ids


def test_dataset_build_and_export_show_progress_and_a_summary(sessions: tuple[Path, list[str]], tmp_path: Path) -> None:
    data, ids = sessions
    res = _run("dataset", "build", *ids, "--latency-ms", "0", "--data-dir", str(data))
    assert res.exit_code == 0, res.output
    err = res.stderr.splitlines()
    m = LINE.search(err[-2])
    assert err[-2].startswith("building [") and m and m.group(1) == m.group(2) == "80"
    assert re.fullmatch(r"built ds-\S+: 80 frames \(train \d+, val \d+, test \d+\) in [\d.]+ s, [\d.]+ frames/s, hash [0-9a-f]{12}",
                        err[-1]), err[-1]
    ds_id = res.stdout.strip()
    res = _run("dataset", "export", ds_id, "--format", "numpy", "-o", str(tmp_path / "np"), "--data-dir", str(data))
    assert res.exit_code == 0, res.output
    err = res.stderr.splitlines()
    assert len([ln for ln in err if LINE.search(ln)]) == 11 and all(ln.startswith(f"exporting {ds_id} (numpy) [") for ln in err[:-1])
    assert err[-1] == f"exported {ds_id}: 80 frames (numpy) in {err[-1].split(' in ')[1].split(' s ')[0]} s to {tmp_path / 'np'}"
    assert res.stdout.strip() == str(tmp_path / "np")

    # A dataset that lost a file: export and train say which and how to rebuild it, in one line.
    folder = data / "datasets" / ds_id
    (folder / "labels.npy").rename(folder / "labels.bak")
    try:
        _one_line_error(_run("dataset", "export", ds_id, "--format", "numpy", "-o", str(tmp_path / "np2"), "--data-dir", str(data)),
                        "missing labels.npy", f"steerlab dataset build --from-card {ds_id}")
        _one_line_error(_run("train", "--dataset", ds_id, "--preset", "tiny", "--epochs", "1", "--data-dir", str(data)),
                        "missing labels.npy", "--from-card")
        assert not (data / "runs").exists() or not any((data / "runs").iterdir())  # no half-made run left behind
    finally:
        (folder / "labels.bak").rename(folder / "labels.npy")


def test_unknown_or_ambiguous_ids_are_one_line_with_the_fix(sessions: tuple[Path, list[str]]) -> None:
    data, ids = sessions
    d = ["--data-dir", str(data)]
    _one_line_error(_run("dataset", "build", "nosuch", *d), "no session 'nosuch'", "steerlab sessions list")
    common = ids[0][: next(i for i, (a, b) in enumerate(zip(*ids)) if a != b)]
    _one_line_error(_run("dataset", "build", common, *d), "matches 2 sessions", "give more of the id")
    _one_line_error(_run("dataset", "export", "nosuch", *d), "no dataset 'nosuch'", "steerlab dataset list")
    for cmd in (["eval", "nosuch"], ["report", "nosuch"], ["eval", "nosuch", "--closed-loop"]):
        _one_line_error(_run(*cmd, *d), "no run 'nosuch'", "Runs page")
    _one_line_error(_run("eval", "../up", *d), "bad run id")


def test_eval_of_a_run_without_a_dataset_points_to_the_closed_loop(tmp_path: Path) -> None:
    from server.synthetic.run import make_run

    make_run(tmp_path / "runs" / "untrained", "netgated", "tiny", export=False)
    _one_line_error(_run("eval", "untrained", "--data-dir", str(tmp_path)), "names no dataset",
                    "steerlab eval untrained --closed-loop")
    _one_line_error(_run("eval", "untrained", "--closed-loop", "--data-dir", str(tmp_path)), "has no export/",
                    "steerlab export untrained")
