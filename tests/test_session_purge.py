"""Purging sessions from the trash for good, on real recordings and a real catalog: the library,
``steerlab sessions delete|purge``, ``POST /api/sessions/{id}/purge`` and the Sessions page's
Delete forever button. Only the trash is purged, and a dataset built from a purged session keeps
its frames."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from click.testing import CliRunner, Result

from server.catalog import Catalog
from server.catalog import datasets as D
from server.catalog import edits as E
from server.catalog import sessions as S
from server.cli import main
from server.curate.edit_rules import Edit
from server.curate.library import Library, SessionStateError
from server.settings import DataDir
from server.synthetic.session import record_session


def _cli(data: Path, *args: str, stdin: str | None = None) -> Result:
    return CliRunner().invoke(main, ["sessions", *args, "--data-dir", str(data)], input=stdin)


@pytest.fixture
def recorded(tmp_path: Path) -> Iterator[tuple[DataDir, Catalog, str, str]]:
    """A data directory with two recorded sessions, the second with an edit and a cached index."""
    paths = DataDir(tmp_path / "data").ensure()
    cat = Catalog(paths.catalog)
    a = record_session(paths, cat, 40, world="office")
    b = record_session(paths, cat, 30, robot_id="sim2", seed=5)
    lib = Library(paths, cat)
    try:
        lib.add_edit(b, Edit(kind="exclude", start=0, end=5))
        lib.index(lib.session(b))  # writes <data>/cache/<stem>.frames.npz
    finally:
        lib.close()
    yield paths, cat, a, b
    cat.close()


def test_cli_purges_only_the_trash_and_frees_the_files(recorded: tuple[DataDir, Catalog, str, str]) -> None:
    paths, cat, a, b = recorded
    built = CliRunner().invoke(main, ["dataset", "build", b, "--split", "random", "--data-dir", str(paths.root)])
    assert built.exit_code == 0, built.output
    ds = D.list_datasets(cat)[0]
    frames_before = np.load(paths.root / ds.path / "color.npy", mmap_mode="r").copy()
    row = S.get(cat, b)
    assert row is not None
    cache = paths.root / "cache" / f"{Path(row.path).stem}.frames.npz"
    assert cache.exists()

    refused = _cli(paths.root, "purge", b, "--yes")
    assert refused.exit_code != 0 and "not in the trash" in refused.output and "Traceback" not in refused.output
    assert (paths.root / row.path).exists()

    mixed = _cli(paths.root, "delete", b)
    assert mixed.exit_code == 0
    both = _cli(paths.root, "purge", b, a, "--yes")  # a is not in the trash: neither is purged
    assert both.exit_code != 0 and f"session {a} is not in the trash" in both.output
    still = S.get(cat, b)
    assert still is not None and (paths.root / still.path).exists()
    assert _cli(paths.root, "restore", b).exit_code == 0
    moved = _cli(paths.root, "delete", a, b)
    assert moved.exit_code == 0 and moved.output.count("moved to the trash") == 2
    prefix = _cli(paths.root, "purge", b[:-2], "--yes")
    assert prefix.exit_code != 0 and "whole id" in prefix.output
    kept = _cli(paths.root, "purge", b, stdin="n\n")  # asked, and answered no
    assert kept.exit_code != 0 and S.get(cat, b) is not None
    recent = _cli(paths.root, "purge", "--all", "--older-than", "1", "--yes")
    assert recent.exit_code == 0 and "nothing to purge" in recent.output and S.get(cat, b) is not None
    assert _cli(paths.root, "purge", "--older-than", "1", b).exit_code != 0  # --older-than goes with --all

    trashed = S.get(cat, b)
    assert trashed is not None and trashed.deleted_at
    files = [paths.root / rel for rel in (trashed.path, trashed.thumbnail) if rel]
    assert all(f.exists() for f in files)
    out = _cli(paths.root, "purge", b, "--yes")
    assert out.exit_code == 0, out.output
    assert f"{b} purged" in out.output and "freed" in out.output
    assert S.get(cat, b) is None and E.list_edits(cat, b, include_undone=True) == []
    assert not any(f.exists() for f in files) and not cache.exists()
    assert S.get(cat, a) is not None  # only what was named

    # the dataset built from it keeps its frames
    assert D.get(cat, ds.id) is not None
    assert np.array_equal(np.load(paths.root / ds.path / "color.npy", mmap_mode="r"), frames_before)

    everything = _cli(paths.root, "purge", "--all", "--yes")
    assert everything.exit_code == 0 and f"{a} purged" in everything.output
    assert S.list_sessions(cat, include_deleted=True) == [] and list(paths.trash.glob("*.mcap")) == []
    assert _cli(paths.root, "purge", b, "--yes").exit_code != 0  # purged twice: no such session


def test_a_purge_cut_short_finishes_when_run_again(recorded: tuple[DataDir, Catalog, str, str]) -> None:
    paths, cat, _, b = recorded
    lib = Library(paths, cat)
    try:
        row = lib.trash(b)
        assert row.thumbnail
        thumb = paths.root / row.thumbnail
        thumb.unlink()
        thumb.mkdir()  # a file that cannot be removed: one clear error, the row stays
        with pytest.raises(SessionStateError, match="could not remove"):
            lib.purge(b)
        assert S.get(cat, b) is not None
        assert not (paths.root / row.path).exists()  # the recording went first: a purge cut short
        thumb.rmdir()
        assert lib.list_view(deleted=True)[0]["file_exists"] is False
        assert lib.purge(b) > 0  # the cached index is still freed
        assert S.get(cat, b) is None
    finally:
        lib.close()


@pytest.fixture
def server(live_server: Any) -> Iterator[tuple[Any, DataDir, Catalog, str]]:
    """The live app (login off) on a data directory holding one session in the trash."""
    paths = DataDir(Path(live_server.settings.data_dir))
    cat = Catalog(paths.catalog)
    sid = record_session(paths, cat, 30, world="office")
    yield live_server, paths, cat, sid
    cat.close()


def test_http_purge(server: tuple[Any, DataDir, Catalog, str]) -> None:
    srv, paths, cat, sid = server
    with httpx.Client(base_url=srv.url, timeout=30) as c:
        r = c.post(f"/api/sessions/{sid}/purge")
        assert r.status_code == 409 and "not in the trash" in r.json()["detail"]
        assert c.delete(f"/api/sessions/{sid}").status_code == 200
        assert c.post(f"/api/sessions/{sid[:-1]}/purge").status_code == 404  # no prefixes
        assert c.post("/api/sessions/nothing-here/purge").status_code == 404
        r = c.post(f"/api/sessions/{sid}/purge")
        assert r.status_code == 200, r.text
        assert r.json()["id"] == sid and r.json()["bytes"] > 0
        assert c.get("/api/sessions", params={"deleted": True}).json() == []
        assert c.get(f"/api/sessions/{sid}").status_code == 404
        assert c.post(f"/api/sessions/{sid}/purge").status_code == 404
    assert list(paths.trash.glob("*.mcap")) == []


@pytest.mark.browser
def test_sessions_page_deletes_from_the_trash_for_good(server: tuple[Any, DataDir, Catalog, str], chromium: Any) -> None:
    srv, paths, cat, sid = server
    Library(paths, cat).trash(sid)
    page = chromium.new_page()
    errors: list[str] = []
    dialogs: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))

    def answer(dialog: Any) -> None:
        dialogs.append(dialog.message)
        dialog.dismiss() if len(dialogs) == 1 else dialog.accept()

    page.on("dialog", answer)
    try:
        page.goto(f"{srv.url}/#/sessions")
        page.click("#trash-toggle", timeout=15000)
        button = f"tr[data-session='{sid}'] button.purge"
        page.click(button, timeout=15000)
        assert page.locator(f"tr[data-session='{sid}']").count() == 1 and S.get(cat, sid) is not None  # dismissed
        page.click(button)
        page.wait_for_selector(f"tr[data-session='{sid}']", state="detached", timeout=15000)
        page.wait_for_selector("text=The trash is empty.", timeout=5000)
    finally:
        page.close()
    assert errors == []
    assert len(dialogs) == 2 and sid in dialogs[0] and "cannot be restored" in dialogs[0]
    assert S.get(cat, sid) is None and list(paths.trash.glob("*.mcap")) == []
