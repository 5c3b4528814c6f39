"""The page's number fields, messages and small states, in Debian's headless Chromium against a
real ``dclay serve``: an empty or non-finite field is named and nothing is sent; a shape the
server clipped says how many pins; the server's messages speak of what the user typed, in the
units typed; an auto-filled height is not marked invalid; the moulded surface downloads under a
dated name; a lost device link does not read as armed. Screenshots go to out/test-artifacts/.
"""

from __future__ import annotations

import io
import json
import re

import numpy as np
import pytest
from PIL import Image

from digital_clay import shapes
from test_browser import (_with_frames, at_routed_rate, browser, latest, open_page, put_shape,  # noqa: F401
                          server, shoot)


def _gentle(page):
    """Route the page's WebSocket so that it subscribes at the routed rate (frames from the
    server pass through untouched): these tests are about forms and messages, and a page that
    draws 30 frames a second on a loaded machine answers its clicks late."""
    def handler(ws):
        server = ws.connect_to_server()
        ws.on_message(lambda message: server.send(at_routed_rate(message)))
    page.route_web_socket("**/api/ws*", handler)


@pytest.fixture(scope="module")
def page(server, browser):  # noqa: F811 (the shared page, at a gentler telemetry rate)
    page = open_page(browser, server.url, _gentle)
    yield page
    page.close()

def _message(page) -> str:
    box = page.locator("#message")
    box.wait_for(state="visible", timeout=20_000)
    return page.locator("#message-text").inner_text()


def _dismiss(page) -> None:
    if page.locator("#message").is_visible():
        page.click("#message-close")


class _Sent:
    """The changing HTTP requests the page makes to the API while this is open."""

    def __init__(self, page):
        self.page, self.requests = page, []

    def _seen(self, request):
        if "/api/" in request.url and request.method not in ("GET", "HEAD"):
            self.requests.append(f"{request.method} {request.url}")

    def __enter__(self):
        self.page.on("request", self._seen)
        return self

    def __exit__(self, *exc):
        self.page.remove_listener("request", self._seen)


def _set_field(page, selector: str, value: str) -> None:
    """Type ``value`` into a number field as a person would (whatever the browser makes of it)."""
    page.locator(selector).evaluate("e => { e.value = ''; }")
    page.locator(selector).focus()
    if value:
        page.keyboard.type(value)
    page.locator(selector).evaluate("e => e.dispatchEvent(new Event('change'))")


def _png(level: int = 128) -> bytes:
    buf = io.BytesIO()
    Image.new("L", (10, 10), level).save(buf, format="PNG")
    return buf.getvalue()


# --- item: empty number fields are not 0 ----------------------------------------------------------


def test_empty_or_non_finite_number_fields_are_named_and_nothing_is_sent(page):
    put_shape(page, [10.0] * 25)
    page.wait_for_function("window.digitalClay.latest().target_mm.every((t) => t === 10)", timeout=30_000)
    page.select_option("#primitive", "sphere_cap")

    def field(selector, value, then, expected):
        _dismiss(page)
        before = _set_and_remember(selector)
        _set_field(page, selector, value)
        with _Sent(page) as sent:
            then()
            text = _message(page)
            page.wait_for_timeout(400)
        assert expected in text, (selector, value, text)
        assert sent.requests == [], (selector, value, sent.requests)
        _set_field(page, selector, before)
        return text

    def _set_and_remember(selector):
        return page.locator(selector).input_value()

    click = lambda selector: (lambda: page.click(selector))  # noqa: E731
    upload = lambda selector, name, data: (lambda: page.set_input_files(  # noqa: E731
        selector, files=[{"name": name, "mimeType": "application/octet-stream", "buffer": data}]))
    stl = shapes.to_stl(np.full((5, 5), 0.02), pitch=0.01, path=_tmp_stl())

    texts = [
        field("#pin-height", "", click("#set-pin"), "Could not set pin (0, 0): height needs a number"),
        field("#pin-height", "1e400", click("#set-pin"), "height needs a number"),
        field("#param-peak_mm", "", click("#show-primitive"), "Could not display the sphere cap: peak needs a number"),
        field("#anim-amplitude", "", click("#anim-play"), "amplitude needs a number"),
        field("#anim-fps", "", click("#anim-play"), "frame rate needs a number"),
        field("#supply-psi", "", click("#supply-apply"), "Could not set the supply pressure: setpoint needs a number"),
        field("#image-low", "", upload("#image-file", "grey.png", _png()), "Could not display grey.png: black at needs a number"),
        field("#stl-high", "", upload("#stl-file", "part.stl", stl.read_bytes()), "top at needs a number"),
    ]
    # A zero amplitude is no wave: refused with the range the field takes.
    texts.append(field("#anim-amplitude", "0", click("#anim-play"), "amplitude = 0 mm"))
    assert "[0.5, 24] mm" in texts[-1], texts[-1]
    # The material's rectangle: a cleared width is not 0 pins.
    page.select_option("#material-region", "rect")
    texts.append(field("#region-w", "", click("#material-apply"), "width needs a number"))
    page.select_option("#material-region", "all")
    shoot(page, "ui-field-needs-a-number.png")
    _dismiss(page)
    assert np.allclose(latest(page, "target_mm"), 10.0)  # nothing moved
    assert latest(page, "supply_target_psi") is None
    for text in texts:
        assert " 0 mm" not in text.replace("= 0 mm", ""), text


def _tmp_stl():
    import tempfile
    from pathlib import Path

    return Path(tempfile.mkdtemp(prefix="dclay-test-")) / "part.stl"


def test_haptic_parameters_out_of_range_are_refused_in_the_units_shown(page):
    page.select_option("#haptic-mode", "admittance")
    page.wait_for_selector("#hp-mass")
    _dismiss(page)
    _set_field(page, "#hp-mass", "-3")
    with _Sent(page) as sent:
        page.click("#haptic-apply")
        text = _message(page)
        page.wait_for_timeout(300)
    assert sent.requests == []
    assert "mass = -3 g" in text and "[5, 1000] g" in text and "kg" not in text, text
    _dismiss(page)
    page.select_option("#haptic-mode", latest(page, "haptic")["mode"])


# --- item: clipped shapes say so --------------------------------------------------------------------


def test_an_upload_off_the_stroke_is_refused_or_clipped_and_says_how_many_pins(page):
    put_shape(page, [10.0] * 25)
    _dismiss(page)
    stl = shapes.to_stl(np.full((5, 5), 0.020), pitch=0.010, path=_tmp_stl())  # a 22 mm block, in mm
    page.select_option("#stl-units", "m")  # read as metres: 20 m tall
    page.select_option("#stl-heights", "scale")
    upload = {"name": "block.stl", "mimeType": "model/stl", "buffer": stl.read_bytes()}
    page.set_input_files("#stl-file", files=[upload])
    # Refused by default, saying which pins and how to clip them; the shape is kept.
    text = _message(page)
    assert "block.stl" in text and "25 of 25 pins are outside it" in text and "clip heights to the stroke" in text, text
    assert latest(page, "target_mm") == [10.0] * 25
    _dismiss(page)
    page.check("#clip-stroke")
    page.set_input_files("#stl-file", files=[upload])
    text = _message(page)
    assert "block.stl" in text and "25 of 25 pins" in text and "clipped" in text and "0–48 mm" in text, text
    page.wait_for_function("window.digitalClay.latest().target_mm.every((t) => t === 48)", timeout=30_000)
    shoot(page, "ui-clipped.png")
    _dismiss(page)
    page.uncheck("#clip-stroke")
    page.select_option("#stl-units", "mm")
    page.select_option("#stl-heights", "auto")
    # A shape that fits says nothing (a saved surface: at its own 20 mm).
    page.set_input_files("#stl-file", files=[{"name": "block.stl", "mimeType": "model/stl", "buffer": stl.read_bytes()}])
    page.wait_for_function("window.digitalClay.latest().target_mm.every((t) => t === 20)", timeout=30_000)
    page.wait_for_timeout(500)
    assert not page.locator("#message").is_visible()


# --- item: messages without internals, in the user's units -------------------------------------------


def _answer(response) -> dict:
    body = response.json()
    assert set(body) >= {"error", "message"}, body
    return body


INTERNALS = ("/tmp", "module", "charset", "content type", "application/", "clip=True", "metres", " m;", " kg",
             "Traceback", "upload.stl", "upload.png")


def _plain(message: str) -> None:
    for word in INTERNALS:
        assert word not in message, (word, message)


def test_shape_errors_speak_millimetres(page):
    nan = page.request.put("/api/shape", data=('{"heights_mm": [NaN' + ", 10" * 24 + "]}").encode(),
                           headers={"content-type": "application/json"})
    assert nan.status == 400
    message = _answer(nan)["message"]
    _plain(message)
    assert "heights_mm" in message and "mm" in message and "pin (0, 0)" in message, message
    high = page.request.put("/api/shape", data=json.dumps({"heights_mm": [10.0] * 7 + [60.0] + [10.0] * 17}),
                            headers={"content-type": "application/json"})
    assert high.status == 400
    message = _answer(high)["message"]
    _plain(message)
    assert "pin (2, 1)" in message and "60 mm" in message and "[0, 48] mm" in message, message
    library = page.request.post("/api/shape/primitive", data=json.dumps({"name": "plane", "params": {"height_mm": 60}}),
                                headers={"content-type": "application/json"})
    message = _answer(library)["message"]
    _plain(message)
    assert "height = 60 mm" in message and "[0, 48] mm" in message, message
    wave = page.request.post("/api/shape/primitive", data=json.dumps({"name": "wave", "params": {"centre_mm": 40,
                                                                                           "amplitude_mm": 16}}),
                             headers={"content-type": "application/json"})
    message = _answer(wave)["message"]
    _plain(message)
    assert "56 mm" in message and "[0, 48] mm" in message, message
    frames = page.request.post("/api/animation", data=json.dumps({"frames_mm": [[10.0] * 25, [60.0] * 25], "fps": 2}),
                               headers={"content-type": "application/json"})
    message = _answer(frames)["message"]
    _plain(message)
    assert "frame 1" in message and "60 mm" in message and "[0, 48] mm" in message, message


def test_upload_errors_name_the_file_and_what_it_is_not(page):
    png = page.request.post("/api/shape/stl?name=photo.stl", data=_png(), headers={"content-type": "model/stl"})
    assert png.status == 400
    message = _answer(png)["message"]
    _plain(message)
    assert "photo.stl is not an STL file" in message, message
    text = page.request.post("/api/shape/image?name=notes.txt", data=b"shopping list",
                             headers={"content-type": "text/plain"})
    assert text.status == 415
    message = _answer(text)["message"]
    _plain(message)
    assert "notes.txt is not an image" in message and "PNG" in message, message
    # From the page: the same words, under the file's name.
    _dismiss(page)
    page.set_input_files("#image-file", files=[{"name": "notes.txt", "mimeType": "text/plain",
                                                "buffer": b"shopping list"}])
    shown = _message(page)
    _plain(shown)
    assert "notes.txt is not an image" in shown, shown
    _dismiss(page)
    page.set_input_files("#stl-file", files=[{"name": "photo.stl", "mimeType": "model/stl", "buffer": _png()}])
    shown = _message(page)
    _plain(shown)
    assert "photo.stl is not an STL file" in shown, shown
    shoot(page, "ui-not-an-stl.png")
    _dismiss(page)
    page.problems[:] = [p for p in page.problems if "status of 4" not in p]


def test_a_recording_start_does_not_answer_with_a_server_path(page):
    started = page.request.post("/api/recording/start")
    assert started.ok, started.text()
    try:
        _plain(started.text())
        assert "limit_s" in started.json()["result"]
    finally:
        page.request.post("/api/recording/stop")


# --- item 11: the page's small states -------------------------------------------------------------


def test_an_auto_filled_height_is_not_outlined_as_invalid(page):
    put_shape(page, [23.7] * 25)
    page.wait_for_function("window.digitalClay.latest().target_mm.every((t) => t === 23.7)", timeout=30_000)
    _dismiss(page)
    page.click("#toggle-view")  # the top view's cells select a pin wherever the pins are on their way
    page.locator("#topgrid .cell[data-index='6']").click()  # selecting fills the height in
    page.wait_for_function("window.digitalClay.latest().pin.x === 1 && window.digitalClay.latest().pin.y === 1",
                           timeout=30_000)
    page.click("#toggle-view")
    assert page.input_value("#pin-height") == "23.7"
    invalid = page.evaluate("[...document.querySelectorAll('input[type=number]')]"
                            ".filter((e) => !e.checkValidity()).map((e) => e.id)")
    assert invalid == []
    colour = page.locator("#pin-height").evaluate("e => getComputedStyle(e).borderColor")
    assert colour != "rgb(255, 107, 107)", colour


def test_the_moulded_surface_downloads_under_a_dated_name(page):
    for selector, kind in (("#save-moulded", "moulded"), ("#save-measured", "measured"), ("#save-target", "target")):
        anchor = page.locator(selector)
        if not anchor.is_visible():
            anchor.scroll_into_view_if_needed()
        with page.expect_download() as info:
            page.click(selector)
        name = info.value.suggested_filename
        assert re.fullmatch(rf"digital-clay-{kind}-\d{{4}}-\d{{2}}-\d{{2}}-\d{{6}}\.stl", name), name


LOST_LINK = {"receiving": False, "frames": 4210, "frames_lost": 0, "crc_errors": 0, "malformed": 0,
             "latency_ms": 0.4, "latency_max_ms": 1.2, "timeouts": 0, "reconnects": 0,
             "status": {"armed": True, "fault_latched": False, "watchdog": False, "estop": False, "pump_lost": False,
                        "sensor_fault": False},
             "faults": [], "faults_total": 0}


def test_a_lost_device_link_does_not_read_armed_and_watchdog_ok(server, browser):
    lost = open_page(browser, server.url, _with_frames(lambda frame: frame.update(link=LOST_LINK)))
    try:
        lost.wait_for_function("document.querySelector('.flag[data-flag=armed]')?.dataset.on === 'true'",
                               timeout=30_000)
        assert lost.locator("#device-link").is_visible()
        assert lost.locator(".flag[data-flag=link]").inner_text() == "NO LINK"
        chips = {c.get_attribute("data-flag"): (c.inner_text(), c.get_attribute("class"))
                 for c in lost.locator("#dl-flags .flag").all()}
        assert chips["link"][1] == "flag bad", chips
        assert chips["armed"][0] == "armed (last known)" and "stale" in chips["armed"][1], chips
        assert chips["watchdog"][0] == "watchdog ok (last known)" and "stale" in chips["watchdog"][1], chips
        assert not any(tone in cls.split() for _, cls in chips.values() for tone in ("good", "ok")), chips
        shoot(lost, "ui-link-lost-flags.png")
    finally:
        lost.close()
