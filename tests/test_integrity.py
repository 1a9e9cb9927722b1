"""``steerlab check`` on a real data directory: real recordings, a dataset built by the real
builder, a real catalog; then each kind of damage a lab's disk can suffer, found by the quick
check or only by ``--deep``, with the data left as it was."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import httpx
import pytest
from click.testing import CliRunner, Result

from server.catalog import Catalog
from server.catalog import datasets as D
from server.catalog import runs as R
from server.catalog import sessions as S
from server.cli import main
from server.datasets.verify import compute_hash, verify_dataset
from server.settings import DataDir
from server.synthetic.session import record_session
from tests.test_browser_pages import AXE, _axe


def _check(data: Path, *args: str) -> Result:
    return CliRunner().invoke(main, ["check", *args, "--data-dir", str(data)])


def _flip(path: Path, offset: int) -> None:
    """Flip one bit at ``offset`` (negative: from the end), in place, size unchanged."""
    with open(path, "r+b") as f:
        f.seek(offset, 0 if offset >= 0 else 2)
        pos = f.tell()
        b = f.read(1)
        f.seek(pos)
        f.write(bytes([b[0] ^ 0x01]))


def test_check_finds_each_kind_of_damage_and_changes_nothing(tmp_path: Path) -> None:
    paths = DataDir(tmp_path / "data").ensure()
    cat = Catalog(paths.catalog)
    a = record_session(paths, cat, 40, world="office")
    b = record_session(paths, cat, 30, robot_id="sim2", seed=5)
    c = record_session(paths, cat, 30, robot_id="sim3", seed=6)
    d = record_session(paths, cat, 30, robot_id="sim4", seed=7)
    built = CliRunner().invoke(main, ["dataset", "build", a, "--split", "random", "--data-dir", str(paths.root)])
    assert built.exit_code == 0, built.output
    ds = D.list_datasets(cat)[0]
    folder = paths.root / ds.path
    assert compute_hash(folder) == ds.hash  # the verifier reads back the builder's hash

    clean = _check(paths.root)
    assert clean.exit_code == 0, clean.output
    assert "no problems found" in clean.output and "recordings" in clean.output and "free of" in clean.output
    deep = _check(paths.root, "--deep", "--json")
    assert deep.exit_code == 0, deep.output
    body = json.loads(deep.stdout)
    assert body["ok"] and body["deep"] and body["checked"] == {"sessions": 4, "datasets": 1, "runs": 0}
    assert body["usage"]["recordings"]["files"] >= 3 and body["usage"]["datasets"]["bytes"] > 0

    # damage: a recording gone, one truncated, one bit flipped inside another (size and magic intact),
    # a stray recording, a dataset byte flipped, a trained run without its checkpoint
    row_b, row_c, row_a, row_d = S.get(cat, b), S.get(cat, c), S.get(cat, a), S.get(cat, d)
    assert row_a is not None and row_b is not None and row_c is not None and row_d is not None
    rec_d = paths.root / row_d.path  # a folder where its recording was: unreadable, even as root
    rec_d.unlink()
    rec_d.mkdir()
    (paths.root / row_b.path).unlink()
    rec_c = paths.root / row_c.path
    with open(rec_c, "r+b") as f:
        f.truncate(rec_c.stat().st_size - 100)
    stray = paths.recordings / "copied-in.mcap"
    shutil.copy(paths.root / row_a.path, stray)
    _flip(paths.root / row_a.path, 5000)  # inside the first chunk's compressed data
    _flip(folder / "color.npy", -5)
    R.create_run(cat, "run-lost", ds.id, ds.hash, "netgated", {"dataset": str(folder)}, status="trained")
    R.update_run(cat, "run-lost", epochs_done=3)
    (paths.runs / "run-lost").mkdir(parents=True)
    before = {p: p.stat().st_size for p in paths.root.rglob("*") if p.is_file() and p.name != paths.catalog.name
              and not p.name.startswith(paths.catalog.name)}

    quick = _check(paths.root)
    assert quick.exit_code == 1, quick.output
    out = quick.stdout  # the report; the progress line is on stderr
    assert f"session {b}: recording missing" in out and f"steerlab sessions delete {b}" in out
    assert f"session {c}: recording is" in out and "the catalog recorded" in out
    assert "file recordings/copied-in.mcap: a recording no session names" in out and "sessions import" in out
    assert "run run-lost: 3 epoch(s) trained but no best.pt or last.pt" in out
    assert f"session {d}: cannot read" in out
    assert f"session {a}:" not in out and f"dataset {ds.id}:" not in out  # only --deep reads them
    assert "Traceback" not in quick.output

    deep = _check(paths.root, "--deep", "--json")
    assert deep.exit_code == 1
    problems = {(p["kind"], p["subject"]): p for p in json.loads(deep.stdout)["problems"]}
    assert ("session", a) in problems and "CRC" in problems[("session", a)]["detail"]
    assert ("dataset", ds.id) in problems and "not the dataset its hash names" in problems[("dataset", ds.id)]["detail"]
    assert f"--from-card {ds.id}" in problems[("dataset", ds.id)]["fix"]
    assert {("session", b), ("session", c), ("file", "recordings/copied-in.mcap"), ("run", "run-lost")} <= set(problems)

    # read only: every file is as it was, and the catalog still lists everything
    assert {p: p.stat().st_size for p in before} == before
    assert {r.id for r in S.list_sessions(cat, include_deleted=True)} == {a, b, c, d} and D.get(cat, ds.id) is not None
    cat.close()


def test_verify_reports_a_dataset_it_cannot_read(tmp_path: Path) -> None:
    check = verify_dataset(tmp_path / "nothing", "0" * 64)
    assert not check.ok and check.computed is None and check.error and "FileNotFoundError" in check.error


@pytest.mark.browser
def test_storage_api_and_the_system_pages_panel(live_server: Any, chromium: Any) -> None:
    paths = DataDir(Path(live_server.settings.data_dir))
    cat = Catalog(paths.catalog)
    try:
        kept = record_session(paths, cat, 30, world="office")
        lost = record_session(paths, cat, 30, robot_id="sim2", seed=3)
        row = S.get(cat, lost)
        assert row is not None
        (paths.root / row.path).unlink()
    finally:
        cat.close()
    r = httpx.get(f"{live_server.url}/api/system/storage", timeout=30)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["ok"] is False and body["checked"]["sessions"] == 2 and body["disk_free"] > 0
    assert [(p["kind"], p["subject"]) for p in body["problems"]] == [("session", lost)]
    assert body["usage"]["recordings"]["files"] >= 2

    page = chromium.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto(f"{live_server.url}/#/system")
        page.wait_for_selector("#storage .storage-bar .seg", timeout=15000)
        assert page.locator("#storage tr[data-area='recordings']").count() == 1
        assert "free of" in page.locator("#storage-summary").inner_text()
        problem = page.locator("#storage-problems li[data-kind='session']")
        assert problem.count() == 1 and lost in problem.inner_text() and "recording missing" in problem.inner_text()
        assert kept not in page.locator("#storage-problems").inner_text()
        page.click("#storage-again")
        page.wait_for_selector("#storage-problems li", timeout=15000)
        if AXE.exists():  # the panel with a problem listed, which the all-pages check (no problems) never shows
            assert _axe(page, AXE, "System, Storage with a problem") == []
    finally:
        page.close()
    assert errors == []
