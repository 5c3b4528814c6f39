"""Helpers shared by the server's tests."""

import time


def wait_for(predicate, client, seconds=15.0):
    """Poll telemetry until ``predicate(frame)`` holds; returns the last frame."""
    deadline = time.monotonic() + seconds
    while True:
        frame = client.get("/api/telemetry").json()
        if predicate(frame) or time.monotonic() > deadline:
            return frame
        time.sleep(0.1)


def receive_until(ws, kind, limit=400):
    """Read WebSocket frames until one of type ``kind`` (fails after ``limit`` frames)."""
    for _ in range(limit):
        frame = ws.receive_json()
        if frame["type"] == kind:
            return frame
    raise AssertionError(f"no {kind} frame")
