"""`Device.calibrate` / `dclay calibrate`: each identified quantity against the twin's truth,
the calibrated file the loop reads, faults, and bad input."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

import digital_clay.calibrate as calibration
from digital_clay import Device
from digital_clay._devices import load_device
from digital_clay.cli import main
from digital_clay.experiments.unit_calibration import accuracy

#: An off-model unit: other pins (spread seed), friction and leakage off the file's.
OFF_MODEL = {"spread.seed": 99, "pin.coulomb_friction_n": 0.065, "pin.leakage_m3_per_pa_s": 3.9e-15}


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """One calibration of an off-model 5×5 twin, written to a file."""
    dev = Device.simulated(5, 5, seed=0, twin_overrides=OFF_MODEL)
    path = tmp_path_factory.mktemp("unit") / "unit.toml"
    cal = dev.calibrate(out=path)
    return dev, cal, path


def test_each_identified_value_is_near_the_twins_truth_within_its_stated_error(calibrated):
    dev, cal, _ = calibrated
    assert cal.faults == []
    acc = accuracy(cal, dev, OFF_MODEL)
    # Median relative error over the 25 pins, and the bound on the worst pin (fractions).
    bounds = {"coulomb_friction_n": (0.08, 0.3), "viscous_damping_n_s_per_m": (0.1, 0.35),
              "leakage_m3_per_pa_s": (0.06, 0.15), "opening_delay_s": (0.04, 0.1),
              "supply_discharge_coeff": (0.04, 0.1), "sink_discharge_coeff": (0.04, 0.1),
              "membrane_bulk_modulus_pa": (0.15, 0.3)}
    for key, (median, worst) in bounds.items():
        rel = acc[key]["relative_error"]
        assert rel["median"] <= median and rel["max"] <= worst, (key, rel)
        # The stated standard errors are honest: most pins within two of them of the truth.
        assert acc[key]["within_2_stderr"] >= 21, (key, acc[key])


def test_sensor_stops_and_duty_lines_are_measured(calibrated):
    dev, cal, _ = calibrated
    params = dev.params
    zero = np.array(cal.values["sensor_zero_count"])
    top = np.array(cal.values["sensor_top_count"])
    span = params["pin"]["stroke_m"] / params["sensor"]["resolution_m"]
    assert np.all(np.abs(zero - params["sensor"]["zero_count"]) < 0.25)
    assert np.all(np.abs(top - zero - span) < 0.5)
    # The dead band: 10-20 % (the thesis' device), each pin its own.
    for key in ("up_offset", "down_offset"):
        offsets = np.array(cal.values[key])
        assert np.all((offsets > 0.10) & (offsets < 0.22)) and np.ptp(offsets) > 0.005, key
    # A row valve passes more with more pins open, and not N times more.
    up = np.array(cal.row_flow_up_m3_per_s)
    assert cal.row_flow_open_pins == [1, 2, 3, 4, 5]
    assert np.all(np.diff(up, axis=1) > 0) and np.all(up[:, -1] < 1.3 * up[:, 0])
    assert abs(cal.supply["regulator_pressure_pa"] - params["supply"]["supply_pressure_pa"]) < 3e3
    assert 60 <= cal.device_time_s <= 200


def test_the_calibrated_file_is_what_the_controllers_read(calibrated):
    dev, cal, path = calibrated
    params = load_device(path)
    section = params["calibration"]
    assert section["rows"] == 5 and section["routine_version"] == calibration.ROUTINE_VERSION
    assert section["coulomb_friction_n"] == pytest.approx(cal.values["coulomb_friction_n"], rel=1e-5)
    assert params["feedforward"]["up_offset"] == pytest.approx(cal.values["up_offset"], rel=1e-5)
    assert re.search(r"^taken = \"\d{4}-\d\d-\d\dT", path.read_text(), re.M)
    # The controllers on the calibrated file, the twin on the unit: the twin is untouched by it.
    unit = Device.simulated(5, 5, device=str(path), twin="gt-5x5", twin_overrides=OFF_MODEL)
    assert unit.pin_models == dev.pin_models
    unit.display(np.full((5, 5), 0.03))
    unit.set_environment((2, 2), "hand", force=0.3)
    unit.run(2.0)
    estimate = unit.snapshot()["signals"]["force_estimate_ekf_n"]
    assert np.all(np.isfinite(estimate))


def test_a_pin_that_cannot_cross_its_stroke_is_reported_and_the_others_calibrated(tmp_path):
    dev = Device.simulated(5, 5, seed=1)
    # A stuck pin: a rigid stop 5 mm up keeps it from the stroke's middle.
    dev.set_environment((3, 1), "stop", height=0.005)
    cal = dev.calibrate(leak_hold_s=4.0)
    assert {f.pin for f in cal.faults} == {(3, 1)}
    assert all("did not" in f.reason or "lifted" in f.reason for f in cal.faults)
    path = calibration.write_calibrated(cal, "gt-5x5", tmp_path / "unit.toml", "test")
    section = load_device(path)["calibration"]
    i = 3 + 5 * 1
    assert section["faulty_pins"] == [[3, 1]]
    # The stuck pin keeps the nominal values, with an infinite error; the others are measured.
    assert section["coulomb_friction_n"][i] == pytest.approx(0.05)
    # (an infinite error reads back as None through the parameters' JSON)
    assert section["coulomb_friction_n_stderr"][i] in (None, math.inf)
    assert math.isfinite(section["coulomb_friction_n_stderr"][i + 1])


def test_an_interrupted_calibration_leaves_the_device_safe_and_the_old_file_whole(tmp_path, monkeypatch):
    path = tmp_path / "unit.toml"
    path.write_text("the previous file\n")
    dev = Device.simulated(5, 5, seed=0)
    calls = {"n": 0}
    real = calibration._column

    def interrupted(*args, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(calibration, "_column", interrupted)
    with pytest.raises(KeyboardInterrupt):
        dev.calibrate(out=path)
    assert path.read_text() == "the previous file\n"
    assert list(tmp_path.iterdir()) == [path]
    snap = dev.snapshot()
    assert not np.any(snap["column_open"]) and not np.any(snap["row_duty"])
    assert math.isnan(snap["supply_target_pa"])


def _edited(path, tmp_path, pattern, replacement):
    """The calibrated file with one line of its [calibration] section changed."""
    head, sep, section = path.read_text().partition("[calibration]\n")
    text = head + sep + re.sub(pattern, replacement, section, count=1, flags=re.M)
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    return bad


def test_a_calibration_of_another_unit_or_routine_or_out_of_range_is_refused(calibrated, tmp_path):
    _, _, path = calibrated
    cases = [
        (r"^rows = 5$", "rows = 4", "a calibration of another unit"),
        (r"^routine_version = \d+$", "routine_version = 99", "another version of the routine"),
        (r"^coulomb_friction_n = \[[^,]+", "coulomb_friction_n = [-1.0", "calibration.coulomb_friction_n[0]"),
        (r"^leakage_m3_per_pa_s = \[[^,]+,", "leakage_m3_per_pa_s = [", "leakage_m3_per_pa_s` has 24 values"),
    ]
    for pattern, replacement, message in cases:
        bad = _edited(path, tmp_path, pattern, replacement)
        with pytest.raises(ValueError, match=re.escape(message)):
            load_device(bad)
        with pytest.raises(ValueError, match=re.escape(message)):
            Device.simulated(5, 5, device=str(bad))


def test_dclay_calibrate_writes_a_device_file_for_an_off_model_twin(tmp_path, capsys):
    out = tmp_path / "unit.toml"
    code = main(["calibrate", "--device", "gt-5x5", "--out", str(out), "--twin-set", "spread.seed=7",
                 "--twin-set", "valve.opening_delay_s=0.0015", "--leak-hold-s", "3", "--quiet"])
    assert code == 0
    said = capsys.readouterr().out
    assert "wrote" in said and "device time" in said
    delays = np.array(load_device(out)["calibration"]["opening_delay_s"])
    # The twin's valves pull in 20 % later than the file says: the calibration sees it.
    assert 1.35e-3 < np.median(delays) < 1.65e-3
    assert main(["calibrate", "--device", "gt-5x5", "--out", str(tmp_path / "x.txt")]) == 2
    assert main(["calibrate", "--device", "gt-5x5", "--out", str(out), "--twin-set", "nokey"]) == 2


def test_the_planned_refresh_plans_on_the_units_own_row_flows(calibrated):
    from digital_clay import refresh_bound, shapes

    _, _, path = calibrated
    params = load_device(path)
    flows = refresh_bound.calibrated_row_flows(params, 5, 5)
    assert [f.open_pins for f in flows] == [1, 2, 3, 4, 5]
    # Measured on the unit at the duty limit: near what the nominal twin's row passes, and more
    # with more pins open.
    nominal = refresh_bound.row_flows("gt-5x5", cols=5)
    for mine, model in zip(flows, nominal):
        assert mine.up_m3_per_s == pytest.approx(model.up_m3_per_s, rel=0.15)
    assert all(a.up_m3_per_s < b.up_m3_per_s for a, b in zip(flows, flows[1:]))
    assert refresh_bound.calibrated_row_flows(params, 4, 5) is None
    assert refresh_bound.calibrated_row_flows(load_device("gt-5x5"), 5, 5) is None
    # A planned refresh on the unit's own flows ends on the shape (the grouped correction's
    # tolerance, a count beside) about as fast as one planned on the model's.
    times = []
    for device in (str(path), "gt-5x5"):
        unit = Device.simulated(5, 5, device=device, twin="gt-5x5", twin_overrides=OFF_MODEL)
        result = unit.display(shapes.sphere_cap(5, 5), schedule="planned")
        assert result["max_error_m"] <= 0.75e-3 + 1e-12
        times.append(result["seconds"])
    assert times[0] <= 1.25 * times[1], times
