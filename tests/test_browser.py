"""The browser UI, driven by Playwright in Debian's headless Chromium against a real
``dclay serve`` process: it loads cleanly, draws the 25 pins, follows a shape, shows a finger's
contact and force, and downloads a valid STL. The screenshot is kept in out/test-artifacts/.
"""

from __future__ import annotations

import io
import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from digital_clay.server import STATIC_DIR
from digital_clay.server.process import ServerProcess

CHROMIUM = "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parents[1] / "out" / "test-artifacts"
#: Software WebGL in a headless browser without a GPU.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-dev-shm-usage"]


@pytest.fixture(scope="module")
def server():
    """``dclay serve`` on a free port; stopped with Ctrl-C (SIGINT) at the end."""
    if not (STATIC_DIR / "index.html").is_file():
        pytest.fail(f"the UI is not built ({STATIC_DIR} has no index.html): run `make web`")
    with ServerProcess() as served:
        yield served


@pytest.fixture(scope="module")
def page(server):
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: the setup installs Debian's chromium (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1400, "height": 800}, accept_downloads=True,
                                base_url=server.url.split("?")[0])
        problems = []
        page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
        page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
        page.goto(server.url)
        page.wait_for_function("window.digitalClay && window.digitalClay.latest() !== null", timeout=30_000)
        page.problems = problems
        yield page
        browser.close()


def put_shape(page, heights_mm):
    response = page.request.put("/api/shape", data=json.dumps({"heights_mm": list(heights_mm)}),
                                headers={"content-type": "application/json"})
    assert response.ok, response.text()


def download(page, selector, path):
    """Click a download link and save what it gives to ``path``."""
    with page.expect_download() as info:
        page.click(selector)
    info.value.save_as(path)
    return path


def wait_rendered(page, target, tol_mm=1.0, seconds=20.0):
    deadline = time.monotonic() + seconds
    while True:
        rendered = np.array(page.evaluate("window.digitalClay.renderedHeightsMm()"))
        if np.max(np.abs(rendered - target)) < tol_mm or time.monotonic() > deadline:
            return rendered
        page.wait_for_timeout(200)


def test_the_page_loads_without_console_errors_and_draws_25_pins(page):
    assert page.evaluate("window.digitalClay.pinCount()") == 25
    assert page.locator("#link").inner_text() == "connected"
    assert page.locator("#mode option").all_inner_texts() == ["display", "off"]
    picture = np.asarray(Image.open(io.BytesIO(page.locator("#view canvas").screenshot())).convert("RGB"))
    assert len(np.unique(picture.reshape(-1, 3), axis=0)) > 50, "the 3D view is blank"
    assert page.problems == []


def test_a_shape_sent_to_the_server_moves_the_rendered_pins(page):
    before = np.array(page.evaluate("window.digitalClay.renderedHeightsMm()"))
    target = np.tile(np.array([6.0, 12.0, 18.0, 24.0, 30.0]), 5)  # a ramp along x
    put_shape(page, target)
    rendered = wait_rendered(page, target)
    assert np.max(np.abs(rendered - target)) < 1.0, rendered
    assert np.max(np.abs(rendered - before)) > 5.0
    ghost = np.array(page.evaluate("window.digitalClay.renderedTargetsMm()"), dtype=float)
    assert np.allclose(ghost, target, atol=1e-3)  # the target surface is drawn as the ghost


def test_dragging_a_pin_presses_it_and_shows_contact_and_force(page):
    put_shape(page, [20.0] * 25)
    wait_rendered(page, np.full(25, 20.0))
    page.wait_for_timeout(500)
    spot = page.evaluate("window.digitalClay.pinScreenPosition(12)")
    readout = page.locator("#readout")
    page.mouse.move(spot["x"], spot["y"])
    page.mouse.down()
    page.mouse.move(spot["x"], spot["y"] + 60, steps=6)  # 60 px ≈ 3 mm of fingertip travel
    page.wait_for_function("document.getElementById('readout').dataset.contact === 'true'", timeout=10_000)
    page.wait_for_function("Number(document.getElementById('readout').dataset.forceN) > 0.3", timeout=10_000)
    text = readout.inner_text()
    assert "pin (2, 2)" in text and "CONTACT" in text and "true" in text and " N" in text
    page.select_option("#colour-by", "contact")
    page.wait_for_timeout(300)
    colours = page.evaluate("window.digitalClay.renderedColours()")
    r, g, b = (int(colours[12][k:k + 2], 16) for k in (1, 3, 5))
    assert r > g > b, colours[12]  # the pressed pin is drawn in the contact colour …
    assert len(set(colours[:12] + colours[13:])) == 1  # … and every other pin alike
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "ui-press.png"))
    page.mouse.up()
    page.wait_for_function("document.getElementById('readout').dataset.contact === 'false'", timeout=10_000)
    page.select_option("#colour-by", "height")


def test_the_force_observer_shown_can_be_chosen(page):
    assert page.locator("#observer option").all_inner_texts() == ["ekf", "dob", "pio"]
    page.select_option("#observer", "pio")
    page.wait_for_function("window.digitalClay.latest().observer === 'pio'", timeout=10_000)
    assert "(PIO)" in page.locator("#readout").inner_text()
    page.select_option("#observer", "ekf")
    page.wait_for_function("window.digitalClay.latest().observer === 'ekf'", timeout=10_000)


def test_save_shape_as_stl_downloads_a_valid_solid(page, tmp_path):
    page.select_option("#primitive", "sphere_cap")
    page.click("#show-primitive")
    page.wait_for_function("window.digitalClay.latest().target_mm[12] > 30", timeout=10_000)
    mesh = trimesh.load(download(page, "#save-target", tmp_path / "shape.stl"))
    assert mesh.is_watertight and mesh.is_winding_consistent
    peak = page.evaluate("Math.max(...window.digitalClay.latest().target_mm)")
    assert mesh.bounds[1][2] == pytest.approx(peak * 1e-3 + 0.002, abs=1e-5)  # top of the cap + base, m


def test_an_uploaded_image_becomes_the_shape(page, tmp_path):
    picture = Image.new("L", (40, 40), 0)
    picture.paste(255, (0, 20, 40, 40))  # bottom half of the image white → the front rows high
    path = tmp_path / "half.png"
    picture.save(path)
    page.set_input_files("#image-file", str(path))
    page.wait_for_function("window.digitalClay.latest().target_mm[0] > 40", timeout=10_000)
    target = np.array(page.evaluate("window.digitalClay.latest().target_mm")).reshape(5, 5)
    assert target[0].min() > 40 and target[4].max() < 1


def test_a_recording_is_started_stopped_and_downloaded_from_the_page(page, tmp_path):
    from digital_clay import load_recording

    page.click("#record-start")
    page.wait_for_function("window.digitalClay.latest().recording.active", timeout=10_000)
    page.wait_for_timeout(500)
    page.click("#record-stop")
    page.wait_for_selector("#record-download:not([hidden])", timeout=10_000)
    recording = load_recording(download(page, "#record-download", tmp_path / "recording.parquet"))
    assert len(recording) > 200 and recording["sensor_height_m"].shape[1] == 25


def test_screenshot_of_the_displayed_shape(page):
    response = page.request.post("/api/shape/primitive", data=json.dumps({"name": "sphere_cap"}),
                                 headers={"content-type": "application/json"})
    assert response.ok, response.text()
    target = np.array(response.json()["result"]["target_mm"])
    wait_rendered(page, target)
    page.wait_for_timeout(300)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / "ui.png"
    page.screenshot(path=str(path))
    print(f"screenshot: {path}")
    assert path.stat().st_size > 20_000
    assert page.problems == []


def test_ctrl_c_stops_the_server_cleanly(server, page):
    assert server.stop() == 0
    assert "safe state" in server.output
