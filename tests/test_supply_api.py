"""The supply line's pressure control over the network: setpoints in psi with a controller,
release, telemetry of the setpoint and of a lost pump, and every bad-input rule."""

from __future__ import annotations

import json
import math
import time

import pytest
from fastapi.testclient import TestClient

from digital_clay.server import DeviceService, create_app
from digital_clay.units import PSI
from server_helpers import receive_until, served_fixtures, wait_for


service, client = served_fixtures(5)




def put_supply(client, body):
    return client.put("/api/supply", content=body if isinstance(body, str) else json.dumps(body),
                      headers={"content-type": "application/json"})


def test_hello_and_state_list_the_controllers_and_the_psi_range(client, service):
    params = service.device.params
    low = params["supply_line"]["holding_pressure_pa"] / PSI
    high = params["supply"]["supply_pressure_pa"] / PSI
    with client.websocket_connect("/api/ws") as ws:
        hello = ws.receive_json()
    supply = hello["supply"]
    assert [c["name"] for c in supply["controllers"]] == ["default", "thesis"]
    assert all(c["description"] for c in supply["controllers"])
    # The range as written is inside the device's (rounded inwards), both ends taken.
    assert supply["min_psi"] == pytest.approx(12.0) and low <= supply["min_psi"] < low + 0.01
    assert supply["max_psi"] == pytest.approx(25.0) and high - 0.01 < supply["max_psi"] <= high
    state = client.get("/api/state").json()["supply"]
    assert state["min_psi"] == supply["min_psi"] and state["max_psi"] == supply["max_psi"]
    assert "/api/supply" in client.get("/api/openapi.json").json()["paths"]


def test_a_setpoint_is_reached_and_reported_then_released(client):
    r = put_supply(client, {"psi": 18, "controller": "default"})
    assert r.status_code == 200, r.text
    assert r.json()["result"] == {"target_psi": 18.0, "controller": "default"}
    frame = wait_for(lambda f: f["supply_target_psi"] == 18.0 and abs(f["supply_psi"] - 18.0) < 0.5, client)
    assert frame["supply_target_psi"] == pytest.approx(18.0)
    assert frame["supply_controller"] == "default" and frame["supply_lost"] is False
    assert abs(frame["supply_psi"] - 18.0) < 0.5, frame["supply_psi"]
    state = client.get("/api/supply").json()
    assert state["target_psi"] == pytest.approx(18.0) and state["controller"] == "default"
    assert abs(state["pressure_psi"] - 18.0) < 1.0 and state["lost"] is False

    r = client.delete("/api/supply")
    assert r.status_code == 200 and r.json()["result"] == {"target_psi": None, "controller": None}
    frame = wait_for(lambda f: f["supply_target_psi"] is None and f["supply_psi"] > 23.0, client)
    assert frame["supply_target_psi"] is None and frame["supply_controller"] is None
    assert frame["supply_psi"] > 23.0  # back on the regulator (25 psi)


def test_the_thesis_controller_can_be_chosen(client):
    r = put_supply(client, {"psi": 15.0, "controller": "thesis"})
    assert r.status_code == 200, r.text
    frame = wait_for(lambda f: f["supply_controller"] == "thesis" and abs(f["supply_psi"] - 15.0) < 1.0, client)
    assert frame["supply_controller"] == "thesis" and frame["supply_target_psi"] == pytest.approx(15.0)
    assert abs(frame["supply_psi"] - 15.0) < 1.0, frame["supply_psi"]
    client.delete("/api/supply")


RANGE = "[12.00, 25.00] psi"


@pytest.mark.parametrize("body, needles", [
    ('{"psi": NaN}', [RANGE]),
    ('{"psi": Infinity}', [RANGE]),
    ({"psi": 30.0}, [RANGE]),
    ({"psi": 25.01}, [RANGE]),
    ({"psi": 11.99}, [RANGE]),
    ({"psi": -5}, [RANGE]),
    ({"psi": "18"}, ["psi", RANGE]),
    ({"psi": True}, ["psi", RANGE]),
    ({"psi": None}, ["psi", RANGE]),
    ({"controller": "default"}, ["either psi", "neither", RANGE]),
    ({"psi": 18, "times_s": [0, 1], "profile_psi": [15, 18]}, ["either psi", "both"]),
    ({"times_s": [0, 1], "profile_psi": [15]}, ["as many times_s as profile_psi", "2 and 1"]),
    ({"times_s": [0, 1], "profile_psi": [15, 30]}, ["profile_psi[1] = 30", RANGE]),
    ({"times_s": [1, 0.5], "profile_psi": [15, 16]}, ["times_s[1] = 0.5", "non-decreasing"]),
    ({"times_s": [-1], "profile_psi": [15]}, ["times_s[0] = -1", "from 0"]),
    ('{"times_s": [0, NaN], "profile_psi": [15, 16]}', ["times_s[1] = nan"]),
    ({"times_s": ["0"], "profile_psi": [15]}, ["times_s", RANGE]),
    ({"psi": 18, "controller": "pid"}, ["'pid'", "default, thesis"]),
    ({"psi": 18, "controller": 3}, ["controller", '"default" (if omitted) or "thesis"']),
    ({"psi": 18, "pa": 124000}, ["pa", RANGE]),
    ("[18]", ["psi", RANGE]),
    ("psi=18", ["JSON", RANGE]),
    ("", ["psi", RANGE]),
])
def test_bad_setpoints_are_refused_with_what_is_allowed_and_the_setpoint_stays(client, body, needles):
    assert put_supply(client, {"psi": 20.0, "controller": "thesis"}).status_code == 200
    wait_for(lambda f: f["supply_target_psi"] == 20.0, client)
    r = put_supply(client, body)
    assert r.status_code == 400, r.text
    message = r.json()["message"]
    for needle in needles:
        assert needle in message, message
    time.sleep(0.05)
    frame = client.get("/api/telemetry").json()
    assert frame["supply_target_psi"] == pytest.approx(20.0) and frame["supply_controller"] == "thesis"


def test_both_ends_of_the_range_are_taken(client):
    for psi in (12.0, 25.0):
        r = put_supply(client, {"psi": psi})
        assert r.status_code == 200, r.text
        assert r.json()["result"]["controller"] == "default"
        assert wait_for(lambda f: f["supply_target_psi"] == psi, client)["supply_target_psi"] == pytest.approx(psi)
    client.delete("/api/supply")


def test_the_mode_off_releases_the_line_and_refuses_setpoints(client):
    assert put_supply(client, {"psi": 16.0}).status_code == 200
    wait_for(lambda f: f["supply_target_psi"] == 16.0, client)
    assert client.post("/api/stop").status_code == 200
    frame = wait_for(lambda f: f["supply_target_psi"] is None, client)
    assert frame["supply_target_psi"] is None and frame["supply_controller"] is None
    r = put_supply(client, {"psi": 16.0})
    assert r.status_code == 409 and "display" in r.json()["message"], r.text
    assert client.put("/api/mode", json={"mode": "display"}).status_code == 200
    assert put_supply(client, {"psi": 16.0}).status_code == 200
    assert wait_for(lambda f: f["supply_target_psi"] == 16.0, client)["supply_controller"] == "default"
    client.delete("/api/supply")


def test_the_websocket_sets_and_releases_the_setpoint(client):
    with client.websocket_connect("/api/ws") as ws:
        receive_until(ws, "hello")
        ws.send_json({"type": "supply", "psi": 17.5, "controller": "thesis", "id": 7})
        ack = receive_until(ws, "ack")
        assert ack["id"] == 7 and ack["result"] == {"target_psi": 17.5, "controller": "thesis"}
        for _ in range(200):
            frame = receive_until(ws, "telemetry")
            if frame["supply_target_psi"] == 17.5:
                break
        assert frame["supply_target_psi"] == 17.5 and frame["supply_controller"] == "thesis"
        ws.send_json({"type": "supply", "psi": 40, "id": 8})
        error = receive_until(ws, "error")
        assert error["id"] == 8 and error["error"] == "invalid" and RANGE in error["message"], error
        ws.send_json({"type": "supply", "psi": "high", "id": 9})
        error = receive_until(ws, "error")
        assert error["id"] == 9 and RANGE in error["message"] and "psi" in error["message"], error
        ws.send_json({"type": "supply", "psi": 18, "controller": "fuzzy", "id": 10})
        error = receive_until(ws, "error")
        assert error["id"] == 10 and "default, thesis" in error["message"], error
        assert receive_until(ws, "telemetry")["supply_target_psi"] == 17.5  # the setpoint stays
        ws.send_json({"type": "supply_release", "id": 11})
        assert receive_until(ws, "ack")["id"] == 11
        for _ in range(200):
            frame = receive_until(ws, "telemetry")
            if frame["supply_target_psi"] is None:
                break
        assert frame["supply_target_psi"] is None and frame["supply_controller"] is None


def test_telemetry_reports_a_lost_pump():
    svc = DeviceService.open("sim", seed=6)
    frame = svc.telemetry()
    assert frame.supply_lost is False and frame.supply_target_psi is None
    svc.device.set_pump_lost(True)  # only between runs
    svc.start()
    try:
        with TestClient(create_app(svc)) as c:
            frame = wait_for(lambda f: f["supply_lost"], c)
            assert frame["supply_lost"] is True and frame["supply_psi"] < 12.0
            assert c.get("/api/supply").json()["lost"] is True
            assert not math.isnan(frame["supply_psi"])
    finally:
        svc.stop()


def test_a_profile_is_followed_point_by_point_over_http(client):
    # 14 → 20 psi over 1 s, then held: the telemetry's setpoint walks along the ramp.
    r = put_supply(client, {"times_s": [0.0, 1.0], "profile_psi": [14.0, 20.0]})
    assert r.status_code == 200, r.text
    assert r.json()["result"] == {"points": 2, "duration_s": 1.0, "first_psi": 14.0, "last_psi": 20.0,
                                  "controller": "default"}
    mid = wait_for(lambda f: f["supply_target_psi"] is not None and 15.0 < f["supply_target_psi"] < 19.0, client)
    assert 15.0 < mid["supply_target_psi"] < 19.0
    end = wait_for(lambda f: f["supply_target_psi"] == 20.0 and abs(f["supply_psi"] - 20.0) < 0.5, client)
    assert abs(end["supply_psi"] - 20.0) < 0.5, end
    client.delete("/api/supply")
