"""The HTTP and WebSocket API: what it does and every bad-input rule it enforces."""

from __future__ import annotations

import io
import json
import math
import tempfile
import time

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient
from PIL import Image
from starlette.websockets import WebSocketDisconnect

from digital_clay import Device, load_recording
from digital_clay.server import DeviceService, create_app, is_loopback, serve
from digital_clay.server import protocol
from digital_clay.server.service import LoopWatch
from server_helpers import receive_frame, receive_until, served_fixtures, wait_for

PINS = 25


service, client = served_fixtures(3, record_limit_s=5.0)




def test_state_describes_the_device_and_openapi_documents_the_api(client):
    state = client.get("/api/state").json()
    assert state["device"]["rows"] == 5 and state["device"]["cols"] == 5
    assert state["device"]["stroke_mm"] == pytest.approx(48.0)
    assert {m["name"] for m in state["modes"]} == {"display", "off"}
    assert state["loop"]["running"]
    paths = client.get("/api/openapi.json").json()["paths"]
    for path in ("/api/state", "/api/shape", "/api/shape/primitive", "/api/shape/image", "/api/shape/stl",
                 "/api/shape.stl", "/api/mode", "/api/material", "/api/finger", "/api/recording/start",
                 "/api/recording/stop", "/api/recording.parquet", "/api/telemetry"):
        assert path in paths, path


def test_the_committed_websocket_schema_matches_the_protocol(client):
    committed = json.loads(protocol.SCHEMA_PATH.read_text())
    assert committed == json.loads(json.dumps(protocol.websocket_schema())), \
        "the protocol changed: run `dclay schema` and commit the schema"
    assert client.get("/api/websocket.schema.json").json() == committed


def test_a_shape_put_over_http_is_displayed(client):
    target = np.linspace(5.0, 30.0, PINS)
    r = client.put("/api/shape", json={"heights_mm": target.tolist()})
    assert r.status_code == 200, r.text
    frame = wait_for(lambda f: not f["busy"] and np.max(np.abs(np.array(f["heights_mm"]) - target)) < 0.75, client)
    assert np.max(np.abs(np.array(frame["heights_mm"]) - target)) < 0.75
    assert frame["target_mm"] == pytest.approx(target.tolist(), abs=1e-3)
    assert frame["loop"]["rate_hz"] > 100 and frame["supply_psi"] > 0


def test_a_planned_refresh_over_http_reaches_the_shape(client):
    target = np.linspace(5.0, 30.0, PINS)
    r = client.put("/api/shape", json={"heights_mm": target.tolist(), "schedule": "planned"})
    assert r.status_code == 200, r.text
    frame = wait_for(lambda f: not f["busy"] and np.max(np.abs(np.array(f["heights_mm"]) - target)) < 0.75, client)
    assert np.max(np.abs(np.array(frame["heights_mm"]) - target)) < 0.75


@pytest.mark.parametrize("body, needle", [
    ({"heights_mm": [10.0] * 24}, "needs 25 heights"),
    ({"heights_mm": [10.0] * 24 + [100.0]}, "[0, 48] mm"),
    ({"heights_mm": [10.0] * 24 + [-1.0]}, "[0, 48] mm"),
    ({"heights_mm": "flat"}, "heights_mm"),
    ({"heights_mm": [10.0] * 25, "schedule": "diagonal"}, "schedule"),
    ({"heights_mm": [10.0] * 25, "colour": "red"}, "colour"),
])
def test_bad_shapes_are_refused_with_what_is_allowed(client, body, needle):
    r = client.put("/api/shape", json=body)
    assert r.status_code == 400, r.text
    assert needle in r.text


def test_a_body_that_is_not_json_is_refused_in_words(client, service):
    before = service.shape_m.copy()
    r = client.put("/api/shape", content='{"heights_mm": [1, 2,', headers={"content-type": "application/json"})
    assert r.status_code == 400 and r.json()["message"].startswith("the body is not valid JSON ("), r.text
    assert "body." not in r.json()["message"] and np.array_equal(service.shape_m, before)


def test_nan_heights_are_refused_and_the_shape_is_kept(client, service):
    before = service.shape_m.copy()
    r = client.put("/api/shape", content='{"heights_mm": [NaN' + ", 1.0" * 24 + "]}",
                   headers={"content-type": "application/json"})
    assert r.status_code == 400 and ("finite" in r.text or "NaN" in r.text or "nan" in r.text), r.text
    assert np.array_equal(service.shape_m, before)


def test_clipping_is_opt_in(client):
    r = client.put("/api/shape", json={"heights_mm": [60.0] * PINS, "clip": True})
    assert r.status_code == 200 and r.json()["result"]["clipped"] == PINS
    assert max(r.json()["result"]["target_mm"]) == pytest.approx(48.0)


def test_bodies_must_say_what_they_are_and_be_small(client):
    r = client.put("/api/shape", content=json.dumps({"heights_mm": [1.0] * PINS}), headers={"content-type": "text/plain"})
    assert r.status_code == 415 and "application/json" in r.json()["message"]
    big = b"{" + b" " * (protocol.MAX_JSON_BYTES + 10) + b"}"
    r = client.put("/api/shape", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "at most" in r.json()["message"]
    r = client.post("/api/shape/stl", content=b"\0" * (protocol.MAX_UPLOAD_BYTES + 1),
                    headers={"content-type": "application/octet-stream"})
    assert r.status_code == 413


def test_primitives_and_their_options(client):
    r = client.post("/api/shape/primitive", json={"name": "sphere_cap", "params": {"peak_mm": 30.0}})
    assert r.status_code == 200, r.text
    assert max(r.json()["result"]["target_mm"]) == pytest.approx(30.0, abs=0.5)
    r = client.post("/api/shape/primitive", json={"name": "sphere_cap", "params": {"height": 3}})
    assert r.status_code == 400 and "peak_mm" in r.json()["message"]
    r = client.post("/api/shape/primitive", json={"name": "teapot"})
    assert r.status_code == 400 and "sphere_cap" in r.json()["message"]


def test_every_source_of_a_shape_refuses_heights_off_the_stroke_or_clips_them_when_asked(client, service):
    # A library shape whose options together leave the stroke (a 40 mm wave ±20 mm) and a mesh
    # scaled past it: refused by default (the shape kept), clipped and counted with clip.
    before = service.shape_m.copy()
    wave = {"name": "wave", "params": {"centre_mm": 40.0, "amplitude_mm": 20.0}}
    r = client.post("/api/shape/primitive", json=wave)
    assert r.status_code == 400 and "outside the stroke" in r.json()["message"], r.text
    assert np.array_equal(service.shape_m, before)
    r = client.post("/api/shape/primitive", json={**wave, "clip": True})
    assert r.status_code == 200, r.text
    result = r.json()["result"]
    assert 0 < result["clipped"] < PINS and max(result["target_mm"]) == pytest.approx(48.0), result
    client.put("/api/shape", json={"heights_mm": [20.0] * PINS})
    stl = client.get("/api/shape.stl").content
    scaled = "/api/shape/stl?fit=false&scale=10"
    r = client.post(scaled + "&clip=false", content=stl, headers={"content-type": "model/stl"})
    assert r.status_code == 400 and "outside the stroke" in r.json()["message"], r.text
    r = client.post(scaled, content=stl, headers={"content-type": "model/stl"})
    assert r.status_code == 200 and r.json()["result"]["clipped"] == PINS, r.text


def test_braille_text_is_displayed_and_bad_text_says_what_fits(client):
    r = client.post("/api/shape/braille", json={"text": "ab", "raised_mm": 12.0})
    assert r.status_code == 200, r.text
    target = np.array(r.json()["result"]["target_mm"]).reshape(5, 5)
    assert {(x, y) for y in range(5) for x in range(5) if target[y, x] == 12.0} == {(0, 3), (3, 3), (3, 2)}
    for body, needle in (({"text": "a1"}, "a-z and space"), ({"text": "abc"}, "fits 2"),
                         ({"text": "a", "raised_mm": 60.0}, "[0.5, 48] mm"), ({"text": "a", "raised_mm": 0.0}, "[0.5, 48]"),
                         ({"text": ""}, "text")):
        r = client.post("/api/shape/braille", json=body)
        assert r.status_code == 400 and needle in r.json()["message"], (body, r.text)


def test_uploads_of_images_and_meshes(client, tmp_path):
    img = Image.new("L", (50, 50), 0)
    img.paste(255, (25, 0, 50, 50))  # right half white → right columns high
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    r = client.post("/api/shape/image", content=buf.getvalue(), headers={"content-type": "image/png"})
    assert r.status_code == 200, r.text
    target = np.array(r.json()["result"]["target_mm"]).reshape(5, 5)
    assert target[:, 4].min() > 40 and target[:, 0].max() < 1
    # Converted only (an animation's frame): the heights come back and nothing is displayed.
    img.paste(0, (25, 0, 50, 50))
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    r = client.post("/api/shape/image?show=false&low_mm=5&high_mm=20", content=buf.getvalue(),
                    headers={"content-type": "image/png"})
    assert r.status_code == 200, r.text
    assert r.json()["result"]["heights_mm"] == [5.0] * PINS
    shown = np.array(client.get("/api/state").json()["shape_mm"]).reshape(5, 5)
    assert shown[:, 4].min() > 40, "a conversion leaves the displayed shape alone"
    r = client.post("/api/shape/image", content=b"not a png", headers={"content-type": "image/png"})
    assert r.status_code == 400 and "image" in r.json()["message"]
    r = client.post("/api/shape/image", content=b"", headers={"content-type": "image/png"})
    assert r.status_code == 400 and "empty" in r.json()["message"]
    stl = client.get("/api/shape.stl").content
    r = client.post("/api/shape/stl", content=stl, headers={"content-type": "model/stl"})
    assert r.status_code == 200, r.text
    r = client.post("/api/shape/stl", content=b"solid nothing\nendsolid\n", headers={"content-type": "model/stl"})
    assert r.status_code == 400


def test_the_stl_download_is_a_closed_solid_of_the_shape(client):
    client.post("/api/shape/primitive", json={"name": "ramp", "params": {"low_mm": 5, "high_mm": 25}})
    r = client.get("/api/shape.stl?source=target")
    assert r.status_code == 200 and r.headers["content-type"] == "model/stl"
    mesh = trimesh.load(io.BytesIO(r.content), file_type="stl")
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.bounds[1][2] == pytest.approx(25.0 + 2.0, abs=1e-3)  # peak + base, mm
    assert client.get("/api/shape.stl?source=measured").status_code == 200
    assert client.get("/api/shape.stl?source=dream").status_code == 400


def test_stl_files_are_in_millimetres_unless_metres_are_asked_for(client):
    client.post("/api/shape/primitive", json={"name": "ramp", "params": {"low_mm": 5, "high_mm": 25}})
    mm = client.get("/api/shape.stl").content
    assert b"units: mm" in mm[:80]
    assert trimesh.load(io.BytesIO(mm), file_type="stl").bounds[1][0] == pytest.approx(50.0)  # 5 pins × 10 mm
    r = client.get("/api/shape.stl?units=m")
    metres = r.content
    assert b"units: m " in metres[:80] and "digital-clay-target-m.stl" in r.headers["content-disposition"]
    assert trimesh.load(io.BytesIO(r.content), file_type="stl").bounds[1][0] == pytest.approx(0.05)
    r = client.get("/api/shape.stl?units=inch")
    assert r.status_code == 400 and "units: mm, m" in r.json()["message"]
    # Uploads read millimetres too (units=m for metres): a file's own heights, unfitted, come back
    # (less the base its header names).
    expected = np.array(client.get("/api/state").json()["shape_mm"])
    for data, units in ((mm, "mm"), (metres, "m")):
        r = client.post(f"/api/shape/stl?fit=false&units={units}", content=data,
                        headers={"content-type": "model/stl"})
        assert r.status_code == 200, r.text
        assert np.allclose(r.json()["result"]["target_mm"], expected, atol=1e-3), units


def test_a_saved_surface_uploaded_again_is_the_same_surface_by_default(client):
    """An 8–40 mm cap saved as STL (mm or m) and uploaded with the defaults comes back within a
    sensor count; another program's mesh is still fitted to the stroke."""
    client.post("/api/shape/primitive", json={"name": "sphere_cap", "params": {"base_mm": 8, "peak_mm": 40}})
    target = np.array(client.get("/api/state").json()["shape_mm"])
    assert target.min() == pytest.approx(8.0, abs=0.01) and target.max() == pytest.approx(40.0, abs=0.01)
    count_mm = 48.0 / 4096  # one count of the 12-bit sensor over the stroke
    for units in ("mm", "m"):
        saved = client.get(f"/api/shape.stl?units={units}").content
        client.put("/api/shape", json={"heights_mm": [5.0] * PINS})
        r = client.post("/api/shape/stl", content=saved, headers={"content-type": "model/stl"})
        assert r.status_code == 200, r.text
        back = np.array(r.json()["result"]["target_mm"])
        assert np.max(np.abs(back - target)) <= count_mm, (units, back - target)
        client.post("/api/shape/primitive", json={"name": "sphere_cap", "params": {"base_mm": 8, "peak_mm": 40}})
    # The same mesh without the header that names it (another program's STL) is fitted.
    other = b"exported by a CAD program".ljust(80, b" ") + saved[80:]
    r = client.post("/api/shape/stl", content=other, headers={"content-type": "model/stl"})
    assert max(r.json()["result"]["target_mm"]) == pytest.approx(48.0, abs=1e-3)


def test_a_shape_is_refused_while_the_mode_is_off(client, service):
    client.put("/api/shape", json={"heights_mm": [15.0] * PINS})
    assert client.put("/api/mode", json={"mode": "off"}).status_code == 200
    before = service.shape_m.copy()
    refusals = [
        client.put("/api/shape", json={"heights_mm": [30.0] * PINS}),
        client.post("/api/shape/primitive", json={"name": "saddle"}),
        client.put("/api/shape/pin", json={"x": 0, "y": 0, "height_mm": 30.0}),
        client.post("/api/shape/image", content=b"anything", headers={"content-type": "image/png"}),
    ]
    for r in refusals:
        assert r.status_code == 409, r.text
        assert r.json()["error"] == "unavailable" and "switch the mode to 'display'" in r.json()["message"]
    with client.websocket_connect("/api/ws") as ws:
        ws.send_json({"type": "display", "heights_mm": [30.0] * PINS, "id": 4})
        frame = receive_until(ws, "error")
        assert frame["id"] == 4 and frame["error"] == "unavailable" and "'off'" in frame["message"]
    assert service.mode == "off" and np.array_equal(service.shape_m, before)
    assert wait_for(lambda f: f["mode"] == "off", client)["mode"] == "off"
    # Only an explicit mode change leaves the safe state; it shows the last shape again.
    assert client.put("/api/mode", json={"mode": "display"}).status_code == 200
    assert client.put("/api/shape", json={"heights_mm": [30.0] * PINS}).status_code == 200


def test_stop_all_lifts_the_finger_and_switches_off(client, service):
    client.put("/api/shape", json={"heights_mm": [20.0] * PINS})
    client.post("/api/finger", json={"x": 1, "y": 1, "depth_mm": 2.0})
    r = client.post("/api/stop")
    assert r.status_code == 200 and r.json()["result"] == {"mode": "off"}
    frame = client.get("/api/telemetry").json()
    assert frame["mode"] == "off" and frame["finger"] is None
    assert client.put("/api/mode", json={"mode": "display"}).status_code == 200
    with client.websocket_connect("/api/ws") as ws:
        ws.send_json({"type": "stop", "id": "s"})
        assert receive_until(ws, "ack")["result"] == {"mode": "off"}
    assert service.mode == "off"
    assert client.put("/api/mode", json={"mode": "display"}).status_code == 200


def test_one_pin_of_the_shape_can_be_set(client):
    client.put("/api/shape", json={"heights_mm": [10.0] * PINS})
    r = client.put("/api/shape/pin", json={"x": 3, "y": 1, "height_mm": 25.0})
    assert r.status_code == 200, r.text
    target = np.array(r.json()["result"]["target_mm"])
    assert target[3 + 5 * 1] == pytest.approx(25.0) and np.allclose(np.delete(target, 8), 10.0)
    r = client.put("/api/shape/pin", json={"x": 3, "y": 1, "height_mm": 60.0})
    assert r.status_code == 400 and "[0, 48] mm" in r.json()["message"]
    r = client.put("/api/shape/pin", json={"x": 7, "y": 1, "height_mm": 5.0})
    assert r.status_code == 400 and "outside the device" in r.json()["message"]


def test_upload_errors_name_the_users_file_and_never_a_server_path(client):
    folder = tempfile.gettempdir()
    cases = [
        ("/api/shape/stl?name=broken-part.stl", b"solid nothing\nendsolid\n", "model/stl", "broken-part.stl"),
        ("/api/shape/image?name=C%3A%5Cfakepath%5Choliday.png", b"not a png", "image/png", "holiday.png"),
        ("/api/shape/stl", b"solid nothing\nendsolid\n", "model/stl", "the uploaded STL"),
        ("/api/shape/image?name=empty.png", b"", "image/png", "empty.png is empty"),
    ]
    for url, body, kind, needle in cases:
        r = client.post(url, content=body, headers={"content-type": kind})
        assert r.status_code == 400, r.text
        message = r.json()["message"]
        assert needle in message, message
        assert folder not in message and "upload.stl" not in message and "upload.png" not in message, message


def test_upload_options_scale_offset_and_invert(client, tmp_path):
    img = Image.new("L", (50, 50), 0)
    img.paste(255, (25, 0, 50, 50))  # right half white
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    r = client.post("/api/shape/image?low_mm=10&high_mm=30&invert=true", content=buf.getvalue(),
                    headers={"content-type": "image/png"})
    assert r.status_code == 200, r.text
    target = np.array(r.json()["result"]["target_mm"]).reshape(5, 5)
    assert np.allclose(target[:, 0], 30.0, atol=0.1) and np.allclose(target[:, 4], 10.0, atol=0.1)
    client.post("/api/shape/primitive", json={"name": "ramp", "params": {"low_mm": 0, "high_mm": 20}})
    stl = client.get("/api/shape.stl").content
    r = client.post("/api/shape/stl?fit=true&low_mm=5&high_mm=15", content=stl, headers={"content-type": "model/stl"})
    fitted = np.array(r.json()["result"]["target_mm"]).reshape(5, 5)
    assert fitted.max() == pytest.approx(15.0) and fitted[0, 0] < fitted[0, 4]
    r = client.post("/api/shape/stl?fit=true&low_mm=5&high_mm=15&invert=true", content=stl, headers={"content-type": "model/stl"})
    assert np.allclose(np.array(r.json()["result"]["target_mm"]).reshape(5, 5), 20.0 - fitted, atol=1e-6)
    r = client.post("/api/shape/stl?fit=false&scale=0.5&offset_mm=3", content=stl, headers={"content-type": "model/stl"})
    assert np.array(r.json()["result"]["target_mm"]).reshape(5, 5)[0, 4] == pytest.approx(3 + 0.5 * 20, abs=1e-3)
    for query, needle in (("low_mm=30&high_mm=10", "low_mm < high_mm"), ("high_mm=90", "<= 48"),
                          ("fit=false&scale=0", "scale"), ("units=furlong", "units: mm, m")):
        r = client.post(f"/api/shape/stl?{query}", content=stl, headers={"content-type": "model/stl"})
        assert r.status_code == 400 and needle in r.json()["message"], (query, r.text)
    r = client.post("/api/shape/stl?fit=maybe", content=stl, headers={"content-type": "model/stl"})
    assert r.status_code == 400 and "fit: auto, true or false" in r.json()["message"], r.text
    for spelling, scaled in (("1", False), ("False", True), ("off", True), ("yes", False), ("True", False)):
        r = client.post(f"/api/shape/stl?fit={spelling}&scale=0.5", content=stl, headers={"content-type": "model/stl"})
        assert r.status_code == 200, (spelling, r.text)
        top = np.array(r.json()["result"]["target_mm"]).reshape(5, 5)[0, 4]
        assert top == pytest.approx(10.0 if scaled else 48.0, abs=1e-3), (spelling, top)


def test_loop_health_warns_when_the_loop_falls_behind():
    watch = LoopWatch(1000.0)
    counters = {"ticks": 0, "overruns": 0, "skipped": 0}
    t = 0.0
    for _ in range(30):  # 3 s at the nominal rate
        t += 0.1
        counters["ticks"] += 100
        health = watch.update(t, counters)
    assert not health["behind"] and health["rate_hz"] == pytest.approx(1000.0)
    for _ in range(20):  # 2 s at 800 Hz, skipping 20 periods a second
        t += 0.1
        counters["ticks"] += 80
        counters["skipped"] += 2
        health = watch.update(t, counters)
    assert health["behind"] and health["rate_hz"] == pytest.approx(800.0)
    assert health["skipped_recent"] == 40 and 4.9 <= health["window_s"] <= 5.1
    for _ in range(60):  # healthy again: the warning goes once the window has passed
        t += 0.1
        counters["ticks"] += 100
        health = watch.update(t, counters)
    assert not health["behind"] and health["skipped_recent"] == 0
    for _ in range(20):  # late on 5 % of the ticks, none skipped
        t += 0.1
        counters["ticks"] += 100
        counters["overruns"] += 5
        health = watch.update(t, counters)
    assert health["behind"] and health["overruns_recent"] >= 100


def test_telemetry_carries_the_recent_loop_counts(client):
    loop = client.get("/api/telemetry").json()["loop"]
    assert {"overruns_recent", "skipped_recent", "window_s", "behind"} <= set(loop)


def test_modes_and_materials(client):
    r = client.put("/api/mode", json={"mode": "off"})
    assert r.status_code == 200
    assert wait_for(lambda f: f["mode"] == "off", client)["mode"] == "off"
    r = client.put("/api/mode", json={"mode": "levitate"})
    assert r.status_code == 400 and "display, off" in r.json()["message"]
    r = client.put("/api/material", json={"material": "jelly"})
    assert r.status_code == 400 and "elastic, viscous" in r.json()["message"]
    assert client.put("/api/material", json={"material": "elastic"}).status_code == 200
    assert client.put("/api/mode", json={"mode": "display"}).status_code == 200


def test_the_simulated_finger_presses_and_lifts(client):
    client.put("/api/shape", json={"heights_mm": [20.0] * PINS})
    wait_for(lambda f: not f["busy"], client)
    r = client.post("/api/finger", json={"x": 2, "y": 2, "depth_mm": 2.0})
    assert r.status_code == 200, r.text
    frame = wait_for(lambda f: f["contact"][12] and f["true_force_n"][12] > 0.5, client, 5.0)
    assert frame["contact"][12] and frame["true_force_n"][12] > 0.5
    assert not frame["contact"][0]
    # The observer sees the duty the surface level really applied: its estimate follows the
    # finger (true ≈ 0.79 N here, about the most a pin pushes back).
    estimates = []
    for _ in range(10):
        time.sleep(0.05)
        f = client.get("/api/telemetry?x=2&y=2").json()["pin"]
        estimates.append(f["force_n"] - f["true_force_n"])
    assert f["force_valid"] and abs(np.mean(estimates)) < 0.25, estimates
    for bad in ({"x": 5, "y": 0, "depth_mm": 1}, {"x": 0, "y": 0, "depth_mm": 50}, {"x": 0, "y": 0}):
        r = client.post("/api/finger", json=bad)
        assert r.status_code == 400, bad
    assert client.delete("/api/finger").status_code == 200
    frame = wait_for(lambda f: not any(f["contact"]), client, 5.0)
    assert not any(frame["contact"])


def test_recordings_start_stop_and_download(client, tmp_path):
    assert client.get("/api/recording.parquet").status_code == 404
    assert client.post("/api/recording/stop").status_code == 409
    assert client.post("/api/recording/start").status_code == 200
    assert client.post("/api/recording/start").status_code == 409  # one at a time
    time.sleep(0.3)
    r = client.post("/api/recording/stop")
    assert r.status_code == 200 and r.json()["result"]["ticks"] > 100
    data = client.get("/api/recording.parquet").content
    (tmp_path / "r.parquet").write_bytes(data)
    rec = load_recording(tmp_path / "r.parquet")
    assert len(rec) == r.json()["result"]["ticks"]
    assert rec["sensor_height_m"].shape[1] == PINS
    assert wait_for(lambda f: f["loop"]["running"], client)["loop"]["running"]  # the loop runs on


def test_a_download_under_way_survives_the_next_recording_and_a_lost_file_is_a_clear_404(client, service, tmp_path):
    """Keeping a new recording removes the last one's file (in the server's temporary folder):
    a download that opened it before ends whole, the next download gets the new one, and a
    recording file removed by anything else is refused with a message, not a server error."""
    def record() -> int:
        assert client.post("/api/recording/start").status_code == 200
        time.sleep(0.3)
        r = client.post("/api/recording/stop")
        assert r.status_code == 200
        return r.json()["result"]["ticks"]

    first_ticks = record()
    first = service.last_recording
    opened = service.open_last_recording()  # a download of the first, under way
    second_ticks = record()
    assert not first.exists() and service.last_recording != first
    (tmp_path / "first.parquet").write_bytes(opened.read())
    opened.close()
    assert len(load_recording(tmp_path / "first.parquet")) == first_ticks
    r = client.get("/api/recording.parquet")
    assert r.status_code == 200 and r.headers["content-disposition"] == 'attachment; filename="digital-clay.parquet"'
    (tmp_path / "second.parquet").write_bytes(r.content)
    assert len(load_recording(tmp_path / "second.parquet")) == second_ticks
    assert int(r.headers["content-length"]) == len(r.content)
    service.last_recording.unlink()
    for path in ("/api/recording.parquet", "/api/recording/replay"):
        r = client.get(path)
        assert r.status_code == 404 and "is gone" in r.json()["message"] and "record again" in r.json()["message"], r.text
    assert client.get("/api/state").status_code == 200  # still serving
    record()
    assert client.get("/api/recording/replay").status_code == 200


def test_the_websocket_streams_and_takes_commands(client):
    with client.websocket_connect("/api/ws") as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello" and hello["device"]["rows"] == 5 and hello["protocol"] == 1
        first = receive_until(ws, "telemetry")
        assert len(first["heights_mm"]) == PINS
        assert hello["observers"][0] == "ekf" and set(hello["observers"]) == {"ekf", "pio", "dob"}
        ws.send_json({"type": "subscribe", "rate_hz": 60, "x": 1, "y": 3, "observer": "pio", "id": 7})
        assert receive_until(ws, "ack")["id"] == 7
        frame = receive_until(ws, "telemetry")
        assert (frame["pin"]["x"], frame["pin"]["y"]) == (1, 3) and frame["observer"] == "pio"
        ws.send_json({"type": "display", "heights_mm": [12.0] * PINS, "id": "d1"})
        assert receive_until(ws, "ack")["id"] == "d1"
        assert receive_until(ws, "telemetry")["target_mm"].tolist() == [12.0] * PINS
        ws.send_json({"type": "press", "x": 0, "y": 0, "depth_mm": 1.5, "id": 9})
        assert receive_until(ws, "ack")["result"]["pins"] == [[0, 0]]
        ws.send_json({"type": "release"})
        receive_until(ws, "ack")


def test_websocket_telemetry_is_binary_with_16_bit_pin_arrays_and_a_json_trailer(client, service):
    client.put("/api/shape", json={"heights_mm": [12.3] * PINS})
    with client.websocket_connect("/api/ws") as ws:
        assert ws.receive_json()["type"] == "hello"
        message = ws.receive()
        while message.get("bytes") is None:  # the first telemetry after the hello
            message = ws.receive()
    data = message["bytes"]
    header = protocol.TELEMETRY_HEADER.unpack_from(data)
    magic, version, size, seq, rows, cols, mask, height_lsb, velocity_lsb, force_lsb = header
    assert (magic, version, size, rows, cols) == (b"DCTF", 1, 32, 5, 5)
    assert mask == 0b111111 and height_lsb == 2000 and velocity_lsb == 20_000 and force_lsb == 1000  # nm, nm/s, µN
    arrays = protocol.telemetry_bytes(5, 5)
    assert arrays == 32 + 5 * 2 * PINS + PINS  # five int16 arrays and the flags byte
    trailer = json.loads(data[arrays:])
    assert trailer["type"] == "telemetry" and trailer["seq"] == seq and "heights_mm" not in trailer
    frame = protocol.decode_telemetry(data)
    assert frame["target_mm"].tolist() == [12.3] * PINS  # a count of 2 µm decodes exactly
    assert frame["heights_mm"].dtype == np.float64 and frame["contact"].dtype == bool
    as_json = client.get("/api/telemetry").json()
    # Another instant, the same scale (a wrong one is off by far more): the pins may be moving
    # towards the 12.3 mm shape meanwhile, some tens of ms at up to ~50 mm/s.
    assert np.allclose(frame["heights_mm"], as_json["heights_mm"], atol=3.0)
    # The same frame over HTTP for a client that asks for it binary.
    r = client.get("/api/telemetry?x=1&y=2", headers={"accept": "application/octet-stream"})
    assert r.headers["content-type"] == "application/octet-stream"
    assert protocol.decode_telemetry(r.content)["pin"]["y"] == 2
    for bad, needle in ((b"", "32-byte header"), (b"JUNK" + data[4:], "not a telemetry message"),
                        (data[:40], "cut short in heights_mm"), (data[:arrays] + b"{", "not JSON")):
        with pytest.raises(ValueError, match=needle):
            protocol.decode_telemetry(bad)


def test_binary_telemetry_clips_and_marks_missing_values():
    pins = protocol.PinArrays(heights_m=np.array([-0.00025, 0.1, np.nan]), target_m=np.array([np.nan, 0.048, 0.0]),
                              velocity_m_per_s=np.array([0.0, -5.0, 0.001]), force_n=np.array([0.5, 40.0, -0.001]),
                              true_force_n=None, contact=np.array([True, False, False]),
                              hot_area=np.array([False, True, False]), force_valid=np.array([False, False, True]),
                              touch_sensed=np.array([True, True, False]))
    trailer = protocol.TelemetryTrailer.model_construct(seq=7)
    data = protocol.encode_telemetry(trailer, 1, 3, pins, protocol.height_lsb_nm(0.048))
    assert len(data) == protocol.telemetry_bytes(1, 3, simulated=False) + len(trailer.model_dump_json())
    frame = protocol.decode_telemetry(data)
    assert frame["heights_mm"][0] == -0.25 and frame["heights_mm"][1] == pytest.approx(65.534)  # clipped to ±32767
    assert math.isnan(frame["heights_mm"][2]) and math.isnan(frame["target_mm"][0]) and frame["target_mm"][1] == 48.0
    assert frame["velocity_mm_s"].tolist() == [0.0, -655.34, 1.0] and frame["force_n"].tolist() == [0.5, 32.767, -0.001]
    assert frame["true_force_n"] is None and frame["contact"].tolist() == [True, False, False]
    assert frame["hot_area"].tolist() == [False, True, False] and frame["force_valid"].tolist() == [False, False, True]
    assert frame["touch_sensed"].tolist() == [True, True, False]
    with pytest.raises(ValueError, match="does not fit"):
        protocol.height_lsb_nm(10.0)


@pytest.mark.parametrize("raw, error, needle", [
    ("{not json", "malformed", "not JSON"),
    ('{"type": "dance"}', "invalid", "type 'dance' is not a message this server takes; the types are 'display'"),
    ('{"id": 4}', "invalid", "the message has no 'type' field"),
    ('{"type": "display", "heights_mm": [1, 2]}', "invalid", "needs 25 heights"),
    ('{"type": "press", "x": 9, "y": 0, "depth_mm": 1}', "invalid", "outside the device"),
    ('{"type": "subscribe", "rate_hz": 500}', "invalid", "rate_hz"),
    ('{"type": "subscribe", "observer": "oracle"}', "invalid", "observers: ekf"),
    ('{"type": "mode", "mode": "warp"}', "invalid", "modes: display, off"),
    ('[1, 2, 3]', "invalid", "message"),
])
def test_bad_websocket_messages_get_an_error_frame_and_the_connection_stays(client, raw, error, needle):
    with client.websocket_connect("/api/ws") as ws:
        ws.send_text(raw)
        frame = receive_until(ws, "error")
        assert frame["error"] == error and needle in frame["message"], frame
        ws.send_json({"type": "ping", "id": 1})
        assert receive_until(ws, "pong")["id"] == 1


def test_websocket_size_and_rate_limits(client):
    with client.websocket_connect("/api/ws") as ws:
        ws.send_text(" " * (protocol.MAX_MESSAGE_BYTES + 1))
        assert receive_until(ws, "error")["error"] == "too_large"
        for k in range(int(protocol.RATE_BURST) + 50):
            ws.send_json({"type": "ping", "id": k})
        kinds = []
        while len([k for k in kinds if k in ("pong", "error")]) < protocol.RATE_BURST + 50:
            kinds.append(receive_frame(ws)["type"])
        assert "error" in kinds  # some were refused as rate-limited …
        time.sleep(0.1)  # the bucket refills at RATE_PER_S …
        ws.send_json({"type": "ping", "id": "still"})  # … and the connection still works
        assert any(receive_until(ws, "pong")["id"] == "still" for _ in range(50))


def test_too_many_requests_are_told_when_to_retry_and_the_server_keeps_serving(service, monkeypatch):
    # A slow limit (2 requests/s, 5 at once) that a test client outruns.
    monkeypatch.setattr(protocol, "RATE_PER_S", 2.0)
    monkeypatch.setattr(protocol, "RATE_BURST", 5.0)
    with TestClient(create_app(service)) as c:
        # Garbage bodies: each is refused by the limit or, within it, as invalid (no effect).
        answers = [c.put("/api/shape", json={"heights_mm": "x"}) for _ in range(12)]
        limited = [r for r in answers if r.status_code == 429]
        assert len(limited) >= 5 and all(r.json()["error"] == "rate_limited" for r in limited)
        assert all(int(r.headers["Retry-After"]) >= 1 for r in limited), limited[0].headers
        assert c.get("/api/state").status_code == 200  # reading is never limited


def test_websocket_origin_is_checked(client):
    with client.websocket_connect("/api/ws", headers={"origin": "http://testserver"}) as ws:
        assert ws.receive_json()["type"] == "hello"
    with pytest.raises(WebSocketDisconnect) as refused:
        with client.websocket_connect("/api/ws", headers={"origin": "http://evil.example"}) as ws:
            ws.receive_json()
    assert refused.value.code == 1008
    r = client.put("/api/mode", json={"mode": "display"}, headers={"origin": "http://evil.example"})
    assert r.status_code == 403


def test_a_token_guards_every_request(service):
    with TestClient(create_app(service, token="s3cret")) as c:
        assert c.get("/api/state").status_code == 401
        assert c.get("/").status_code == 401
        assert c.get("/api/state", headers={"authorization": "Bearer wrong"}).status_code == 401
        assert c.get("/api/state", headers={"authorization": "Bearer s3cret"}).status_code == 200
        assert c.get("/api/state?token=s3cret").status_code == 200
        with pytest.raises(WebSocketDisconnect):
            with c.websocket_connect("/api/ws") as ws:
                ws.receive_json()
        with c.websocket_connect("/api/ws?token=s3cret") as ws:
            assert ws.receive_json()["type"] == "hello"
    # The page opened with the token loads its own files through the cookie it is given; the
    # API never takes the cookie.
    with TestClient(create_app(service, token="s3cret")) as c:
        assert c.get("/main.js").status_code == 401
        page = c.get("/?token=s3cret")
        assert page.status_code == 200 and "HttpOnly" in page.headers["set-cookie"]
        assert c.get("/main.js").status_code == 200
        assert c.get("/api/state").status_code == 401


def test_other_hosts_need_a_token():
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.0.2.1")
    with pytest.raises(ValueError, match="--token"):
        serve(host="0.0.0.0")
    with pytest.raises(ValueError, match="no such port"):
        DeviceService.open("serial:/dev/ttyUSB0")


def test_telemetry_has_no_nan_and_labels_its_units(client):
    frame = client.get("/api/telemetry?x=4&y=4").json()
    for key in ("heights_mm", "velocity_mm_s", "force_n", "true_force_n"):
        assert all(isinstance(v, float) and math.isfinite(v) for v in frame[key]), key
    assert client.get("/api/telemetry?x=5&y=0").status_code == 400
    assert client.get("/api/telemetry?observer=dob").json()["observer"] == "dob"
    assert client.get("/api/telemetry?observer=oracle").status_code == 400


def test_a_loopback_server_takes_only_its_own_host_names(service):
    with TestClient(create_app(service, allowed_hosts=("127.0.0.1:8765", "localhost:8765"))) as c:
        ok = c.get("/api/state", headers={"host": "localhost:8765"})
        assert ok.status_code == 200
        rebound = c.get("/api/state", headers={"host": "evil.example:8765"})
        assert rebound.status_code == 403 and rebound.json()["error"] == "forbidden_host"
        with pytest.raises(WebSocketDisconnect):
            with c.websocket_connect("/api/ws", headers={"host": "evil.example:8765",
                                                         "origin": "http://evil.example:8765"}) as ws:
                ws.receive_json()


def test_chunked_bodies_must_say_what_they_are_too(client):
    def chunks():
        yield b'{"mode": "display"}'

    r = client.put("/api/mode", content=chunks(), headers={"content-type": "text/plain"})
    assert r.status_code == 415


def test_hello_lists_the_library_shapes_with_their_options(client):
    with client.websocket_connect("/api/ws") as ws:
        hello = ws.receive_json()
    primitives = {p["name"]: p for p in hello["primitives"]}
    assert list(primitives)[0] == "sphere_cap" and set(primitives) == set(protocol.PrimitiveBody.model_fields["name"]
                                                                           .annotation.__args__)
    cap = {q["name"]: q for q in primitives["sphere_cap"]["params"]}
    assert cap["peak_mm"]["default"] == 40.0 and cap["peak_mm"]["unit"] == "mm" and cap["peak_mm"]["max"] == 48.0
    assert cap["radius_pins"]["default"] == 2.5 and cap["radius_pins"]["unit"] == "pins"
    # Every option offered is taken, with its default.
    for name, spec in primitives.items():
        params = {q["name"]: q["default"] for q in spec["params"]}
        r = client.post("/api/shape/primitive", json={"name": name, "params": params, "schedule": "column"})
        assert r.status_code == 200, (name, r.text)
    r = client.post("/api/shape/image?schedule=diagonal", content=b"x", headers={"content-type": "image/png"})
    assert r.status_code == 400 and "schedule" in r.json()["message"]


def test_a_recording_comes_back_as_frames_for_a_replay(client, tmp_path):
    client.put("/api/shape", json={"heights_mm": [12.0] * PINS})
    client.post("/api/recording/start")
    time.sleep(0.6)
    client.post("/api/recording/stop")
    parquet = client.get("/api/recording.parquet").content
    r = client.post("/api/replay?name=run-7.parquet&rate_hz=20", content=parquet,
                    headers={"content-type": "application/vnd.apache.parquet"})
    assert r.status_code == 200, r.text
    replay = r.json()
    n = len(replay["time_s"])
    assert replay["name"] == "run-7.parquet" and replay["rows"] == 5 and replay["rate_hz"] == 20
    assert replay["time_s"][0] == 0 and np.all(np.diff(replay["time_s"]) > 0)
    assert n == pytest.approx(replay["duration_s"] * 20 + 1, abs=2)
    for key in ("heights_mm", "target_mm", "force_n", "contact", "hot_area"):
        assert len(replay[key]) == n and len(replay[key][0]) == PINS, key
    assert np.allclose(np.array(replay["target_mm"], dtype=float), 12.0)  # mm, as displayed
    (tmp_path / "r.parquet").write_bytes(parquet)
    rec = load_recording(tmp_path / "r.parquet")
    assert np.allclose(replay["heights_mm"][0], rec["sensor_height_m"][0] * 1e3, atol=1e-3)
    last = client.get("/api/recording/replay").json()
    assert last["name"] == "the last recording" and last["ticks"] == replay["ticks"]
    for body, needle in ((b"PAR1 not really", "run-7.parquet is not a Parquet file"), (b"", "run-7.parquet is empty")):
        r = client.post("/api/replay?name=run-7.parquet", content=body, headers={"content-type": "application/octet-stream"})
        assert r.status_code == 400 and needle in r.json()["message"], r.text
        assert tempfile.gettempdir() not in r.json()["message"]
    with_other_grid = tmp_path / "one.parquet"
    one = Device.simulated(rows=1, cols=1)
    one.run(0.05)
    one.recording().save(with_other_grid)
    r = client.post("/api/replay?name=one.parquet", content=with_other_grid.read_bytes(),
                    headers={"content-type": "application/octet-stream"})
    assert r.status_code == 400 and "1×1 device; this one is 5×5" in r.json()["message"]


def test_a_client_that_says_what_it_has_seen_has_at_most_two_frames_on_their_way(client):
    """Flow control: once a client acknowledges frames (``seen``), the server sends the next only
    while fewer than two are unseen, and forgets an unseen frame after a second (one the client
    could not decode); a malformed ``seen`` is refused like any bad message."""
    import time

    from digital_clay.server import protocol

    with client.websocket_connect("/api/ws") as ws:
        receive_until(ws, "hello")
        first = receive_until(ws, "telemetry")
        ws.send_json({"type": "seen", "seq": first["seq"]})
        gaps, last = [], time.monotonic()
        for _ in range(protocol.FRAMES_IN_FLIGHT + 1):  # none of them seen
            receive_until(ws, "telemetry")
            now = time.monotonic()
            gaps.append(now - last)
            last = now
        # Two more come at the rate (one may have been on its way already); the next waits
        # until the unseen ones are forgotten.
        assert gaps[-1] > 0.6 * protocol.UNSEEN_FORGOTTEN_S, gaps
        ws.send_json({"type": "seen", "seq": -1})
        error = receive_until(ws, "error")
        assert error["error"] == "invalid" and "seq" in error["message"], error


def test_telemetry_says_what_the_refresh_does_with_its_progress(client):
    with client.websocket_connect("/api/ws") as ws:
        receive_until(ws, "hello")
        client.put("/api/shape", json={"heights_mm": [17.3] * PINS})  # not a shape other tests show
        states, eta = set(), None
        for _ in range(600):
            t = receive_until(ws, "telemetry")
            r = t["refresh"]
            states.add(r["state"])
            assert r["pins"] in (0, PINS) and 0 <= r["on_target"] <= r["pins"]  # 0: no shape shown yet
            if r["state"] == "refreshing":
                assert r["elapsed_s"] >= 0
                eta = eta if r["eta_s"] is None else r["eta_s"]
            if r["state"] == "idle" and "refreshing" in states:
                break
        # (a raw reading of a settled pin may stand a count past the tolerance the refresh judged on its average)
        assert "refreshing" in states and r["state"] == "idle" and r["on_target"] >= PINS - 2, (states, r)
        assert eta is not None and eta >= 0, eta


def test_a_recording_stops_at_the_record_limit_and_is_kept(client, service, tmp_path):
    """Left running, a recording stops at the server's record limit (5 s here) and is kept for
    download; a recording stopped by hand before its limit is not stopped again by the timer."""
    assert client.post("/api/recording/start").status_code == 200
    stream = service.recording_stream
    assert stream is not None
    deadline = time.monotonic() + service.record_limit_s + 10.0
    while service.recording_stream is not None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert service.recording_stream is None, "still recording past its limit"
    state = wait_for(lambda f: f["recording"]["available"] and not f["recording"]["active"], client)["recording"]
    # Device time recorded: the limit's wall time, less what a loop behind real time (a busy
    # machine) did not run.
    assert 0.0 < state["seconds"] <= service.record_limit_s + 0.5, state
    (tmp_path / "r.parquet").write_bytes(client.get("/api/recording.parquet").content)
    assert len(load_recording(tmp_path / "r.parquet")) > 0
    # A stop by hand, then a new recording: the first one's timer leaves the second alone.
    assert client.post("/api/recording/start").status_code == 200
    assert client.post("/api/recording/stop").status_code == 200
    assert service.stop_recording_at_limit(stream) is None
