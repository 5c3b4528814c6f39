"""A pin whose model drifted from its calibration, in the browser UI (Playwright, Debian's
headless Chromium, a real ``dclay serve --device unit.toml --twin changed.toml``): the page lists
it above the view with what drifted in the units of the quantity, the pin's readout says so, and
"Recalibrate from use" gives it the measured value while the shape stays on display.
Screenshots are kept in out/test-artifacts/.
"""

from __future__ import annotations

import json

import pytest

from digital_clay import Device
from digital_clay._devices import load_device_text
from digital_clay.server.process import ServerProcess
from test_browser import ARTIFACTS, browser, open_page  # noqa: F401  (the browser fixture)
from test_browser_haptics import api

#: The pin whose sensor reads high on its stop after the calibration, and by how many counts.
SHIFTED, COUNTS = (3, 1), 8.0


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    folder = tmp_path_factory.mktemp("drift")
    unit = folder / "unit.toml"
    Device.simulated(5, 5).calibrate(out=unit, leak_hold_s=4.0)
    text, _ = load_device_text("gt-5x5")
    zero = Device.simulated(1, 1).params["sensor"]["zero_count"]
    changed = folder / "changed.toml"
    changed.write_text(text + f"\n[[pin_override]]\npin = [{SHIFTED[0]}, {SHIFTED[1]}]\n"
                              f"sensor_zero_count = {zero + COUNTS}\n")
    with ServerProcess("--device", str(unit), "--twin", str(changed)) as served:
        yield served


def test_a_drifted_zero_is_listed_explained_and_recalibrated_from_the_page(server, browser):  # noqa: F811
    page = open_page(browser, server.url)
    try:
        # A flat shape on the bottom stops: the shifted pin is driven into its stop reading
        # 2 mm, and the loop measures the shift there.
        api(page, "PUT", "/api/shape", {"heights_mm": [0.0] * 25})
        notice = page.locator("#drift-warning")
        notice.wait_for(state="visible", timeout=20_000)
        text = notice.inner_text()
        assert "1 PIN OFF ITS CALIBRATION" in text and "pin (3, 1): sensor zero" in text, text
        import re

        shown = re.search(r"sensor zero ([\d.]+) counts, calibrated ([\d.]+) ± 1 counts", text)
        assert shown and abs(float(shown[1]) - float(shown[2]) - COUNTS) < 0.3, text
        # The readout of the pin says it too.
        page.evaluate(f"window.digitalClay.selectPin({SHIFTED[0]}, {SHIFTED[1]})")
        page.wait_for_function("document.getElementById('readout').textContent.includes('off its calibration')",
                               timeout=5_000)
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "ui-model-drift.png"))
        page.locator("#drift-recalibrate").click()
        notice.wait_for(state="hidden", timeout=10_000)
        assert "Recalibrated from what was measured in use" in page.locator("#message").inner_text()
        frame = api(page, "GET", "/api/telemetry")
        assert frame["drifted_pins"] == []
        # The pin now reads its true height: on its stop, 0 mm like the others.
        heights = frame["heights_mm"]
        assert abs(heights[SHIFTED[0] + 5 * SHIFTED[1]]) <= 0.5, heights
        # A malformed request is refused, saying why.
        bad = page.request.fetch("/api/pins/recalibrate", method="POST", data=json.dumps({"pins": [{"x": 9, "y": 9}]}),
                                 headers={"content-type": "application/json"})
        assert bad.status == 404 and "outside the device" in bad.text()
        assert page.problems == []
    finally:
        page.close()
