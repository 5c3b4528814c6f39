"""The browser UI, driven by Playwright in Debian's headless Chromium against a real
``dclay serve`` process: it loads cleanly, draws the 25 pins, follows a shape, shows a finger's
contact and force, selects a pin by a click, stops everything, shows readable plots, the top
view, the loop's health and the errors of uploads, and downloads a valid STL. Screenshots are
kept in out/test-artifacts/.
"""

from __future__ import annotations

from contextlib import contextmanager

import io
import json
import os
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest
import trimesh
from PIL import Image

from digital_clay.server import STATIC_DIR, protocol
from digital_clay.server.process import ServerProcess

CHROMIUM = "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parents[1] / "out" / "test-artifacts"
#: Software WebGL in a headless browser without a GPU.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-dev-shm-usage"]


def require_ui() -> None:
    """Fail, saying what to run, where the UI bundle is not built."""
    if not (STATIC_DIR / "index.html").is_file():
        pytest.fail(f"the UI is not built ({STATIC_DIR} has no index.html): run `make web`")


def require_chromium() -> None:
    """Fail, saying what installs it, where Debian's chromium is missing."""
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: the setup installs Debian's chromium (apt-get install chromium)")


@pytest.fixture(scope="module")
def server():
    """``dclay serve`` on a free port; stopped with Ctrl-C (SIGINT) at the end."""
    require_ui()
    with ServerProcess() as served:
        yield served


@pytest.fixture(scope="module")
def browser():
    require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


def open_page(browser, url, before=None):
    """A page of the UI at ``url``, loaded and showing telemetry; ``before(page)`` runs before it
    loads (to route its traffic). ``page.problems`` collects console errors."""
    page = browser.new_page(viewport={"width": 1400, "height": 800}, accept_downloads=True, base_url=url.split("?")[0])
    problems = []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    if before is not None:
        before(page)
    page.goto(url)
    page.wait_for_function("window.digitalClay && window.digitalClay.latest() !== null", timeout=30_000)
    page.problems = problems
    return page


@pytest.fixture(scope="module")
def page(server, browser):
    page = open_page(browser, server.url)
    yield page
    page.close()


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
    path = download(page, "#save-target", tmp_path / "shape.stl")
    mesh = trimesh.load(path)
    assert mesh.is_watertight and mesh.is_winding_consistent
    peak = page.evaluate("Math.max(...window.digitalClay.latest().target_mm)")
    assert mesh.bounds[1][2] == pytest.approx(peak + 2.0, abs=1e-2)  # top of the cap + base, mm
    assert mesh.bounds[1][0] == pytest.approx(50.0, abs=1e-3)  # 5 pins at 10 mm: 50 mm, as a slicer reads it
    assert b"units: mm" in path.read_bytes()[:80]
    page.select_option("#save-units", "m")
    metres = trimesh.load(download(page, "#save-target", tmp_path / "shape-m.stl"))
    assert metres.bounds[1][0] == pytest.approx(0.05, abs=1e-6)
    page.select_option("#save-units", "mm")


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


def latest(page, key=None):
    frame = page.evaluate("window.digitalClay.latest()")
    return frame if key is None else frame[key]


def settle(page, heights_mm):
    put_shape(page, heights_mm)
    wait_rendered(page, np.asarray(heights_mm, dtype=float))
    page.wait_for_function("!window.digitalClay.latest().busy", timeout=20_000)


def shoot(page, name):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / name))


#: Smallest span of each plot's y axis, in the unit on the axis.
MIN_SPANS = {"Height": ("mm", 2.0), "Velocity estimate": ("mm/s", 10.0), "Force": ("N", 0.5),
             "Supply pressure": ("psi", 1.0)}


def test_plots_have_labelled_ticks_units_and_sensible_spans(page):
    settle(page, [20.0] * 25)  # every pin at rest: the sensor flickers by its 0.25 mm step
    for pin in (1, 0):  # selecting another pin starts the plots afresh: only the pin at rest is on them
        page.mouse.click(**page.evaluate(f"window.digitalClay.pinScreenPosition({pin})"))
        page.wait_for_function(f"window.digitalClay.latest().pin.x === {pin}", timeout=10_000)
    page.wait_for_timeout(2500)
    axes = page.evaluate("window.digitalClay.plotAxes()")
    assert [a["title"] for a in axes] == list(MIN_SPANS)
    frame = latest(page)
    for axis in axes:
        unit, span = MIN_SPANS[axis["title"]]
        assert axis["label"] == unit, axis
        assert len(axis["ticks"]) >= 3, axis  # at least three labelled ticks
        assert axis["max"] - axis["min"] >= span - 1e-9, axis
    height = axes[0]
    assert height["max"] - height["min"] <= 5.0  # a pin at rest is not blown up …
    assert height["min"] <= frame["pin"]["height_mm"] <= height["max"]  # … and its data is on the plot
    force = axes[2]
    assert force["max"] - force["min"] <= 5.0, force  # not 0–100 N for forces near 0 N
    shoot(page, "ui-plots.png")


def test_a_click_selects_a_pin_without_pressing_it(page):
    settle(page, [20.0] * 25)
    page.mouse.click(**page.evaluate("window.digitalClay.pinScreenPosition(7)"))  # pin (2, 1)
    page.wait_for_function("window.digitalClay.latest().pin.x === 2 && window.digitalClay.latest().pin.y === 1",
                           timeout=10_000)
    assert page.locator("#selected-pin").inner_text() == "(2, 1)"
    for _ in range(5):
        assert latest(page, "finger") is None and not any(latest(page, "contact"))
        page.wait_for_timeout(200)
    assert page.evaluate("window.digitalClay.outlinedPin()") == 7


def test_the_selected_pin_is_outlined_and_keeps_its_colour(page):
    settle(page, [20.0] * 25)
    page.mouse.click(**page.evaluate("window.digitalClay.pinScreenPosition(12)"))
    page.wait_for_function("window.digitalClay.latest().pin.x === 2 && window.digitalClay.latest().pin.y === 2",
                           timeout=10_000)
    page.wait_for_timeout(300)
    # Heights and colours as drawn, read together (one frame), until another pin stands at the
    # selected one's height (the sensor's noise moves them by a count or two from frame to frame).
    for _ in range(50):
        heights, colours = page.evaluate("[window.digitalClay.renderedHeightsMm(), "
                                         "window.digitalClay.renderedColours()]")
        heights = np.round(heights, 3)
        same = [i for i in range(25) if i != 12 and heights[i] == heights[12]]
        if same:
            break
        page.wait_for_timeout(100)
    assert same and all(colours[i] == colours[12] for i in same), (colours, heights)  # no tint on the selected pin
    assert page.evaluate("window.digitalClay.outlinedPin()") == 12


def test_reset_view_brings_the_camera_back(page):
    camera = page.evaluate("window.digitalClay.cameraView()")
    start = page.evaluate("window.digitalClay.pinScreenPosition(0)")
    box = page.locator("#view canvas").bounding_box()
    corner = (box["x"] + 40, box["y"] + box["height"] - 40)  # empty floor: the drag orbits
    page.mouse.move(*corner)
    page.mouse.down()
    page.mouse.move(corner[0] + 150, corner[1] - 40, steps=8)
    page.mouse.up()
    page.wait_for_timeout(300)
    moved = page.evaluate("window.digitalClay.pinScreenPosition(0)")
    assert abs(moved["x"] - start["x"]) + abs(moved["y"] - start["y"]) > 20
    page.click("#reset-view")
    page.wait_for_timeout(300)
    assert page.evaluate("window.digitalClay.cameraView()") == pytest.approx(camera, abs=1e-6)


def test_disabled_buttons_look_disabled(page):
    stop, start = page.locator("#record-stop"), page.locator("#record-start")
    assert stop.is_disabled() and start.is_enabled()
    style = "e => { const s = getComputedStyle(e); return [Number(s.opacity), s.cursor]; }"
    assert stop.evaluate(style)[0] < 0.6 and stop.evaluate(style)[1] == "not-allowed"
    assert start.evaluate(style) == [1, "pointer"]


def test_the_colour_legend_is_a_swatch_with_its_range(page):
    legend = page.locator("#colour-legend")
    bar = legend.locator(".swatch")
    assert bar.count() == 1
    gradient = bar.evaluate("e => getComputedStyle(e).backgroundImage")
    assert "rgb(43, 76, 126)" in gradient and "rgb(242, 193, 78)" in gradient  # the view's low and high colours
    assert "0 mm" in legend.inner_text() and "48 mm" in legend.inner_text()
    page.select_option("#colour-by", "contact")
    assert legend.locator(".swatch").first.evaluate("e => getComputedStyle(e).backgroundColor") == "rgb(255, 122, 26)"
    assert "in contact" in legend.inner_text()
    page.select_option("#colour-by", "height")


def test_not_valid_is_explained_where_it_appears(page):
    settle(page, [20.0] * 25)
    page.select_option("#observer", "pio")
    page.wait_for_function("window.digitalClay.latest().observer === 'pio' && !window.digitalClay.latest().pin.force_valid",
                           timeout=10_000)
    page.wait_for_timeout(200)
    readout = page.locator("#readout")
    assert "(not valid)" in readout.inner_text()
    why = readout.locator(".why").inner_text()
    assert why.startswith("not valid:") and "at rest" in why and "valve" in why
    page.select_option("#observer", "ekf")
    page.wait_for_function("window.digitalClay.latest().observer === 'ekf'", timeout=10_000)


def test_stop_all_switches_off_and_shapes_are_refused_until_display_is_chosen(page):
    try:
        _stop_all_and_back(page)
    finally:  # whatever failed, the tests after this one find the mode they expect
        page.request.put("/api/mode", data=json.dumps({"mode": "display"}), headers={"content-type": "application/json"})
        page.wait_for_function("window.digitalClay.latest().mode === 'display'", timeout=10_000)


def _stop_all_and_back(page):
    settle(page, [20.0] * 25)
    page.click("#stop-all")
    page.wait_for_function("window.digitalClay.latest().mode === 'off'", timeout=10_000)
    # The page draws what telemetry says on its next animation frame.
    page.wait_for_selector("#mode-off-hint", state="visible", timeout=5_000)
    assert page.locator("#show-primitive").is_disabled() and page.locator("#image-file").is_disabled()
    before = np.array(page.evaluate("window.digitalClay.renderedHeightsMm()"))
    r = page.request.put("/api/shape", data=json.dumps({"heights_mm": [35.0] * 25}),
                         headers={"content-type": "application/json"})
    assert r.status == 409 and "switch the mode to 'display'" in r.json()["message"]
    page.wait_for_timeout(1500)
    after = np.array(page.evaluate("window.digitalClay.renderedHeightsMm()"))
    assert np.max(np.abs(after - before)) < 1.0  # the pins did not move
    assert latest(page, "mode") == "off"
    shoot(page, "ui-off.png")
    page.select_option("#mode", "display")
    page.wait_for_function("window.digitalClay.latest().mode === 'display'", timeout=10_000)
    page.wait_for_selector("#mode-off-hint", state="hidden", timeout=5_000)
    assert page.locator("#show-primitive").is_enabled()
    page.keyboard.press("Escape")  # Esc stops everything too
    page.wait_for_function("window.digitalClay.latest().mode === 'off'", timeout=10_000)
    page.select_option("#mode", "display")
    page.wait_for_function("window.digitalClay.latest().mode === 'display'", timeout=10_000)


def test_an_upload_error_names_the_file_and_stays_until_dismissed(page):
    page.set_input_files("#stl-file", files=[{"name": "broken-part.stl", "mimeType": "model/stl",
                                              "buffer": b"solid nothing\nendsolid\n"}])
    message = page.locator("#message")
    message.wait_for(state="visible", timeout=10_000)
    text = message.inner_text()
    assert "broken-part.stl" in text and "holds no triangles" in text, text
    assert "/tmp" not in text and "upload.stl" not in text and "400" not in text, text
    assert page.locator("#stl-file").evaluate("e => e.value") == ""  # the refused file is not left named
    shoot(page, "ui-upload-error.png")
    page.wait_for_timeout(7000)
    assert message.is_visible() and "broken-part.stl" in message.inner_text()  # still there
    page.click("#message-close")
    assert not message.is_visible()
    # The browser logs the refused upload (400) as a console error: that one was asked for.
    page.problems[:] = [p for p in page.problems if "status of 400" not in p]


def test_library_shapes_take_their_options_and_the_refresh_schedule(page):
    page.select_option("#primitive", "ramp")
    page.fill("#param-low_mm", "10")
    page.fill("#param-high_mm", "30")
    page.select_option("#schedule", "column")
    page.click("#show-primitive")
    page.wait_for_function("window.digitalClay.latest().target_mm[4] === 30", timeout=10_000)
    target = np.array(latest(page, "target_mm")).reshape(5, 5)
    assert np.allclose(target[:, 0], 10.0) and np.allclose(target[:, 4], 30.0)
    page.select_option("#schedule", "grouped")
    page.select_option("#primitive", "sphere_cap")
    labels = page.locator("#primitive-params label").all_inner_texts()
    assert labels == ["peak", "base", "radius"] and page.input_value("#param-peak_mm") == "40"


def test_an_animation_plays_from_the_page_and_stops(page):
    page.fill("#anim-amplitude", "4")
    page.fill("#anim-fps", "2")
    assert page.evaluate("document.querySelector('#anim-fps').checkValidity()"), "the frame rate field takes 2 fps"
    page.click("#anim-play")
    page.wait_for_function("document.querySelector('#anim-state').textContent.includes('shown')", timeout=10_000)
    # The target shown follows the frames: a wave of ±4 mm about 24 mm along x.
    page.wait_for_function("Math.max(...window.digitalClay.latest().target_mm) > 26", timeout=10_000)
    target = np.array(latest(page, "target_mm")).reshape(5, 5)
    assert 19.9 <= target.min() and target.max() <= 28.1 and np.allclose(target, target[0])
    page.click("#anim-stop")
    page.wait_for_function("document.querySelector('#anim-state').textContent === 'stopped'", timeout=10_000)


def test_an_animation_plays_from_a_set_of_images_in_file_name_order(page):
    def png(level: int) -> bytes:
        buf = io.BytesIO()
        Image.new("L", (10, 10), level).save(buf, format="PNG")
        return buf.getvalue()

    page.select_option("#anim-source", "images")
    assert page.is_hidden("#anim-amplitude") and page.is_visible("#anim-images")
    page.fill("#image-low", "10")
    page.fill("#image-high", "30")
    # frame2 comes before frame10 (numbers in names are counted as numbers).
    page.set_input_files("#anim-images", [
        {"name": "frame10.png", "mimeType": "image/png", "buffer": png(255)},
        {"name": "frame2.png", "mimeType": "image/png", "buffer": png(0)},
    ])
    page.fill("#anim-fps", "1")
    page.click("#anim-play")
    page.wait_for_function("document.querySelector('#anim-state').textContent.includes('/2,')", timeout=10_000)
    # The first frame is the black image: every pin at 10 mm.
    page.wait_for_function("window.digitalClay.latest().target_mm.every((t) => Math.abs(t - 10) < 0.01)", timeout=10_000)
    page.wait_for_function("window.digitalClay.latest().target_mm.every((t) => Math.abs(t - 30) < 0.01)", timeout=10_000)
    page.click("#anim-stop")
    page.wait_for_function("document.querySelector('#anim-state').textContent === 'stopped'", timeout=10_000)
    # One image is no animation: said, and nothing is sent.
    page.set_input_files("#anim-images", [{"name": "one.png", "mimeType": "image/png", "buffer": png(0)}])
    page.click("#anim-play")
    page.wait_for_function("document.querySelector('#message').textContent.includes('two or more images')", timeout=5_000)


def test_flat_and_undo_put_the_earlier_shapes_back_in_turn(page):
    """Flat sends every pin to 0 mm; each Undo displays the shape shown before the last
    display from the page, newest first, and the button says how many are left."""
    settle(page, [10.0] * 25)
    page.select_option("#primitive", "ramp")
    page.fill("#param-low_mm", "10")
    page.fill("#param-high_mm", "30")
    page.click("#show-primitive")
    page.wait_for_function("window.digitalClay.latest().target_mm[4] === 30 && !window.digitalClay.latest().busy",
                           timeout=20_000)
    ramp = np.array(latest(page, "target_mm"))
    undo = page.locator("#shape-undo")
    before = int(undo.inner_text().split("(")[1].rstrip(")"))
    page.click("#shape-flat")
    page.wait_for_function("window.digitalClay.latest().target_mm.every(v => v === 0)", timeout=20_000)
    assert undo.inner_text() == f"Undo last shape ({before + 1})" and undo.is_enabled()
    shoot(page, "ui-flat-undo.png")
    page.click("#shape-undo")
    page.wait_for_function("window.digitalClay.latest().target_mm[4] === 30", timeout=20_000)
    assert np.allclose(latest(page, "target_mm"), ramp, atol=1e-3)
    assert undo.inner_text() == (f"Undo last shape ({before})" if before else "Undo last shape")
    page.click("#shape-undo")  # the 10 mm plane before the ramp
    page.wait_for_function("window.digitalClay.latest().target_mm.every(v => v === 10)", timeout=20_000)
    page.wait_for_function("!window.digitalClay.latest().busy", timeout=20_000)
    assert page.problems == []


def test_pin_numbers_name_each_pin_over_its_top(page):
    settle(page, [20.0] * 25)
    page.click("#pin-numbers")
    assert page.locator("#pin-numbers").get_attribute("aria-pressed") == "true"
    page.wait_for_function("window.digitalClay.pinNumbers().length === 25", timeout=5_000)
    page.wait_for_timeout(300)
    labels = page.evaluate("window.digitalClay.pinNumbers()")
    for i, label in enumerate(labels):
        assert label["text"] == f"{i % 5}, {i // 5}", label
        top = page.evaluate(f"window.digitalClay.pinScreenPosition({i})")
        # Just above the pin's top, where the camera sees it.
        assert abs(label["x"] - top["x"]) < 4 and 0 < top["y"] - label["y"] < 30, (i, label, top)
    assert not any(label["behind"] for label in labels), labels  # a plane hides no pin's top
    shoot(page, "ui-pin-numbers.png")
    # A wall along the front row (y = 0, nearest the camera) hides the low pins behind it: their
    # numbers are dimmed (drawn over the canvas, nothing else would), the wall's stay bright.
    settle(page, [45.0] * 5 + [2.0] * 20)
    page.wait_for_timeout(300)
    labels = page.evaluate("window.digitalClay.pinNumbers()")
    assert not any(label["behind"] for label in labels[:5]), labels[:5]
    assert sum(label["behind"] for label in labels[5:10]) >= 3, labels[5:10]
    shoot(page, "ui-pin-numbers-behind.png")
    page.click("#pin-numbers")
    page.wait_for_function("window.digitalClay.pinNumbers().length === 0", timeout=5_000)
    assert page.problems == []


def test_text_is_shown_in_braille_from_the_page(page):
    page.fill("#braille-text", "ba")
    page.fill("#braille-raised", "15")
    page.click("#show-braille")
    page.wait_for_function("window.digitalClay.latest().target_mm.filter(v => v === 15).length === 3", timeout=20_000)
    target = np.array(latest(page, "target_mm")).reshape(5, 5)
    assert {(x, y) for y in range(5) for x in range(5) if target[y, x] == 15} == {(0, 3), (0, 2), (3, 3)}
    page.fill("#braille-text", "abc")
    page.click("#show-braille")
    message = page.locator("#message")
    message.wait_for(state="visible", timeout=5_000)
    assert "fits 2" in message.inner_text(), message.inner_text()
    page.click("#message-close")
    page.problems[:] = [p for p in page.problems if "status of 400" not in p]


def test_heights_off_the_stroke_are_refused_or_clipped_by_the_shape_panel_s_option(page):
    """Every source of a shape follows one rule: heights outside the stroke are refused, saying
    how to clip them, or clipped and counted once "clip heights to the stroke" is ticked."""
    page.select_option("#primitive", "wave")
    page.fill("#primitive-params input[data-param='centre_mm']", "40")
    page.fill("#primitive-params input[data-param='amplitude_mm']", "20")
    page.click("#show-primitive")
    message = page.locator("#message")
    message.wait_for(state="visible", timeout=10_000)
    text = message.inner_text()
    assert "outside the stroke" in text and 'Tick "clip heights to the stroke"' in text, text
    page.click("#message-close")
    page.check("#clip-stroke")
    page.click("#show-primitive")
    page.wait_for_function("Math.max(...window.digitalClay.latest().target_mm) === 48", timeout=10_000)
    message.wait_for(state="visible", timeout=10_000)
    assert "clipped to the stroke" in message.inner_text(), message.inner_text()
    page.locator("#clip-stroke").scroll_into_view_if_needed()
    shoot(page, "ui-clip-to-stroke.png")
    page.click("#message-close")
    page.uncheck("#clip-stroke")
    page.select_option("#primitive", "sphere_cap")
    page.problems[:] = [p for p in page.problems if "status of 400" not in p]


def test_the_velocity_plot_names_its_estimator(page):
    estimator = page.evaluate("window.digitalClay.device().velocity_estimator")
    assert estimator == "lae"
    titles = page.locator("#plots .u-title").all_inner_texts()
    assert "Velocity estimate (LAE), mm/s" in titles, titles


def test_one_pin_height_can_be_set(page):
    settle(page, [10.0] * 25)
    page.mouse.click(**page.evaluate("window.digitalClay.pinScreenPosition(3)"))  # pin (3, 0)
    page.wait_for_function("window.digitalClay.latest().pin.x === 3", timeout=10_000)
    page.fill("#pin-height", "30")
    page.click("#set-pin")
    page.wait_for_function("window.digitalClay.latest().target_mm[3] === 30", timeout=10_000)
    target = np.array(latest(page, "target_mm"))
    assert np.allclose(np.delete(target, 3), 10.0)


def test_image_and_mesh_uploads_take_their_options(page, tmp_path):
    picture = Image.new("L", (40, 40), 0)
    picture.paste(255, (0, 20, 40, 40))  # bottom half white → the front rows
    picture.save(tmp_path / "half.png")
    page.fill("#image-low", "10")
    page.fill("#image-high", "30")
    page.check("#image-invert")
    page.set_input_files("#image-file", str(tmp_path / "half.png"))
    # The whole shape, not one pin: the shape before may share a pin's height.
    page.wait_for_function("(t => t.slice(0, 5).every(h => Math.abs(h - 10) < 0.1) && "
                           "t.slice(20).every(h => Math.abs(h - 30) < 0.1))(window.digitalClay.latest().target_mm)",
                           timeout=10_000)
    target = np.array(latest(page, "target_mm")).reshape(5, 5)
    assert np.allclose(target[0], 10.0, atol=0.1) and np.allclose(target[4], 30.0, atol=0.1)
    page.uncheck("#image-invert")
    page.fill("#image-low", "0")
    page.fill("#image-high", "48")
    # A downloaded STL comes back as it was, with the page's defaults.
    shape = latest(page, "target_mm")
    stl = download(page, "#save-target", tmp_path / "shape.stl")
    put_shape(page, [5.0] * 25)
    page.set_input_files("#stl-file", str(stl))
    page.wait_for_function("window.digitalClay.latest().target_mm[0] !== 5", timeout=10_000)
    assert np.allclose(latest(page, "target_mm"), shape, atol=1e-3)
    page.locator("#stl-heights").scroll_into_view_if_needed()
    shoot(page, "ui-stl-as-saved.png")


def test_the_top_view_shows_each_pins_height_in_mm(page):
    settle(page, list(np.linspace(2.0, 40.0, 25)))
    page.click("#toggle-view")
    cells = page.locator("#topgrid .cell")
    assert cells.count() == 25
    page.wait_for_timeout(500)
    assert cells.first.get_attribute("data-index") == "20"  # the back row (y = 4) on top, x from the left
    frame = latest(page)
    for i in (0, 12, 24):
        shown = float(page.locator(f"#topgrid .cell[data-index='{i}'] .h").inner_text())
        assert shown == pytest.approx(frame["heights_mm"][i], abs=0.6), i
    assert "mm" in page.locator("#topview").inner_text()
    page.locator("#topgrid .cell[data-index='6']").click()
    page.wait_for_function("window.digitalClay.latest().pin.x === 1 && window.digitalClay.latest().pin.y === 1",
                           timeout=10_000)
    assert "selected" in page.locator("#topgrid .cell[data-index='6']").get_attribute("class")
    shoot(page, "ui-top-view.png")
    page.click("#toggle-view")
    assert not page.locator("#topview").is_visible()


def test_heights_can_be_painted_with_a_brush_in_the_top_view(page):
    settle(page, [10.0] * 25)
    page.click("#toggle-view")
    page.check("#paint")
    page.fill("#brush-height", "30")
    first = page.locator("#topgrid .cell[data-index='0']").bounding_box()
    last = page.locator("#topgrid .cell[data-index='2']").bounding_box()
    page.mouse.move(first["x"] + first["width"] / 2, first["y"] + first["height"] / 2)
    page.mouse.down()
    page.mouse.move(last["x"] + last["width"] / 2, last["y"] + last["height"] / 2, steps=10)
    page.mouse.up()
    page.wait_for_function("window.digitalClay.latest().target_mm[1] === 30", timeout=10_000)
    target = np.array(latest(page, "target_mm"))
    assert np.allclose(target[:3], 30.0) and np.allclose(target[3:], 10.0), target  # the front row's first three
    page.uncheck("#paint")
    page.click("#toggle-view")


#: Telemetry rate a routed page subscribes at: each frame makes a round trip through this
#: process, which a loaded machine cannot keep up with at the page's 30 Hz.
ROUTED_RATE_HZ = 5.0


def at_routed_rate(message):
    """A message from the page on its way to the server, its telemetry subscription capped at
    :data:`ROUTED_RATE_HZ`."""
    if isinstance(message, str) and '"subscribe"' in message:
        asked = json.loads(message)
        asked["rate_hz"] = min(asked.get("rate_hz", ROUTED_RATE_HZ), ROUTED_RATE_HZ)
        return json.dumps(asked)
    return message


@contextmanager
def launched_page(url: str):
    """Debian's chromium, headless, with the page at ``url`` open (:func:`open_page`)."""
    require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            yield open_page(browser, url)
        finally:
            browser.close()


@contextmanager
def page_on_a_restartable_server():
    """A page on a server of its own, the server, and ``restart()``: a new server on the same
    port, for tests of the page across its server's restart (the test stops the first). Every
    server started is stopped at the end."""
    require_ui()
    servers = [ServerProcess().start()]
    port = urlparse(servers[0].url).port

    def restart() -> ServerProcess:
        servers.append(ServerProcess("--port", str(port)).start())  # the last --port wins
        return servers[-1]

    try:
        with launched_page(servers[0].url) as page:
            yield page, servers[0], restart
    finally:
        for server in servers:
            server.stop()


def reconnect_now(page) -> None:
    """Press "Reconnect now" once the page shows it, unless the page's own retry reconnected
    first (a loaded machine restarts a server slowly enough for a retry to come due), and wait
    until the page is connected again."""
    connected = "document.getElementById('link').textContent === 'connected'"
    page.wait_for_function(f"{connected} || (document.getElementById('reconnect-now').offsetParent !== null)",
                           timeout=30_000)
    if not page.evaluate(connected):
        try:
            page.click("#reconnect-now", timeout=5_000)
        except Exception:  # hidden meanwhile: the retry got there first
            pass
    page.wait_for_function(connected, timeout=30_000)


def _with_frames(change):
    """Route the page's WebSocket through the test, ``change(frame)`` rewriting the JSON trailer
    of every (binary) telemetry frame on its way to the page (at :data:`ROUTED_RATE_HZ`)."""
    def route(page):
        def handler(ws):
            server = ws.connect_to_server()

            ws.on_message(lambda message: server.send(at_routed_rate(message)))

            def forward(message):
                if isinstance(message, str):  # hello, ack, error, pong
                    ws.send(message)
                    return
                at = protocol.trailer_offset(message)  # telemetry: the pin arrays, then its JSON trailer
                frame = json.loads(message[at:])
                change(frame)
                ws.send(bytes(message[:at]) + json.dumps(frame).encode())
            server.on_message(forward)
        page.route_web_socket("**/api/ws*", handler)
    return route


def _with_loop(loop: dict):
    """Route the page's WebSocket through the test, overriding the loop health of every frame."""
    return _with_frames(lambda frame: frame["loop"].update(loop))


def test_a_loop_that_falls_behind_shows_a_warning_with_its_counts(server, browser):
    behind = open_page(browser, server.url, _with_loop({"behind": True, "rate_hz": 812.0, "skipped_recent": 940,
                                                       "overruns_recent": 37, "window_s": 5.0}))
    warning = behind.locator("#loop-warning")
    warning.wait_for(state="visible", timeout=10_000)
    text = warning.inner_text()
    assert "falling behind" in text and "812 of 1000 Hz" in text and "940 skipped" in text and "37 late" in text
    colour = behind.locator("#h-rate").evaluate("e => getComputedStyle(e).color")
    assert colour == "rgb(255, 176, 32)", colour  # the counts turn amber
    behind.locator("aside").first.evaluate("e => e.scrollTop = e.scrollHeight")
    shoot(behind, "ui-loop-behind.png")
    behind.close()
    healthy = open_page(browser, server.url, _with_loop({"behind": False, "skipped_recent": 0, "overruns_recent": 0}))
    healthy.wait_for_timeout(500)
    assert not healthy.locator("#loop-warning").is_visible()
    healthy.close()


def test_a_recording_is_replayed_in_the_view_with_a_timeline(page, tmp_path):
    settle(page, [5.0] * 25)
    page.click("#record-start")
    page.wait_for_function("window.digitalClay.latest().recording.active", timeout=10_000)
    put_shape(page, list(np.linspace(5.0, 40.0, 25)))  # the pins move during the recording
    page.wait_for_timeout(2500)
    page.click("#record-stop")
    page.wait_for_selector("#replay-last:enabled", timeout=10_000)
    page.click("#replay-last")
    page.locator("#timeline").wait_for(state="visible", timeout=20_000)
    assert "REPLAY" in page.locator("#readout").inner_text()
    start = np.array(page.evaluate("window.digitalClay.renderedHeightsMm()"))
    assert np.allclose(start, 5.0, atol=1.0), start  # the first frame: the pins as they were
    # Scrub to the end: the drawn pins are the recording's, not the live device's.
    page.evaluate("""() => { const s = document.getElementById('replay-slider'); s.value = '1000';
                             s.dispatchEvent(new Event('input')); }""")
    state = page.evaluate("window.digitalClay.replayState()")
    drawn = np.array(page.evaluate("window.digitalClay.renderedHeightsMm()"))
    assert np.allclose(drawn, state["heightsMm"], atol=1e-6) and drawn.max() > 30
    put_shape(page, [20.0] * 25)  # the live device moves on; the replay holds still
    page.wait_for_timeout(1500)
    assert np.allclose(page.evaluate("window.digitalClay.renderedHeightsMm()"), state["heightsMm"], atol=1e-6)
    page.evaluate("""() => { const s = document.getElementById('replay-slider'); s.value = '0';
                             s.dispatchEvent(new Event('input')); }""")
    page.click("#replay-play")
    page.wait_for_function("window.digitalClay.replayState().time_s > 0.5", timeout=10_000)
    assert "Pause" in page.locator("#replay-play").inner_text()
    shoot(page, "ui-replay.png")
    page.click("#replay-play")
    page.click("#replay-exit")
    assert not page.locator("#timeline").is_visible()
    wait_rendered(page, np.full(25, 20.0))  # live again
    # A recording file replays too; a file that is not one is named in the error.
    saved = download(page, "#record-download", tmp_path / "run.parquet")
    page.set_input_files("#replay-file", str(saved))
    page.locator("#timeline").wait_for(state="visible", timeout=20_000)
    assert "run.parquet" in page.locator("#readout").inner_text()
    page.click("#replay-exit")
    page.set_input_files("#replay-file", files=[{"name": "notes.parquet", "mimeType": "application/octet-stream",
                                                "buffer": b"not parquet"}])
    page.locator("#message").wait_for(state="visible", timeout=10_000)
    assert "notes.parquet is not a Parquet file" in page.locator("#message").inner_text()
    page.click("#message-close")
    page.problems[:] = [p for p in page.problems if "status of 400" not in p]


def _supply_on_plot(page):
    """The newest line pressure and setpoint on the supply-pressure plot, psi."""
    return page.evaluate("window.digitalClay.plotLatest()")["Supply pressure"]


def test_the_supply_pressure_is_set_from_the_page_and_drawn_with_its_setpoint(page):
    page.wait_for_function("window.digitalClay.latest().mode === 'display'", timeout=10_000)
    assert page.locator("#supply-range").inner_text() == "12.00–25.00"
    assert page.locator("#supply-controller option").all_inner_texts() == ["default", "thesis"]
    assert page.locator("#supply-release").is_disabled()  # nothing to release yet
    page.fill("#supply-psi", "18")
    page.select_option("#supply-controller", "default")
    page.click("#supply-apply")
    page.wait_for_function("window.digitalClay.latest().supply_target_psi === 18", timeout=10_000)
    deadline = time.monotonic() + 15.0
    while True:  # the line reaches the setpoint within 1 psi, on the plot and in the readout
        on_plot = _supply_on_plot(page)
        readout = float(page.locator("#h-supply").inner_text().split(" psi")[0])
        if (on_plot["setpoint"] == 18 and abs(on_plot["line"] - 18) < 1 and abs(readout - 18) < 1) \
                or time.monotonic() > deadline:
            break
        page.wait_for_timeout(200)
    assert on_plot["setpoint"] == 18 and abs(on_plot["line"] - 18) < 1, on_plot
    assert abs(readout - 18) < 1 and "→ 18.0" in page.locator("#h-supply").inner_text()
    page.wait_for_timeout(1000)  # the setpoint is on the plot's axis
    axis = next(a for a in page.evaluate("window.digitalClay.plotAxes()") if a["title"] == "Supply pressure")
    assert axis["min"] <= 18 <= axis["max"] and axis["max"] - axis["min"] <= 12, axis
    assert "regulating at 18.00 psi (default)" in page.locator("#supply-status").inner_text()
    assert page.locator("#supply-release").is_enabled()
    page.locator("#plots").evaluate("e => e.parentElement.scrollTop = e.parentElement.scrollHeight")
    page.locator("aside").first.evaluate("e => e.scrollTop = 0")
    shoot(page, "ui-supply.png")
    page.locator("#plots").evaluate("e => e.parentElement.scrollTop = 0")

    # Out of range: the server's message says what is taken, and the setpoint stays.
    page.fill("#supply-psi", "40")
    page.click("#supply-apply")
    page.locator("#message").wait_for(state="visible", timeout=10_000)
    message = page.locator("#message").inner_text()
    assert "Could not set the supply pressure" in message and "[12.00, 25.00] psi" in message, message
    page.wait_for_timeout(300)
    assert latest(page, "supply_target_psi") == 18 and latest(page, "supply_controller") == "default"
    page.click("#message-close")

    page.fill("#supply-psi", "15")
    page.select_option("#supply-controller", "thesis")
    page.press("#supply-psi", "Enter")
    page.wait_for_function("window.digitalClay.latest().supply_controller === 'thesis' && "
                           "window.digitalClay.latest().supply_target_psi === 15", timeout=10_000)
    page.click("#supply-release")
    page.wait_for_function("window.digitalClay.latest().supply_target_psi === null", timeout=10_000)
    page.wait_for_function("window.digitalClay.plotLatest()['Supply pressure'].setpoint === null", timeout=10_000)
    assert "not regulating" in page.locator("#supply-status").inner_text()
    assert not page.locator("#pump-warning").is_visible()
    page.problems[:] = [p for p in page.problems if "status of 400" not in p]


def test_a_lost_pump_shows_a_warning_over_the_view(server, browser):
    def lose_pump(frame):
        frame.update(supply_lost=True, supply_psi=3.2)
    lost = open_page(browser, server.url, _with_frames(lose_pump))
    warning = lost.locator("#pump-warning")
    warning.wait_for(state="visible", timeout=10_000)
    text = warning.inner_text()
    assert "PUMP LOST" in text and "3.2 psi" in text and "below 12.0 psi" in text, text
    box, view = warning.bounding_box(), lost.locator("#view").bounding_box()
    assert box["y"] - view["y"] < 20 and box["width"] > 0.9 * view["width"] - 20  # across the top of the view
    readout = lost.locator("#readout").bounding_box()
    assert readout["y"] >= box["y"] + box["height"]  # and hides nothing
    assert "PUMP LOST" in lost.locator("#h-supply").inner_text()
    colour = lost.locator("#h-supply").evaluate("e => getComputedStyle(e).color")
    assert colour == "rgb(255, 107, 107)", colour
    shoot(lost, "ui-pump-lost.png")
    lost.click("#toggle-view")  # the top view does not hide it either
    assert warning.is_visible()
    assert lost.problems == []
    lost.close()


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


