"""The surface level on the 5×5 twin: displaying shapes through the matrix drive."""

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
    # Held at the duty limit, the pin pushes back with what its hydraulics give (≈0.8 N) and
    # gives way beyond; the EKF reads that force, the pin returns to the shape after the lift.
    for p in (medium, deep):
        assert 0.6 < p["true_force_n"] < 1.0
        assert abs(p["ekf_n"] - p["true_force_n"]) < 0.05
        assert p["back_within_mm"] < 0.3
    assert light["sink_mm"] < medium["sink_mm"] < deep["sink_mm"]
    assert (tmp_path / "press.png").stat().st_size > 20_000
