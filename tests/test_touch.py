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
    # The row valve pushes back what the line's pressure gives (≈0.84 N); a fingertip held
    # deeper than the line can lift it back is met by the rigid hold's seal (the sealed
    # adapter's spring, ≈480 N/m) while it presses the pin down.
    assert rec["contact_force_n"][held, 0] > 0.7
    assert rec["sealed_under_push"][:, 0].max() == 1.0
    assert np.all(np.abs(dev.truth().height_m - 0.024) <= 0.5e-3), dev.truth().height_m


@pytest.mark.parametrize("mode, unit", [("rigid", "own twin"), ("rigid", "off-model"), ("admittance", "off-model")])
def test_a_light_steady_press_on_a_sealed_pin_is_sensed_within_100_ms_on_every_pin(mode, unit):
    """0.15 N, under the hot area's 0.25 N force rule and sinking a sealed pin only ≈0.3 mm (inside
    the tolerance): sensed on all 25 pins within 100 ms, on the own twin and on a unit off the
    controllers' model, in any mode. The pins stay sealed and the drift maintenance leaves them
    where the finger holds them (before, no pin was ever taken as touched and the maintenance
    lifted the pressed pin back)."""
    from digital_clay.experiments import ch7

    r = ch7.light_touch_every_pin(mode, seed=0, twin_overrides=None if unit == "own twin" else ch7.RIGID_OFF_MODEL)
    assert r["sensed"] == 25 and r["within_100_ms"] == 25, r
    assert r["hot"] <= 2, r
    assert r["lifted_while_pressed_m"]["max"] < 0.1e-3, r


def test_no_touch_is_sensed_on_an_untouched_surface_even_on_a_leaky_unit():
    """A minute of a displayed plane with no finger, on a unit whose pins leak ten times the
    device file's (its drift maintenance runs every few seconds): nothing is sensed."""
    base = Device.simulated().params
    dev = Device.simulated(5, 5, seed=3, twin_overrides={
        "pin.leakage_m3_per_pa_s": 10 * base["pin"]["leakage_m3_per_pa_s"]})
    dev.display(np.full((5, 5), 0.02))
    dev.configure_recording(channels=["touch_sensed", "hot_area"], window_s=61.0)
    dev.clear_recording()
    dev.run(60.0)
    rec = dev.recording()
    assert dev.counters()["maintenances"] > 5
    assert not (rec["touch_sensed"] > 0.5).any() and not (rec["hot_area"] > 0.5).any()


def test_a_long_light_press_on_a_leaky_unit_never_drains_the_pressed_pin():
    """0.2 N held 20 s in the rigid mode on a unit leaking ten times the device file's: the long
    touch holds the drift maintenance off, the other pins sink a little, and their force
    estimates read a phantom push. That phantom opened more columns, and through their shared
    row channel the pressed pin drained into a neighbour and fell to its bottom stop within
    the 20 s. A push by force now has to sink its pin as a finger does first."""
    base = Device.simulated().params
    dev = Device.simulated(5, 5, seed=0, twin_overrides={
        "pin.leakage_m3_per_pa_s": 10 * base["pin"]["leakage_m3_per_pa_s"]})
    dev.display(np.full((5, 5), 0.02))
    dev.set_mode("rigid")
    dev.run(1.0)
    dev.clear_recording()
    dev.set_environment((2, 2), "hand", force=([0.0, 0.05], [0.0, 0.2]))
    dev.run(20.0)
    rec = dev.recording()
    assert rec["true_height_m"][:, 12].min() > 0.018, rec["true_height_m"][:, 12].min()
    others = np.delete(rec["hot_area"] > 0.5, 12, axis=1)
    assert not others.any(), np.flatnonzero(others.any(axis=0))


@pytest.mark.parametrize("leak_factor, push_n", [(10.0, 0.2), (1.0, 0.15)])
def test_a_slow_press_is_sensed_early_left_alone_and_ended_by_the_lift_after_a_long_hold(leak_factor, push_n):
    """A push growing over 4 s (the pin sinks ≈0.1 mm/s into its adapter, as slowly as the leak
    drifts on a unit leaking ten times the device file's), then held 30 s, in the rigid mode:
    it is sensed before the push reaches 0.1 N, the drift maintenance never lifts the pin while
    the light touch lasts (the rigid hold, which takes it by the 0.25 N rule, holds it at the
    shape), and the lift after the long hold ends the touch within a second (the pin springs
    back by its adapter's compression, whatever the leak took meanwhile)."""
    base = Device.simulated().params
    dev = Device.simulated(5, 5, seed=0, twin_overrides={
        "pin.leakage_m3_per_pa_s": leak_factor * base["pin"]["leakage_m3_per_pa_s"]})
    dev.display(np.full((5, 5), 0.02))
    dev.set_mode("rigid")
    dev.run(1.5)
    dev.configure_recording(channels=["touch_sensed", "hot_area"], window_s=40.0)
    dev.clear_recording()
    dev.set_environment((2, 2), "hand", force=([0.0, 4.0], [0.0, push_n]))
    dev.run(34.0)
    rec = dev.recording()
    sensed, hot = rec["touch_sensed"][:, 12] > 0.5, rec["hot_area"][:, 12] > 0.5
    assert sensed.any(), "the slow press was never sensed"
    first = int(np.argmax(sensed))
    assert rec["contact_force_n"][first, 12] < 0.1, rec["contact_force_n"][first, 12]
    assert sensed[first:].all(), "the touch was let go while the finger stayed"
    light = slice(first, int(np.argmax(hot)) if hot.any() else None)
    h = rec["true_height_m"][light, 12]
    assert h.max() - h[0] < 0.1e-3, "the maintenance lifted the pin under the finger"
    dev.set_environment((2, 2), "free")
    dev.clear_recording()
    dev.run(1.0)
    assert not (dev.recording()["touch_sensed"][-200:, 12] > 0.5).any(), "the lift did not end the touch"
