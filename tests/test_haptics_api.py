"""The haptic level over the network: the modes and materials listed with their parameters,
choosing them (every bad-input rule, the mode in force kept on a refusal), the material of a
region, the force-controlled finger press and its release, and a dent moulded by hand in the
shaping mode read back from the state and the measured STL."""

from __future__ import annotations

import io
import json
import math
import time

import numpy as np
import pytest
import trimesh

from digital_clay import haptics
from digital_clay.server.protocol import MAX_PRESS_FORCE_N
from digital_clay.server.service import LIFT_S
from server_helpers import receive_until, served_fixtures, wait_for

PINS = 25
CENTRE = 12  # pin (2, 2)


service, client = served_fixtures(11)


def put(client, path, body):
    return client.put(path, content=body if isinstance(body, str) else json.dumps(body),
                      headers={"content-type": "application/json"})


def show_plane(client, height_mm=20.0):
    """Display a plane and wait until it is shown and calm: no refresh, no hot area (a touch
    that ends is followed by a refresh of the pins it could not drive, which a new press would
    meet) for half a second."""
    assert client.put("/api/mode", json={"mode": "display"}).status_code == 200
    assert client.put("/api/shape", json={"heights_mm": [height_mm] * PINS}).status_code == 200
    calm_since = [None]

    def calm(f):
        quiet = (not f["busy"] and not any(f["hot_area"])
                 and np.max(np.abs(np.array(f["heights_mm"]) - height_mm)) < 0.75)
        calm_since[0] = (calm_since[0] or time.monotonic()) if quiet else None
        return quiet and time.monotonic() - calm_since[0] >= 0.5

    assert calm(wait_for(calm, client, 20.0)), "the plane is not shown and calm"


def catalog_as_served(table, stroke_m=None):
    return {name: [{**q, "max": min(q["max"], stroke_m) if stroke_m and q["unit"] == "m" else q["max"]}
                   for q in entry["params"]] for name, entry in table.items()}


def test_hello_state_and_get_haptic_list_the_modes_and_materials_with_their_parameters(client, service):
    stroke = service.device.params["pin"]["stroke_m"]
    with client.websocket_connect("/api/ws") as ws:
        hello = receive_until(ws, "hello")
    state = client.get("/api/state").json()
    info = client.get("/api/haptic").json()
    modes = catalog_as_served(haptics.MODES, stroke)
    materials = catalog_as_served(haptics.MATERIALS)
    for listing in (hello, state, info):
        key = "modes" if listing is info else "haptic_modes"
        assert {m["name"]: m["params"] for m in listing[key]} == modes
        assert {m["name"]: m["params"] for m in listing["materials"]} == materials
        assert all(m["description"] for m in listing[key] + listing["materials"])
    # The surface's own modes stay as they were.
    assert [m["name"] for m in hello["modes"]] == ["display", "off"] == [m["name"] for m in state["modes"]]
    assert list(modes) == ["rigid", "admittance", "impedance", "shaping"]
    assert list(materials) == ["elastic", "viscous", "plastic", "clay", "creep", "buckling"]
    # Each parameter says its unit, default, range and what it does; a height ends at the stroke.
    rest = next(q for q in modes["shaping"] if q["name"] == "rest")
    assert rest["unit"] == "m" and rest["max"] == pytest.approx(stroke) and rest["doc"]
    assert {q["unit"] for q in modes["admittance"]} >= {"kg", "flag"}
    assert hello["limits"]["max_press_force_n"] == MAX_PRESS_FORCE_N
    # Each mode says the largest push it resists on this device.
    for listing in (hello, state, info):
        key = "modes" if listing is info else "haptic_modes"
        resists = {m["name"]: m for m in listing[key]}
        assert 0.5 < resists["rigid"]["max_force_n"] < 1.5 and "Holds the shape up to" in resists["rigid"]["resists"]
        assert 0.5 < resists["admittance"]["max_force_n"] < 1.5 and "psi" in resists["admittance"]["resists"]
        assert all(m["resists"] for m in listing[key]) and all(m["resists"] is None for m in listing["materials"])
    paths = client.get("/api/openapi.json").json()["paths"]
    assert "put" in paths["/api/haptic"] and "get" in paths["/api/haptic"] and "put" in paths["/api/material"]


def test_a_haptic_mode_is_set_with_its_parameters_and_reported(client):
    r = put(client, "/api/haptic", {"mode": "shaping", "params": {"hold_s": 0.8, "stiffness": 40}})
    assert r.status_code == 200, r.text
    result = r.json()["result"]
    assert result["mode"] == "shaping"
    assert result["params"]["hold_s"] == 0.8 and result["params"]["stiffness"] == 40.0
    defaults = {q["name"]: q["default"] for q in haptics.MODES["shaping"]["params"]}
    assert result["params"]["push_speed"] == defaults["push_speed"]  # the rest at their defaults
    frame = client.get("/api/telemetry").json()
    assert frame["haptic"]["mode"] == "shaping" and frame["haptic"]["params"] == result["params"]
    assert client.get("/api/state").json()["haptic"]["params"] == result["params"]
    # Flags as booleans.
    r = put(client, "/api/haptic", {"mode": "admittance", "params": {"passivity": True, "mass": 0.03}})
    assert r.status_code == 200, r.text
    assert r.json()["result"]["params"]["passivity"] is True
    assert client.get("/api/haptic").json()["params"]["passivity"] is True
    assert put(client, "/api/haptic", {"mode": "rigid"}).json()["result"] == {"mode": "rigid", "params": {}}


@pytest.mark.parametrize("body, needles", [
    ({"mode": "warp"}, ["'warp'", "rigid, admittance, impedance, shaping"]),
    ('{"mode": "shaping", "params": {"hold_s": NaN}}', ["hold_s", "finite", "[0.1, 10", "] s"]),
    ('{"mode": "shaping", "params": {"hold_s": Infinity}}', ["hold_s", "finite", "] s"]),
    ({"mode": "shaping", "params": {"hold_s": 100}}, ["hold_s = 100", "[0.1, 10", "] s"]),
    ({"mode": "shaping", "params": {"still_speed": -1}}, ["still_speed", "m/s"]),
    ({"mode": "shaping", "params": {"rest": 0.06}}, ["rest", "0.048", "] m"]),
    ({"mode": "impedance", "params": {"stiffness": 1e6}}, ["stiffness", "3000", "N/m"]),
    ({"mode": "shaping", "params": {"speed": 0.01}}, ["unexpected", "speed", "hold_s"]),
    ({"mode": "shaping", "params": {"hold_s": "1"}}, ["hold_s", "valid number", "GET /api/haptic"]),
    ({"mode": "admittance", "params": {"passivity": 0.5}}, ["passivity", "flag"]),
    ({"mode": "admittance", "params": {"mass": True}}, ["mass", "number", "kg"]),
    ({"params": {}}, ["mode", "Field required", "rigid, admittance"]),
    ({"mode": "rigid", "colour": "red"}, ["colour"]),
    ("mode=shaping", ["JSON", "GET /api/haptic"]),
])
def test_bad_haptic_modes_are_refused_with_what_is_allowed_and_the_mode_stays(client, body, needles):
    assert put(client, "/api/haptic", {"mode": "shaping", "params": {"hold_s": 1.5}}).status_code == 200
    before = client.get("/api/telemetry").json()["haptic"]
    r = put(client, "/api/haptic", body)
    assert r.status_code == 400, r.text
    message = r.json()["message"]
    for needle in needles:
        assert needle in message, message
    after = client.get("/api/telemetry").json()["haptic"]
    assert after["mode"] == "shaping" and after["params"] == before["params"]
    assert after["params"]["hold_s"] == 1.5


def test_materials_are_given_to_the_surface_or_a_region(client, service):
    r = put(client, "/api/material", {"material": "viscous", "params": {"damping": 8}})
    assert r.status_code == 200, r.text
    assert r.json()["result"]["region"] == {"x": 0, "y": 0, "width": 5, "height": 5}
    regions = client.get("/api/haptic").json()["regions"]
    assert len(regions) == 1 and regions[0]["material"] == "viscous" and regions[0]["params"]["damping"] == 8.0
    r = put(client, "/api/material", {"material": "clay", "region": {"x": 1, "y": 2, "width": 3, "height": 2}})
    assert r.status_code == 200, r.text
    frame = client.get("/api/telemetry?x=2&y=3").json()
    assert frame["pin"]["material"] == "clay" and frame["material"] == "clay"
    assert client.get("/api/telemetry?x=0&y=0").json()["pin"]["material"] == "viscous"
    assert [g["material"] for g in frame["haptic"]["regions"]] == ["viscous", "clay"]
    defaults = {q["name"]: q["default"] for q in haptics.MATERIALS["clay"]["params"]}
    assert frame["haptic"]["regions"][1]["params"] == defaults
    # A region given over every pin of an earlier one leaves only those still felt.
    assert put(client, "/api/material", {"material": "plastic", "region": {"x": 0, "y": 2, "width": 5,
                                                                             "height": 2}}).status_code == 200
    assert [g["material"] for g in client.get("/api/haptic").json()["regions"]] == ["viscous", "plastic"]
    assert put(client, "/api/material", {"material": "elastic"}).status_code == 200
    assert [g["material"] for g in client.get("/api/state").json()["haptic"]["regions"]] == ["elastic"]


@pytest.mark.parametrize("body, needles", [
    ({"material": "jelly"}, ["'jelly'", "elastic, viscous, plastic, clay, creep, buckling"]),
    ('{"material": "clay", "params": {"yield_force": NaN}}', ["yield_force", "finite", "] N"]),
    ({"material": "clay", "params": {"stiffness": -1}}, ["stiffness", "0.001", "N/m"]),
    ({"material": "buckling", "params": {"collapse": 1}}, ["collapse", "] m"]),
    ({"material": "clay", "params": {"hardness": 1}}, ["unexpected", "hardness"]),
    ({"material": "clay", "region": {"x": 4, "y": 0, "width": 2, "height": 1}}, ["region", "x + width <= 5"]),
    ({"material": "clay", "region": {"x": 0, "y": 0, "width": 0, "height": 1}}, ["region", "at least 1"]),
    ({"material": "clay", "region": {"x": -1, "y": 0, "width": 1, "height": 1}}, ["region", "0 <= x"]),
    ({"material": "clay", "region": {"x": 0, "y": 0}}, ["width", "Field required", '"region"']),
    ({"material": "clay", "params": {"stiffness": "soft"}}, ["stiffness", "valid number"]),
])
def test_bad_materials_are_refused_and_nothing_changes(client, body, needles):
    assert put(client, "/api/material", {"material": "creep"}).status_code == 200
    before = client.get("/api/haptic").json()["regions"]
    r = put(client, "/api/material", body)
    assert r.status_code == 400, r.text
    message = r.json()["message"]
    for needle in needles:
        assert needle in message, message
    assert client.get("/api/haptic").json()["regions"] == before
    assert client.get("/api/telemetry").json()["material"] == "creep"


def test_the_websocket_sets_the_haptic_mode_and_material(client):
    with client.websocket_connect("/api/ws") as ws:
        receive_until(ws, "hello")
        ws.send_json({"type": "haptic", "mode": "impedance", "params": {"stiffness": 120.0}, "id": 1})
        ack = receive_until(ws, "ack")
        assert ack["id"] == 1 and ack["result"]["mode"] == "impedance" and ack["result"]["params"]["stiffness"] == 120
        for _ in range(100):
            frame = receive_until(ws, "telemetry")
            if frame["haptic"]["mode"] == "impedance":
                break
        assert frame["haptic"]["params"]["stiffness"] == 120.0
        ws.send_json({"type": "haptic", "mode": "impedance", "params": {"stiffness": 0}, "id": 2})
        error = receive_until(ws, "error")
        assert error["id"] == 2 and error["error"] == "invalid" and "stiffness" in error["message"], error
        ws.send_json({"type": "haptic", "mode": "levitate", "id": 3})
        error = receive_until(ws, "error")
        assert error["id"] == 3 and "rigid, admittance, impedance, shaping" in error["message"], error
        ws.send_json({"type": "haptic", "mode": "shaping", "params": {"hold_s": "long"}, "id": 4})
        error = receive_until(ws, "error")
        assert error["id"] == 4 and "hold_s" in error["message"] and "GET /api/haptic" in error["message"], error
        assert receive_until(ws, "telemetry")["haptic"]["params"]["stiffness"] == 120.0  # the mode stays
        ws.send_json({"type": "material", "material": "plastic", "params": {"yield_force": 0.5},
                      "region": {"x": 0, "y": 0, "width": 1, "height": 1}, "id": 5})
        ack = receive_until(ws, "ack")
        assert ack["id"] == 5 and ack["result"]["params"]["yield_force"] == 0.5
        ws.send_json({"type": "material", "material": "plastic", "params": {"yield_force": 99}, "id": 6})
        error = receive_until(ws, "error")
        assert error["id"] == 6 and "yield_force" in error["message"] and "] N" in error["message"], error
        ws.send_json({"type": "press", "x": 1, "y": 1, "force_n": 0.2, "id": 7})
        assert receive_until(ws, "ack")["result"] == {"pins": [[1, 1]], "force_n": 0.2}
        ws.send_json({"type": "release", "id": 8})
        assert receive_until(ws, "ack")["result"]["lifting"] == [[1, 1]]
    put(client, "/api/haptic", {"mode": "rigid"})
    put(client, "/api/material", {"material": "elastic"})


def test_the_surface_mode_off_keeps_the_haptic_mode(client):
    assert put(client, "/api/haptic", {"mode": "shaping"}).status_code == 200
    assert client.post("/api/stop").status_code == 200
    frame = wait_for(lambda f: f["mode"] == "off", client)
    assert frame["mode"] == "off" and frame["haptic"]["mode"] == "shaping"
    assert put(client, "/api/haptic", {"mode": "admittance"}).status_code == 200  # taken while off
    assert client.put("/api/mode", json={"mode": "display"}).status_code == 200
    assert client.get("/api/telemetry").json()["haptic"]["mode"] == "admittance"
    put(client, "/api/haptic", {"mode": "rigid"})


def test_a_force_press_pushes_with_its_force_and_a_release_lifts_then_frees_the_pin(client, service):
    show_plane(client)
    put(client, "/api/haptic", {"mode": "rigid"})
    r = client.post("/api/finger", json={"x": 2, "y": 2, "force_n": 0.3})
    assert r.status_code == 200 and r.json()["result"] == {"pins": [[2, 2]], "force_n": 0.3}, r.text
    frame = wait_for(lambda f: abs(f["true_force_n"][CENTRE] - 0.3) < 0.03, client, 5.0)
    assert frame["true_force_n"][CENTRE] == pytest.approx(0.3, abs=0.03)  # the pad carries the hand's push
    assert frame["finger"] == {"pins": [[2, 2]], "depth_mm": None, "force_n": 0.3}
    assert frame["contact"][CENTRE] and not frame["contact"][0]
    # Pressing again changes the force.
    assert client.post("/api/finger", json={"x": 2, "y": 2, "force_n": 0.5}).status_code == 200
    frame = wait_for(lambda f: abs(f["true_force_n"][CENTRE] - 0.5) < 0.03, client, 5.0)
    assert frame["true_force_n"][CENTRE] == pytest.approx(0.5, abs=0.03) and frame["finger"]["force_n"] == 0.5
    r = client.delete("/api/finger")
    assert r.status_code == 200 and r.json()["result"] == {"lifting": [[2, 2]], "free_in_s": LIFT_S}
    frame = wait_for(lambda f: f["true_force_n"][CENTRE] < 0.005, client, 2.0)
    assert frame["finger"] is None and frame["true_force_n"][CENTRE] < 0.005  # lifted off …
    time.sleep(LIFT_S + 0.2)
    client.get("/api/telemetry")
    assert service._lifting == {}  # … and the pin is free again


def test_a_force_press_ramps_to_its_force_over_ramp_s(client):
    """A new press with ramp_s = 2 s pushes in a straight line from 0 to its 0.4 N: half of it
    about a second in, all of it after two."""
    show_plane(client)
    put(client, "/api/haptic", {"mode": "rigid"})
    start = client.get("/api/telemetry").json()["time_s"]
    assert client.post("/api/finger", json={"x": 2, "y": 2, "force_n": 0.4, "ramp_s": 2.0}).status_code == 200
    halfway = wait_for(lambda f: f["time_s"] - start > 1.0, client, 5.0)
    share = (halfway["time_s"] - start) / 2.0
    assert halfway["true_force_n"][CENTRE] == pytest.approx(0.4 * share, abs=0.08), (halfway["time_s"] - start,
                                                                                        halfway["true_force_n"][CENTRE])
    full = wait_for(lambda f: f["time_s"] - start > 2.6, client, 5.0)
    assert full["true_force_n"][CENTRE] == pytest.approx(0.4, abs=0.03)
    assert client.delete("/api/finger").status_code == 200


@pytest.mark.parametrize("body, needle", [
    ({"x": 2, "y": 2, "force_n": 0.2, "ramp_s": -1}, "ramp_s = -1"),
    ({"x": 2, "y": 2, "force_n": 0.2, "ramp_s": 99}, "[0, 30] s"),
    ({"x": 2, "y": 2, "depth_mm": 1.0, "ramp_s": 1}, "ramp_s is for a force press"),
    ({"x": 2, "y": 2, "force_n": -0.1}, f"[0, {MAX_PRESS_FORCE_N:g}] N"),
    ({"x": 2, "y": 2, "force_n": 10}, f"[0, {MAX_PRESS_FORCE_N:g}] N"),
    ('{"x": 2, "y": 2, "force_n": NaN}', "force_n = nan"),
    ({"x": 2, "y": 2, "force_n": 0.2, "depth_mm": 1}, "exactly one of depth_mm"),
    ({"x": 2, "y": 2}, "exactly one of depth_mm"),
    ({"x": 7, "y": 2, "force_n": 0.2}, "outside the device"),
])
def test_bad_force_presses_are_refused(client, body, needle):
    r = client.post("/api/finger", content=body if isinstance(body, str) else json.dumps(body),
                    headers={"content-type": "application/json"})
    assert r.status_code == 400 and needle in r.json()["message"], r.text
    assert client.get("/api/telemetry").json()["finger"] is None


def test_stop_all_lifts_a_force_press(client):
    show_plane(client)
    assert client.post("/api/finger", json={"x": 1, "y": 3, "force_n": 0.4}).status_code == 200
    wait_for(lambda f: f["true_force_n"][16] > 0.3, client, 5.0)
    assert client.post("/api/stop").status_code == 200
    frame = wait_for(lambda f: f["true_force_n"][16] < 0.005, client, 2.0)
    assert frame["finger"] is None and frame["true_force_n"][16] < 0.005 and frame["mode"] == "off"
    assert client.put("/api/mode", json={"mode": "display"}).status_code == 200


def press_and_mould(client):
    """The hand pushes pin (2, 2): 0.4 N for 0.3 s frees it, 0.25 N held 2.5 s sets it, then it
    lifts. Returns the pin's trace (time s, height mm, target mm, true force N, hot) for messages."""
    trace = []

    def follow(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            f = client.get("/api/telemetry?x=2&y=2").json()
            trace.append((round(f["time_s"], 2), f["pin"]["height_mm"], f["pin"]["target_mm"],
                          f["pin"]["true_force_n"], f["hot_area"][CENTRE]))
            time.sleep(0.05)

    assert client.post("/api/finger", json={"x": 2, "y": 2, "force_n": 0.4}).status_code == 200
    follow(0.3)
    assert client.post("/api/finger", json={"x": 2, "y": 2, "force_n": 0.25}).status_code == 200
    follow(2.5)
    assert client.delete("/api/finger").status_code == 200
    follow(1.5)
    return trace


def test_shaping_moulds_a_dent_that_stays_after_the_lift_and_shows_in_the_measured_stl(client, service):
    show_plane(client, 20.0)
    # A pin held still for hold_s sets; a push faster than push_speed frees it again (back to the
    # shaping height). On a loaded machine the wall-clock loop's late ticks can make the held pin
    # tremble that fast: a shorter hold sets it again within the 2.5 s. The set pin's first sink
    # under the 0.4 N press is ≈10 mm/s, the default push_speed itself: 6 mm/s frees it however
    # the press's first ticks fall.
    assert put(client, "/api/haptic", {"mode": "shaping", "params": {"hold_s": 0.6, "push_speed": 0.006}}
               ).status_code == 200
    before = client.get("/api/telemetry").json()["loop"]
    trace = press_and_mould(client)
    frame = client.get("/api/telemetry?x=2&y=2").json()
    state = client.get("/api/state").json()
    assert frame["finger"] is None and frame["true_force_n"][CENTRE] < 0.005
    heights = np.array(frame["heights_mm"])
    dent = state["shape_mm"][CENTRE] - heights[CENTRE]
    loop = {k: frame["loop"][k] - before[k] for k in ("ticks", "overruns", "skipped")}
    assert dent > 4.0, f"{heights.reshape(5, 5)}\nloop during the press: {loop}\n{trace}"  # several mm below the shape, with the finger gone
    assert frame["pin"]["shape_mm"] == 20.0 and frame["target_mm"][CENTRE] < 16.0  # the surface took the dent
    others = np.delete(heights, CENTRE)
    assert np.max(np.abs(others - 20.0)) < 1.5, heights.reshape(5, 5)
    time.sleep(1.0)
    assert client.get("/api/telemetry").json()["heights_mm"][CENTRE] < 16.0  # and keeps it
    r = client.get("/api/shape.stl?source=measured")
    assert r.status_code == 200
    mesh = trimesh.load(io.BytesIO(r.content), file_type="stl")
    assert mesh.is_watertight
    top = mesh.vertices[np.isclose(mesh.vertices[:, 0], 25.0) & np.isclose(mesh.vertices[:, 1], 25.0)][:, 2].max()
    corner = mesh.vertices[np.isclose(mesh.vertices[:, 0], 5.0) & np.isclose(mesh.vertices[:, 1], 5.0)][:, 2].max()
    assert corner - top > 4.0, (top, corner)  # mm: the dent in the solid
    put(client, "/api/haptic", {"mode": "rigid"})
    assert not math.isnan(top)
