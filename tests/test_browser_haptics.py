"""The haptic panel and the simulated finger in the browser UI (Playwright, Debian's headless
Chromium, a real ``dclay serve``): the haptic modes and materials with their parameters in the
units a person reads, the server's refusal shown with the mode kept, a dent moulded by hand in
the shaping mode with the force press (kept after the lift, drawn in the force–depth plot, in the
downloaded STL), a drag that pushes with the slider's force, and a material given to one pin.
Screenshots are kept in out/test-artifacts/.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import trimesh
from playwright.sync_api import TimeoutError as PlaywrightTimeout

from digital_clay import haptics
from digital_clay.server.process import ServerProcess
from test_browser import ARTIFACTS, browser, open_page  # noqa: F401  (the browser fixture)

CENTRE = 12  # pin (2, 2)


@pytest.fixture(scope="module")
def server():
    with ServerProcess() as served:
        yield served


@pytest.fixture(scope="module")
def page(server, browser):  # noqa: F811
    page = open_page(browser, server.url)
    yield page
    assert page.problems == []
    page.close()


def api(page, method, path, body=None):
    kw = {} if body is None else {"data": json.dumps(body), "headers": {"content-type": "application/json"}}
    response = page.request.fetch(path, method=method, **kw)
    assert response.ok, response.text()
    return response.json()


def latest(page):
    return page.evaluate("window.digitalClay.latest()")


def shoot(page, name, locator=None):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    (page.locator(locator) if locator else page).screenshot(path=str(ARTIFACTS / name))


def show_plane_calm(page, height_mm=20.0):
    """Display a plane and wait until it is shown, no refresh and no hot area for half a second."""
    api(page, "PUT", "/api/mode", {"mode": "display"})
    api(page, "PUT", "/api/shape", {"heights_mm": [height_mm] * 25})
    deadline, since = time.monotonic() + 25.0, None
    while time.monotonic() < deadline:
        f = latest(page)
        quiet = (not f["busy"] and not any(f["hot_area"]) and f["finger"] is None
                 and np.max(np.abs(np.array(f["heights_mm"]) - height_mm)) < 0.75)
        since = (since or time.monotonic()) if quiet else None
        if since and time.monotonic() - since > 0.5:
            return
        page.wait_for_timeout(100)
    raise AssertionError("the plane is not shown and calm")


def select_pin(page, index):
    page.mouse.click(**page.evaluate(f"window.digitalClay.pinScreenPosition({index})"))
    page.wait_for_function(f"window.digitalClay.latest().pin.x === {index % 5} && "
                           f"window.digitalClay.latest().pin.y === {index // 5}", timeout=10_000)


def form(page, box):
    """The parameter inputs of a panel box: label → (value shown, unit, range text)."""
    return page.evaluate(f"""() => {{
        const box = document.getElementById('{box}');
        const out = {{}};
        const cells = [...box.children];
        for (let k = 0; k + 2 < cells.length; k += 3) {{
            const input = cells[k + 1].querySelector('input');
            out[cells[k].textContent] = [input.type === 'checkbox' ? input.checked : Number(input.value),
                                         cells[k + 1].textContent.trim(), cells[k + 2].textContent];
        }}
        return out;
    }}""")


def set_param(page, box, name, value):
    page.fill(f"#{box} input[data-param='{name}']", str(value))


def test_the_panel_lists_the_haptic_modes_and_materials_with_units_and_ranges(page):
    assert page.locator("#haptic-mode option").all_inner_texts() == list(haptics.MODES)
    assert page.locator("#material option").all_inner_texts() == list(haptics.MATERIALS)
    assert page.locator("#mode option").all_inner_texts() == ["display", "off"]  # the surface's own modes
    assert "rigid" in page.locator("#haptic-now").inner_text()
    # Every mode's help says the largest push it resists on this device.
    for mode, needle in (("rigid", "Holds the shape up to"), ("admittance", "N per pin"), ("impedance", "psi"),
                         ("shaping", "A set pin is firm up to")):
        page.select_option("#haptic-mode", mode)
        assert needle in page.locator("#haptic-help").inner_text(), mode
    page.select_option("#haptic-mode", "shaping")
    shaping = form(page, "haptic-params")
    # SI in the catalog, mm and mm/s on the page; the unit in a name is not repeated (hold_s → hold).
    assert shaping["still speed"] == [5.0, "mm/s", "0.5–50"]
    assert shaping["hold"] == [1.0, "s", "0.1–10"]
    assert shaping["stiffness"] == [30.0, "N/m", "1–3000"]
    assert shaping["rest"] == [20.0, "mm", "0–48"]  # heights end at the stroke
    page.select_option("#haptic-mode", "impedance")
    impedance = form(page, "haptic-params")
    assert impedance["max pressure"][1] == "psi" and impedance["max pressure"][0] == pytest.approx(23.0, abs=0.01)
    assert impedance["damping"][1] == "N·s/m" and impedance["filter"][1] == "Hz"
    assert impedance["passivity"] == [False, "", "on / off"]  # a flag is a checkbox
    page.select_option("#haptic-mode", "admittance")
    mass = form(page, "haptic-params")["mass"]
    default_g = haptics.MODES["admittance"]["params"][0]["default"] * 1e3
    assert mass[0] == pytest.approx(default_g) and mass[1] == "g"
    page.select_option("#material", "buckling")
    buckling = form(page, "material-params")
    assert buckling["collapse"][1] == "mm" and buckling["buckle force"][1] == "N"
    assert "Not felt now" in page.locator("#material-help").inner_text()  # the mode is rigid
    assert not page.locator("#haptic-pending").is_hidden()  # the form shows another mode than the one in force
    page.select_option("#haptic-mode", "shaping")
    shoot(page, "ui-haptic-panel.png", "aside >> nth=0")


def test_a_refused_parameter_shows_the_servers_message_and_the_mode_stays(page):
    page.select_option("#haptic-mode", "shaping")
    set_param(page, "haptic-params", "hold_s", 100)
    page.click("#haptic-apply")
    message = page.locator("#message")
    message.wait_for(state="visible", timeout=10_000)
    text = message.inner_text()
    assert "Could not set the haptic mode shaping" in text and "hold = 100 s" in text and "] s" in text, text
    page.wait_for_timeout(300)
    assert latest(page)["haptic"]["mode"] == "rigid"
    page.click("#message-close")
    page.problems[:] = [p for p in page.problems if "status of 400" not in p]
    set_param(page, "haptic-params", "hold_s", 1)


def test_shaping_moulds_a_dent_with_the_force_press_drawn_against_depth_and_saved_as_stl(page, tmp_path):
    show_plane_calm(page)
    page.select_option("#haptic-mode", "shaping")
    # A pin held still for hold_s sets (within still_speed × 0.2 s); a loaded machine's late ticks
    # make a held pin tremble: a shorter hold and a wider band set it within the 2.5 s.
    set_param(page, "haptic-params", "hold_s", 0.6)
    set_param(page, "haptic-params", "still_speed", 10)
    page.click("#haptic-apply")
    page.wait_for_function("window.digitalClay.latest().haptic.mode === 'shaping' && "
                           "window.digitalClay.latest().haptic.params.hold_s === 0.6", timeout=10_000)
    assert page.locator("#haptic-pending").is_hidden()
    assert "hold 0.6 s" in page.locator("#haptic-now").inner_text()
    select_pin(page, CENTRE)
    assert page.locator("#press-toggle").inner_text() == "Press pin (2, 2)"
    page.fill("#press-force", "0.4")
    assert page.locator("#press-force-value").inner_text() == "0.40 N"
    page.click("#press-toggle")
    page.wait_for_function("window.digitalClay.latest().finger !== null", timeout=5_000)
    page.wait_for_timeout(300)
    page.fill("#press-force", "0.25")  # moving the slider while pressing changes the push
    page.wait_for_function("window.digitalClay.latest().finger.force_n === 0.25", timeout=5_000)
    page.wait_for_timeout(1200)
    assert page.locator("#press-toggle").inner_text() == "Lift the finger"
    assert "pressing" in page.locator("#finger-panel").get_attribute("class")
    assert page.locator("#fd-status").get_attribute("data-state") == "pressing"
    assert "pushing 0.25 N" in page.locator("#press-state").inner_text()
    shoot(page, "ui-haptic-pressing.png")
    page.wait_for_timeout(1300)
    page.click("#press-toggle")  # lift
    page.wait_for_function("window.digitalClay.latest().finger === null", timeout=5_000)
    page.wait_for_timeout(1500)

    frame = latest(page)
    shape = api(page, "GET", "/api/state")["shape_mm"]
    dent = shape[CENTRE] - frame["heights_mm"][CENTRE]
    assert dent > 4.0, frame["heights_mm"]  # several mm below the shape with the finger gone
    assert frame["true_force_n"][CENTRE] < 0.005 and frame["target_mm"][CENTRE] < shape[CENTRE] - 4.0
    plot = page.evaluate("window.digitalClay.forcePlot()")
    assert plot["pin"] == [2, 2] and not plot["pressing"] and plot["points"] > 30, plot
    assert plot["maxDepth"] > 4.0 and 0.2 < plot["maxTrueForce"] < 1.5, plot
    assert plot["xLabel"] == "depth below the shape, mm" and plot["yLabel"] == "N"
    assert len(plot["xTicks"]) >= 3 and len(plot["yTicks"]) >= 3, plot
    assert plot["xRange"][0] <= 0 <= plot["xRange"][1] and plot["xRange"][1] >= plot["maxDepth"]
    assert "lifted from pin (2, 2)" in plot["status"] and "below its shape" in plot["status"]
    shoot(page, "ui-haptic-moulded.png")
    shoot(page, "ui-force-depth.png", "#finger-panel")

    with page.expect_download() as info:
        page.click("#save-moulded")
    path = tmp_path / "moulded.stl"
    info.value.save_as(path)
    assert b"units: mm" in path.read_bytes()[:80]
    mesh = trimesh.load(path)
    assert mesh.is_watertight and mesh.is_winding_consistent

    def top(x_mm, y_mm):
        at = np.isclose(mesh.vertices[:, 0], x_mm) & np.isclose(mesh.vertices[:, 1], y_mm)
        return mesh.vertices[at][:, 2].max()

    assert top(15.0, 15.0) - top(25.0, 25.0) > 4.0  # mm: pin (2, 2)'s dent against pin (1, 1)
    api(page, "PUT", "/api/haptic", {"mode": "rigid"})
    # Stopped, nothing is on display: the plot no longer measures a depth below a shape.
    page.click("#stop-all")
    page.wait_for_function("window.digitalClay.latest().mode === 'off' && "
                           "window.digitalClay.forcePlot().status.includes('no shape on display')", timeout=10_000)
    assert "below its shape" not in page.evaluate("window.digitalClay.forcePlot()")["status"]
    points = page.evaluate("window.digitalClay.forcePlot()")["points"]
    api(page, "POST", "/api/finger", {"x": 2, "y": 2, "force_n": 0.2})  # pressed while stopped
    page.wait_for_function("window.digitalClay.forcePlot().status.includes('no depth to measure')", timeout=10_000)
    api(page, "DELETE", "/api/finger")
    page.wait_for_function("window.digitalClay.latest().finger === null && "
                           "window.digitalClay.forcePlot().status.startsWith('lifted from pin (2, 2)')", timeout=10_000)
    assert page.evaluate("window.digitalClay.forcePlot()")["points"] == points  # the moulding's record kept


def test_a_drag_presses_with_the_sliders_force_in_a_haptic_mode_and_to_a_depth_in_rigid(page):
    show_plane_calm(page)
    api(page, "PUT", "/api/haptic", {"mode": "admittance"})
    page.wait_for_function("window.digitalClay.latest().haptic.mode === 'admittance'", timeout=5_000)
    page.fill("#press-force", "0.3")
    spot = page.evaluate("window.digitalClay.pinScreenPosition(7)")  # pin (2, 1)
    page.mouse.move(spot["x"], spot["y"])
    page.mouse.down()
    page.mouse.move(spot["x"], spot["y"] + 40, steps=5)
    page.wait_for_function("window.digitalClay.latest().finger !== null", timeout=5_000)
    finger = latest(page)["finger"]
    assert finger["force_n"] == 0.3 and finger["depth_mm"] is None and finger["pins"] == [[2, 1]]
    page.wait_for_function("window.digitalClay.latest().true_force_n[7] > 0.2", timeout=5_000)
    assert "finger pushing 0.30 N" in page.locator("#readout").inner_text()
    page.mouse.up()
    page.wait_for_function("window.digitalClay.latest().finger === null", timeout=5_000)
    api(page, "PUT", "/api/haptic", {"mode": "rigid"})
    page.wait_for_function("window.digitalClay.latest().haptic.mode === 'rigid'", timeout=5_000)
    show_plane_calm(page)
    page.mouse.move(spot["x"], spot["y"])
    page.mouse.down()
    page.mouse.move(spot["x"], spot["y"] + 40, steps=5)  # 40 px: 2 mm of fingertip travel
    page.wait_for_function("window.digitalClay.latest().finger !== null && "
                           "window.digitalClay.latest().finger.depth_mm > 1.5", timeout=5_000)
    assert latest(page)["finger"]["force_n"] is None
    page.mouse.up()
    page.wait_for_function("window.digitalClay.latest().finger === null", timeout=5_000)


def test_a_material_is_given_to_the_selected_pin_and_shown(page):
    select_pin(page, 18)  # pin (3, 3)
    page.select_option("#material", "clay")
    set_param(page, "material-params", "yield_force", 0.5)
    page.select_option("#material-region", "pin")
    page.click("#material-apply")
    page.wait_for_function("window.digitalClay.latest().pin.material === 'clay'", timeout=5_000)
    regions = latest(page)["haptic"]["regions"]
    assert regions[-1] == {"material": "clay", "region": {"x": 3, "y": 3, "width": 1, "height": 1},
                           "params": {**regions[-1]["params"], "yield_force": 0.5}}
    assert "clay pin (3, 3)" in page.locator("#material-now").inner_text()
    page.select_option("#material-region", "rect")
    assert page.locator("#material-rect").is_visible()
    page.select_option("#material", "elastic")
    page.select_option("#material-region", "all")
    page.click("#material-apply")
    page.wait_for_function("window.digitalClay.latest().haptic.regions.length === 1", timeout=5_000)


def test_a_settled_press_reads_its_stiffness_on_the_force_depth_plot(page):
    """Admittance with a 60 N/m elastic material, the finger's push ramped to 0.3 N over 1.5 s:
    once the pin has settled the plot's status reads the stiffness (force over depth), true and
    from the estimate, and the readout is what the frames say."""
    show_plane_calm(page)
    api(page, "PUT", "/api/material", {"material": "elastic", "params": {"stiffness": 60.0}})
    api(page, "PUT", "/api/haptic", {"mode": "admittance"})
    page.wait_for_function("window.digitalClay.latest().haptic.mode === 'admittance'", timeout=5_000)
    select_pin(page, CENTRE)
    page.fill("#press-force", "0.3")
    page.fill("#press-ramp", "1.5")  # the push ramps from 0 to 0.3 N over 1.5 s
    page.click("#press-toggle")
    try:
        page.wait_for_function("window.digitalClay.latest().finger !== null", timeout=5_000)
        early = latest(page)["pin"]["true_force_n"]
        assert early < 0.2, early  # still ramping
        # Taken together: the readout and the frame it was read on (a frame later the press may
        # look unsettled for a moment, by a sensor count).
        deadline = time.monotonic() + 15.0
        while True:
            plot, frame = page.evaluate("[window.digitalClay.forcePlot(), window.digitalClay.latest()]")
            k = plot["stiffness"]
            if k is not None or time.monotonic() > deadline:
                break
            page.wait_for_timeout(200)
        assert k is not None, plot
        depth = frame["pin"]["shape_mm"] - frame["pin"]["height_mm"]
        assert 2.0 < k["depth_mm"] < 10.0, k  # 0.3 N on 60 N/m: 5 mm
        assert k["true_n_per_m"] == pytest.approx(frame["pin"]["true_force_n"] / depth * 1e3, rel=0.15), (k, frame["pin"])
        assert 40 < k["true_n_per_m"] < 90 and 30 < k["estimate_n_per_m"] < 100, k
        status = page.locator("#fd-status").inner_text()
        assert "settled:" in status and "N/m true" in status and "N/m from the estimate" in status, status
        shoot(page, "ui-force-depth-stiffness.png", "#finger-panel")
    finally:
        page.click("#press-toggle")
        page.wait_for_function("window.digitalClay.latest().finger === null", timeout=5_000)
        page.fill("#press-ramp", "0")
        api(page, "PUT", "/api/haptic", {"mode": "rigid"})


def test_a_light_press_in_rigid_is_sensed_and_shown_with_the_pin_kept_sealed(page):
    """0.15 N on a sealed pin of the plane in the rigid mode: the surface senses the touch (the
    frame's touch_sensed) without taking the pin into the hot area, and the selected pin's
    readout says so; the lift ends it."""
    api(page, "PUT", "/api/haptic", {"mode": "rigid"})
    page.wait_for_function("window.digitalClay.latest().haptic.mode === 'rigid'", timeout=5_000)
    show_plane_calm(page)
    select_pin(page, CENTRE)
    # A pin's rest reading counts once it has been sealed 0.5 s, and a column the drift
    # maintenance re-seals with the finger on it takes the finger into its rest reading
    # (docs/haptics.md, the light touch's limits): on the wall-clock loop a press now and then
    # lands so. Such a press is lifted and made once more on the surface at rest.
    misses = []
    for attempt in range(2):
        page.wait_for_timeout(1000)
        api(page, "POST", "/api/finger", {"x": 2, "y": 2, "force_n": 0.15})
        try:
            page.wait_for_function(f"window.digitalClay.latest().touch_sensed[{CENTRE}] === true", timeout=5_000)
            break
        except PlaywrightTimeout:
            misses.append(latest(page)["pin"])
            api(page, "DELETE", "/api/finger")
            show_plane_calm(page)
    assert len(misses) < 2, f"a 0.15 N press was not sensed twice: {misses}"
    page.wait_for_function("document.getElementById('readout').innerText.includes('light touch sensed')",
                           timeout=5_000)
    frame = latest(page)
    assert frame["hot_area"][CENTRE] is False, "kept sealed: not in the hot area"
    shoot(page, "ui-light-touch.png")
    api(page, "DELETE", "/api/finger")
    page.wait_for_function(f"window.digitalClay.latest().touch_sensed[{CENTRE}] === false", timeout=10_000)
