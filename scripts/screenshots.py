"""Regenerate the README's screenshots in headless Chromium: the Drive page and a run's report.

    python scripts/screenshots.py                              # the Drive page only
    python scripts/screenshots.py --data-dir D --run RUN       # and RUN's report (an evaluated run)

The Drive page is shot against a fresh server and a simulated robot (MuJoCo, office world) on
loopback, in a temporary data directory; the report is the run's own ``report.html`` in ``D``,
written again first. Images go to ``docs/img/`` (``drive.png``, ``report.png``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu"]


def shoot_drive(out: Path, browser: object) -> None:
    """The Drive page with live frames from a sim robot, at 1280x900."""
    from robot_agent.zenoh_config import free_tcp_endpoint, listener
    from server.cli.demo import start_sim_agent
    from server.cli.serve import BackgroundServer, free_port
    from server.settings import Settings

    endpoint = free_tcp_endpoint()
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(data_dir=Path(tmp), host="127.0.0.1", port=free_port(), zenoh=listener(endpoint), auth=False)
        with BackgroundServer(settings) as srv:
            agent = start_sim_agent(endpoint, "sim1", "office", 3)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 900})  # type: ignore[attr-defined]
                page.goto(f"{srv.url}/#/drive")
                page.wait_for_selector("#role[data-state='operator']", timeout=30000)
                page.wait_for_function("document.querySelector('#st-fps').textContent !== '–'", timeout=30000)
                page.click("#btn-left")
                page.wait_for_timeout(1500)  # a few frames after the turn, for the picture
                page.screenshot(path=str(out))
                page.close()
            finally:
                agent.stop()


def shoot_report(data_dir: Path, run: str, out: Path, browser: object) -> None:
    """``RUN``'s report from its Table 2 on (the metrics, Table 3 and the first figures), at 1100 px
    wide; the settings table above it is left out (it holds the data folder's local path)."""
    from server.learn.report import write_report

    html = write_report(data_dir / "runs" / run)
    page = browser.new_page(viewport={"width": 1100, "height": 1400})  # type: ignore[attr-defined]
    page.goto(html.as_uri())
    box = page.locator("h2").first.bounding_box()
    top = max(0.0, box["y"] - 16) if box else 0.0
    page.screenshot(path=str(out), full_page=True, clip={"x": 0, "y": top, "width": 1100, "height": 1400})
    page.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-dir", type=Path, help="data directory holding the run for the report screenshot")
    ap.add_argument("--run", help="an evaluated run id for the report screenshot")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img")
    ns = ap.parse_args(argv)
    if bool(ns.run) != bool(ns.data_dir):
        ap.error("--run and --data-dir go together")
    from playwright.sync_api import sync_playwright

    ns.out.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            shoot_drive(ns.out / "drive.png", browser)
            print(ns.out / "drive.png")
            if ns.run:
                shoot_report(ns.data_dir, ns.run, ns.out / "report.png", browser)
                print(ns.out / "report.png")
        finally:
            browser.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
