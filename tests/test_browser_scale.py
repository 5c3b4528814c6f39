"""The browser UI at 100×100 pins (``dclay serve --device gt-100x100``), in Debian's headless
Chromium with software WebGL: 10,000 pins in one merged mesh, the render frame rate counted
with requestAnimationFrame in the page, the binary telemetry's frames per second and bytes per
frame as the page receives them (and the same at 5×5), what each costs the page (decoding,
showing, rendering), a shape displayed and a pin pressed from the page, and the top view without
10,000 elements. The measured numbers are printed (``pytest -s``); screenshots are kept in
out/test-artifacts/.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from digital_clay.server import protocol
from digital_clay.server.process import ServerProcess
from test_browser import ARTIFACTS, browser, open_page  # noqa: F401  (the browser fixture)

ROWS = COLS = 100
PINS = ROWS * COLS
#: Seconds over which the rates are measured.
MEASURE_S = 5.0
#: What this machine's headless Chromium reliably reaches (it renders WebGL with SwiftShader on
#: the CPU, on 2 cores shared with the device's loop, which keeps real time at 100×100 and so
#: takes most of one; see the printed numbers and docs/performance.md): animation frames per
#: second of the page as it runs (a frame is rendered when a telemetry frame changed
#: something, which at 100×100 is every frame: sensor noise), and renders per second when
#: every frame is drawn anew, at 100×100 (measured 13–18) and at 5×5 (the 5×5 measured while
#: the 100×100 server still runs). The goal is 30 frames per second, which a GPU reaches; the
#: floors are about half what is measured here, so that a loaded machine does not fail them.
PAGE_FPS_FLOOR = 7.0
RENDER_FPS_FLOOR_100 = 7.0
RENDER_FPS_FLOOR_5 = 1.0
#: Telemetry frames per second the page must take in of the 30 it subscribes to (measured
#: 17–40 at 100×100 over 5 s windows, where the page's rendering shares its thread with its message
#: handling, and 9.9 once, with 12.8 animation frames/s, on a machine loaded by the rest of the
#: test suite; at 5×5 16.6–30: the page takes a frame per animation frame, and headless
#: Chromium's animation frames slow down on a loaded machine). The floors are about half the
#: lowest measured.
TELEMETRY_FPS_FLOOR_100 = 5.0
TELEMETRY_FPS_FLOOR = 9.0
#: A shape to press into: a 10×10 patch 20 mm up around the centre pin (ten columns refresh
#: together), mm.
PATCH_MM = [20.0 if abs(i % COLS - COLS // 2) < 5 and abs(i // COLS - ROWS // 2) < 5 else 0.0 for i in range(PINS)]
#: Device time the loop must run for a test to ask the pins to have moved, s.
MOVE_DEVICE_S = 2.0

MEASURE_JS = """async ([seconds, continuous]) => {
  const dc = window.digitalClay;
  const s0 = dc.telemetryStats(), r0 = dc.renderStats();
  const t0 = performance.now();
  let frames = 0;
  await new Promise((resolve) => {
    const step = (now) => {
      frames += 1;
      if (continuous) dc.invalidate();
      if (now - t0 < seconds * 1000) requestAnimationFrame(step); else resolve();
    };
    requestAnimationFrame(step);
  });
  const dt = (performance.now() - t0) / 1000;
  const s1 = dc.telemetryStats(), r1 = dc.renderStats();
  const received = s1.frames - s0.frames, rendered = r1.frames - r0.frames;
  return {seconds: dt, raf_fps: frames / dt, renders_per_s: rendered / dt,
          render_ms: (r1.ms - r0.ms) / Math.max(rendered, 1), draw_calls: r1.calls,
          telemetry_fps: received / dt, bytes_per_frame: (s1.bytes - s0.bytes) / Math.max(received, 1),
          decode_ms: (s1.decodeMs - s0.decodeMs) / Math.max(received, 1),
          handle_ms: (s1.handleMs - s0.handleMs) / Math.max(received, 1)};
}"""


def measure(page, label: str, continuous: bool) -> dict:
    """The page's rates over :data:`MEASURE_S`, printed with ``label``: as it runs (a frame is
    rendered when something changed) or, ``continuous``, rendering every animation frame as if
    every pin moved every frame."""
    rates = page.evaluate(MEASURE_JS, [MEASURE_S, continuous])
    how = "rendering every frame" if continuous else "rendering on change"
    print(f"\n{label}, {how}: {rates['raf_fps']:.1f} animation frames/s, {rates['renders_per_s']:.1f} renders/s "
          f"({rates['render_ms']:.2f} ms issuing one, {rates['draw_calls']} draw calls), telemetry "
          f"{rates['telemetry_fps']:.1f} frames/s of "
          f"{rates['bytes_per_frame']:.0f} B (decoding {rates['decode_ms']:.2f} ms, showing {rates['handle_ms']:.2f} "
          "ms a frame)")
    return rates


def api(page, method, path, body=None):
    kw = {} if body is None else {"data": json.dumps(body), "headers": {"content-type": "application/json"}}
    response = page.request.fetch(path, method=method, **kw)
    assert response.ok, response.text()
    return response.json()


def rendered(page) -> np.ndarray:
    return np.array(page.evaluate("window.digitalClay.renderedHeightsMm()"))


@pytest.fixture(scope="module")
def server():
    with ServerProcess("--device", "gt-100x100") as served:
        yield served


@pytest.fixture(scope="module")
def page(server, browser):  # noqa: F811
    page = open_page(browser, server.url)
    yield page
    assert page.problems == []
    page.close()


def test_the_rates_at_5x5_for_comparison(browser):  # noqa: F811
    # First in the module: the 100×100 server (a module fixture) is not running yet to load the machine.
    with ServerProcess() as small:
        page = open_page(browser, small.url)
        try:
            rates = measure(page, "5x5", continuous=False)
            worst = measure(page, "5x5", continuous=True)
        finally:
            page.close()
    assert protocol.telemetry_bytes(5, 5) <= rates["bytes_per_frame"] < 4_000
    assert rates["telemetry_fps"] >= TELEMETRY_FPS_FLOOR and rates["raf_fps"] >= RENDER_FPS_FLOOR_5, rates
    assert worst["renders_per_s"] >= RENDER_FPS_FLOOR_5, worst


def test_10000_pins_are_drawn_in_one_mesh(page):
    assert page.evaluate("window.digitalClay.pinCount()") == PINS
    assert page.locator("#device-name").inner_text().startswith("gt-100x100 · 100×100")
    page.wait_for_timeout(500)
    # The plate, the pins, the target's ghost and the selected pin's two rings: one call each.
    assert page.evaluate("window.digitalClay.renderStats().calls") <= 5
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "ui-100x100.png"))


def test_the_page_renders_and_receives_binary_telemetry_fast_enough(page):
    rates = measure(page, "100x100", continuous=False)
    expected = protocol.telemetry_bytes(ROWS, COLS)  # header and pin arrays: 110,032 B
    assert expected <= rates["bytes_per_frame"] < expected + 8_000  # plus the JSON trailer
    assert rates["telemetry_fps"] >= TELEMETRY_FPS_FLOOR_100, rates
    assert rates["raf_fps"] >= PAGE_FPS_FLOOR, rates
    worst = measure(page, "100x100", continuous=True)  # every frame drawn anew: what the GPU allows
    assert worst["renders_per_s"] >= RENDER_FPS_FLOOR_100, worst


def device_time(page) -> float:
    return page.evaluate("window.digitalClay.latest().time_s")


def wait_moved(page, condition: str, since_s: float, what: str, wall_s: float = 60.0) -> None:
    """Wait until ``condition`` holds in the page; skip (saying how far the loop got) if the
    device's loop ran less than :data:`MOVE_DEVICE_S` of device time meanwhile, since the pins
    can only move as fast as the loop runs (the 100×100 twin runs slower than real time on a
    small machine)."""
    try:
        page.wait_for_function(condition, timeout=wall_s * 1000)
    except Exception:
        ran = device_time(page) - since_s
        if ran < MOVE_DEVICE_S:
            pytest.skip(f"{what}: the loop ran {ran:.2f} s of device time in {wall_s:.0f} s of wall time")
        raise


def test_a_pin_is_picked_and_pressed_at_100x100(page):
    centre = COLS // 2 + COLS * (ROWS // 2)
    page.mouse.click(**page.evaluate(f"window.digitalClay.pinScreenPosition({centre})"))
    page.wait_for_function(f"window.digitalClay.latest().pin.x === {COLS // 2} && "
                           f"window.digitalClay.latest().pin.y === {ROWS // 2}", timeout=30_000)
    assert page.evaluate("window.digitalClay.outlinedPin()") == centre
    since = device_time(page)
    # A pin to press into (PATCH_MM).
    api(page, "PUT", "/api/shape", {"heights_mm": PATCH_MM})
    wait_moved(page, f"window.digitalClay.latest().heights_mm[{centre}] > 15", since, "the pins did not rise yet",
               wall_s=120.0)
    # The patch's refresh over and the view drawing what the telemetry says: a pin a few
    # pixels wide is pointed at where it is drawn (a loaded machine draws frames late).
    page.wait_for_function("!window.digitalClay.latest().busy", timeout=60_000)
    page.wait_for_function(f"Math.abs(window.digitalClay.renderedHeightsMm()[{centre}] - "
                           f"window.digitalClay.latest().heights_mm[{centre}]) < 0.5", timeout=30_000)
    top = page.evaluate(f"window.digitalClay.latest().heights_mm[{centre}]")
    # Pressed by dragging down on the pin in the page, as on the 5×5.
    since = device_time(page)
    spot = page.evaluate(f"window.digitalClay.pinScreenPosition({centre})")
    page.mouse.move(spot["x"], spot["y"])
    page.mouse.down()
    try:
        page.mouse.move(spot["x"], spot["y"] + 100, steps=6)  # 100 px ≈ 5 mm of fingertip travel
        page.wait_for_function("window.digitalClay.latest().finger !== null", timeout=30_000)
        assert page.evaluate("window.digitalClay.latest().finger.pins") == [[COLS // 2, ROWS // 2]]
        # The fingertip pushes the pin down as the loop runs.
        wait_moved(page, f"window.digitalClay.latest().heights_mm[{centre}] < {top - 1.0} || "
                         "document.getElementById('readout').dataset.contact === 'true'", since,
                   "the pin did not sink yet")
        page.screenshot(path=str(ARTIFACTS / "ui-100x100-press.png"))
    finally:
        # Let go (also after a failure, so the next test's page is not mid-drag): the fingertip
        # rises back over the pin's return; the page shows the finger until the pin is free
        # (checked on the 5×5, where the return takes a fraction of a second).
        page.mouse.up()
    page.wait_for_function("window.digitalClay.latest().finger === null", timeout=60_000)


def test_a_shape_displayed_at_100x100_is_drawn_and_the_pins_follow_it(page):
    before = rendered(page)
    since = device_time(page)
    api(page, "POST", "/api/shape/primitive", {"name": "sphere_cap", "params": {"peak_mm": 30, "base_mm": 5}})
    # The loop takes the shape at its next tick and publishes it as the displayed target.
    wait_moved(page, f"window.digitalClay.latest().target_mm[{PINS // 2 + COLS // 2}] > 25", since,
               "the loop did not take the shape yet")
    # One frame's target, the ghost drawn from it and the pins drawn with it.
    target, ghost, drawn = (np.array(a, dtype=float) for a in page.evaluate(
        "[window.digitalClay.latest().target_mm, window.digitalClay.renderedTargetsMm(),"
        " window.digitalClay.renderedHeightsMm()]"))
    marked = ~np.isnan(ghost)
    # The target is drawn, to the telemetry's 2 µm, over every pin away from it (on a large
    # array only there), which right after the shape was given is most of them.
    assert np.allclose(ghost[marked], target[marked], atol=2e-3)
    assert marked[np.abs(drawn - target) > 0.5 + 1e-3].all()
    assert marked.sum() > PINS // 2, marked.sum()
    # The loop-health panel counts the pins on target while the refresh runs.
    page.wait_for_function("/(queued|planning|refreshing) · [0-9,]+ of 10,000 pins on target/.test("
                           "document.getElementById('h-busy').textContent)", timeout=30_000)
    page.screenshot(path=str(ARTIFACTS / "ui-100x100-sphere-cap.png"))
    # The refresh runs on the device's loop: the drawn pins rise towards the shape.
    page.evaluate("(before) => { window.heightsBefore = before; }", before.tolist())
    wait_moved(page, "window.digitalClay.renderedHeightsMm().filter((h, i) => h - window.heightsBefore[i] > 3).length"
                     f" > {PINS // 20}", device_time(page), "the pins did not rise yet")
    moved = rendered(page) - before
    assert np.sum(moved > 3.0) > PINS // 20, np.sum(moved > 3.0)
    page.screenshot(path=str(ARTIFACTS / "ui-100x100-sphere-cap.png"))


def test_the_top_view_draws_10000_pins_on_one_canvas_and_names_the_pin_pointed_at(page):
    page.click("#toggle-view")
    assert page.locator("#topgrid .cell").count() == 0 and page.locator("#topcanvas").is_visible()
    box = page.locator("#topcanvas").bounding_box()
    assert box["width"] >= 300 and box["height"] >= 300
    # Pin (10, 0) is in the front row, drawn at the bottom.
    page.mouse.move(box["x"] + box["width"] * 10.5 / COLS, box["y"] + box["height"] * (1 - 0.5 / ROWS))
    page.wait_for_function("document.getElementById('topview-hover').innerText.startsWith('pin (10, 0):')",
                           timeout=30_000)
    page.mouse.click(box["x"] + box["width"] * 20.5 / COLS, box["y"] + box["height"] * (1 - 30.5 / ROWS))
    page.wait_for_function("window.digitalClay.latest().pin.x === 20 && window.digitalClay.latest().pin.y === 30",
                           timeout=30_000)
    page.screenshot(path=str(ARTIFACTS / "ui-100x100-top.png"))
    page.click("#toggle-view")


#: Longest a click on STOP ALL or the end of a drag may wait before the page acts on it at
#: 100×100 while a refresh runs, s (the page used to take 10 s and more: its input queued behind
#: telemetry frames it drew one by one).
INPUT_LATENCY_S = 1.5

HOOK_SENDS_JS = """() => {
  if (window.__sent) return;
  window.__sent = [];
  const send = WebSocket.prototype.send;
  WebSocket.prototype.send = function (data) {
    try { window.__sent.push(JSON.parse(data).type); } catch (e) { /* binary: not ours */ }
    return send.call(this, data);
  };
}"""


def test_stop_all_and_the_end_of_a_drag_act_at_once_under_load(page):
    """While 10,000 pins refresh and telemetry streams in, STOP ALL reaches the server and the end
    of a drag sends its release within :data:`INPUT_LATENCY_S` of the click (wall time)."""
    import time

    api(page, "PUT", "/api/mode", {"mode": "display"})
    api(page, "POST", "/api/shape/primitive", {"name": "sphere_cap", "params": {}})
    page.wait_for_timeout(3000)  # the refresh under way, frames streaming
    page.evaluate(HOOK_SENDS_JS)
    box = page.locator("#stop-all").bounding_box()
    start = time.monotonic()
    with page.expect_response("**/api/stop", timeout=60_000) as answered:
        with page.expect_request("**/api/stop", timeout=60_000):
            page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        stop_s = time.monotonic() - start
    assert answered.value.ok  # the page's stop done before the mode is set back (else it lands after)
    api(page, "PUT", "/api/mode", {"mode": "display"})
    api(page, "POST", "/api/shape/primitive", {"name": "plane", "params": {"height_mm": 20}})
    page.wait_for_timeout(3000)
    centre = COLS // 2 + COLS * (ROWS // 2)
    spot = page.evaluate(f"window.digitalClay.pinScreenPosition({centre})")
    page.mouse.move(spot["x"], spot["y"])
    page.mouse.down()
    page.mouse.move(spot["x"], spot["y"] + 60, steps=4)
    start = time.monotonic()
    page.mouse.up()
    page.wait_for_function("window.__sent.includes('release')", timeout=60_000, polling=20)
    release_s = time.monotonic() - start
    print(f"\n100x100 under a refresh: STOP ALL sent after {stop_s * 1e3:.0f} ms, a drag's release after "
          f"{release_s * 1e3:.0f} ms")
    api(page, "POST", "/api/stop")
    api(page, "PUT", "/api/mode", {"mode": "display"})
    assert stop_s < INPUT_LATENCY_S and release_s < INPUT_LATENCY_S, (stop_s, release_s)


def test_a_refresh_shows_its_state_progress_and_time_left_at_once(page):
    """Display at 100×100: the page says the refresh is queued or under way as soon as the
    request returns (it read "idle", or the last shape's count, for 12–14 s), with a progress
    bar, the pins on target and, once it has made progress, the time left at its pace."""
    import time

    api(page, "POST", "/api/stop")  # the mode off: nothing under way
    page.wait_for_function("window.digitalClay.latest().refresh.state === 'idle'", timeout=30_000)
    api(page, "PUT", "/api/mode", {"mode": "display"})
    page.wait_for_timeout(3000)  # the page past its first frames of the shape shown again
    start = time.monotonic()
    api(page, "POST", "/api/shape/primitive", {"name": "sphere_cap", "params": {"peak_mm": 41}})
    asked = time.monotonic() - start
    centre = COLS // 2 + COLS * (ROWS // 2)
    new_shape = f"Math.abs(window.digitalClay.latest().target_mm[{centre}] - 41) < 0.01"
    page.wait_for_function(f"{new_shape} && ['queued', 'refreshing'].includes("
                           "document.getElementById('refresh-status').dataset.state)", timeout=30_000, polling=50)
    shown = time.monotonic() - start
    page.wait_for_function("window.digitalClay.latest().refresh.eta_s !== null", timeout=120_000)
    page.wait_for_function("!document.getElementById('refresh-bar').hidden", timeout=10_000)
    text = page.locator("#refresh-text").inner_text()
    print(f"\n100x100 display: the request took {asked * 1e3:.0f} ms, the page said so after {shown * 1e3:.0f} ms; "
          f"then: {text}")
    assert shown - asked < 2.0, (asked, shown)
    assert "refreshing" in text and "of 10,000 pins on target" in text and "left at this pace" in text, text
    page.locator("#refresh-status").scroll_into_view_if_needed()
    page.screenshot(path=str(ARTIFACTS / "ui-100x100-refresh-progress.png"))
    api(page, "POST", "/api/stop")
    api(page, "PUT", "/api/mode", {"mode": "display"})


#: The served 100×100's tick rate with this page open and a press under way must stay above
#: this, Hz. The goal is the nominal 1000 Hz with at most 1 % of the periods skipped; on this
#: 2-core machine the page's software WebGL takes a core of its own, and the loop measured
#: 725–860 Hz, with 18–22 % of the periods skipped (docs/performance.md). The floor is about half
#: of that, so that a machine loaded
#: by the rest of the suite does not fail it; a loop that collapses (as it did to ≈25 Hz before
#: a large array started sealed) does.
LOOP_RATE_FLOOR_HZ = 350.0


def test_the_loop_keeps_its_rate_with_the_page_open_and_a_press_under_way(page):
    """The served loop's health (``/api/state``'s ``loop``: the tick rate over the last second,
    the periods skipped and the ticks started late over the last 5 s) with this page open, a
    shape displayed (its refresh over: a refresh drives its open columns' pins on the twin's
    sub-steps, the "driven" case of the benchmark) and a hand's 0.5 N on the centre pin; printed,
    and held to a floor."""
    api(page, "PUT", "/api/mode", {"mode": "display"})
    centre = COLS // 2 + COLS * (ROWS // 2)
    api(page, "PUT", "/api/shape", {"heights_mm": PATCH_MM})
    page.wait_for_function(f"Math.abs(window.digitalClay.latest().target_mm[{centre}] - 20) < 0.01 && "
                           "!window.digitalClay.latest().busy", timeout=180_000)
    page.wait_for_timeout(2000)  # the sealed pins' filters asleep again
    api(page, "POST", "/api/finger", {"x": COLS // 2, "y": ROWS // 2, "force_n": 0.5})
    try:
        page.wait_for_timeout(6000)  # the loop's 5 s window all under the press
        loop = api(page, "GET", "/api/state")["loop"]
    finally:
        api(page, "DELETE", "/api/finger")
    window_ticks = max(loop["rate_hz"] * loop["window_s"], 1.0)
    print(f"\n100x100 served, page open, 0.5 N pressed: {loop['rate_hz']:.0f} ticks/s of 1000, "
          f"{loop['skipped_recent']} periods skipped and {loop['overruns_recent']} ticks late in the last "
          f"{loop['window_s']:.1f} s (≈{100 * loop['skipped_recent'] / (window_ticks + loop['skipped_recent']):.0f} % "
          "of the periods skipped)")
    assert loop["rate_hz"] >= LOOP_RATE_FLOOR_HZ, loop
