"""The page's plots when its server is restarted: the new server's session starts its device time
at 0, and the plots start their time axis afresh instead of keeping the old session's. Its own
servers, so that stopping one spares the other tests'."""

from __future__ import annotations

from test_browser import ARTIFACTS, page_on_a_restartable_server, reconnect_now

#: Device time the first session runs before it is stopped, s (more than the new one will have).
FIRST_SESSION_S = 14.0


def test_the_plots_restart_their_time_axis_on_a_new_server_session():
    with page_on_a_restartable_server() as (page, server, restart):
        page.wait_for_function(f"window.digitalClay.latest().time_s > {FIRST_SESSION_S}", timeout=60_000)
        old = page.evaluate("window.digitalClay.plotTime()")
        assert old["last"] > FIRST_SESSION_S, old

        assert server.stop() == 0
        page.locator("#overlay").wait_for(state="visible", timeout=15_000)
        restart()
        reconnect_now(page)
        # The new session's first frames on the page (the old session's last one may still be
        # the frame drawn when the link comes back).
        page.wait_for_function(f"window.digitalClay.latest().time_s < {old['last']}", timeout=20_000)
        seq = page.evaluate("window.digitalClay.latest().seq")
        page.wait_for_function(f"window.digitalClay.latest().seq > {seq} + 20", timeout=20_000)
        now = page.evaluate("window.digitalClay.latest().time_s")
        assert now < FIRST_SESSION_S - 2, now  # a new session: its device time started again
        plotted = page.evaluate("window.digitalClay.plotTime()")
        # Only the new session's frames are on the plots, and the axis spans them.
        assert 0 <= plotted["first"] <= plotted["last"] <= now + 0.5, plotted
        assert plotted["axis_max"] <= now + 1.0 and plotted["axis_min"] >= plotted["first"] - 1.0, plotted
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "ui-plots-after-restart.png"))
