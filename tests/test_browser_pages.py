"""Every page of the UI in Chromium against the real app with login on, a sim robot, a recorded
session and two evaluated runs: no page error while navigating between all pages (Drive left
and re-entered, signing in twice), no serious accessibility violation on any page (axe-core from
npm, colour contrast included), the Run page's stages and buttons, live chart hover values, the
Runs form's dataset list, and the Drive page on a phone (portrait, landscape) and a tablet with
touch: the live view and the touch controls on one screen, no sideways scroll."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Callable

import pytest

from server.catalog import Catalog
from server.catalog import runs as R
from server.synthetic.session import record_session
from server.learn import service, worker
from server.synthetic.dataset import make_evaluated_run
from server.learn.report import write_report
from server.settings import DataDir

pytestmark = pytest.mark.browser
AXE = Path(__file__).resolve().parent.parent / "node_modules" / "axe-core" / "axe.min.js"
RUNS = ("cmp-a", "cmp-b")


@pytest.fixture
def axe_path() -> Path:
    """axe-core as npm installed it (``npm ci``, done by scripts/test.sh and .ci/run)."""
    if not AXE.exists():
        msg = f"{AXE} is missing: run `npm ci` in the repository (scripts/test.sh does)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return AXE


@pytest.fixture
def site(server_settings: Any, start_agent: Callable[..., Any]) -> Iterator[Any]:
    """The real app with login required, a sim agent, a recorded session and two evaluated runs."""
    from server.cli.serve import BackgroundServer, announce_login

    paths = DataDir(Path(server_settings.data_dir)).ensure()
    cat = Catalog(paths.catalog)
    sid = record_session(paths, cat, 40, world="office")
    for run_id, arch in zip(RUNS, ("netconemb", "netgated")):
        folder = make_evaluated_run(paths.runs / run_id, arch, seed=len(run_id) + (arch == "netgated"))
        cfg = json.loads((folder / "config.json").read_text())
        m = json.loads((folder / "metrics.json").read_text())
        R.create_run(cat, run_id, "synthetic", None, arch, cfg, status="evaluated")
        R.update_run(cat, run_id, epochs_done=cfg["epochs"], best_val_loss=0.01, best_epoch=cfg["epochs"] - 1,
                     metrics=service.metrics_summary(m))
        if run_id == RUNS[-1]:  # the Run page shown is cmp-b's; cmp-a's report would only cost seconds of drawing
            write_report(folder)
    cat.close()
    server_settings.auth = True
    start_agent("sim1")
    with BackgroundServer(server_settings) as srv:
        lines: list[str] = []
        announce_login(srv.app, srv.url, lines.append)
        srv.link = lines[0].split(": ", 1)[1]
        srv.token = lines[1].rsplit(" ", 1)[1]
        srv.sid, srv.paths = sid, paths
        yield srv


def _axe(page: Any, axe: Path, where: str) -> list[str]:
    """Serious and critical axe-core violations on the page as it is now."""
    page.add_script_tag(path=str(axe))
    res = page.evaluate("async () => (await axe.run(document, { resultTypes: ['violations'] })).violations"
                        ".map((v) => ({ id: v.id, impact: v.impact, help: v.help,"
                        " nodes: v.nodes.slice(0, 3).map((n) => `${n.target.join(' ')}: ${n.failureSummary}`) }))")
    return [f"{where}: {v['id']} ({v['impact']}): {v['help']} at {v['nodes']}" for v in res if v["impact"] in ("serious", "critical")]


# page -> (hash route, a selector that shows the page has rendered its content)
PAGES = {
    "Drive": ("#/drive", "#st-fps:not(:text('–'))"),
    "Sessions": ("#/sessions", "tr[data-session]"),
    "Session": ("#/session?id={sid}", "#frame-color[data-frame]"),
    "Datasets": ("#/datasets", "#dataset-sessions label"),
    "Runs": ("#/runs", "text=cmp-b"),
    "Run": ("#/run?id=cmp-b", "figure[data-figure='scatter'] img"),
    "Compare": ("#/compare?ids=cmp-a,cmp-b", "figure[data-figure='residuals'] img"),
    "Deploy": ("#/deploy", "main h1"),
    "System": ("#/system", ".graph svg"),
}


def _settle(page: Any) -> None:
    """Let the page's first requests finish before axe looks at it. Pages that poll (the live
    ones) may never go network-idle, and their ready selector has already appeared, so the
    wait is bounded instead of fatal."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        page.wait_for_load_state("networkidle", timeout=5000)
    except PlaywrightTimeout:
        pass


def test_all_pages_without_page_errors_or_serious_accessibility_violations(site: Any, chromium: Any, axe_path: Path) -> None:
    ctx = chromium.new_context(viewport={"width": 1280, "height": 900})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(f"{page.url}: {e}"))
    problems: list[str] = []
    try:
        page.goto(f"{site.url}/#/drive")
        page.wait_for_selector("#login-form, form", timeout=15000)
        assert "#/login" in page.url
        problems += _axe(page, axe_path, "Login")
        page.goto(site.link)
        page.wait_for_selector("#st-conn", timeout=15000)
        for name, (route, ready) in PAGES.items():
            page.evaluate("(h) => { location.hash = h; }", route.format(sid=site.sid))
            page.wait_for_selector(ready, timeout=20000)
            _settle(page)
            problems += _axe(page, axe_path, name)
        page.evaluate("() => { location.hash = '#/drive'; }")  # and leave Drive once more
        page.wait_for_selector("#st-fps:not(:text('–'))", timeout=15000)
        page.evaluate("() => { location.hash = '#/runs'; }")
        page.wait_for_selector("text=cmp-a", timeout=15000)
        page.click("#logout")  # and sign in again with the token: Drive once more
        page.wait_for_selector("#login-token", timeout=10000)
        page.fill("#login-token", site.token)
        page.click("#login-submit")
        page.wait_for_selector("#st-fps:not(:text('–'))", timeout=15000)
        page.evaluate("() => { location.hash = '#/sessions'; }")
        page.wait_for_selector("tr[data-session]", timeout=15000)
    finally:
        ctx.close()
    assert errors == [], errors
    assert problems == [], "\n".join(problems)


def _signed_in(chromium: Any, site: Any, **ctx_args: Any) -> tuple[Any, Any, list[str]]:
    ctx = chromium.new_context(**ctx_args)
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(site.link)
    return ctx, page, errors


def test_run_page_stages_buttons_hover_and_figure_download(site: Any, chromium: Any) -> None:
    ctx, page, errors = _signed_in(chromium, site, viewport={"width": 1280, "height": 900}, accept_downloads=True)
    try:
        page.goto(f"{site.url}/#/run?id=cmp-b")
        page.wait_for_selector("figure[data-figure='confusion'] figcaption", timeout=20000)
        # Table 3 and the error per steering level each have their figure under them (loaded), not in the gallery
        page.wait_for_function("() => [...document.querySelectorAll(\"figure[data-figure='ablation'] img, "
                               "figure[data-figure='per-level'] img\")].filter((i) => i.complete && i.naturalWidth > 0).length === 2",
                               timeout=60000)  # over 20 s once, with training on both cores
        placed = page.evaluate("""() => ['ablation', 'per-level'].map((name) => {
            const fig = document.querySelector(`figure[data-figure='${name}']`);
            const table = fig.parentElement.previousElementSibling;
            return [table.tagName, table.querySelector('th').parentElement.textContent,
                    document.querySelectorAll(`figure[data-figure='${name}']`).length];
        })""")
        assert placed[0][0] == "TABLE" and "zeroed in" in placed[0][1] and placed[0][2] == 1, placed
        assert placed[1][0] == "TABLE" and "quantized acc." in placed[1][1] and placed[1][2] == 1, placed
        assert "Ablation (Table 3)" in page.get_attribute("figure[data-figure='ablation'] img", "alt")
        # a closed-loop evaluation written later, and written again, shows without a reload
        cl = site.paths.runs / "cmp-b" / "closedloop.json"

        def closed_loop(distance: float) -> None:
            ci = {"value": 1.5, "lo": 0.5, "hi": 3.0}
            cl.write_text(json.dumps({"aggregate": {"driving_distance_m": distance, "collisions_per_100m_ci": ci,
                                                    "interventions_per_100m_ci": ci, "collision_free_share_ci": ci}}))

        closed_loop(123.0)
        page.wait_for_selector("td:text-is('123.0')", timeout=10000)
        closed_loop(456.0)
        page.wait_for_selector("td:text-is('456.0')", timeout=10000)
        cl.unlink()
        btn = lambda a: page.locator(f"#run-actions button[data-action='{a}']")  # noqa: E731
        # finished, evaluated, no checkpoint: nothing to cancel or resume, nothing to evaluate
        assert [btn(a).is_disabled() for a in ("cancel", "resume", "eval", "export", "report")] == [True, True, True, True, False]
        (site.paths.runs / "cmp-b" / "best.pt").write_bytes(b"checkpoint")
        page.wait_for_function("!document.querySelector(\"#run-actions button[data-action='eval']\").disabled", timeout=10000)
        assert btn("resume").is_disabled() and btn("cancel").is_disabled()

        # a stage as the job process announces it shows at once, and goes when it ends
        cat = Catalog(site.paths.catalog)
        try:
            before = worker._stage(cat, site.paths, "cmp-b", "export")
            page.wait_for_selector("#run-stage:text('exporting ONNX')", timeout=10000)
            page.wait_for_selector("#run-status[data-status='exporting']", timeout=10000)
            worker._stage_done(cat, site.paths, "cmp-b", "export", before)
            page.wait_for_selector("#run-status[data-status='evaluated']", timeout=10000)
            assert page.inner_text("#run-stage") == ""
        finally:
            cat.close()

        # hovering the live epoch chart shows the values at that epoch
        chart = page.locator("svg.chart").nth(1)
        box = chart.bounding_box()
        page.mouse.move(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.5)
        hover = chart.get_attribute("data-hover") or ""
        assert hover.startswith("epoch ") and "train: " in hover and "val: " in hover, hover
        assert page.locator("svg.chart .tip text").count() == 3

        with page.expect_download() as dl:
            page.click("#figures-zip")
        import zipfile

        with zipfile.ZipFile(dl.value.path()) as z:
            names = z.namelist()
        assert "cmp-b-figures/scatter.pdf" in names and "cmp-b-figures/scatter.png" in names and "cmp-b-figures/loss.svg" in names

        page.goto(f"{site.url}/#/compare?ids=cmp-a,cmp-b")
        page.wait_for_selector("figure[data-figure='scatter'] figcaption:text('shared axes')", timeout=20000)
        assert page.evaluate("() => document.querySelector(\"figure[data-figure='ablation']\").parentElement"
                             ".previousElementSibling.textContent.includes('zeroed in')")
        with page.expect_download() as dl:
            page.click("#figures-zip")
        with zipfile.ZipFile(dl.value.path()) as z:
            assert {"compare-figures/loss.pdf", "compare-figures/residuals.png"} <= set(z.namelist())
    finally:
        ctx.close()
    assert errors == []


def test_runs_form_lists_datasets_or_links_to_build_one(site: Any, chromium: Any) -> None:
    ctx, page, errors = _signed_in(chromium, site, viewport={"width": 1280, "height": 900})
    try:
        page.goto(f"{site.url}/#/runs")
        page.wait_for_selector("#run-no-datasets a[href='#/datasets']", timeout=15000)
        assert page.locator("#new-run button[type=submit]").is_disabled()
        assert page.locator("#new-run input[name=dataset_id]").count() == 0  # no free-text id box
        page.click("#run-no-datasets a")
        page.wait_for_selector("#dataset-sessions label", timeout=15000)
    finally:
        ctx.close()
    assert errors == []


def test_runs_form_queues_a_run_with_the_ticked_augmentation(site: Any, chromium: Any) -> None:
    from server.catalog import datasets as DS
    from server.synthetic.dataset import make_synthetic_dataset

    folder = make_synthetic_dataset(site.paths.datasets / "tiny-aug", n=20, seed=1)
    card = json.loads((folder / "card.json").read_text())
    cat = Catalog(site.paths.catalog)
    try:
        DS.insert(cat, DS.DatasetRow(id="tiny-aug", hash=card.get("hash", "h"), frames=20, path="datasets/tiny-aug", card=card), [])
    finally:
        cat.close()
    ctx, page, errors = _signed_in(chromium, site, viewport={"width": 1280, "height": 900})
    try:
        page.goto(f"{site.url}/#/runs")
        page.wait_for_selector("#run-dataset option[value='tiny-aug']", state="attached", timeout=15000)
        page.select_option("#new-run select[name=preset]", "tiny")
        page.fill("#new-run input[name=epochs]", "1")
        page.check("#run-augment input[value=mirror]")
        page.click("#new-run button[type=submit]")
        page.wait_for_url("**/#/run?id=*", timeout=15000)  # queued: the page moves to the new run
        run_id = page.url.rsplit("id=", 1)[1]
    finally:
        ctx.close()
    assert errors == []
    config = json.loads((site.paths.runs / run_id / "config.json").read_text())
    assert config["augment"] == ["mirror"] and config["preset"] == "tiny" and config["epochs"] == 1


DEVICES = {
    "phone portrait": {"viewport": {"width": 390, "height": 844}, "device_scale_factor": 3},
    "phone landscape": {"viewport": {"width": 844, "height": 390}, "device_scale_factor": 3},
    "tablet": {"viewport": {"width": 820, "height": 1180}, "device_scale_factor": 2},
}
ON_SCREEN = ["#live-color", "#live-depth", "#btn-left", "#btn-right", "#btn-go", "#btn-stop", "#estop",
             ".lvl[data-level='3']", ".lvl[data-level='-3']"]


@pytest.mark.parametrize("device", list(DEVICES))
def test_drive_page_fits_a_touch_screen(site: Any, chromium: Any, device: str) -> None:
    ctx, page, errors = _signed_in(chromium, site, has_touch=True, is_mobile=True, **DEVICES[device])
    try:
        page.wait_for_selector("#st-fps:not(:text('–'))", timeout=20000)
        page.wait_for_selector("#role[data-state='operator']", timeout=10000)
        w, h, sw = page.evaluate("() => [innerWidth, innerHeight, document.documentElement.scrollWidth]")
        assert sw <= w, f"{device}: page is {sw} px wide in a {w} px viewport"
        for sel in ON_SCREEN:
            b = page.locator(sel).bounding_box()
            assert b and b["x"] >= 0 and b["y"] >= 0 and b["x"] + b["width"] <= w + 0.5 and b["y"] + b["height"] <= h + 0.5, \
                f"{device}: {sel} at {b} is not inside the {w}x{h} screen"
        live = page.locator("#live-color").bounding_box()
        assert live["width"] >= 150, f"{device}: live view only {live['width']} px wide"
        for sel in ("#nav a[href='#/system']", "#nav a[href='#/drive']"):
            b = page.locator(sel).bounding_box()
            assert b["x"] + b["width"] <= w, f"{device}: navigation cut off at {sel}"
        page.tap("#btn-left")  # touch steers
        page.wait_for_selector(".lvl.active[data-level='1']", timeout=5000)
    finally:
        ctx.close()
    assert errors == []
