"""Four tiles, each its own ``dclay serve`` process, composed by ``dclay tiles`` into one
array served as one device: a shape across the tile boundaries shows within tolerance, a
killed tile is reported within a stated time while the others go on, and it rejoins."""

import os
import signal
import time

import numpy as np
import pytest

from digital_clay.net.launch import Child
from digital_clay.net.tiles import spawn_tile

#: A shape is shown when every pin is within this of it, m.
TOLERANCE_M = 1.0e-3
#: A killed tile is reported lost within this, s (liveliness: ≈20 ms measured, docs/network.md).
DETECT_S = 1.0


def _until(predicate, timeout_s, what, step_s=0.02):
    deadline = time.monotonic() + timeout_s
    start = time.monotonic()
    while True:
        value = predicate()
        if value:
            return time.monotonic() - start
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} did not happen within {timeout_s:g} s")
        time.sleep(step_s)


@pytest.fixture(scope="module")
def tiles():
    coordinator = Child("tiles", "--grid", "2x2", "--tile", "3x3", "--port", "0", "--name", "tt",
                        "--dead-after-s", "0.5", label="dclay tiles")
    try:
        line = coordinator.wait_for("Digital Clay is serving", 120)
        endpoint = line.split("Zenoh ", 1)[1].split(";")[0]
        pids = {l.split()[2]: int(l.split("pid")[1].split()[0]) for l in coordinator.lines if " pid " in l}
        yield coordinator, endpoint, pids
    finally:
        code = coordinator.stop(grace_s=20.0)
    assert code == 0, "".join(coordinator.lines[-20:])


def test_shape_across_tiles_then_a_lost_tile_and_its_rejoin(tiles):
    from digital_clay.remote import RemoteDevice

    coordinator, endpoint, pids = tiles
    assert sorted(pids) == ["tt-0-0", "tt-0-1", "tt-1-0", "tt-1-1"]
    remote = RemoteDevice(coordinator.url)
    assert (remote.rows, remote.cols) == (6, 6)
    # A ramp along x and y: every tile boundary has a step in it.
    target = 0.010 + 0.003 * np.add.outer(np.arange(6), np.arange(6))
    remote.display(target)

    def error(area=np.s_[:, :]):
        h = remote.telemetry()["heights_m"][area]
        return np.max(np.where(np.isfinite(h), np.abs(h - target[area]), np.inf))

    _until(lambda: error() < TOLERANCE_M, 60, f"the shape within {TOLERANCE_M * 1e3:g} mm on every tile", 0.2)

    # A press through the coordinator reaches its tile: pin (4, 1) is tile tt-0-1's (1, 1).
    remote.press((4, 1), 5e-3)
    _until(lambda: remote.telemetry()["heights_m"][1, 4] < target[1, 4] - 1e-3, 2.0,
           "the pressed pin 1 mm down on its tile", 0.01)
    assert remote.telemetry()["hot_area"][1, 4]
    time.sleep(0.4)
    remote.release()
    # (A released sealed pin may stay where the fingertip left it: the surface's, not the
    # network's, docs/network.md; the shape is shown again before the failure below.)
    remote.display(target)
    _until(lambda: error() < TOLERANCE_M, 30, "the shape back on every tile after the press", 0.1)

    lost_area = np.s_[0:3, 3:6]                      # tt-0-1: rows 0-2, columns 3-5
    os.kill(pids["tt-0-1"], signal.SIGKILL)
    detect = _until(lambda: np.all(np.isnan(remote.telemetry()["heights_m"][lost_area])), DETECT_S,
                    "the killed tile's area shown as lost", 0.01)
    frame = remote.telemetry()
    assert frame["link"]["status"]["fault_latched"], frame["link"]
    assert any("tt-0-1 lost" in f["fault"] for f in frame["link"]["faults"]), frame["link"]
    # The others go on: their pins still there and at the shape, their heights still coming.
    time.sleep(0.5)
    frames = remote.telemetry()["link"]["frames"]
    for area in (np.s_[0:3, 0:3], np.s_[3:6, 0:3], np.s_[3:6, 3:6]):
        assert error(area) < TOLERANCE_M
    time.sleep(0.3)
    assert remote.telemetry()["link"]["frames"] > frames, "the other tiles' heights stopped coming"
    print(f"killed tile seen lost after {detect * 1e3:.0f} ms (≤ {DETECT_S:g} s stated)")

    # The tile comes back: it rejoins and is sent its part of the shape.
    tile = spawn_tile("tt-0-1", (3, 3), endpoint, "gt-5x5")
    try:
        tile.wait_for("serving", 60)
        _until(lambda: error(lost_area) < TOLERANCE_M, 60, "the rejoined tile's area back at the shape", 0.2)
        assert not remote.telemetry()["link"]["status"]["fault_latched"]
    finally:
        assert tile.stop() == 0
