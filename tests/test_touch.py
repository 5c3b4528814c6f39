"""Touches on a displayed surface: the force estimate on sealed pins and presses at any speed."""

import numpy as np
import pytest

from digital_clay import Device


def _displayed(rows, cols, height):
    dev = Device.simulated(rows=rows, cols=cols, seed=0)
    dev.display(np.full((rows, cols), height))
    return dev


def test_the_force_estimate_of_sealed_pins_stays_near_zero_and_a_press_after_ten_minutes_reads_right():
    dev = _displayed(1, 2, 0.020)
    dev.set_recording(False)
    dev.run(600.0)  # ten minutes of device time, every pin sealed, nothing touching
    dev.clear_recording()
    dev.set_recording(True)
    dev.run(0.5)
    rec = dev.recording()
    idle = rec["force_estimate_ekf_n"]
    assert np.all(np.abs(idle) < 0.2), np.abs(idle).max()
    assert rec["force_valid_ekf"].all(), "the EKF models a sealed pin: its estimate is valid"
    # A fingertip 2 mm into the pin as it stands now (the leak has let it sink a little).
    top = dev.shape()[0, 0]
    dev.press((0, 0), 0.4, height=top - 0.002)
    dev.run(1.5)
    rec = dev.recording()
    late = slice(-300, None)
    true = rec["contact_force_n"][late, 0].mean()
    estimate = rec["force_estimate_ekf_n"][late, 0].mean()
    assert rec["hot_area"][-1, 0] == 1.0, "the press is a touch"
    assert true > 0.5
    # The accuracy of the EKF on a connected pin (reproduce ch5's press experiments).
    assert estimate == pytest.approx(true, abs=0.1), (estimate, true)


@pytest.mark.parametrize("speed_mm_s", [0.5, 1.0, 50.0])
def test_a_press_is_a_touch_at_any_speed_and_the_surface_comes_back(speed_mm_s):
    dev = _displayed(2, 2, 0.024)
    dev.run(0.5)
    dev.clear_recording()
    depth, speed = 0.006, speed_mm_s * 1e-3
    down = depth / speed
    times = [0.0, down, down + 2.0, 2 * down + 2.0]
    heights = [0.0245, 0.024 - depth, 0.024 - depth, 0.0295]
    dev.set_environment(pin=(0, 0), kind="finger", height=(times, heights))
    dev.run(times[-1] + 0.1)
    dev.set_environment(pin=(0, 0), kind="free")
    dev.run(1.0)
    rec = dev.recording()
    assert rec["hot_area"][:, 0].max() == 1.0, "the press was taken as a touch"
    held = int((down + 1.0) / dev.period_s)
    # Served by its row valve, the pin pushes back what the supply gives (≈0.79 N), not the
    # sealed adapter's spring (≈2 N at 6 mm).
    assert rec["contact_force_n"][held, 0] < 1.0
    assert np.all(np.abs(dev.truth().height_m - 0.024) <= 0.5e-3), dev.truth().height_m
