"""The device check (`dclay check`, `Device.check`) and pins out of service: every pin of a sound
unit passes, on its own twin and on off-model ones; a stuck or railed sensor, a dead row or
column valve and a leaking pin injected through the emulator or the twin are found and named; a
serial session starts with the check and disables what fails; a disabled pin is left out of
displays, is never touched, takes no closed loop and no push, and comes back when enabled."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import digital_clay as dc
from digital_clay import _core
from digital_clay._devices import load_device_text
from digital_clay.experiments.unit_calibration import UNITS

DCLAY = Path(sys.executable).with_name("dclay")


def failures(report) -> dict[tuple[int, int], str]:
    return {p.pin: "; ".join(p.reasons) for p in report.failed}


@pytest.mark.parametrize("unit", list(UNITS))
def test_every_pin_of_a_sound_unit_passes_on_and_off_the_model(unit):
    dev = dc.Device.simulated(rows=5, cols=5, twin_overrides=UNITS[unit])
    report = dev.check()
    assert report.ok, failures(report)
    assert not dev.disabled_pins
    # The check takes seconds, not minutes (a column at a time, every row in parallel).
    assert report.device_time_s < 8.0
    for p in report.pins:
        assert p.rise_m > 0.005 and p.fall_m > 0.002
        assert abs(p.drift_m_per_s) < p.leak_limit_m_per_s


def _emulated(**faults):
    text, origin = load_device_text("gt-5x5")
    em = _core.Emulator(text, origin, 5, 5, 0)
    em.inject(**faults)
    return em


def test_a_serial_session_starts_with_the_check_and_disables_a_stuck_sensor_and_a_dead_row_valve():
    em = _emulated(stuck_pin=7, dead_row_valve=3)
    try:
        dev = dc.Device.serial(em.path)
        report = dev.check_report
        failed = failures(report)
        assert set(failed) == {(2, 1)} | {(x, 3) for x in range(5)}, failed
        assert "stuck" in failed[(2, 1)]
        assert all("row valve 3 does not open" in failed[(x, 3)] for x in range(5))
        assert set(dev.disabled_pins) == set(failed)
        # The rest of the array still shows a shape; the disabled pins are said to be left out.
        target = np.full((5, 5), 0.02)
        with pytest.warns(RuntimeWarning, match=r"leaves out the disabled pins \(2, 1\): its sensor is stuck"):
            shown = dev.display(target)
        assert shown["done"] and set(shown["left_out"]) == set(failed)
        served = np.ones((5, 5), bool)
        for x, y in failed:
            served[y, x] = False
        assert np.max(np.abs(dev.shape() - target)[served]) < 1.5e-3
        assert np.isnan(dev.snapshot()["signals"]["display_target_m"].reshape(5, 5)[~served]).all()
    finally:
        em.stop()


def test_a_railed_sensor_and_a_dead_column_valve_are_named():
    em = _emulated(railed_pin=12, dead_column_valve=4)
    try:
        dev = dc.Device.serial(em.path, check=False)
        failed = failures(dev.check(disable=False))
        assert set(failed) == {(2, 2)} | {(4, y) for y in range(5)}, failed
        assert "rail" in failed[(2, 2)]
        assert all("column valve 4 does not open" in failed[(4, y)] for y in range(5))
        assert not dev.disabled_pins, "disable=False reports and disables nothing"
    finally:
        em.stop()


def test_a_leaking_pin_is_found(tmp_path):
    text, _ = load_device_text("gt-5x5")
    twin = tmp_path / "leaky.toml"
    # Pin (3, 1) leaks a thousand times its neighbours: sealed, it sinks ≈1 mm/s.
    twin.write_text(text + "\n[[pin_override]]\npin = [3, 1]\nleakage_m3_per_pa_s = 3e-12\n")
    dev = dc.Device.simulated(rows=5, cols=5, twin=str(twin))
    report = dev.check()
    failed = failures(report)
    assert set(failed) == {(3, 1)}, failed
    assert "leaks" in failed[(3, 1)]
    leaky = next(p for p in report.pins if p.pin == (3, 1))
    assert abs(leaky.drift_m_per_s) > 5 * leaky.leak_limit_m_per_s


def test_a_disabled_pin_is_never_touched_takes_no_loop_or_push_and_comes_back():
    dev = dc.Device.simulated(rows=3, cols=3)
    dev.display(np.full((3, 3), 0.02))
    with pytest.raises(ValueError, match="needs a reason"):
        dev.disable_pin((1, 1), " ")
    dev.disable_pin((1, 1), "its sensor is stuck")
    assert dev.disabled_pins == {(1, 1): "its sensor is stuck"}
    with pytest.raises(ValueError, match=r"pin \(1, 1\) is disabled \(its sensor is stuck\)"):
        dev.track((1, 1), displacement=0.01, seconds=0.1)
    with pytest.raises(ValueError, match="is disabled"):
        dev.push((1, 1), 0.5)
    # The same press on the disabled pin and on an enabled one: only the enabled one is a touch
    # (the disabled pin's readings are not trusted) and nothing drives the disabled one back.
    for pin in ((1, 1), (0, 0)):
        dev.set_environment(pin, "hand", force=([0.0, 0.2, 3.0], [0.0, 0.6, 0.6]))
    hot = np.zeros((3, 3))
    for _ in range(30):
        dev.run(0.05)
        signals = dev.snapshot()["signals"]
        hot = np.maximum(hot, signals["hot_area"].reshape(3, 3))
        assert not signals["force_valid_ekf"].reshape(3, 3)[1, 1]
    assert hot[0, 0] == 1.0 and hot[1, 1] == 0.0, hot
    assert dev.shape()[1, 1] < 0.0195, "the press sank it and nothing raised it again"
    for pin in ((1, 1), (0, 0)):
        dev.set_environment(pin, "free")
    # Enabled again, the next display includes it.
    dev.enable_pin((1, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        shown = dev.display(np.full((3, 3), 0.025))
    assert shown["left_out"] == [] and abs(dev.shape()[1, 1] - 0.025) < 1.5e-3
    events = [e["event"] for e in dev.recording().meta["events"]]
    assert "pin_disabled" in events and "pin_enabled" in events


def test_dclay_check_prints_every_pin_writes_its_report_and_exits_1_on_a_failure(tmp_path):
    out = tmp_path / "check.json"
    ok = subprocess.run([str(DCLAY), "check", "--device", "gt-5x5", "--quiet", "--out", str(out)],
                        capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert "every pin passed" in ok.stdout and ok.stdout.count(" ok\n") + ok.stdout.endswith(" ok") >= 25
    report = json.loads(out.read_text())
    assert report["ok"] and len(report["pins"]) == 25
    text, _ = load_device_text("gt-5x5")
    twin = tmp_path / "leaky.toml"
    twin.write_text(text + "\n[[pin_override]]\npin = [0, 4]\nleakage_m3_per_pa_s = 3e-12\n")
    bad = subprocess.run([str(DCLAY), "check", "--device", "gt-5x5", "--twin", str(twin), "--quiet"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 1, bad.stdout + bad.stderr
    assert "1 failed" in bad.stdout and "(0, 4)" in bad.stdout and "leaks" in bad.stdout
