"""Each pin's model followed in use (the loop's tracking stage, `Device.model_tracking`,
`Device.recalibrate_pins`): a calibrated unit that changes is found out by ordinary use, an
unchanged one raises no alarm, and a recalibration in service clears what it found."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from digital_clay import Device
from digital_clay._devices import load_device_text, with_overrides
from digital_clay.experiments import model_tracking as mt

#: The unit: another spread, friction and leakage off the device file's.
UNIT = {"spread.seed": 99, "pin.coulomb_friction_n": 0.065, "pin.leakage_m3_per_pa_s": 3.9e-15}


@pytest.fixture(scope="module")
def unit(tmp_path_factory):
    """The unit calibrated, and the twin of the same unit after the changes of
    :data:`~digital_clay.experiments.model_tracking.CHANGES`."""
    folder = tmp_path_factory.mktemp("tracking")
    calibrated = folder / "unit.toml"
    Device.simulated(5, 5, twin_overrides=UNIT).calibrate(out=calibrated)
    truth = Device.simulated(5, 5, twin_overrides=UNIT)
    text, _ = load_device_text("gt-5x5")
    changed = folder / "changed.toml"
    zero = truth.params["sensor"]["zero_count"]
    changed.write_text(mt.changed_twin(with_overrides(text, UNIT), truth.pin_models, zero))
    return calibrated, changed, zero


def _used(device: str, twin: str, cycles: int, **kw) -> Device:
    dev = Device.simulated(5, 5, device=device, twin=twin, seed=1, **kw)
    dev.set_recording(False)
    mt.use(dev, np.random.default_rng(0), cycles=cycles)
    return dev


@pytest.fixture(scope="module")
def changed_in_use(unit):
    calibrated, changed, _ = unit
    return _used(str(calibrated), str(changed), 6)


def test_ordinary_use_flags_the_changed_leak_and_zero_and_nothing_unchanged(unit, changed_in_use):
    _, changed, zero = unit
    tracking = changed_in_use.model_tracking()
    flags = tracking.drifted_pins
    assert "leakage" in flags.get((1, 3), []) and "sensor zero" in flags.get((3, 1), []), flags
    expected = {pin: q for pin, (*_, q) in mt.CHANGES.items()}
    false = {pin: [q for q in names if expected.get(pin) != q] for pin, names in flags.items()}
    assert not any(false.values()), false
    # What was flagged is what the twin does: the leak within 20 % of the truth, the zero
    # within a fifth of a count.
    truth = Device.simulated(5, 5, device=str(changed)).pin_models
    leak = tracking.quantities["leakage"].tracked[3, 1]
    assert leak == pytest.approx(truth[1 + 5 * 3]["leakage"], rel=0.2)
    assert tracking.quantities["sensor zero"].tracked[1, 3] == pytest.approx(zero + 6.0, abs=0.2)
    message = tracking.message(1, 3)
    assert "leakage" in message and "calibrated" in message and "×" in message, message


def test_friction_tracking_follows_the_truth_over_every_pin(unit, changed_in_use):
    _, changed, _ = unit
    truth = np.array([m["coulomb"] for m in Device.simulated(5, 5, device=str(changed)).pin_models]).reshape(5, 5)
    tracked = changed_in_use.model_tracking().quantities["friction"].tracked
    err = np.abs(tracked - truth)
    assert np.isfinite(tracked).sum() >= 23, tracked
    assert np.nanmedian(err) < 0.008 and np.nanmax(err) < 0.035, np.round(err, 3)
    # The pin whose friction rose 60 % is tracked within 15 % of its new value.
    assert tracked[2, 2] == pytest.approx(truth[2, 2], rel=0.15)


def test_the_unchanged_unit_raises_no_alarm(unit):
    calibrated, _, _ = unit
    dev = Device.simulated(5, 5, device=str(calibrated), twin="gt-5x5", twin_overrides=UNIT, seed=1)
    dev.set_recording(False)
    mt.use(dev, np.random.default_rng(3), cycles=6)
    tracking = dev.model_tracking()
    assert tracking.calibrated and tracking.drifted_pins == {}
    # Every pin's leak was measured while it held its shapes.
    assert np.isfinite(tracking.quantities["leakage"].tracked).all()


def test_recalibration_in_service_clears_the_flags_and_keeps_the_shape(unit):
    calibrated, changed, zero = unit
    dev = _used(str(calibrated), str(changed), 6)
    shape = np.full((5, 5), 0.02)
    dev.display(shape)
    dev.run(1.0)
    before = dev.truth().height_m.reshape(5, 5)
    # The pin whose sensor reads 6 counts high stands 1.5 mm low.
    assert before[1, 3] == pytest.approx(0.02 - 6 * 0.25e-3, abs=0.4e-3)
    taken = dev.recalibrate_pins()
    assert taken[(1, 3)].keys() == {"leakage"} and taken[(3, 1)].keys() == {"sensor zero"}, taken
    # At once its reading is its true height; the surface's upkeep then lifts it to the shape.
    dev.run(0.001)
    assert dev.read().heights_m[1, 3] == pytest.approx(before[1, 3], abs=0.4e-3)
    dev.run(0.5)
    after = dev.truth().height_m.reshape(5, 5)
    assert after[1, 3] == pytest.approx(0.02, abs=0.5e-3)
    others = np.ones((5, 5), bool)
    others[1, 3] = False
    assert np.abs(after - before)[others].max() <= 0.5e-3
    bands = dev.model_tracking().quantities
    assert bands["sensor zero"].calibrated[1, 3] == pytest.approx(zero + 6.0, abs=0.2)
    mt.use(dev, np.random.default_rng(5), cycles=4)
    flags = dev.model_tracking().drifted_pins
    assert "leakage" not in flags.get((1, 3), []) and "sensor zero" not in flags.get((3, 1), []), flags
    # The pin whose zero moved now reaches its bottom target like the others.
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        result = dev.display(np.zeros((5, 5)))
    assert result["done"]
    assert any(e["event"] == "pin_recalibrated" for e in dev.recording().meta["events"])


def test_an_uncalibrated_unit_is_tracked_and_never_judged():
    dev = Device.simulated(5, 5, twin_overrides={"pin.leakage_m3_per_pa_s": 3e-14}, seed=1)
    dev.set_recording(False)
    mt.use(dev, np.random.default_rng(0), cycles=2)
    tracking = dev.model_tracking()
    assert not tracking.calibrated
    leak = tracking.quantities["leakage"]
    assert np.isinf(leak.band).all() and np.isfinite(leak.tracked).all()
    # Ten times the file's leak is seen, and not judged (there is no band to leave).
    assert np.median(leak.tracked) > 5 * dev.params["pin"]["leakage_m3_per_pa_s"]
    assert tracking.drifted_pins == {}
    assert "no calibration" in leak.describe(0, 0)


def test_bad_recalibrations_are_refused_naming_what_and_the_range(unit):
    calibrated, _, _ = unit
    dev = Device.simulated(5, 5, device=str(calibrated), twin="gt-5x5", twin_overrides=UNIT)
    for kw, words in (({"coulomb_n": -0.1}, "Coulomb friction (N)"), ({"leakage_m3_per_pa_s": math.inf}, "leakage"),
                      ({"sensor_zero_count": 1e6}, "sensor zero (counts)")):
        with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)")) as err:
            dev._rt.recalibrate_pin(0, **kw)
        assert "[" in str(err.value)
    with pytest.raises(ValueError, match="outside 0..25"):
        dev._rt.recalibrate_pin(25, coulomb_n=0.05)
    with pytest.raises(ValueError, match="at least one of"):
        dev._rt.recalibrate_pin(0)
    with pytest.raises(ValueError, match="'drifted' or 'measured'"):
        dev.recalibrate_pins(quantities="all")
    with pytest.raises(ValueError):
        dev.recalibrate_pins(pins=[(7, 0)])
    # Nothing measured yet: nothing taken, nothing changed.
    assert dev.recalibrate_pins(pins=[(0, 0)], quantities="measured") == {}


def test_tracking_is_readable_while_the_loop_runs_on_the_wall_clock(unit):
    calibrated, changed, _ = unit
    dev = Device.simulated(5, 5, device=str(calibrated), twin=str(changed))
    dev.start_realtime(seconds=5.0, record_seconds=1.0)
    try:
        dev.display(np.full((5, 5), 0.02))
        tracking = dev.model_tracking()
        assert set(tracking.quantities) == {"leakage", "friction", "sensor zero"}
        dev.recalibrate_pins(pins=[(0, 0)], quantities="measured")
    finally:
        dev.stop_realtime()


def test_a_calibration_of_a_recalibrated_unit_reads_each_zero_from_the_loop(unit):
    """Calibrating again a unit whose readings are already on calibrated (and recalibrated)
    zeros finds the sensor's true zero, not the file's plus a shift."""
    calibrated, changed, zero = unit
    dev = Device.simulated(5, 5, device=str(calibrated), twin=str(changed), seed=2)
    dev.recalibrate_pins(pins=[])  # nothing asked: nothing changes
    dev._rt.recalibrate_pin(8, sensor_zero_count=zero + 3.0)  # pin (3, 1) half way to its truth
    cal = dev.calibrate(leak_hold_s=4.0)
    assert cal.values["sensor_zero_count"][8] == pytest.approx(zero + 6.0, abs=0.25)
    others = [v for i, v in enumerate(cal.values["sensor_zero_count"]) if i != 8]
    assert np.allclose(others, zero, atol=0.25)
