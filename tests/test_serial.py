"""The hardware path without hardware: `dclay emulate --pty` (the twin behind the device
protocol) and `Device.serial` with the whole control stack, as a lab would run a device on USB."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import digital_clay as dc
from digital_clay import _core, shapes
from digital_clay._devices import load_device_text

DCLAY = Path(sys.executable).with_name("dclay")


def emulator(rows=5, cols=5, seed=0):
    text, origin = load_device_text("gt-5x5")
    return _core.Emulator(text, origin, rows, cols, seed)


def _mean_shape(dev, readings: int = 20):
    """The mean of ``readings`` measured surfaces, one a tick."""
    total = np.zeros((dev.rows, dev.cols))
    for _ in range(readings):
        dev.run(dev.period_s)
        total += dev.shape()
    return total / readings


def test_the_sphere_cap_through_the_link_matches_the_twin():
    """The same refresh through SerialDevice + emulator and through the simulated device: both
    on the target (their mean readings within 0.6 mm: the ±0.5 mm tolerance and the counts'
    rounding), within three counts (0.75 mm) of each other, the link's command lag costing at
    most a fifth more time."""
    em = emulator()
    try:
        dev = dc.Device.serial(em.path, check=False)
        assert not dev.is_simulated and (dev.rows, dev.cols) == (5, 5)
        target = shapes.sphere_cap(5, 5)
        linked = dev.display(target)
        health = dev.link_health()
        twin = dc.Device.simulated(rows=5, cols=5)
        simulated = twin.display(target)
        # Judged on 20 readings' mean, as the refresh judges its smoothed heights: one reading
        # carries the sensor's 0.25 mm counts and its noise on top.
        linked_shape, twin_shape = _mean_shape(dev), _mean_shape(twin)
        assert np.max(np.abs(linked_shape - target)) <= 0.6e-3 and np.max(np.abs(twin_shape - target)) <= 0.6e-3
        assert np.max(np.abs(linked_shape - twin_shape)) <= 0.75e-3
        assert linked["seconds"] <= 1.2 * simulated["seconds"]
        assert health["crc_errors"] == 0 and health["frames_lost"] == 0
        assert 0 < health["latency_ms"] < 5
        assert health["status"]["armed"] and not health["status"]["fault_latched"]
        with pytest.raises(RuntimeError, match="needs a simulated device"):
            dev.truth()
    finally:
        em.stop()


def test_a_fingertip_on_the_emulated_device_is_found_by_the_host():
    em = emulator()
    try:
        dev = dc.Device.serial(em.path, check=False)
        dev.display(np.full((5, 5), 0.02))
        em.press(2, 2, [0.0, 0.3, 1.5], [0.0, 0.6, 0.6])
        dev.start_realtime(5.0)
        hot = 0.0
        deadline = time.time() + 1.5
        while time.time() < deadline:
            hot = max(hot, float(np.asarray(dev.snapshot()["signals"]["hot_area"]).ravel()[2 * 5 + 2]))
            time.sleep(0.02)
        dev.stop_realtime()
        assert hot == 1.0, "the press on the device is a touch on the host"
    finally:
        em.stop()


def test_bad_ports_say_what_is_wrong():
    with pytest.raises(RuntimeError, match="no such port|cannot open"):
        dc.Device.serial("/dev/clay-not-here")
    em = emulator(rows=2, cols=2)
    try:
        with pytest.raises(RuntimeError, match="the device is 2x2, the device file asks for 5x5"):
            dc.Device.serial(em.path)
    finally:
        em.stop()


def test_injected_faults_are_detected_counted_and_the_watchdog_makes_the_device_safe():
    em = emulator(rows=1, cols=2)
    try:
        dev = dc.Device.serial(em.path, rows=1, cols=2, check=False)
        em.inject(drop_rate=0.05, corrupt_rate=0.05)
        dev.open_loop([0.3], column_open=[True, True])
        dev.run(1.0)
        health = dev.link_health()
        assert health["frames_lost"] > 10, "dropped frames show as gaps"
        assert health["crc_errors"] + health["malformed"] > 10, "corrupted frames are refused"
        stats = em.stats()
        assert stats["dropped"] > 10 and stats["corrupted"] > 10
        # A stuck sensor on a driven pin is caught by the host.
        em.inject(stuck_pin=0)
        dev.open_loop([0.6], column_open=[True, False])
        dev.run(0.3)
        assert any("stuck" in f["fault"] and f["pin"] == 0 for f in dev.link_health()["faults"])
        dev.open_loop([0.0], column_open=[True, True])
        # A railed sensor is reported by the device and logged by the host.
        em.inject(railed_pin=1)
        dev.run(0.2)
        assert any("rail" in f["fault"] for f in dev.link_health()["faults"])
        # The host stops feeding it: within the 20 ms watchdog (+2 ticks) the device is safe
        # and says so.
        em.inject()
        dev.run(0.1)
        time.sleep(0.1)
        stats = em.stats()
        assert stats["safe"] and stats["latched"].startswith("watchdog")
        assert stats["last_trip_s"] - stats["last_command_s"] <= 0.0225
    finally:
        em.stop()


def test_emulate_and_serve_run_together_and_a_killed_host_leaves_the_device_safe(tmp_path):
    emu = subprocess.Popen([str(DCLAY), "emulate", "--pty"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = emu.stdout.readline().strip()
        assert path.startswith("/dev/"), path
        host = subprocess.Popen([sys.executable, "-c", (
            "import digital_clay as dc, time, sys\n"
            f"d = dc.Device.serial({path!r}, check=False)\n"
            "d.start_realtime(60)\n"
            "print('running', flush=True)\n"
            "time.sleep(60)\n")], stdout=subprocess.PIPE, text=True)
        assert host.stdout.readline().strip() == "running"
        time.sleep(0.3)
        host.send_signal(signal.SIGKILL)
        host.wait(timeout=5)
        time.sleep(0.2)
        # The same emulator still serves a new host (it kept the port), which finds the
        # watchdog's latch, reported, and clears it by resuming.
        dev = dc.Device.serial(path, check=False)
        dev.run(0.05)
        health = dev.link_health()
        assert any(f["fault"].startswith("watchdog") for f in health["faults"]) or health["status"]["watchdog"]
        dev.run(0.2)
        assert not dev.link_health()["status"]["fault_latched"]
        del dev
    finally:
        emu.send_signal(signal.SIGINT)
        out, err = emu.communicate(timeout=10)
    assert emu.returncode == 0, err
    assert "watchdog trips 1" in err or "watchdog trips 2" in err, err


def test_a_dropped_link_is_reconnected_when_the_port_comes_back(tmp_path):
    """The port as a stable name (a symlink, as udev gives a USB device): the device goes away
    — the host keeps the loop in the safe state, retrying — and comes back on another
    pseudo-terminal behind the same name; the host reconnects and the handshake is redone."""
    link = tmp_path / "ttyClay"
    first = emulator(rows=1, cols=2)
    link.symlink_to(first.path)
    dev = dc.Device.serial(str(link), rows=1, cols=2, reconnect_s=5.0, check=False)
    dev.start_realtime(30.0, record_seconds=0.0)
    second = None
    try:
        time.sleep(0.3)
        first.stop()  # the device is unplugged
        time.sleep(0.3)
        second = emulator(rows=1, cols=2, seed=1)
        link.unlink()
        link.symlink_to(second.path)  # and plugged in again
        deadline = time.time() + 5.0
        while time.time() < deadline and dev.link_health()["reconnects"] == 0:
            time.sleep(0.05)
        health = dev.link_health()
        assert health["reconnects"] >= 1, health
        assert any(f["fault"] == "link restored" for f in health["faults"])
        frames = health["frames"]
        time.sleep(0.3)
        assert dev.link_health()["frames"] > frames + 100, "frames flow again"
        assert dev.running
    finally:
        dev.stop_realtime()
        if second is not None:
            second.stop()
