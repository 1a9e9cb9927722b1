"""Access tokens in the web UI (System page), in Chromium against the real app with login on:
an operator makes a viewer token, copies its secret (shown once), sees it listed, revokes it
after a confirmation, and the token no longer signs anyone in. A viewer sees no token panel;
with login off the page says there are no tokens.
axe-core checks the page with the new secret on screen."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator

import httpx
import pytest

from tests import test_browser_pages as pages
from tests.conftest import signed_in_server

pytestmark = pytest.mark.browser
axe_path = pages.axe_path  # the fixture: axe-core as npm installed it


@pytest.fixture
def site(server_settings: Any) -> Iterator[Any]:
    with signed_in_server(server_settings) as srv:
        yield srv


def _me(srv: Any, token: str) -> httpx.Response:
    return httpx.get(f"{srv.url}/api/robots", headers={"Authorization": f"Bearer {token}"}, timeout=10)


def test_make_copy_list_and_revoke_a_token_in_the_ui(site: Any, chromium: Any, axe_path: Path) -> None:
    ctx = chromium.new_context(viewport={"width": 1280, "height": 900})
    ctx.grant_permissions(["clipboard-read", "clipboard-write"], origin=site.url)
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto(site.link)  # the one-time link: an operator's session
        page.goto(f"{site.url}/#/system")
        page.wait_for_selector("#token-list tbody tr")  # the start-up token is listed
        page.fill("#token-name", "guest-ui")
        page.select_option("#token-role", "viewer")
        page.select_option("#token-expiry", "7")
        page.click("#new-token button[type=submit]")
        secret = page.wait_for_selector("#new-token-value").input_value()
        assert secret.startswith("stl_")
        kid = secret.split("_")[1]
        assert _me(site, secret).status_code == 200  # the shown secret works

        page.click("#new-token-secret button:has-text('Copy token')")
        page.wait_for_selector("#new-token-secret [role=status]:has-text('Copied')")
        assert page.evaluate("navigator.clipboard.readText()") == secret

        row = page.wait_for_selector(f"#token-list tr[data-kid='{kid}']")
        text = row.inner_text()
        assert "guest-ui" in text and "viewer" in text.lower() and "never" not in text  # it expires
        assert pages._axe(page, axe_path, "system with a new token") == []

        page.click("#new-token-secret button:has-text('Done')")
        assert page.query_selector("#new-token-value") is None  # shown once: gone from the page

        dialogs: list[str] = []

        def accept(d: Any) -> None:
            dialogs.append(d.message)
            d.accept()

        page.once("dialog", accept)
        page.click(f"#token-list tr[data-kid='{kid}'] button:has-text('Revoke')")
        page.wait_for_selector(f"#token-list tr[data-kid='{kid}']", state="detached")
        assert dialogs and "guest-ui" in dialogs[0]
        assert _me(site, secret).status_code == 401  # revoked: no longer signs in
        listed = httpx.get(f"{site.url}/api/auth/tokens", headers={"Authorization": f"Bearer {site.token}"}).json()
        assert kid not in {t["kid"] for t in listed}
        assert errors == []
    finally:
        ctx.close()


def test_a_dismissed_confirmation_keeps_the_token_and_viewers_see_no_panel(site: Any, chromium: Any) -> None:
    made = httpx.post(f"{site.url}/api/auth/tokens", json={"role": "viewer", "name": "watcher"},
                      headers={"Authorization": f"Bearer {site.token}"}, timeout=10).json()
    assert _me(site, made["token"]).status_code == 200  # used once: the list says when
    ctx = chromium.new_context()
    page = ctx.new_page()
    try:
        page.goto(site.link)
        page.goto(f"{site.url}/#/system")
        cells = page.wait_for_selector(f"#token-list tr[data-kid='{made['kid']}']").query_selector_all("td")
        assert "not since" not in cells[5].inner_text() and cells[5].query_selector("time") is not None
        page.once("dialog", lambda d: d.dismiss())
        page.click(f"#token-list tr[data-kid='{made['kid']}'] button:has-text('Revoke')")
        page.wait_for_selector(f"#token-list tr[data-kid='{made['kid']}']")
        assert _me(site, made["token"]).status_code == 200  # not revoked

        viewer = chromium.new_context()
        vpage = viewer.new_page()
        try:
            vpage.goto(made["link"])  # the viewer's own one-time link
            vpage.goto(f"{site.url}/#/system")
            vpage.wait_for_selector("#system-graph")
            assert vpage.query_selector("#token-list") is None
        finally:
            viewer.close()
    finally:
        ctx.close()


def test_with_login_off_the_system_page_says_there_are_no_tokens(live_server: Any, chromium: Any) -> None:
    page = chromium.new_page()
    try:
        page.goto(f"{live_server.url}/#/system")
        note = page.wait_for_selector("section.tokens").inner_text()
        assert "Login is off" in note and page.query_selector("#new-token") is None
    finally:
        page.close()
