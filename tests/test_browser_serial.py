"""The browser UI on a device on a serial link: `dclay serve --device serial:PATH` on the port of
`dclay emulate --pty`, in Debian's headless Chromium. A shape displayed from the page reaches the
device and shows in the 3D view, the readout and the top view; the Device link panel shows the
device armed and its frames counting; a host that stalls trips the device's watchdog, shown in red
across the view until Clear fault clears it; what needs the simulated finger says so. Screenshots
are kept in out/test-artifacts/."""

from __future__ import annotations

import json
import re
import time

import numpy as np
import pytest

from server_helpers import emulated_server
from test_browser import ARTIFACTS, CHROMIUM, CHROMIUM_ARGS, open_page, require_chromium, require_ui, wait_rendered

RED = "rgb(179, 38, 30)"  # a latched fault's chip and button


@pytest.fixture(scope="module")
def served():
    require_ui()
    with emulated_server() as served:
        yield served


@pytest.fixture(scope="module")
def browser():
    require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@pytest.fixture(scope="module")
def page(served, browser):
    page = open_page(browser, served.url)
    yield page
    page.close()


def shoot(page, name):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / name))


def frames(page) -> int:
    return int(page.locator("#device-link").get_attribute("data-frames"))


def latched(page) -> bool:
    return page.locator("#device-link").get_attribute("data-latched") == "true"


def clear_a_late_host(served, page) -> bool:
    """Clear, from the page, a watchdog trip the test did not provoke: on a small machine a
    software-rendered browser can hold the host's loop up past the device's 20 ms watchdog, and
    the device latches that like any other trip (the page shows it, Clear fault clears it).
    Whether there was one."""
    if not latched(page):
        return False
    link = served.telemetry()["link"]
    assert link["status"]["watchdog"], f"a latch other than the watchdog's: {link}"
    print(f"a late host tripped the watchdog: {link['faults'][-1]}; cleared from the page")
    page.click("#clear-fault")
    page.wait_for_function("document.getElementById('device-link').dataset.latched === 'false'", timeout=10_000)
    return True


def unlatched_for_a_while(served, page, quiet_s: float = 0.5, attempts: int = 5) -> None:
    """Clear late-host trips (:func:`clear_a_late_host`) until the device has stayed unlatched
    for ``quiet_s``: the load that made one late can make the next, and a device that latched
    again before a test provokes its own trip reports no new fault for it (a latch is reported
    once)."""
    for _ in range(attempts):
        clear_a_late_host(served, page)
        time.sleep(quiet_s)
        if not latched(page) and not served.telemetry()["link"]["status"]["fault_latched"]:
            return
    raise AssertionError(f"the device latched again after {attempts} clears: {served.telemetry()['link']}")


def display(served, page, send, target, attempts=3):
    """``send()`` a shape and wait until the drawn pins show ``target`` (mm); a refresh that a
    late host's watchdog trip stopped (see :func:`clear_a_late_host`) is cleared and sent again."""
    for _ in range(attempts):
        trips = served.telemetry()["link"]["faults_total"]
        send()
        rendered = wait_rendered(page, target, tol_mm=1.0, seconds=25)
        if np.max(np.abs(rendered - target)) < 1.0 or served.telemetry()["link"]["faults_total"] == trips:
            return rendered
        clear_a_late_host(served, page)
    return rendered


def test_the_link_panel_shows_the_device_armed_and_its_frames_counting(served, page):
    panel = page.locator("#device-link")
    panel.wait_for(state="visible", timeout=10_000)
    assert "serial link" in page.locator("#device-name").inner_text()
    assert served.path in page.locator("#dl-port").inner_text()
    page.wait_for_function("document.getElementById('device-link').dataset.armed === 'true'", timeout=10_000)
    clear_a_late_host(served, page)
    armed = page.locator(".flag[data-flag=armed]")
    assert armed.inner_text() == "armed" and armed.get_attribute("data-on") == "true"
    assert page.locator(".flag[data-flag=fault_latched]").inner_text() == "no fault"
    for flag, text in (("watchdog", "watchdog ok"), ("estop", "e-stop ok"), ("pump_lost", "pump ok"),
                       ("sensor_fault", "sensors ok")):
        assert page.locator(f".flag[data-flag={flag}]").inner_text() == text
    assert not page.locator("#fault-warning").is_visible()
    first = frames(page)
    page.wait_for_function(f"Number(document.getElementById('device-link').dataset.frames) > {first + 500}",
                           timeout=10_000)
    page.wait_for_function("/\\d\\/s$/.test(document.getElementById('dl-frames').textContent)", timeout=10_000)
    rate = float(re.search(r"· (\d+)/s", page.locator("#dl-frames").inner_text()).group(1))
    assert 800 <= rate <= 1200, rate  # the device's 1 kHz tick
    assert page.locator("#dl-lost").inner_text() == "0" and page.locator("#dl-crc").inner_text() == "0 / 0"
    last, top = (float(v) for v in re.findall(r"[\d.]+", page.locator("#dl-latency").inner_text())[:2])
    assert 0 < last <= top
    assert page.locator("#press-toggle").is_disabled() and "hardware" in page.locator("#press-state").inner_text()
    assert page.problems == []


def test_a_shape_displayed_from_the_page_shows_in_the_view_and_the_readouts(served, page):
    from digital_clay import shapes

    clear_a_late_host(served, page)
    page.select_option("#primitive", "sphere_cap")
    target = np.round(shapes.sphere_cap(5, 5).ravel() * 1e3, 4)  # the library's defaults, as the page sends
    rendered = display(served, page, lambda: page.click("#show-primitive"), target)
    assert np.allclose(page.evaluate("window.digitalClay.latest().target_mm"), target, atol=1e-3)
    assert np.max(np.abs(rendered - target)) < 1.0, rendered  # the drawn pins, from the device's sensors
    assert np.allclose(page.evaluate("window.digitalClay.renderedTargetsMm()"), target, atol=1e-3)  # the ghost
    page.wait_for_function("!window.digitalClay.latest().busy", timeout=20_000)
    # A click selects the centre pin: the readout shows its height and target, no true force.
    spot = page.evaluate("window.digitalClay.pinScreenPosition(12)")
    page.mouse.click(spot["x"], spot["y"])
    page.wait_for_function("window.digitalClay.selectedPin() === 12", timeout=5_000)
    page.wait_for_function("document.getElementById('readout').textContent.includes('pin (2, 2)')", timeout=5_000)
    readout = page.locator("#readout").inner_text()
    height = float(re.search(r"height ([\d.]+) mm", readout).group(1))
    assert abs(height - target[12]) < 1.0 and f"target {target[12]:.2f} mm" in readout, readout
    assert "true" not in readout
    page.locator("aside.right").evaluate("e => e.scrollTop = 0")
    shoot(page, "ui-serial-shape.png")
    # The top view reads every pin's height, mm.
    page.click("#toggle-view")
    cells = page.locator("#topgrid .cell")
    heights = np.array([float(cells.nth(k).locator(".h").inner_text()) for k in range(25)])
    order = [int(cells.nth(k).get_attribute("data-index")) for k in range(25)]
    assert np.max(np.abs(heights - target[order])) < 1.0, heights
    shoot(page, "ui-serial-top.png")
    page.click("#toggle-view")
    # Dragging a pin asks for the simulated finger, which hardware has not.
    page.mouse.move(spot["x"], spot["y"])
    page.mouse.down()
    page.mouse.move(spot["x"], spot["y"] + 60, steps=6)
    page.mouse.up()
    assert "Pressing needs the simulated finger" in page.locator("#message-text").inner_text()
    page.click("#message-close")
    assert page.problems == []


def test_a_stalled_host_latches_the_watchdog_in_red_until_clear_fault(served, page):
    unlatched_for_a_while(served, page)
    trips = served.telemetry()["link"]["faults_total"]
    served.stall_host(0.2)  # the loop feeds the device nothing for ten times its watchdog
    page.wait_for_function("document.getElementById('device-link').dataset.latched === 'true'", timeout=10_000)
    warning = page.locator("#fault-warning")
    warning.wait_for(state="visible", timeout=5_000)
    text = warning.inner_text()
    assert "DEVICE FAULT LATCHED" in text and "watchdog" in text and "safe state" in text, text
    assert warning.evaluate("e => getComputedStyle(e).borderTopColor") == "rgb(255, 107, 107)"
    chip = page.locator(".flag[data-flag=fault_latched]")
    assert chip.inner_text() == "FAULT LATCHED" and chip.evaluate("e => getComputedStyle(e).backgroundColor") == RED
    assert page.locator(".flag[data-flag=watchdog]").inner_text() == "WATCHDOG"
    assert page.locator("#clear-fault").evaluate("e => getComputedStyle(e).backgroundColor") == RED
    page.wait_for_function("Number(document.getElementById('dl-fault-count').textContent.slice(1).split(' ')[0]) > "
                           f"{trips}", timeout=5_000)  # the trip in the log
    log = page.locator("#dl-faults li").all_inner_texts()
    assert "watchdog: no valid command in time" in log[0], log  # newest first
    # The readout stays below the warning, which hides nothing.
    box, readout = warning.bounding_box(), page.locator("#readout").bounding_box()
    assert readout["y"] >= box["y"] + box["height"]
    page.locator("aside.right").evaluate("e => e.scrollTop = 0")
    shoot(page, "ui-serial-latched.png")

    page.click("#fault-clear")
    page.wait_for_function("document.getElementById('device-link').dataset.latched === 'false'", timeout=10_000)
    warning.wait_for(state="hidden", timeout=5_000)
    assert chip.inner_text() == "no fault" and page.locator(".flag[data-flag=armed]").inner_text() == "armed"
    # The answer to the clear and the telemetry frames race: wait for the note.
    page.wait_for_function("document.getElementById('clear-fault-state').textContent === 'cleared'", timeout=5_000)
    # The device obeys again: a new shape reaches it.
    rendered = display(served, page, lambda: page.request.put(
        "/api/shape", data=json.dumps({"heights_mm": [20.0] * 25}), headers={"content-type": "application/json"}),
        np.full(25, 20.0))
    assert np.max(np.abs(rendered - 20.0)) < 1.0, rendered
    shoot(page, "ui-serial-cleared.png")
    assert page.problems == []


def test_a_sensor_fault_names_its_pin(served, browser):
    def railed(frame):
        frame["link"]["status"]["sensor_fault"] = True
        frame["link"]["faults"].append({"time_s": 1.5, "fault": "a height sensor reads its rail", "pin": 7})
        frame["link"]["faults_total"] += 1

    from test_browser import _with_frames

    page = open_page(browser, served.url, _with_frames(railed))
    page.wait_for_function("document.querySelector('.flag[data-flag=sensor_fault]').dataset.on === 'true'",
                           timeout=10_000)
    chip = page.locator(".flag[data-flag=sensor_fault]")
    assert chip.inner_text() == "SENSOR FAULT" and chip.evaluate("e => getComputedStyle(e).backgroundColor") == RED
    newest = page.locator("#dl-faults li").first.inner_text()
    assert "1.50 s" in newest and "rail" in newest and "pin (2, 1)" in newest, newest  # index 7 on 5 columns
    assert page.problems == []
    page.close()


def test_pins_that_fail_the_session_check_are_listed_and_drawn_dark(browser):
    """A device with a stuck sensor (pin 7) and a dead row valve (row 3): the server's session
    starts with the check, which disables those pins; the page lists each with its reason above
    the view and draws it dark, and a shape displayed from the page leaves them out."""
    with emulated_server("--stuck-pin", "7", "--dead-row-valve", "3") as served:
        frame = served.telemetry()
        disabled = {(p["x"], p["y"]): p["reason"] for p in frame["disabled_pins"]}
        assert set(disabled) == {(2, 1)} | {(x, 3) for x in range(5)}, disabled
        status, state = served.request("GET", "/api/state")
        assert status == 200 and len(state["disabled_pins"]) == 6
        page = open_page(browser, served.url)
        try:
            warning = page.locator("#disabled-warning")
            warning.wait_for(state="visible", timeout=10_000)
            text = warning.inner_text()
            assert "6 PINS OUT OF SERVICE" in text and "pin (2, 1): its sensor is stuck" in text, text
            assert "pins (0, 3), (1, 3), (2, 3), (3, 3), (4, 3): row valve 3 does not open" in text, text
            status, _ = served.request("PUT", "/api/shape", {"heights_mm": [20.0] * 25})
            assert status == 200
            target = np.array(served.wait_for(lambda t: not t["busy"] and t["refresh"]["state"] == "idle")["target_mm"],
                              dtype=object).reshape(5, 5)
            assert target[1, 2] is None and all(target[3, x] is None for x in range(5))
            page.wait_for_timeout(500)
            colours = page.evaluate("window.digitalClay.renderedColours()")
            dark = {colours[i] for i in (7, 15, 16, 17, 18, 19)}
            assert dark == {"#2a2d33"}, colours
            assert "#2a2d33" not in {colours[i] for i in range(25) if i not in (7, 15, 16, 17, 18, 19)}
            shoot(page, "ui-serial-disabled-pins.png")
            assert page.problems == []
        finally:
            page.close()
