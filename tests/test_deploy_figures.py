"""A closed-loop result's figures on the Deploy page: the real app serves each figure (SVG, PDF,
300 dpi PNG), their zip and the report by the result's name, 404s for anything else, and the
page shows the ticked run's latest figures in Chromium with links to download them."""

from __future__ import annotations

import io
import json
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.settings import DataDir, Settings


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[DataDir, str]:
    """An exported run driven closed-loop once with the expert (the real runner, the real report)."""
    from server.closedloop.runner import run_closed_loop
    from server.synthetic.run import make_run

    paths = DataDir(tmp_path_factory.mktemp("deploy-figures") / "data").ensure()
    make_run(paths.runs / "straight", "netgated", "tiny", omega=0.0)
    summary = run_closed_loop(["straight"], episodes=1, seconds=2.0, data_dir=paths.root, worlds=["empty_room"], record=False)
    (paths.root / "closedloop" / "unfinished").mkdir()  # a result folder with no figures (yet)
    from server.catalog import Catalog
    from server.catalog import runs as R

    cat = Catalog(paths.catalog)
    try:
        cfg = json.loads((paths.runs / "straight" / "config.json").read_text())
        R.create_run(cat, "straight", "untrained", None, "netgated", cfg, status="exported")
        from server.catalog import jobs as J

        job = J.enqueue(cat, "closedloop", {"run_ids": ["straight"], "episodes": 3})  # stopped after 2 of 6 episodes
        J.set_progress(cat, job.id, {"type": "episode", "driver": "expert", "done": 2, "total": 6})
        J.finish(cat, job.id, "cancelled")
    finally:
        cat.close()
    return paths, Path(summary["report"]).parent.name


def _settings(paths: DataDir) -> Settings:
    from robot_agent.zenoh_config import free_tcp_endpoint, listener
    from server.cli.serve import free_port

    return Settings(data_dir=paths.root, host="127.0.0.1", port=free_port(), zenoh=listener(free_tcp_endpoint()), auth=False)


@pytest.fixture
def client(data: tuple[DataDir, str]) -> Iterator[TestClient]:
    from server.app import create_app

    with TestClient(create_app(_settings(data[0])), base_url="http://localhost") as c:
        yield c


def test_a_results_figures_are_served_by_name_in_every_format(client: TestClient, data: tuple[DataDir, str]) -> None:
    _, name = data
    (run,) = client.get("/api/deploy/runs").json()
    assert run["run_id"] == "straight" and run["closed_loop"]["result"] == name
    r = client.get(f"/api/deploy/results/{name}/figures")
    assert r.status_code == 200, r.text
    view = r.json()
    assert view["drivers"] == ["straight", "expert"] and view["zip"] == f"/api/deploy/results/{name}/figures.zip"
    assert [f["name"] for f in view["figures"]] == ["rates", "steering-levels", "episode-00-empty_room-1000"]
    rates = view["figures"][0]
    assert "95%" in rates["title"] and set(rates["files"]) == {"svg", "pdf", "png"}
    svg = client.get(rates["files"]["svg"])
    assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml")
    root = ET.fromstring(svg.content)
    assert root.tag == "{http://www.w3.org/2000/svg}svg" and "collisions per 100 m" in svg.text
    assert client.get(rates["files"]["pdf"]).content.startswith(b"%PDF-")
    from PIL import Image

    with Image.open(io.BytesIO(client.get(rates["files"]["png"]).content)) as im:
        assert im.format == "PNG" and round(im.info["dpi"][0]) == 300
    z = client.get(view["zip"])
    assert z.status_code == 200 and z.headers["content-type"] == "application/zip"
    names = zipfile.ZipFile(io.BytesIO(z.content)).namelist()
    assert {f"{name}-figures/rates.{x}" for x in ("svg", "pdf", "png")} <= set(names) and len(names) == 9
    report = client.get(view["report"])
    assert report.status_code == 200 and 'href="figures.zip"' in report.text  # resolves to the zip route above


@pytest.mark.parametrize("path", [
    "/api/deploy/results/nope/figures",  # no such result
    "/api/deploy/results/unfinished/figures",  # a folder without figures
    "/api/deploy/results/unfinished/figures.zip",
    "/api/deploy/results/nope/report",
    "/api/deploy/results/..%2Fruns/figures",
    "/api/deploy/results/.hidden/figures",
    "/api/deploy/results/" + "a" * 300 + "/figures",
    "/api/deploy/results/{name}/figure/figures.json",  # on disk, but not a figure
    "/api/deploy/results/{name}/figure/nope.svg",
    "/api/deploy/results/{name}/figure/..%2F..%2Fsummary.json",
    "/api/deploy/results/{name}/figure/rates.svg%00",
])
def test_unknown_results_and_files_are_a_clear_4xx(client: TestClient, data: tuple[DataDir, str], path: str) -> None:
    r = client.get(path.format(name=data[1]))
    assert r.status_code in (404, 422), (path, r.status_code, r.text)
    assert r.json()["detail"]
    if "unfinished" in path and r.status_code == 404:
        assert "no figures" in r.json()["detail"]


@pytest.mark.browser
def test_the_deploy_page_shows_the_ticked_runs_closed_loop_figures(data: tuple[DataDir, str], chromium: Any) -> None:
    from server.cli.serve import BackgroundServer

    paths, name = data
    with BackgroundServer(_settings(paths)) as srv:
        ctx = chromium.new_context(viewport={"width": 1280, "height": 900}, accept_downloads=True)
        page = ctx.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        try:
            page.goto(f"{srv.url}/#/deploy")
            page.wait_for_selector("#deploy-runs input[data-run='straight']", timeout=20000)
            page.wait_for_selector("#closedloop-figures :text('No closed-loop figures yet')", timeout=10000)  # nothing ticked
            page.check("#deploy-runs input[data-run='straight']")
            page.wait_for_selector(f"#closedloop-figures-of[data-result='{name}']", timeout=10000)
            rates = page.locator("#closedloop-figures figure[data-figure='rates'] img")
            rates.wait_for(timeout=10000)
            page.wait_for_function("document.querySelector(\"figure[data-figure='rates'] img\").naturalWidth > 0", timeout=10000)
            assert "95%" in (rates.get_attribute("alt") or "")
            links = page.locator("figure[data-figure='rates'] .fig-files a")
            assert [links.nth(i).get_attribute("data-format") for i in range(links.count())] == ["svg", "pdf", "png"]
            assert page.locator("figure[data-figure='steering-levels'] img").count() == 1
            assert page.locator("#closedloop-episodes figure[data-figure='episode-00-empty_room-1000']").count() == 1
            with page.expect_download() as dl:
                page.click("#closedloop-figures-zip")
            with zipfile.ZipFile(dl.value.path()) as z:
                assert f"{name}-figures/rates.pdf" in z.namelist()
            with page.expect_download() as dl:
                links.nth(1).click()
            assert Path(dl.value.path()).read_bytes().startswith(b"%PDF-")
            # The closed-loop form asks for the camera-view experts when ticked (the request as sent; the
            # route itself is tested in tests/test_job_kinds.py).
            sent: list[dict] = []

            def capture(route: Any) -> None:
                sent.append(json.loads(route.request.post_data or "{}"))
                route.abort()

            page.route("**/api/deploy/closedloop", lambda route: capture(route) if route.request.method == "POST"
                       else route.continue_())
            page.select_option("#closedloop-suite", "quick")
            page.check("#closedloop-camera-experts")
            page.click("button:text('Evaluate ticked runs')")
            page.wait_for_function("document.body.innerText.includes('closed loop:')", timeout=10000)
            assert sent and sent[-1]["run_ids"] == ["straight"] and sent[-1]["suite"] == "quick"
            assert sent[-1]["expert_views"] == ["camera", "camera-memory"]
            page.unroute("**/api/deploy/closedloop")
            page.uncheck("#deploy-runs input[data-run='straight']")  # back to nothing shown
            page.wait_for_selector("#closedloop-figures :text('No closed-loop figures yet')", timeout=10000)
            page.click(f"#deploy-runs button[data-show-result='{name}']")  # or pick the run's result by its button
            page.wait_for_selector(f"#closedloop-figures-of[data-result='{name}']", timeout=10000)

            page.goto(f"{srv.url}/#/run?id=straight")  # the run's page: its closed-loop rates as a figure, not only a table
            page.wait_for_selector(f"#run-closedloop-figures[data-result='{name}'] figure[data-figure='rates'] img", timeout=20000)
            page.wait_for_function("document.querySelector(\"#run-closedloop-figures figure[data-figure='rates'] img\")"
                                   ".naturalWidth > 0", timeout=10000)
            assert page.locator("#run-closedloop-figures figure[data-figure^='episode-']").count() == 0  # those stay on Deploy

            page.goto(f"{srv.url}/#/runs")  # the job queue shows how far a job got as a bar with counts
            bar = page.locator("progress[aria-label^='job '][aria-label$=' progress']")
            bar.wait_for(timeout=20000)
            assert (bar.get_attribute("value"), bar.get_attribute("max")) == ("2", "6")
            assert "2/6 episode" in page.inner_text("main")
        finally:
            ctx.close()
    assert errors == []
    assert json.loads((paths.runs / "straight" / "closedloop.json").read_text())["report"].endswith(f"{name}/report.html")
