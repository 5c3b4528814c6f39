"""The surface level on the 5×5 twin: displaying shapes through the matrix drive."""

import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

from digital_clay import Device, shapes

SHAPES = {"sphere cap": shapes.sphere_cap(5, 5), "random": shapes.random(5, 5, seed=1),
          "saddle": shapes.saddle(5, 5), "ramp": shapes.ramp(5, 5), "checkerboard": shapes.checkerboard(5, 5)}


def test_a_sphere_cap_is_displayed_within_half_a_millimetre_and_read_back(tmp_path):
    dev = Device.simulated(rows=5, cols=5, seed=0)
    target = shapes.sphere_cap(5, 5)
    result = dev.display(target)
    truth = dev.truth().height_m
    assert np.max(np.abs(truth - target)) <= 0.5e-3
    # Read back through the sensors (0.25 mm quantisation, noise).
    assert np.max(np.abs(dev.shape() - target)) <= 0.75e-3
    assert result["max_error_m"] <= 0.75e-3 and 0 < result["seconds"] < 10
    # The displayed shape as a CAD solid.
    path = shapes.to_stl(dev.shape(), pitch=0.01, path=tmp_path / "cap.stl")
    mesh = trimesh.load(path)
    assert mesh.is_watertight and mesh.volume > 0
    # Sealed, the shape holds.
    dev.run(1.0)
    assert np.max(np.abs(dev.truth().height_m - target)) <= 0.5e-3


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_the_grouped_schedule_beats_column_by_column(name):
    times, errors = {}, {}
    for schedule in ("column", "grouped"):
        dev = Device.simulated(rows=5, cols=5, seed=0)
        times[schedule] = dev.display(SHAPES[name], schedule=schedule)["seconds"]
        errors[schedule] = np.max(np.abs(dev.truth().height_m - SHAPES[name]))
    assert times["grouped"] < times["column"], times
    assert errors["grouped"] <= 0.5e-3, errors


@pytest.mark.parametrize("heights, words", [
    (np.zeros((4, 5)), "shape (5, 5)"),
    (np.full((5, 5), np.nan), "NaN"),
    (np.full((5, 5), 0.06), "[0, 0.048]"),
])
def test_display_rejects_bad_shapes_and_keeps_the_surface(heights, words):
    dev = Device.simulated(rows=5, cols=5, seed=0)
    dev.display(shapes.plane(5, 5, 0.01))
    before = dev.truth().height_m
    with pytest.raises(ValueError) as err:
        dev.display(heights)
    assert words in str(err.value)
    assert np.array_equal(dev.truth().height_m, before)


def test_display_can_clip_and_says_so():
    dev = Device.simulated(rows=5, cols=5, seed=0)
    result = dev.display(np.full((5, 5), 0.06), clip=True)
    assert result["clipped"] == 25 and np.all(result["target_m"] == 0.048)
    event = dev.recording().meta["events"][-1]
    assert event["event"] == "display" and event["clip"] and event["pins_clipped"] == 25
    with pytest.raises(ValueError, match="schedule"):
        dev.display(shapes.plane(5, 5), schedule="fast")


def test_a_100x100_array_runs():
    dev = Device.simulated(rows=100, cols=100, seed=0)
    dev.open_loop(row_duty=[0.5] * 100, column_open=[c % 2 == 0 for c in range(100)])
    dev.run(0.03)
    h = dev.truth().height_m
    assert h.shape == (100, 100) and np.all(np.isfinite(h))
    assert h[:, 0].mean() > h[:, 1].mean()  # open columns rise, sealed ones hold


def test_a_fingertip_on_the_displayed_surface_is_held_and_its_force_read(tmp_path):
    from digital_clay.experiments import press

    m = press.run(tmp_path, seed=0, show_progress=False, depths_m=(0.5e-3, 2e-3, 4e-3))
    light, medium, deep = m["presses"]
    assert not light["hot_area"] and medium["hot_area"] and deep["hot_area"]
    # Held at the duty limit, the pin pushes back with what its hydraulics give (≈0.8 N); the
    # fingertip holds it deeper, so the rigid hold seals it under the finger. The EKF reads
    # that force (a sealed pin's within 0.1 N), the pin returns to the shape after the lift.
    for p in (medium, deep):
        assert 0.6 < p["true_force_n"] < 1.0
        assert abs(p["ekf_n"] - p["true_force_n"]) < 0.1
        assert p["back_within_mm"] < 0.3
    assert light["sink_mm"] < medium["sink_mm"] < deep["sink_mm"]
    assert (tmp_path / "press.png").stat().st_size > 20_000


def _held_shape(device=None, minutes=3.0, leak_factor=10.0):
    """The sphere cap held for ``minutes`` on a 5×5 twin whose pins leak ``leak_factor`` times
    the device file's (the drift of an hour in a few minutes): ch7-surface's steady-state run."""
    from digital_clay.experiments.ch7_surface import false_contacts

    params = Device.simulated().params
    leak = {"pin.leakage_m3_per_pa_s": params["pin"]["leakage_m3_per_pa_s"] * leak_factor}
    r = false_contacts(0, minutes * 60.0, device=device, sample_s=2.0, twin_overrides=leak)
    return r["max_drift_mm"] * 1e-3, r


def test_a_displayed_shape_keeps_within_tolerance_by_refreshing_drifted_columns(tmp_path):
    worst, activity = _held_shape()
    assert worst < 0.5e-3, f"the shape drifted {worst * 1e3:.2f} mm"
    assert activity["maintenances"] > 0 and activity["column_switches"] >= 2 * activity["maintenances"], activity
    # Without maintenance the same leak takes the shape out of its tolerance (until pins sink far
    # enough for the hot-area processor to take them for touched and hold them).
    text = (Path(__file__).parents[1] / "devices" / "gt-5x5.toml").read_text()
    off = tmp_path / "no-maintenance.toml"
    off.write_text(re.sub(r"(?m)^maintain_threshold_m = .*$", "maintain_threshold_m = 0.0", text))
    drift, idle = _held_shape(device=str(off))
    assert drift > 0.75e-3 and idle["maintenances"] == 0, (drift, idle)


def test_a_touch_in_progress_is_not_disturbed_by_maintenance():
    # Pins leaking three times the device file's: in the 40 s a finger rests on the cap the
    # untouched columns drift past the maintenance threshold, yet no pass starts until it lifts.
    params = Device.simulated().params
    leak = {"pin.leakage_m3_per_pa_s": params["pin"]["leakage_m3_per_pa_s"] * 3.0}
    dev = Device.simulated(rows=5, cols=5, twin_overrides=leak)
    dev.set_mode("rigid")
    target = shapes.sphere_cap(5, 5)
    dev.display(target)
    dev.set_recording(False)
    dev.press((2, 2), 0.5, height=target[2, 2] - 0.002)
    dev.run(0.5)
    before = dev.counters()["maintenances"]
    dev.run(40.0)
    assert dev.counters()["maintenances"] == before, "no maintenance pass while the surface is touched"
    dev.set_environment((2, 2), "free")
    dev.run(40.0)
    assert dev.counters()["maintenances"] > before, "the passes resume once the touch is over"
    assert np.abs(dev.truth().height_m - target).max() < 0.5e-3


def test_an_animation_is_played_at_the_rate_the_matrix_drive_allows():
    dev = Device.simulated(rows=5, cols=5)
    ys, xs = np.mgrid[0:5, 0:5]
    frames = np.stack([0.024 + 0.004 * np.sin(2 * np.pi * (xs / 4.0 - 0.3 * k)) for k in range(3)])
    dev.display(frames[0])
    dev.clear_recording()
    start = dev.time
    slow = dev.play_shapes(frames, fps=1.0)
    assert slow["complete"] == 3 and slow["achieved_fps"] == pytest.approx(1.0)
    assert all(0 < s < 1.0 for s in slow["refresh_s"]) and slow["rms_error_m"] < 3e-3
    assert dev.time == pytest.approx(start + 3.0, abs=2e-3), "the animation lasts its frames' time"
    # 30 fps is beyond the matrix drive: frames are superseded, none complete.
    fast = dev.play_shapes(np.repeat(frames, 10, axis=0), fps=30.0)
    assert fast["complete"] < fast["frames"] // 3


@pytest.mark.parametrize("frames, words", [
    (np.zeros((2, 4, 5)), "frames of 5 rows × 5 columns"),
    (np.zeros((0, 5, 5)), "one or more frames"),
    (np.full((1, 5, 5), np.nan), "finite"),
])
def test_play_shapes_refuses_bad_frames_before_anything_moves(frames, words):
    dev = Device.simulated(rows=5, cols=5)
    t0 = dev.time
    with pytest.raises(ValueError, match=re.escape(words)):
        dev.play_shapes(frames, fps=2.0)
    with pytest.raises(ValueError, match="fps"):
        dev.play_shapes(np.zeros((1, 5, 5)), fps=0.0)
    assert dev.time == t0


def test_per_pin_valves_refresh_a_shape_several_times_faster_than_the_matrix_drive():
    from digital_clay.experiments.ch7_surface import per_pin_device

    target = shapes.sphere_cap(5, 5)
    matrix = Device.simulated(rows=5, cols=5)
    per_pin = per_pin_device()
    t_matrix = matrix.display(target)["seconds"]
    t_pin = per_pin.display(target.reshape(25, 1))["seconds"]
    assert t_matrix > 2.5 * t_pin, (t_matrix, t_pin)
    assert np.abs(per_pin.truth().height_m.reshape(5, 5) - target).max() < 0.5e-3


@pytest.mark.parametrize("schedule", ["gradual", "approximate-gradual"])
def test_the_gradual_schedules_show_the_shape_with_smaller_steps_between_neighbours(schedule):
    from digital_clay.experiments.ch7_surface import smoothness

    target = shapes.sphere_cap(5, 5)
    steps = {}
    for s in ("grouped", schedule):
        dev = Device.simulated(rows=5, cols=5)
        start = dev.truth().height_m
        r = dev.display(target, schedule=s)
        assert np.abs(dev.truth().height_m - target).max() < 0.5e-3, s
        steps[s] = smoothness(dev.recording(), start, target, 5)["neighbour_step_beyond_m"]
        assert r["seconds"] > 0
    assert steps[schedule] < 0.5 * steps["grouped"], steps
    with pytest.raises(ValueError, match="approximate-gradual"):
        Device.simulated(rows=5, cols=5).display(target, schedule="levels")


def test_a_refresh_a_touch_interrupts_stays_busy_and_finishes_after_it():
    """A hand pressing a pin of a column already refreshed halts the refresh (thesis 7.3.2):
    the device stays busy (a display waits) through the touch, and the refresh resumes and
    finishes once the hand has gone; STOP ALL ends a halted refresh."""
    for stop in (False, True):
        dev = Device.simulated(rows=5, cols=5, seed=0)
        dev.set_recording(False)
        target = shapes.sphere_cap(5, 5)
        dev._rt.display_queued(target.ravel().tolist(), "grouped")
        was_open = False
        for _ in range(200):
            dev.run(0.01)
            open_now = bool(dev.snapshot()["column_open"][0])
            if was_open and not open_now:
                break
            was_open |= open_now
        assert was_open and dev.snapshot()["busy"], "column 0 refreshed, the refresh goes on"
        dev.set_environment((0, 2), "hand", force=0.6)
        dev.run(0.5)
        assert dev.counters()["hot_areas"] == 1
        assert dev.snapshot()["busy"], "halted by the touch, the refresh is still to finish"
        if stop:
            dev.stop_all()
            dev.run(0.05)
            assert not dev.snapshot()["busy"], "STOP ALL ends it"
            continue
        dev.set_environment((0, 2), "free")
        for _ in range(100):
            dev.run(0.1)
            if not dev.snapshot()["busy"]:
                break
        assert not dev.snapshot()["busy"], "resumed and finished"
        assert np.abs(dev.truth().height_m - target).max() < 0.5e-3


def test_the_planned_schedule_follows_its_plan_and_ends_on_the_shape():
    target = shapes.sphere_cap(5, 5)
    dev = Device.simulated(rows=5, cols=5)
    r = dev.display(target, schedule="planned")
    assert np.abs(dev.truth().height_m - target).max() < 0.5e-3
    event = dev.recording().meta["events"][-1]
    assert event["schedule"] == "planned" and event["phases"] >= 2
    # The first phase opens the plan's widest set of columns, all moving at once.
    rec = dev.recording()
    h = rec["true_height_m"].reshape(len(rec), 5, 5)
    moving = np.abs(np.diff(h, axis=0)).max(axis=1) > 1e-5  # (ticks, cols): a column's pins move
    first = moving[np.argmax(moving.any(axis=1))]
    assert first.sum() >= 3, first
    # Shown again, only what the sensor sees off the shape is planned: a tenth of the time.
    again = dev.display(target, schedule="planned")
    assert again["seconds"] < 0.1 * r["seconds"] and np.abs(dev.truth().height_m - target).max() < 0.5e-3
    # The plan tries every set of columns: refused on a wider array, with what to use instead.
    with pytest.raises(ValueError, match="at most 8 columns.*grouped"):
        Device.simulated(rows=2, cols=9).display(np.full((2, 9), 0.01), schedule="planned")


def test_a_refresh_cut_off_by_its_timeout_says_so():
    dev = Device.simulated(3, 3)
    with pytest.warns(RuntimeWarning, match=r"did not finish within timeout_s = 0.05 s .* mm off"):
        r = dev.display(np.full((3, 3), 0.03), timeout_s=0.05)
    assert r["done"] is False and r["max_error_m"] > 0.01
    finished = dev.display(np.full((3, 3), 0.03))
    assert finished["done"] is True


def test_the_default_refresh_timeout_grows_with_the_columns():
    assert Device.simulated(5, 5).display_timeout_s() == 60.0
    assert Device.simulated(2, 30).display_timeout_s() == 110.0
