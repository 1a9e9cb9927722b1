"""Deleting datasets (server/datasets/delete.py): the CLI, the HTTP route and the Datasets page,
on the real app and a real SQLite catalog.

An unused dataset goes (folder, row and its sessions' rows; recordings stay); one a run uses is
refused naming the run unless forced; one a queued job needs is refused even forced; unknown and
malformed ids are one-line errors or 4xx; viewers get 403; a deletion that fails midway, or that a
crash cut short, leaves the dataset either listed and complete or gone.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from click.testing import CliRunner, Result

from server.catalog import Catalog
from server.catalog import datasets as D
from server.catalog import jobs as J
from server.catalog import runs as R
from server.datasets import delete as DEL
from server.settings import DataDir
from server.synthetic.dataset import make_synthetic_dataset

from tests.conftest import signed_in_server

AXE = Path(__file__).resolve().parent.parent / "node_modules" / "axe-core" / "axe.min.js"
"""axe-core as ``npm ci`` installs it (tests/test_browser_pages.py requires it; here it is checked when present)."""


def _add_dataset(paths: DataDir, cat: Catalog, ds_id: str, sessions: tuple[str, ...] = ("s-1",)) -> Path:
    """A synthetic dataset folder in ``<data>/datasets/<id>`` and its catalog rows."""
    folder = make_synthetic_dataset(paths.datasets / ds_id, n=10, seed=len(ds_id))
    card = json.loads((folder / "card.json").read_text())
    D.insert(cat, D.DatasetRow(id=ds_id, hash=card["hash"], frames=10, path=f"datasets/{ds_id}", name=f"{ds_id} name", card=card),
             [(s, 10) for s in sessions])  # fmt: skip
    return folder


def _add_run(cat: Catalog, run_id: str, dataset_id: str, folder: Path | None = None) -> None:
    R.create_run(cat, run_id, dataset_id, None, "netgated", {"dataset": str(folder) if folder else ""}, status="trained")


@pytest.fixture
def cli(lab: tuple[DataDir, Catalog]) -> Callable[..., Result]:
    """``cli("delete", "x")``: ``steerlab dataset ...`` on the lab's data directory."""
    from server.cli.dataset import dataset

    paths, _ = lab

    def run(*args: str) -> Result:
        return CliRunner().invoke(dataset, [*args, "--data-dir", str(paths.root)])

    return run


def _trash(paths: DataDir) -> list[str]:
    where = DEL.trash_dir(paths)
    return sorted(p.name for p in where.iterdir()) if where.exists() else []


# -- the CLI ----------------------------------------------------------------------------------

def test_cli_deletes_an_unused_dataset_and_keeps_the_recordings(lab: tuple[DataDir, Catalog], cli: Callable[..., Result]) -> None:
    paths, cat = lab
    folder = _add_dataset(paths, cat, "ds-unused", sessions=("s-1", "s-2"))
    keep = _add_dataset(paths, cat, "ds-kept", sessions=("s-1",))
    recording = paths.recordings / "s-1.mcap"
    recording.write_bytes(b"mcap bytes")
    assert "ds-unused" in cli("list").output

    r = cli("delete", "ds-unu")  # a unique prefix, as `show` takes
    assert r.exit_code == 0, r.output
    assert r.output.startswith("deleted ds-unused: 10 frames, ") and r.output.count("\n") == 1, r.output
    assert not folder.exists() and _trash(paths) == []
    assert D.get(cat, "ds-unused") is None and D.for_session(cat, "s-2") == [] and D.for_session(cat, "s-1") == ["ds-kept"]
    listed = cli("list").output
    assert "ds-unused" not in listed and "ds-kept" in listed
    assert keep.is_dir() and recording.read_bytes() == b"mcap bytes"


def test_cli_refuses_a_dataset_runs_use_naming_them_and_force_deletes_it(lab: tuple[DataDir, Catalog],
                                                                         cli: Callable[..., Result]) -> None:  # fmt: skip
    paths, cat = lab
    folder = _add_dataset(paths, cat, "ds-used")
    _add_run(cat, "run-by-id", "ds-used")
    _add_run(cat, "run-by-folder", "made-from-a-folder", folder)  # `steerlab train --dataset DIR`: only its config names it
    _add_run(cat, "run-other", "ds-other")

    r = cli("delete", "ds-used")
    assert r.exit_code == 1 and "Traceback" not in r.output, r.output
    assert "run-by-folder" in r.output and "run-by-id" in r.output and "run-other" not in r.output and "--force" in r.output
    assert folder.is_dir() and D.get(cat, "ds-used") is not None

    r = cli("delete", "ds-used", "--force")
    assert r.exit_code == 0, r.output
    assert "still named by 2 runs: run-by-folder, run-by-id" in r.output
    assert not folder.exists() and D.get(cat, "ds-used") is None
    assert R.get_run(cat, "run-by-id") is not None  # the runs stay


def test_cli_refuses_a_dataset_a_queued_job_needs_even_forced(lab: tuple[DataDir, Catalog], cli: Callable[..., Result]) -> None:
    paths, cat = lab
    folder = _add_dataset(paths, cat, "ds-training")
    _add_run(cat, "run-q", "ds-training", folder)
    train = J.enqueue(cat, "train", {"run_id": "run-q", "after": []}, run_id="run-q")
    export = J.enqueue(cat, "dataset_export", {"dataset_id": "ds-training", "format": "numpy"})

    r = cli("delete", "ds-training", "--force")
    assert r.exit_code == 1, r.output
    assert f"train job {train.id} (queued)" in r.output and f"dataset_export job {export.id} (queued)" in r.output
    assert "forcing does not override" in r.output
    assert folder.is_dir() and D.get(cat, "ds-training") is not None

    J.finish(cat, export.id, "cancelled")
    J.finish(cat, train.id, "done")
    r = cli("delete", "ds-training", "--force")  # the run still names it: force, now that no job needs it
    assert r.exit_code == 0, r.output
    assert not folder.exists()


def test_a_dagger_chain_holds_only_the_dataset_of_its_iteration_in_progress(lab: tuple[DataDir, Catalog]) -> None:
    paths, cat = lab
    done = _add_dataset(paths, cat, "ds-it1")
    _add_dataset(paths, cat, "ds-it2")
    _add_run(cat, "chain-it1", "ds-it1", done)
    chain = paths.root / "dagger" / "dagger-x"
    chain.mkdir(parents=True)
    (chain / "dagger.json").write_text(json.dumps({"iterations": [{"iteration": 0, "dataset": None},
                                                                   {"iteration": 1, "dataset": "ds-it1"}],
                                                   "pending": {"sessions": ["s-1"], "dataset": "ds-it2"}}))
    job = J.enqueue(cat, "dagger", {"from_run": "base", "dagger_id": "dagger-x"}, "base")
    with pytest.raises(DEL.DatasetBusy, match=f"dagger job {job.id}"):
        DEL.delete_dataset(paths, cat, "ds-it2", force=True)  # iteration 2 trains on it when the job runs
    gone = DEL.delete_dataset(paths, cat, "ds-it1", force=True)  # iteration 1 is finished: its dataset may go
    assert gone.runs == ["chain-it1"] and not done.exists() and D.get(cat, "ds-it2") is not None


def test_a_build_that_has_registered_its_dataset_holds_it_until_the_job_ends(lab: tuple[DataDir, Catalog]) -> None:
    paths, cat = lab
    _add_dataset(paths, cat, "ds-just-built")
    job = J.enqueue(cat, "dataset_build", {"sessions": ["s-1"]})
    J.claim_next(cat, ["dataset_build"])
    J.set_progress(cat, job.id, {"type": "end", "dataset_id": "ds-just-built", "hash": "h", "frames": 10})
    with pytest.raises(DEL.DatasetBusy, match=f"dataset_build job {job.id} \\(running\\)"):
        DEL.delete_dataset(paths, cat, "ds-just-built", force=True)
    assert D.get(cat, "ds-just-built") is not None


def test_cli_unknown_id_is_one_line(lab: tuple[DataDir, Catalog], cli: Callable[..., Result]) -> None:
    paths, cat = lab
    _add_dataset(paths, cat, "ds-a1")
    _add_dataset(paths, cat, "ds-a2")
    for ident, says in (("nope", "no dataset 'nope'; list them with: steerlab dataset list"),
                        ("ds-a", "'ds-a' matches 2 datasets")):
        r = cli("delete", ident)
        assert r.exit_code == 1 and "Traceback" not in r.output and r.exception is not None
        assert r.output.strip().count("\n") == 0 and says in r.output, r.output
    assert len(D.list_datasets(cat)) == 2


# -- failures midway and crashes -----------------------------------------------------------------

def test_a_folder_that_cannot_be_moved_deletes_nothing(lab: tuple[DataDir, Catalog], monkeypatch: pytest.MonkeyPatch) -> None:
    paths, cat = lab
    folder = _add_dataset(paths, cat, "ds-stuck")

    def refuse(src: Any, dst: Any) -> None:
        raise OSError(18, "Invalid cross-device link")

    monkeypatch.setattr(DEL.os, "rename", refuse)
    with pytest.raises(OSError):
        DEL.delete_dataset(paths, cat, "ds-stuck")
    assert D.get(cat, "ds-stuck") is not None and (folder / "color.npy").exists() and D.for_session(cat, "s-1") == ["ds-stuck"]


def test_a_failure_after_the_move_puts_the_folder_back(lab: tuple[DataDir, Catalog], monkeypatch: pytest.MonkeyPatch) -> None:
    paths, cat = lab
    folder = _add_dataset(paths, cat, "ds-back")
    before = sorted(p.name for p in folder.iterdir())
    real = DEL.fsync_dir
    calls: list[Path] = []

    def fail_on_the_trash(path: Path) -> None:
        calls.append(path)
        if path == DEL.trash_dir(paths):  # the folder is in the trash, the commit not yet made
            raise OSError(5, "Input/output error")
        real(path)

    monkeypatch.setattr(DEL, "fsync_dir", fail_on_the_trash)
    with pytest.raises(OSError):
        DEL.delete_dataset(paths, cat, "ds-back")
    assert calls and D.get(cat, "ds-back") is not None
    assert sorted(p.name for p in folder.iterdir()) == before and _trash(paths) == []


def test_recovery_finishes_or_undoes_what_a_crash_cut_short(lab: tuple[DataDir, Catalog]) -> None:
    paths, cat = lab
    listed = _add_dataset(paths, cat, "ds-crashed-before-commit")
    _add_dataset(paths, cat, "ds-crashed-after-commit")
    DEL.trash_dir(paths).mkdir(parents=True)
    # a crash after the rename, before the commit: the row is listed, the folder in the trash
    (listed).rename(DEL.trash_dir(paths) / "ds-crashed-before-commit-20270101T000000000000Z")
    # a crash after the commit, before the removal: no row, the folder in the trash
    D.delete(cat, "ds-crashed-after-commit")
    (paths.datasets / "ds-crashed-after-commit").rename(DEL.trash_dir(paths) / "ds-crashed-after-commit-20270101T000000000001Z")
    (DEL.trash_dir(paths) / "not-ours").mkdir()  # something else: left alone

    lines = DEL.recover(paths, cat)
    assert len(lines) == 2, lines
    assert (listed / "labels.npy").exists() and D.get(cat, "ds-crashed-before-commit") is not None
    assert not (paths.datasets / "ds-crashed-after-commit").exists() and _trash(paths) == ["not-ours"]
    assert DEL.recover(paths, cat) == []


def test_the_server_recovers_the_trash_at_start(server_settings: Any) -> None:
    from server.cli.serve import BackgroundServer

    paths = DataDir(Path(server_settings.data_dir)).ensure()
    cat = Catalog(paths.catalog)
    try:
        folder = _add_dataset(paths, cat, "ds-restart")
        DEL.trash_dir(paths).mkdir(parents=True)
        folder.rename(DEL.trash_dir(paths) / "ds-restart-20270101T000000000000Z")
    finally:
        cat.close()
    with BackgroundServer(server_settings) as srv:
        assert [d["id"] for d in httpx.get(f"{srv.url}/api/datasets", timeout=10).json()] == ["ds-restart"]
    assert (folder / "card.json").exists() and _trash(paths) == []


# -- HTTP ---------------------------------------------------------------------------------------

@pytest.fixture
def server(live_server: Any) -> Iterator[tuple[Any, DataDir, Catalog]]:
    """The live app (login off), its data directory and a catalog handle of the test's own."""
    paths = DataDir(Path(live_server.settings.data_dir))
    cat = Catalog(paths.catalog)
    yield live_server, paths, cat
    cat.close()


def test_http_delete(server: tuple[Any, DataDir, Catalog]) -> None:
    srv, paths, cat = server
    unused = _add_dataset(paths, cat, "ds-http-unused")
    used = _add_dataset(paths, cat, "ds-http-used")
    _add_run(cat, "run-http", "ds-http-used", used)
    with httpx.Client(base_url=srv.url, timeout=30) as c:
        r = c.delete("/api/datasets/ds-nothing")
        assert r.status_code == 404 and "ds-nothing" in r.json()["detail"]
        for bad in ("a%20b", "%00", "x" * 300, "-dash-first"):
            r = c.delete(f"/api/datasets/{bad}")
            assert r.status_code == 422 and r.json()["detail"], (bad, r.status_code, r.text)

        assert c.delete("/api/datasets/ds-http-unu").status_code == 404  # no prefixes: a deletion cannot be undone
        assert unused.is_dir()

        assert {d["id"]: d["runs"] for d in c.get("/api/datasets").json()} == {"ds-http-unused": [], "ds-http-used": ["run-http"]}
        r = c.delete("/api/datasets/ds-http-used")
        assert r.status_code == 409 and "run-http" in r.json()["detail"]
        assert used.is_dir()
        r = c.delete("/api/datasets/ds-http-used", params={"force": "true"})
        assert r.status_code == 200, r.text
        assert r.json()["runs"] == ["run-http"] and not used.exists()

        r = c.delete("/api/datasets/ds-http-unused")
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["id"] == "ds-http-unused" and body["frames"] == 10 and body["bytes"] > 0 and body["runs"] == []
        assert not unused.exists() and _trash(paths) == []
        assert c.get("/api/datasets").json() == []
        assert c.get("/api/datasets/ds-http-unused").status_code == 404
        assert c.delete("/api/datasets/ds-http-unused").status_code == 404  # deleted twice


def test_http_delete_needs_an_operator(server_settings: Any) -> None:
    paths = DataDir(Path(server_settings.data_dir)).ensure()
    cat = Catalog(paths.catalog)
    try:
        folder = _add_dataset(paths, cat, "ds-guarded")
    finally:
        cat.close()
    with signed_in_server(server_settings) as srv, httpx.Client(base_url=srv.url, timeout=30) as c:
        operator = {"Authorization": f"Bearer {srv.token}"}
        r = c.post("/api/auth/tokens", json={"role": "viewer", "name": "guest"}, headers=operator)
        assert r.status_code == 201, r.text
        viewer = {"Authorization": f"Bearer {r.json()['token']}"}
        r = c.delete("/api/datasets/ds-guarded", headers=viewer)
        assert r.status_code == 403 and "operator" in r.json()["detail"]
        assert folder.is_dir()
        assert c.delete("/api/datasets/ds-guarded", headers=operator).status_code == 200
    assert not folder.exists()


# -- the Datasets page ----------------------------------------------------------------------------

@pytest.mark.browser
def test_datasets_page_deletes_after_confirming_and_shows_a_refusal(server: tuple[Any, DataDir, Catalog], chromium: Any) -> None:
    srv, paths, cat = server
    gone = _add_dataset(paths, cat, "ds-page-gone")
    used = _add_dataset(paths, cat, "ds-page-used")
    _add_run(cat, "run-page", "ds-page-used", used)
    elsewhere = _add_dataset(paths, cat, "ds-page-elsewhere")
    ctx = chromium.new_context(viewport={"width": 1280, "height": 900})
    page = ctx.new_page()
    errors: list[str] = []
    dialogs: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))

    def confirm(dialog: Any) -> None:
        dialogs.append(dialog.message)
        dialog.accept()

    page.on("dialog", confirm)
    try:
        page.goto(f"{srv.url}/#/datasets")
        page.click("tr[data-dataset='ds-page-gone'] button.delete", timeout=15000)
        page.wait_for_selector("tr[data-dataset='ds-page-gone']", state="detached", timeout=15000)
        page.wait_for_selector("#datasets-status:has-text('Deleted ds-page-gone')", timeout=5000)
        assert not gone.exists() and D.get(cat, "ds-page-gone") is None
        # a dataset a run uses: the confirm names the run, and accepting it forces the deletion
        page.click("tr[data-dataset='ds-page-used'] button.delete")
        page.wait_for_selector("#datasets-status:has-text('Deleted ds-page-used')", timeout=15000)
        assert not used.exists() and D.get(cat, "ds-page-used") is None
        assert R.get_run(cat, "run-page") is not None  # the run stays
        # deleted behind the page's back (by the CLI, say): the refusal is shown, the row stays
        DEL.delete_dataset(paths, cat, "ds-page-elsewhere")
        page.click("tr[data-dataset='ds-page-elsewhere'] button.delete")
        page.wait_for_selector("#datasets-error:has-text('ds-page-elsewhere')", timeout=15000)
        assert page.locator("tr[data-dataset='ds-page-elsewhere']").count() == 1
        assert page.locator("#ds-detail [data-dataset]").count() == 0  # the buttons did not open a dataset
        if AXE.exists():  # the Delete buttons and the refusal, which the all-pages check never sees
            page.add_script_tag(path=str(AXE))
            found = page.evaluate("async () => (await axe.run(document, { resultTypes: ['violations'] })).violations"
                                  ".filter((v) => ['serious', 'critical'].includes(v.impact)).map((v) => v.id)")
            assert found == []
    finally:
        ctx.close()
    assert errors == []
    assert len(dialogs) == 3 and "ds-page-gone" in dialogs[0] and "recordings" in dialogs[0]
    assert "run-page" not in dialogs[0] and "used by run run-page" in dialogs[1] and "retrained" in dialogs[1]
    assert not elsewhere.exists()
