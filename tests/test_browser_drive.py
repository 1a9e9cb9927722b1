"""The web UI in real Chromium, against the real server and the agent on the MuJoCo sim."""

from __future__ import annotations

from typing import Any

import pytest

pytestmark = pytest.mark.browser


def _state(sim_server: Any) -> Any:
    return sim_server.services.bridge.robot("sim1").state


def test_drive_page_frames_keys_and_recording(sim_server: Any, chromium: Any, tmp_path: Any) -> None:
    bridge = sim_server.services.bridge
    page = chromium.new_page(viewport={"width": 1200, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto(f"{sim_server.url}/#/drive?robot=sim1")
        page.wait_for_function("(window.__steerlabG2G || []).length >= 3", timeout=15000)
        page.wait_for_selector('#role[data-state="operator"]', timeout=5000)
        assert page.locator("#robot-picker").input_value() == "sim1"

        # Steering shows at once (optimistic), before any server round trip.
        page.keyboard.press("ArrowLeft")
        page.keyboard.press("KeyA")
        assert page.locator(".lvl.active").get_attribute("data-level") == "2"
        yaw0 = _state(sim_server).pose[2]
        page.keyboard.press("ArrowUp")
        assert bridge.wait_for(lambda: _state(sim_server).stop_reason is None and _state(sim_server).applied["angular"] == 0.2, 5)
        assert bridge.wait_for(lambda: _state(sim_server).pose[2] - yaw0 > 0.03, 5)
        page.wait_for_function("document.querySelector('#st-rtt').textContent.endsWith('ms')", timeout=5000)
        page.wait_for_function("document.querySelector('#st-watchdog').textContent === 'ok'", timeout=5000)
        page.keyboard.press("ArrowRight")
        page.keyboard.press("ArrowRight")
        page.keyboard.press("KeyD")
        assert page.locator(".lvl.active").get_attribute("data-level") == "-1"
        assert bridge.wait_for(lambda: _state(sim_server).applied["angular"] == -0.1, 5)
        page.keyboard.press("Space")  # emergency stop
        assert bridge.wait_for(lambda: _state(sim_server).stop_reason == "stop_command", 5)
        page.wait_for_function("document.querySelector('#st-watchdog').textContent.startsWith('stopped')", timeout=5000)

        page.click("#record")
        page.wait_for_function("Number(document.querySelector('#rec-frames').textContent) > 5", timeout=10000)
        page.click("#record")
        page.wait_for_selector("#sessions li[data-session]", timeout=10000)
        assert "sim1" in page.locator("#sessions li").first.get_attribute("data-session")
        page.screenshot(path=str(tmp_path / "drive.png"), full_page=True)
        assert not errors, errors
    finally:
        page.close()


def test_second_browser_views_then_takes_over(sim_server: Any, chromium: Any) -> None:
    ctx_a, ctx_b = chromium.new_context(), chromium.new_context()
    try:
        a, b = ctx_a.new_page(), ctx_b.new_page()
        a.goto(f"{sim_server.url}/#/drive?robot=sim1")
        a.wait_for_selector('#role[data-state="operator"]', timeout=10000)
        b.goto(f"{sim_server.url}/#/drive?robot=sim1")
        b.wait_for_selector('#role[data-state="viewer"]', timeout=10000)
        assert b.locator("#btn-go").is_disabled()
        b.click("#takeover")
        b.wait_for_selector('#role[data-state="operator"]', timeout=5000)
        a.wait_for_selector('#role[data-state="viewer"]', timeout=5000)
        b.keyboard.press("KeyW")
        bridge = sim_server.services.bridge
        assert bridge.wait_for(lambda: _state(sim_server).stop_reason is None, 5)
        assert sim_server.services.control.status("sim1")["operator"] == b.evaluate("localStorage.getItem('steerlab.operator')")
        # Closing the operator's tab stops the robot.
        b.close()
        assert bridge.wait_for(lambda: _state(sim_server).stop_reason is not None, 2)
    finally:
        ctx_a.close()
        ctx_b.close()


def test_system_page_draws_the_graph(sim_server: Any, chromium: Any) -> None:
    page = chromium.new_page()
    try:
        page.goto(f"{sim_server.url}/#/system")
        page.wait_for_selector('#system-graph .edge-label[data-key="steerlab/sim1/frames"]', timeout=10000)
        page.wait_for_selector('#system-graph .node.agent.ok', timeout=5000)
        row = page.locator('table.keys tr[data-key="steerlab/sim1/frames"] td.num').first
        page.wait_for_function(
            "Number(document.querySelector('table.keys tr[data-key=\"steerlab/sim1/frames\"] td.num').textContent) > 5",
            timeout=5000)
        assert float(row.text_content()) > 5
    finally:
        page.close()


FAKE_GAMEPAD = """
window.__pad = { id: 'test pad', index: 0, connected: true, timestamp: 0, mapping: 'standard',
  axes: [0, 0, 0, 0], buttons: Array.from({ length: 16 }, () => ({ pressed: false, touched: false, value: 0 })) };
Object.defineProperty(navigator, 'getGamepads', { value: () => [window.__pad] });
"""


def test_gamepad_stick_steers_and_buttons_go_stop(sim_server: Any, chromium: Any) -> None:
    bridge = sim_server.services.bridge
    page = chromium.new_page()
    try:
        page.add_init_script(FAKE_GAMEPAD)
        page.goto(f"{sim_server.url}/#/drive?robot=sim1")
        page.wait_for_selector('#role[data-state="operator"]', timeout=10000)
        page.wait_for_function("document.querySelector('#gamepad').textContent.includes('test pad')", timeout=5000)
        page.evaluate("window.__pad.axes[0] = -0.95")  # stick hard left
        page.wait_for_function("document.querySelector('.lvl.active').dataset.level === '3'", timeout=5000)
        page.evaluate("window.__pad.buttons[0].pressed = true")  # A: go
        assert bridge.wait_for(lambda: _state(sim_server).stop_reason is None and _state(sim_server).applied["angular"] == 0.3, 5)
        page.evaluate("window.__pad.buttons[0].pressed = false; window.__pad.axes[0] = 0.4")  # a little right
        assert bridge.wait_for(lambda: _state(sim_server).applied["angular"] == -0.1, 5)
        page.evaluate("window.__pad.buttons[1].pressed = true")  # B: stop
        assert bridge.wait_for(lambda: _state(sim_server).stop_reason == "stop_command", 5)
    finally:
        page.close()


def test_drive_page_draws_the_levels_and_keys_the_api_gives(sim_server: Any, chromium: Any) -> None:
    """The steering scale and the keyboard are the API's: the real answer gives the seven
    Python levels; an answer with five levels and other keys gives five buttons and those keys."""
    import httpx

    from robot_agent.safety import STEERING_LEVELS, level_key

    page = chromium.new_page()
    try:
        page.goto(f"{sim_server.url}/#/drive?robot=sim1")
        page.wait_for_selector('#role[data-state="operator"]', timeout=10000)
        buttons = page.locator("#steering-scale .lvl")
        assert buttons.count() == len(STEERING_LEVELS)
        shown = [(int(b.get_attribute("data-level")), b.locator(".lvl-val").text_content()) for b in buttons.all()]
        assert shown == sorted(((round(a * 10), level_key(a)) for a in STEERING_LEVELS), reverse=True)
    finally:
        page.close()

    answer = httpx.get(f"{sim_server.url}/api/steering", timeout=5).json()
    answer["levels"] = [lv for lv in answer["levels"] if abs(lv["index"]) <= 2]
    answer["keyboard"] = [{**b, "codes": ["KeyJ"]} if b["intent"] == "left" else b for b in answer["keyboard"]]
    page = chromium.new_page()
    try:
        page.route("**/api/steering", lambda route: route.fulfill(json=answer))
        page.goto(f"{sim_server.url}/#/drive?robot=sim1")
        page.wait_for_selector('#role[data-state="operator"]', timeout=10000)
        assert [b.get_attribute("data-level") for b in page.locator("#steering-scale .lvl").all()] == ["2", "1", "0", "-1", "-2"]
        assert "J step steering left" in page.locator(".help").text_content()
        for key in ("KeyJ", "KeyJ", "ArrowLeft"):  # the API's left key steps left; ArrowLeft is unbound now
            page.keyboard.press(key)
        assert page.locator(".lvl.active").get_attribute("data-level") == "2"
        page.wait_for_function("window.__steerlabIntents.filter((r) => r.intent === 'left').length === 2", timeout=5000)
    finally:
        page.close()
