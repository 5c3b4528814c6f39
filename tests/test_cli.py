"""The dclay command line, as a user runs it."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

DCLAY = Path(sys.executable).with_name("dclay")


def dclay(*args, check=True):
    return subprocess.run([str(DCLAY), *args], capture_output=True, text=True, check=check, timeout=600)


def test_step_writes_plot_and_metrics(tmp_path):
    out = tmp_path / "step"
    result = dclay("run", "step", "--out", str(out), "--quiet")
    assert str(out.resolve()) in result.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steady_velocity_up_mm_s"] > 50 and metrics["steady_velocity_down_mm_s"] < -50
    assert (out / "step.png").stat().st_size > 10_000


def test_velocity_duty_sweep_covers_every_pin(tmp_path):
    out = tmp_path / "sweep"
    dclay("run", "velocity-duty-sweep", "--out", str(out), "--quiet")
    metrics = json.loads((out / "metrics.json").read_text())
    assert len(metrics["pins"]) == 25
    for pin in metrics["pins"]:
        for direction in ("up", "down"):
            fit = pin[direction]
            assert fit["moving"] and fit["r2"] > 0.98
            assert 10 <= fit["dead_band_pct"] <= 20
            assert 0.3 < fit["slope_pct_per_mm_s"] < 0.6
    assert (out / "velocity_duty_pins.png").is_file() and (out / "velocity_duty_pin1.png").is_file()


def test_device_prints_parameters():
    params = json.loads(dclay("device", "gt-5x5").stdout)
    assert params["device"]["name"] == "gt-5x5"


@pytest.mark.parametrize("args, code, words", [
    (["run", "nope", "--out", "x"], 2, "invalid choice"),
    (["run", "step"], 2, "--out"),
    (["device", "no-such-device"], 2, "unknown device"),
    (["check", "--twin-set", "pin.nonexistent=3"], 2, "no key 'pin.nonexistent' to override; [pin] has stroke_m"),
    (["calibrate", "--device", "gt-5x5", "--out", "u.toml", "--twin-set", "pump.x=1"], 2, "it has no section [pump]; its sections are"),
    (["check", "--device", "serial:/dev/nonexistent"], 2, "--device serial:/dev/nonexistent: "),
    (["check", "--twin-set", "pin.coulomb_friction_n=abc"], 2, "--twin-set pin.coulomb_friction_n: 'abc' is not a number"),
    (["check", "--twin-set", "stroke_m=0.05"], 2, "a key is named with its section, as SECTION.KEY; the sections are device,"),
    # A value out of range is blamed on the override, not on the device file.
    (["check", "--twin-set", "pin.coulomb_friction_n=-1"], 2, "with the twin's overrides pin.coulomb_friction_n = -1: "),
])
def test_bad_command_lines(args, code, words):
    result = dclay(*args, check=False)
    assert result.returncode == code
    assert words in result.stderr and "Traceback" not in result.stderr, result.stderr


@pytest.mark.parametrize("args, needle", [
    (("serve", "--host", "0.0.0.0"), "--token"),
    (("serve", "--device", "serial:/dev/ttyUSB0"), "no such port: /dev/ttyUSB0"),
    (("serve", "--device", "usb"), "sim or serial:PATH"),
    (("serve", "--port", "70000"), "--port"),
    (("serve", "--record-limit", "0"), "record_limit_s"),
    (("serve", "--rows", "0"), "--rows 0 is not allowed: it must be at least 1"),
    (("serve", "--cols", "-2"), "--cols -2 is not allowed"),
])
def test_serve_refuses_what_it_cannot_do_safely(args, needle):
    result = dclay(*args, check=False)
    assert result.returncode == 2 and needle in result.stderr, result.stderr


def test_link_budget_prints_the_table_of_the_protocol_arithmetic():
    out = subprocess.run([str(DCLAY), "link-budget", "--sizes", "5", "100"], capture_output=True, text=True,
                         check=True).stdout
    assert "| 5x5 | 79 | 37 |" in out
    assert "100x100" in out and "tiles" in out
