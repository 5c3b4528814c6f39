"""The browser UI when its server goes away: a clear disconnected state (overlay, controls
off, the link marked), reconnection with growing waits, and everything live again when a server
is back on the same address. Its own server, so that stopping it spares the other tests'."""

from __future__ import annotations

from test_browser import ARTIFACTS, page_on_a_restartable_server, reconnect_now


def test_a_stopped_server_shows_a_disconnected_state_and_the_page_reconnects():
    with page_on_a_restartable_server() as (page, server, restart):
        overlay = page.locator("#overlay")
        assert not overlay.is_visible() and page.locator("#stop-all").is_enabled()

        assert server.stop() == 0
        overlay.wait_for(state="visible", timeout=15_000)
        assert "Disconnected" in overlay.inner_text() and "Reconnecting in" in overlay.inner_text()
        assert page.locator("#link").inner_text().startswith("disconnected")
        for control in ("#stop-all", "#mode", "#show-primitive", "#record-start", "#image-file", "#pin-height",
                        "#supply-psi", "#supply-controller", "#supply-apply", "#supply-release"):
            assert page.locator(control).is_disabled(), control
        assert page.locator("body").get_attribute("class") == "offline"  # the view and the numbers dimmed
        # Back-off: each failed attempt waits twice as long as the last.
        page.wait_for_function("Number(document.getElementById('overlay').dataset.attempt) >= 3", timeout=30_000)
        assert int(overlay.get_attribute("data-retry-ms")) >= 4000
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "ui-disconnected.png"))

        restart()
        reconnect_now(page)
        overlay.wait_for(state="hidden", timeout=5_000)
        assert page.locator("#stop-all").is_enabled() and page.locator("#record-start").is_enabled()
        seq = page.evaluate("window.digitalClay.latest().seq")
        page.wait_for_function(f"window.digitalClay.latest().seq > {seq}", timeout=10_000)  # frames flow again
        problems = [p for p in page.problems if "ERR_CONNECTION_REFUSED" not in p and "WebSocket" not in p]
        assert problems == []
