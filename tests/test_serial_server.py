"""The server over a device on a serial link: `dclay serve --device serial:PATH` on the port of
`dclay emulate --pty`. Telemetry and the state carry the link's health; the API works on it as on
the twin, and what needs the simulation says so; a host that stalls trips the device's watchdog,
which POST /api/device/clear-fault clears; a lost link stops the loop and the API says why."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from digital_clay.server import DeviceService, create_app
from digital_clay.server.protocol import decode_server_message
from server_helpers import emulated_server


@pytest.fixture(scope="module")
def served():
    with emulated_server() as served:
        yield served


def test_state_and_telemetry_carry_the_link_health(served):
    status, state = served.request("GET", "/api/state")
    assert status == 200, state
    assert state["device"]["simulated"] is False and state["device"]["port"] == served.path
    link = state["link"]
    assert link["status"]["armed"] and not link["status"]["fault_latched"], link
    # The watchdog tripped while the port was opened and the loop did not feed it yet: the start
    # resumed from it, and the trip stays in the log.
    assert all(f["fault"].startswith("watchdog") for f in link["faults"]), link["faults"]
    first = served.telemetry()["link"]
    time.sleep(0.5)
    frame = served.telemetry()
    link = frame["link"]
    assert link["receiving"] and link["frames"] - first["frames"] > 300, (first, link)  # the device's 1 kHz
    # None lost while the loop serves it (the session's check, in virtual time, leaves the port
    # unread between its calls, and frames the port's buffer dropped then are counted).
    assert link["frames_lost"] == first["frames_lost"] and link["crc_errors"] == 0 and link["malformed"] == 0
    assert 0 < link["latency_ms"] < 5 and link["latency_ms"] <= link["latency_max_ms"]
    assert link["timeouts"] == 0 and link["reconnects"] == 0
    assert link["faults_total"] == len(link["faults"])
    assert frame["true_force_n"] is None and frame["pin"]["true_force_n"] is None  # no truth on hardware
    assert frame["loop"]["running"] and frame["loop"]["rate_hz"] > 900


def test_the_websocket_says_which_port_and_streams_the_link(served):
    from websockets.sync.client import connect

    with connect(served.url.replace("http", "ws", 1) + "api/ws") as ws:
        hello = json.loads(ws.recv(timeout=10))
        assert hello["device"]["port"] == served.path and hello["device"]["simulated"] is False
        frames = []
        while len(frames) < 3:
            frame = decode_server_message(ws.recv(timeout=10))
            if frame["type"] == "telemetry":
                frames.append(frame)
        assert all(f["link"]["status"]["armed"] for f in frames)
        assert frames[-1]["link"]["frames"] > frames[0]["link"]["frames"]
        ws.send(json.dumps({"type": "press", "x": 2, "y": 2, "depth_mm": 2.0, "id": 7}))
        while (answer := decode_server_message(ws.recv(timeout=10)))["type"] == "telemetry":
            pass
        assert answer["type"] == "error" and answer["id"] == 7 and answer["error"] == "unavailable"
        assert "simulated" in answer["message"] and "hardware" in answer["message"]


def _clear_spurious_trip(served) -> None:
    """On a loaded 2-core machine the host loop (not a real-time thread) can stall longer than
    the device's 20 ms watchdog, which then latches — as it should. A test that is not about
    that clears such a latch first, and says so."""
    if served.telemetry()["link"]["status"]["fault_latched"]:
        print("a watchdog trip from the machine's load was cleared before the test")
        served.request("POST", "/api/device/clear-fault")


def test_a_shape_is_displayed_on_the_device(served):
    _clear_spurious_trip(served)
    status, answer = served.request("POST", "/api/shape/primitive", {"name": "sphere_cap"})
    assert status == 200, answer
    target = np.array(answer["result"]["target_mm"])

    def shown(f):
        if f["link"]["status"]["fault_latched"]:  # a trip under load mid-refresh: clear, show again
            _clear_spurious_trip(served)
            served.request("POST", "/api/shape/primitive", {"name": "sphere_cap"})
            return False
        return not f["busy"] and np.max(np.abs(np.array(f["heights_mm"]) - target)) < 0.75

    frame = served.wait_for(shown, seconds=30)
    assert np.max(np.abs(np.array(frame["heights_mm"]) - target)) < 0.75, frame["heights_mm"]
    assert frame["link"]["status"]["armed"] and not frame["link"]["status"]["fault_latched"]


def test_every_endpoint_answers_on_a_serial_device_and_the_finger_is_refused_clearly(served):
    ok = [
        ("PUT", "/api/haptic", {"mode": "admittance"}),
        ("PUT", "/api/material", {"material": "clay"}),
        ("PUT", "/api/haptic", {"mode": "rigid"}),
        ("PUT", "/api/supply", {"psi": 18}),
        ("GET", "/api/supply", None),
        ("DELETE", "/api/supply", None),
        ("PUT", "/api/shape/pin", {"x": 0, "y": 0, "height_mm": 12.0}),
        ("POST", "/api/recording/start", None),
        ("GET", "/api/haptic", None),
        ("POST", "/api/recording/stop", None),
        ("GET", "/api/recording/replay", None),
        ("PUT", "/api/mode", {"mode": "off"}),
        ("PUT", "/api/mode", {"mode": "display"}),
        ("DELETE", "/api/finger", None),
    ]
    for method, path, body in ok:
        status, answer = served.request(method, path, body)
        assert status == 200, (method, path, answer)
    status, answer = served.request("GET", "/api/shape.stl?source=measured")
    assert status == 200
    status, answer = served.request("POST", "/api/finger", {"x": 2, "y": 2, "depth_mm": 2.0})
    assert status == 409 and answer["error"] == "unavailable" and "none on hardware" in answer["message"]


def test_a_stalled_host_trips_the_watchdog_and_clear_fault_clears_it(served):
    status, answer = served.request("POST", "/api/device/clear-fault")
    assert status == 200 and answer["result"]["fault_latched"] is False, answer
    trips = sum(f["fault"].startswith("watchdog") for f in served.telemetry()["link"]["faults"])
    served.stall_host(0.2)  # the loop feeds the device nothing for 0.2 s: ten times its watchdog
    frame = served.wait_for(lambda f: f["link"]["status"]["fault_latched"], seconds=5)
    link = frame["link"]
    assert link["status"]["fault_latched"] and link["status"]["watchdog"] and not link["status"]["estop"], link
    assert sum(f["fault"].startswith("watchdog") for f in link["faults"]) >= trips + 1
    # Latched, it stays in its safe state: the server does not clear it by itself.
    time.sleep(0.3)
    assert served.telemetry()["link"]["status"]["fault_latched"]

    status, answer = served.request("POST", "/api/device/clear-fault")
    assert status == 200, answer
    result = answer["result"]
    assert result["was_latched"] is True and result["fault_latched"] is False, result
    assert result["status"]["armed"] and not result["status"]["watchdog"]
    frame = served.telemetry()
    assert not frame["link"]["status"]["fault_latched"] and frame["link"]["status"]["armed"]
    # And the device obeys again.
    status, answer = served.request("PUT", "/api/shape", {"heights_mm": [20.0] * 25})
    assert status == 200, answer

    def shown(f):
        if f["link"]["status"]["fault_latched"]:  # another trip under load: clear, show again
            _clear_spurious_trip(served)
            served.request("PUT", "/api/shape", {"heights_mm": [20.0] * 25})
            return False
        return not f["busy"] and np.max(np.abs(np.array(f["heights_mm"]) - 20.0)) < 0.75

    frame = served.wait_for(shown, seconds=30)
    assert np.max(np.abs(np.array(frame["heights_mm"]) - 20.0)) < 0.75, frame["heights_mm"]


def test_a_lost_link_stops_the_loop_and_the_api_says_why():
    with emulated_server() as served:
        assert served.telemetry()["link"]["receiving"]
        code, err = served.stop_emulator()
        assert code == 0, err
        frame = served.wait_for(lambda f: not f["link"]["receiving"], seconds=5)
        assert not frame["link"]["receiving"]
        frame = served.wait_for(lambda f: not f["loop"]["running"], seconds=15)  # after the reconnect time
        assert not frame["loop"]["running"]
        for method, path, body in (("PUT", "/api/shape", {"heights_mm": [10.0] * 25}),
                                   ("POST", "/api/shape/primitive", {"name": "saddle"}),
                                   ("PUT", "/api/haptic", {"mode": "admittance"}),
                                   ("POST", "/api/recording/start", None),
                                   ("POST", "/api/device/clear-fault", None)):
            status, answer = served.request(method, path, body)
            assert status == 409 and answer["error"] == "unavailable", (path, status, answer)
            assert "loop has stopped" in answer["message"] and served.path in answer["message"], answer
        status, answer = served.request("POST", "/api/stop")  # STOP ALL still answers: the device is safe
        assert status == 200 and answer["result"]["mode"] == "off"
        assert served.request("GET", "/api/state")[0] == 200
        assert served.server.stop() == 0
        assert "Traceback" not in served.server.output, served.server.output


def test_the_twin_has_no_link_and_clearing_a_fault_there_is_a_clear_409():
    service = DeviceService.open("sim", seed=1)
    service.start()
    try:
        with TestClient(create_app(service)) as client:
            r = client.post("/api/device/clear-fault")
            assert r.status_code == 409 and r.json()["error"] == "unavailable"
            assert "simulated" in r.json()["message"] and "serial" in r.json()["message"]
            assert client.get("/api/telemetry").json()["link"] is None
            state = client.get("/api/state").json()
            assert state["link"] is None and state["device"]["port"] is None
            assert "/api/device/clear-fault" in client.get("/api/openapi.json").json()["paths"]
    finally:
        service.stop()
