"""``dclay teleop`` as a user starts it: the clay served, the MuJoCo remote its own process over
Zenoh. The HTTP API's teleoperation routes, a press reaching the avatar pin, the carriage, a
killed remote, and the page's remote panel pressed through the clay (chromium)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request

import pytest

from digital_clay.server.process import ServerProcess
from server_helpers import served_fixtures
from test_browser import ARTIFACTS, launched_page, require_ui

service, client = served_fixtures(5)

#: A remote name no other test uses, to find this module's remote process.
REMOTE = "remote-served-test"


def call(url: str, method: str, path: str, body=None) -> tuple[int, dict]:
    data = json.dumps(body).encode() if body is not None else None
    request = urllib.request.Request(url.rstrip("/") + path, data=data, method=method,
                                     headers={"content-type": "application/json"} if data else {})
    try:
        with urllib.request.urlopen(request, timeout=10) as reply:
            return reply.status, json.loads(reply.read() or b"null")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


def wait(predicate, seconds: float = 30.0, every: float = 0.1):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"not within {seconds} s")


def remote_pid() -> int:
    out = subprocess.run(["pgrep", "-f", f"teleop-remote .*--name {REMOTE}"], capture_output=True, text=True).stdout
    pids = [int(p) for p in out.split()]
    assert len(pids) == 1, out
    return pids[0]


@pytest.fixture(scope="module")
def teleop():
    """``dclay teleop soft-block`` on a free port, connected to its remote."""
    require_ui()
    server = ServerProcess(command=(sys.executable, "-m", "digital_clay.cli", "teleop", "soft-block",
                                    "--remote-name", REMOTE), timeout_s=120.0).start()
    try:
        wait(lambda: call(server.url, "GET", "/api/teleop")[1].get("connected"), 60.0)
        # The remote's surface shown on the clay and the refresh over: a press held from
        # before a column is sealed is trapped with it, and the clay cannot tell it from the
        # pin's rest until it moves (docs/haptics.md), so the tests press a displayed clay.
        wait(lambda: (tm := call(server.url, "GET", "/api/telemetry")[1])["refresh"]["state"] == "idle"
             and all(t is not None for t in tm["target_mm"]), 60.0)
        yield server
    finally:
        server.stop()


def test_a_server_that_does_not_teleoperate_says_so(client):
    r = client.get("/api/teleop")
    assert r.status_code == 200 and r.json()["active"] is False and "dclay teleop" in r.json()["message"]
    r = client.put("/api/teleop/carriage", json={"x_mm": 0, "y_mm": 0, "z_mm": 60})
    assert r.status_code == 404 and r.json()["error"] == "not_found" and "dclay teleop SCENE" in r.json()["message"]
    r = client.get("/api/teleop/geometry")
    assert r.status_code == 404


def test_the_teleoperating_server_shows_the_scene_and_its_geometry(teleop):
    status, state = call(teleop.url, "GET", "/api/teleop")
    assert status == 200 and state["active"] and state["connected"] and state["scene_name"] == "soft_block"
    assert state["carriage_range_mm"] == [[-100.0, 100.0], [-100.0, 100.0], [0.0, 250.0]]
    assert len(state["scene"]["heights_mm"]) == len(state["scene"]["forces_n"]) == 25
    assert 0.5 < state["real_time_factor"] < 1.5
    status, geoms = call(teleop.url, "GET", "/api/teleop/geometry")
    names = {g["name"] for g in geoms}
    assert status == 200 and {"floor", "object", "pin_2_2_geom"} <= names
    assert all(str(g["id"]) in state["scene"]["poses"] for g in geoms)
    # Once the remote's probe has swept every pin (10 s), every pin renders the soft block's
    # model (≈210 N/m) instead of the prior.
    wait(lambda: all(150.0 < k < 260.0 for k in call(teleop.url, "GET", "/api/teleop")[1]["rendered_n_per_m"]), 30.0)


def test_a_press_on_the_clay_drives_its_avatar_pin_into_the_block(teleop):
    before = call(teleop.url, "GET", "/api/teleop")[1]["scene"]
    status, _ = call(teleop.url, "POST", "/api/finger", {"x": 3, "y": 1, "force_n": 0.45, "ramp_s": 0.2})
    assert status == 200
    try:
        i = 1 * 5 + 3
        # (A resting pin being probed pushes 0.3 N too, before the avatar moves: the press is
        # the touch and the avatar pin going 1 mm into the block.)
        seen = []

        def pressed():
            scene = call(teleop.url, "GET", "/api/teleop")[1]["scene"]
            seen.append((scene["forces_n"][i], scene["heights_mm"][i]))
            return (scene["forces_n"][i] > 0.2 and [3, 1] in scene["touched"]
                    and scene["heights_mm"][i] < before["heights_mm"][i] - 1.0)

        try:
            wait(pressed)
        except AssertionError:
            raise AssertionError(f"avatar pin from {before['heights_mm'][i]:.2f} mm, "
                                 f"(force N, height mm) last seen {seen[-5:]}") from None
        events = call(teleop.url, "GET", "/api/teleop/events")[1]
        kinds = {e["event"] for e in events["clay"]} | {e["event"] for e in events["remote"]}
        assert {"touch_start", "remote_moved", "remote_pressing", "force_heard"} <= kinds
    finally:
        call(teleop.url, "DELETE", "/api/finger")


def test_the_carriage_moves_and_a_position_out_of_range_is_refused_with_the_range(teleop):
    status, body = call(teleop.url, "PUT", "/api/teleop/carriage", {"x_mm": 0, "y_mm": 0, "z_mm": 300})
    assert status == 400 and "carriage z = 300 mm is outside the scene's range [0, 250] mm" in body["message"]
    status, body = call(teleop.url, "PUT", "/api/teleop/carriage", {"x_mm": 0, "y_mm": "far", "z_mm": 60})
    assert status == 400 and body["error"] == "invalid"
    status, _ = call(teleop.url, "PUT", "/api/teleop/carriage", {"x_mm": 5, "y_mm": 0, "z_mm": 59})
    assert status == 200
    wait(lambda: call(teleop.url, "GET", "/api/teleop")[1]["scene"]["carriage_mm"][0] == pytest.approx(5.0))
    call(teleop.url, "PUT", "/api/teleop/carriage", {"x_mm": 0, "y_mm": 0, "z_mm": 59})


def test_the_page_presses_the_soft_block_through_the_clay_and_shows_the_dent_and_the_force(teleop):
    with launched_page(teleop.url) as page:
        page.locator("#teleop").wait_for(state="visible", timeout=15_000)
        page.wait_for_function("(() => { const t = window.digitalClay.teleop(); return t && t.state && "
                               "Object.keys(t.tipZ).length === 25; })()", timeout=20_000)
        # Select pin (2, 2) by clicking it, then press it with the finger panel's force.
        pos = page.evaluate("window.digitalClay.pinScreenPosition(12)")
        page.mouse.click(pos["x"], pos["y"])
        page.wait_for_function("window.digitalClay.selectedPin() === 12", timeout=5_000)
        page.click("#press-toggle")
        try:
            page.wait_for_function("(() => { const z = window.digitalClay.teleop().tipZ; "
                                   "return z['2,2'] < z['1,2'] - 1.0 && z['2,2'] < z['3,2'] - 1.0; })()", timeout=20_000)
            page.wait_for_function("/avatar pin \\(2, 2\\): 0\\.[1-9]/.test("
                                   "document.getElementById('tp-plot-status').textContent)", timeout=10_000)
            cell = page.locator("#tp-forces td[data-pin='2,2']")
            assert float(cell.inner_text()) > 0.1 and "pressed" in cell.get_attribute("class")
            assert page.locator("#tp-link").inner_text() == "LINKED"
            ARTIFACTS.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "ui-teleop-press.png"))
        finally:
            page.click("#press-toggle")
        assert page.problems == []


def test_a_killed_remote_holds_the_clay_rigid_and_says_the_link_is_lost_within_half_a_second(teleop):
    shape = call(teleop.url, "GET", "/api/state")[1]["shape_mm"]
    os.kill(remote_pid(), signal.SIGKILL)
    killed = time.monotonic()
    state = wait(lambda: (s := call(teleop.url, "GET", "/api/teleop")[1]) and not s["connected"] and s, 5.0, 0.02)
    assert time.monotonic() - killed < 0.5
    assert "stopped" in state["message"] or "nothing from the remote" in state["message"]
    wait(lambda: call(teleop.url, "GET", "/api/haptic")[1]["mode"] == "rigid", 2.0, 0.02)
    time.sleep(1.0)
    assert call(teleop.url, "GET", "/api/state")[1]["shape_mm"] == shape  # the surface holds its shape
    # The server keeps serving.
    assert call(teleop.url, "GET", "/api/telemetry")[0] == 200


def test_teleop_remote_refuses_a_bad_scene_with_the_reason(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><geom type='box' size='1 1 1' colour='red'/></worldbody></mujoco>")
    for scene, reason in ((str(bad), "MuJoCo could not load it"), ("jelly", "neither a shipped scene")):
        done = subprocess.run([sys.executable, "-m", "digital_clay.cli", "teleop-remote", scene], capture_output=True,
                              text=True, timeout=60)
        assert done.returncode == 2 and reason in done.stderr, done.stderr
