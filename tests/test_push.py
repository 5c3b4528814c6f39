"""A push through the supply line (``Device.push``): the remote end of a link presses what is
on a pin with a force set by the line's pressure. Checked on the twin against its own contact
force (the environment's truth), with the twin's friction as the controllers assume it and off
it, and for bad input."""

import numpy as np
import pytest

from digital_clay.device import Device
from digital_clay.net import force

PLANE_M = 0.020
PIN = (2, 2)


def _pushed(k: float, forces, friction_scale: float = 1.0, seed: int = 1):
    """Push PIN of a twin showing a 20 mm plane into a spring of ``k`` N/m engaged at the
    plane with each force (N) in turn, rising; per force: the line's force on the pin, the
    twin's contact force, the measured height (means of the last 0.2 s of 1.2 s)."""
    base = Device.simulated().params["pin"]["coulomb_friction_n"]
    dev = Device.simulated(5, 5, seed=seed, twin_overrides={"pin.coulomb_friction_n": base * friction_scale})
    dev.display(np.full((5, 5), PLANE_M))
    dev.set_environment(PIN, "spring", stiffness=k, engage_height=PLANE_M)
    x, y = PIN
    rows, others = [], []
    for f in forces:
        dev.push(PIN, f)
        samples = []
        for i in range(120):
            dev.run(0.01)
            snap = dev.snapshot()
            if i >= 100:
                samples.append((snap["signals"]["push_force_n"][y, x], dev.truth().contact_force_n[y, x],
                                snap["heights_m"][y, x]))
            heights = dev.truth().height_m.copy()
            heights[y, x] = PLANE_M
            others.append(np.abs(heights - PLANE_M).max())
        rows.append(np.mean(samples, axis=0))
    return dev, np.array(rows), max(others)


@pytest.mark.parametrize("k, friction_scale", [(60.0, 1.0), (200.0, 1.0), (60.0, 1.3), (200.0, 1.3)])
def test_a_push_presses_the_spring_with_the_force_asked_and_its_line_force_gives_the_stiffness(k, friction_scale):
    """The twin's contact force is the force asked within the friction band (0.05 N), the
    line's force less the friction is the contact force within it too, the stiffness fitted
    from the line's force (``EnvironmentEstimator``) is within 8 % of the spring and its contact
    height within the friction band's reach (``friction / k``: a pin stalls anywhere in it) and
    a sensor count, and no other pin leaves the plane by more than the refresh tolerance.
    With the twin's friction 30 % off the controllers' the same bounds hold."""
    forces = [0.1, 0.2, 0.3, 0.4, 0.5]
    dev, rows, others = _pushed(k, forces, friction_scale)
    line, true, height = rows.T
    friction = dev.params["pin"]["coulomb_friction_n"]
    assert np.all(np.isfinite(line)), "the line's force is given while the pin is pushed"
    assert np.abs(true - forces).max() <= friction * friction_scale, (true, forces)
    assert np.abs(line - friction - true).max() <= friction * friction_scale, (line, true)
    est = force.EnvironmentEstimator(friction, dev.params["pin"]["stroke_m"])
    for f, h in zip(line, height):
        for _ in range(10):
            est.add(PIN, h, f, 0.0)
    assert est.update(PIN)
    assert est.stiffness(PIN) == pytest.approx(k, rel=0.08)
    (model,) = est.models(np.full((5, 5), PLANE_M))
    assert abs(model.contact_m) < friction * friction_scale / k + 0.25e-3
    assert others < 0.5e-3, f"another pin left the plane by {others * 1e3:.2f} mm"


def test_the_end_of_a_push_refreshes_the_pin_back_to_the_shape():
    dev, _, _ = _pushed(60.0, [0.4])
    assert dev.snapshot()["heights_m"][2, 2] > PLANE_M + 5e-3
    dev.end_push()
    dev.run(2.0)
    assert np.isnan(dev.snapshot()["signals"]["push_force_n"]).all()
    assert np.abs(dev.truth().height_m - PLANE_M).max() < 0.5e-3


@pytest.mark.parametrize("pin, f, match", [((2, 2), float("nan"), "push force"), ((2, 2), -0.1, "push force"),
                                           ((2, 2), 5.0, "push force"), ((7, 2), 0.2, "outside")])
def test_a_bad_push_is_refused_with_what_is_allowed_and_the_shape_stays(pin, f, match):
    dev = Device.simulated(5, 5, seed=0)
    dev.display(np.full((5, 5), PLANE_M))
    with pytest.raises(ValueError, match=match):
        dev.push(pin, f)
    dev.run(0.5)
    assert np.isnan(dev.snapshot()["signals"]["push_force_n"]).all()
    assert np.abs(dev.truth().height_m - PLANE_M).max() < 0.5e-3
    assert 0.5 < dev.push_limits["max_force_n"] < 1.0


def test_a_push_needs_a_shape_on_display():
    dev = Device.simulated(5, 5, seed=0)
    with pytest.raises(ValueError, match="shape on display"):
        dev.push(PIN, 0.2)


def test_a_push_on_a_lost_pump_ends_counted_and_the_pins_stay():
    """With the pump lost the push cannot press anything: the device ends it (counted in
    ``push_failures``), publishes no line force, and every pin stays at the shape."""
    dev = Device.simulated(5, 5, seed=0)
    dev.display(np.full((5, 5), PLANE_M))
    dev.set_pump_lost(True)
    dev.run(1.0)
    dev.push(PIN, 0.3)
    dev.run(3.0)
    assert dev.counters()["push_failures"] >= 1
    assert np.isnan(dev.snapshot()["signals"]["push_force_n"]).all()
    assert np.abs(dev.truth().height_m - PLANE_M).max() < 0.5e-3
