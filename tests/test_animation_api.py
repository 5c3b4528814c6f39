"""Animations over the network: POST/GET/DELETE /api/animation on the running loop, and every
bad-input rule (the loop keeps serving, the present shape stays)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from server_helpers import served_fixtures


service, client = served_fixtures(7)


def _wave(frames: int, amplitude_mm: float = 5.0) -> list[list[float]]:
    xs = np.tile(np.arange(5), 5)
    return [(24.0 + amplitude_mm * np.sin(2 * np.pi * (xs / 4.0 - 0.3 * k))).round(3).tolist() for k in range(frames)]


def test_an_animation_plays_on_the_loop_and_ends(client, service):
    r = client.post("/api/animation", json={"frames_mm": _wave(4), "fps": 2.0})
    assert r.status_code == 200, r.text
    assert r.json()["result"] == {"frames": 4, "fps": 2.0, "loop": False, "seconds": 2.0}
    assert client.get("/api/animation").json()["playing"]
    deadline = time.monotonic() + 20
    while client.get("/api/animation").json()["playing"] and time.monotonic() < deadline:
        time.sleep(0.1)
    state = client.get("/api/animation").json()
    assert not state["playing"] and state["shown"] == 4 and state["frame"] == 3, state
    # The last frame stays the shape.
    assert np.allclose(service.shape_m.ravel() * 1e3, _wave(4)[-1])


def test_a_looping_animation_stops_on_request_and_on_stop_all(client):
    assert client.post("/api/animation", json={"frames_mm": _wave(3), "fps": 10.0, "loop": True}).status_code == 200
    time.sleep(0.6)
    state = client.get("/api/animation").json()
    assert state["playing"] and state["shown"] > 3, state
    stopped = client.delete("/api/animation").json()["result"]
    assert stopped["playing"] is False
    assert client.post("/api/animation", json={"frames_mm": _wave(3), "fps": 10.0, "loop": True}).status_code == 200
    assert client.post("/api/stop").status_code == 200
    assert client.get("/api/animation").json()["playing"] is False
    # The mode off refuses animations until the mode is display again.
    r = client.post("/api/animation", json={"frames_mm": _wave(2), "fps": 2.0})
    assert r.status_code == 409, r.text
    assert client.put("/api/mode", json={"mode": "display"}).status_code == 200


@pytest.mark.parametrize("body, words", [
    ({"frames_mm": [], "fps": 2.0}, "1 to 10000 frames"),
    ({"frames_mm": [[1.0] * 24], "fps": 2.0}, "25 heights"),
    ({"frames_mm": [[1.0] * 25, [1.0] * 24], "fps": 2.0}, "must all hold 25 heights"),
    ({"frames_mm": [[1.0] * 25, [60.0] * 25], "fps": 2.0}, "frame 1"),
    ({"frames_mm": [[1.0] * 25], "fps": 0.0}, "0.1 to 60 frames per second"),
    ({"frames_mm": [[1.0] * 25], "fps": 100.0}, "0.1 to 60 frames per second"),
    ({"frames_mm": [[1.0] * 25], "fps": 2.0, "schedule": "levels"}, "schedule"),
])
def test_bad_animations_are_refused_with_what_is_allowed(client, body, words):
    r = client.post("/api/animation", json=body)
    assert r.status_code == 400, r.text
    assert words in r.text, r.text
    assert client.get("/api/animation").json()["playing"] is False
    assert client.get("/api/state").status_code == 200
