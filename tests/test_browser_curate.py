"""The curation pages in a real browser (Debian Chromium via Playwright): list, scrub, trim, undo."""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from server.catalog.db import Catalog
from server.synthetic.session import record_session
from server.settings import DataDir

pytestmark = pytest.mark.browser
PAGES = {"sessions": "Sessions", "session": "Session", "datasets": "Datasets"}


@pytest.fixture
def served(server_settings: Any) -> Iterator[Any]:
    from server.cli.serve import BackgroundServer

    paths = DataDir(Path(server_settings.data_dir)).ensure()
    cat = Catalog(paths.catalog)
    sid = record_session(paths, cat, 120, world="office")
    cat.close()
    with BackgroundServer(server_settings) as srv:
        srv.sid = sid
        yield srv


def _register_pages(page: Any) -> None:
    """Serve web/js/pages.js with the curation pages in it, if it does not list them yet."""

    def handle(route: Any) -> None:
        resp = route.fetch()
        body = resp.text()
        extra = "".join(f"  {{ name: '{n}', title: '{t}', load: () => import('./pages/{n}.js') }},\n"
                        for n, t in PAGES.items() if f"pages/{n}.js" not in body)  # fmt: skip
        body = body.replace("export const PAGES = [\n", "export const PAGES = [\n" + extra, 1)
        route.fulfill(response=resp, body=body, headers={**resp.headers, "content-type": "text/javascript"})

    page.route(re.compile(r".*/js/pages\.js$"), handle)


@contextmanager
def _page(chromium: Any) -> Iterator[Any]:
    """A fresh browser page with the curation pages registered; fails the test on any page error."""
    ctx = chromium.new_context(viewport={"width": 1200, "height": 900})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    _register_pages(page)
    try:
        yield page
        assert errors == [], errors
    finally:
        ctx.close()


def test_scrub_trim_undo(served: Any, chromium: Any) -> None:
    with _page(chromium) as page:
        page.goto(f"{served.url}/#/sessions")
        row = page.locator(f"tr[data-session='{served.sid}']")
        row.wait_for(timeout=15000)
        assert "120" in row.inner_text()
        page.fill("#session-search", "no-such-thing")
        page.wait_for_selector(f"tr[data-session='{served.sid}']", state="detached", timeout=5000)
        page.fill("#session-search", "office")
        row.wait_for(timeout=5000)
        row.click()

        page.wait_for_selector("#frame-color[data-frame='0']", timeout=15000)
        viewer = page.locator(".session-viewer")
        # scrub: drag on the timeline from 10% to 75%; the frame follows and the image is fetched
        box = page.locator("#timeline").bounding_box()
        y = box["y"] + box["height"] / 2
        page.mouse.move(box["x"] + box["width"] * 0.1, y)
        page.mouse.down()
        for f in (0.3, 0.5, 0.75):
            page.mouse.move(box["x"] + box["width"] * f, y)
        page.mouse.up()
        frame = int(viewer.get_attribute("data-frame"))
        assert 75 <= frame <= 105, frame
        page.wait_for_selector(f"#frame-color[data-frame='{frame}']", timeout=5000)
        page.wait_for_selector(f"#frame-depth[data-frame='{frame}']", timeout=5000)
        page.keyboard.press("ArrowRight")
        page.wait_for_selector(f"#frame-color[data-frame='{frame + 1}']", timeout=5000)

        # trim: Out at frame 99, In at frame 10 -> keeps [10, 100): removes 30 of 120
        def goto(i: int) -> None:
            page.keyboard.press("Home")
            for _ in range(i // 10):
                page.keyboard.press("Shift+ArrowRight")
            for _ in range(i % 10):
                page.keyboard.press("ArrowRight")
            page.wait_for_function(f"() => document.querySelector('.session-viewer').dataset.frame === '{i}'", timeout=5000)

        goto(99)
        page.click("#mark-out")
        goto(10)
        page.click("#mark-in")
        assert page.inner_text("#selection") == "frames 10–99 (90)"
        page.click("#do-trim")
        page.wait_for_selector("#edit-list li.trim", timeout=5000)
        assert "removes 30 frames" in page.inner_text("#edit-list")
        assert "90 effective" in page.inner_text("#edit-summary")

        # an overlapping exclude is refused with the server's reason
        page.click("#do-exclude")
        page.wait_for_selector("#edit-list li.exclude", timeout=5000)
        assert "removes 90 frames" in page.inner_text("#edit-list li.exclude")
        page.click("#do-exclude")
        page.wait_for_function("() => document.querySelector('#edit-error').textContent.includes('overlaps')", timeout=5000)

        # undo twice (button and Ctrl+Z): back to the recording as it is; redo brings the trim back
        page.click("#undo")
        page.wait_for_selector("#edit-list li.exclude", state="detached", timeout=5000)
        page.keyboard.press("Control+z")
        page.wait_for_selector("#edit-list li.trim", state="detached", timeout=5000)
        assert "120 effective" in page.inner_text("#edit-summary")
        page.click("#redo")
        page.wait_for_selector("#edit-list li.trim", timeout=5000)

        # export the edited copy: the button waits while it is written, then links the 90 frames
        page.click("#export")
        page.wait_for_selector("#export-result a:text('90 frames')", timeout=20000)
        assert page.locator("#export").is_enabled()

        # play at 4x moves the playhead forward
        page.select_option("#speed", "4")
        start = int(viewer.get_attribute("data-frame"))
        page.click("#play")
        page.wait_for_function(f"() => Number(document.querySelector('.session-viewer').dataset.frame) > {start + 5}",
                               timeout=10000)
        page.click("#play")


def test_datasets_page_builds(served: Any, chromium: Any) -> None:
    with _page(chromium) as page:
        page.goto(f"{served.url}/#/datasets?sessions={served.sid}")
        page.wait_for_selector("#ds-preview svg", timeout=15000)
        text = page.inner_text("#ds-preview-text")  # 120 frames; the automatic shift (300 ms at 30 Hz) drops 10
        assert "110 frames" in text and "automatic per-session shift" in text
        page.fill("#ds-shift", "100")
        page.dispatch_event("#ds-shift", "change")
        page.wait_for_function("() => document.querySelector('#ds-preview-text')?.textContent.includes('100 ms')", timeout=5000)
        page.fill("#ds-name", "browser")
        page.click("#ds-build")
        page.wait_for_selector("#ds-job-status[data-status='done']", timeout=60000)
        page.wait_for_selector("#ds-detail [data-dataset]", timeout=10000)
        assert "browser" in page.inner_text("#ds-detail")
        assert page.locator("#datasets-table tbody tr[data-dataset]").count() == 1
        # export as a job: a progress bar while it is queued and runs, then the folder
        page.evaluate("""() => { window.exportSeen = []; const out = document.querySelector('#ds-detail .export-out');
            new MutationObserver(() => window.exportSeen.push([!!out.querySelector('progress'), out.textContent]))
              .observe(out, { childList: true, subtree: true, characterData: true }); }""")
        page.click("#ds-detail button.export-numpy")
        page.wait_for_function("() => document.querySelector('#ds-detail .export-out').textContent.startsWith('numpy: ')",
                               timeout=60000)
        seen = page.evaluate("() => window.exportSeen")
        assert any(bar and "numpy export" in text for bar, text in seen), seen
        assert page.inner_text("#ds-detail .export-out").endswith("-numpy") and page.locator("#ds-detail button.export-numpy").is_enabled()
        page.select_option("#ds-label", "expert")  # this session was recorded without a sim expert
        page.click("#ds-build")
        page.wait_for_function("() => document.querySelector('#dataset-error').textContent"
                               ".includes('carries no expert labels')", timeout=10000)


def test_sessions_page_imports_a_file_from_the_imports_folder(served: Any, chromium: Any) -> None:
    import shutil

    paths = DataDir(Path(served.settings.data_dir))
    src = next(paths.recordings.glob(f"{served.sid}.mcap"))
    shutil.copy(src, paths.imports / "from-usb.mcap")
    (paths.imports / "broken.mcap").write_bytes(b"not an mcap at all")
    with _page(chromium) as page:
        page.goto(f"{served.url}/#/sessions")
        page.locator(f"tr[data-session='{served.sid}']").wait_for(timeout=15000)
        page.click("#import-panel summary")
        page.wait_for_selector("tr[data-import='from-usb.mcap']", timeout=10000)
        assert str(paths.imports.resolve()) in page.inner_text("#imports-folder")
        page.click("button.import[data-file='broken.mcap']")
        page.wait_for_function("() => document.querySelector('#import-status').textContent.includes('not a readable MCAP')",
                               timeout=15000)
        page.click("button.import[data-file='from-usb.mcap']")
        page.wait_for_function("() => / session \\S+, 120 frames$/.test(document.querySelector('#import-status').textContent)",
                               timeout=30000)  # the result, not the progress line ("... of 120 frames written")
        assert page.is_hidden("#import-progress")  # the bar goes with the import it followed
        page.wait_for_function("() => document.querySelectorAll('#sessions-table tr[data-session]').length === 2",
                               timeout=10000)
