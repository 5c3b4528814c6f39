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
              "membrane_bulk_modulus_pa": (0.05, 0.15)}
    for key, (median, worst) in bounds.items():
        rel = acc[key]["relative_error"]
        assert rel["median"] <= median and rel["max"] <= worst, (key, rel)
        # The stated standard errors are honest: most pins within two of them of the truth.
        assert acc[key]["within_2_stderr"] >= 21, (key, acc[key])
    # The membranes are matched a column's rows at a time on a reference twin of those pins: every
    # row as well as the first (the reference's pins past the first once ran on nominal values,
    # and rows 1-4 read 7-11 % off in the median against the first row's 2 %).
    membrane = np.abs(np.asarray(cal.values["membrane_bulk_modulus_pa"])
                      / OFF_MODEL.get("pin.membrane_bulk_modulus_pa", dev.params["pin"]["membrane_bulk_modulus_pa"]) - 1)
    assert np.all(np.median(membrane.reshape(dev.rows, dev.cols), axis=1) <= 0.06), membrane.reshape(dev.rows, dev.cols)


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
    # tolerance, a count beside) about as fast as one planned on the model's. One refresh's
    # time moves with the sensor's noise (1.7–2.3 s over five noise seeds on either file): the
    # medians over five are compared.
    times = {}
    for device in (str(path), "gt-5x5"):
        times[device] = []
        for seed in range(5):
            unit = Device.simulated(5, 5, device=device, twin="gt-5x5", twin_overrides=OFF_MODEL, seed=seed)
            result = unit.display(shapes.sphere_cap(5, 5), schedule="planned")
            assert result["max_error_m"] <= 0.75e-3 + 1e-12
            times[device].append(result["seconds"])
    assert np.median(times[str(path)]) <= 1.2 * np.median(times["gt-5x5"]), times


def test_the_routine_reports_its_device_time_by_stage(calibrated):
    _, cal, _ = calibrated
    stages = cal.stage_device_s
    assert set(stages) == {"row_flows", "park", "columns", "leak_wait", "supply"}
    # The membranes are matched on reference twins: every second of device time is a stage's
    # (but a tick of the safe state at the end).
    assert sum(stages.values()) == pytest.approx(cal.device_time_s, abs=2e-3)
    assert stages["columns"] > stages["row_flows"] > 0
    # The line runs' least measuring time is part of the columns' time, and most of it on the
    # 5×5 (its slow runs): the runs' approaches, their batches' waits and the other tests take
    # the rest.
    assert 0.4 * stages["columns"] < cal.window_device_s < stages["columns"]


def test_slow_runs_take_many_rows_at_once_and_fast_runs_few():
    model = calibration._Model.of(Device.simulated(1, 1).params)
    sizes = {duty: len(calibration._up_batches(100, model, duty)[0]) for duty in (0.2, 0.25, 0.4, 0.7, 1.0)}
    assert sizes[0.2] > sizes[0.25] > sizes[0.4] > sizes[0.7] >= sizes[1.0] >= 1, sizes
    for duty, size in sizes.items():
        # A batch stays within the source's flow for a pin running at the nominal line's speed.
        nominal = (duty - calibration.THESIS_LINE["up_offset"]) / calibration.THESIS_LINE["up_slope_s_per_m"]
        assert size * model.area * min(nominal, calibration.FULL_SPEED_M_PER_S) <= calibration.MAX_BATCH_FLOW_M3_PER_S


def test_a_line_run_stops_each_pin_past_its_end_and_lasts_as_long_as_its_slowest_pin():
    # Five pins of different friction and flows up at 0.4: each row valve is shut as soon as
    # its pin is past the run's end, so the fast pins stop near it instead of on the top stop
    # (where they went while the slowest was still rising), and the run ends with the slowest.
    dev = Device.simulated(5, 1, device="gt-5x5", seed=0)
    dev.set_recording(False)
    model = calibration._Model.of(dev.params)
    calibration._to_bottom(dev, np.ones(1, bool), 0.6)
    t, h, _ = calibration._travel(dev, model, np.arange(5), 0, 0.4, +1)
    end = calibration.SPEED_WINDOW_M[1] + calibration.SLOW_RUN_MARGIN_M
    reached = np.argmax(h >= end, axis=0)  # the first sample past the end, pin by pin
    assert np.all(h[-1] >= end) and np.all(h[-1] < end + 3e-3), h[-1]
    assert t[-1] - t[reached.max()] < 0.015
    assert np.ptp(reached) > 20, reached  # the pins arrived at different times


def test_a_column_of_many_rows_costs_a_few_times_a_column_of_five():
    # Device time of a column's turn: 5 rows run in one batch; 40 rows run their slow duties in
    # one or two batches and only their fast ones in six, so 2.0× the five's (batches of the
    # supply's full flow for every run took 5.4× for the whole routine, 164 s against 30).
    def column_s(rows: int) -> float:
        dev = Device.simulated(rows, 1, device="gt-100x100", seed=0)
        return dev.calibrate(leak_hold_s=2.0).stage_device_s["columns"]

    five, forty = column_s(5), column_s(40)
    assert forty < 2.5 * five, (five, forty)


def test_a_row_flow_is_the_slope_of_its_open_pins_summed_rise():
    # Two open pins share a valve's 1.2 mL/s, 60 % and 40 %, until the first reaches the top
    # stop; the other then takes the whole flow. The flow is the summed rise's slope (the
    # same throughout), not the sum of each pin's own speed over its own stretch (which would
    # count the second pin's speed-up: 1.6 times the flow).
    area, dt, q = 8e-6, 1e-3, 1.2e-6
    t = np.arange(0, 2.0, dt)
    fast = np.minimum(0.6 * q / area * t, 0.046)
    at_top = np.searchsorted(fast, 0.046)
    slow = np.cumsum(np.where(np.arange(t.size) < at_top, 0.4 * q, q) / area * dt)
    slow = np.minimum(slow, 0.046)
    h = np.stack([fast, slow], axis=1)[:, None, :]
    assert calibration._summed_flows(t, h, area)[0] == pytest.approx(q, rel=2e-3)
    # A row whose pins did not move leaves no flow rather than a wrong one.
    still = np.full((t.size, 1, 2), 0.0005)
    assert np.isnan(calibration._summed_flows(t, still, area)[0])


def test_a_friction_a_little_below_zero_is_zero_and_one_far_below_is_a_fault():
    model = calibration._Model.of(Device.simulated(1, 1).params)
    pins = 2
    out = {"_faults": [], "_cols": 2, "_nominal_supply_cd": 0.2, "supply_discharge_coeff": np.full(pins, np.nan)}
    for key in ("coulomb_friction_n", "viscous_damping_n_s_per_m"):
        out[key], out[f"{key}_stderr"] = np.full(pins, np.nan), np.full(pins, np.inf)
    b = 1.0
    k = 0.2 * model.orifice_k_per_cd

    def stairs(friction: float, noise: float) -> list[tuple[float, float, float]]:
        # Speeds of a pin of this friction at three line pressures, b·v = A1·(p1 − p_lift).
        p_lift = model.rest_pa + friction / model.area
        rows = []
        for j, p in enumerate(p_lift + np.array([3e3, 6e3, 9e3])):
            v = model.area * (p - p_lift) / b  # the valve's drop is added back below
            rows.append((float(p + model.drop_pa(np.array(model.area * v), k)), v * (1 + noise * (-1) ** j), 1e-5))
        return rows

    out["_stairs"] = [stairs(-0.002, 0.002), stairs(-0.5, 0.0)]
    calibration._analyse_friction(model, out, range(pins))
    assert out["coulomb_friction_n"][0] == 0.0 and math.isfinite(out["coulomb_friction_n_stderr"][0])
    assert [f.pin for f in out["_faults"]] == [(1, 0)] and "below zero" in out["_faults"][0].reason


def test_the_calibration_time_report_states_each_total_against_its_target():
    from digital_clay.experiments import calibration_time

    stages = {"row_flows": 11.4, "park": 7.2, "columns": 77.1, "leak_wait": 0.0, "supply": 1.6}
    metrics = {"seed": 0, "targets_s": calibration_time.TARGET_S, "row_flow_batches": 15,
               "gt-5x5": {"device_time_s": 97.3, "wall_time_s": 6.0, "stages": stages, "window_s": 38.5},
               "column_of_100_rows": {"wall_time_s": 19.0, "stages": {**stages, "columns": 70.4, "park": 6.5},
                                      "window_s": 17.6, "line_runs_volume_m3": 2e-6},
               "row_flow_slice": {"rows": 7, "cols": 100, "device_time_s": 56.0},
               "gt-100x100": {"row_flows_at_most_s": 840.0, "per_column_s": 76.9, "columns": 100,
                              "supply_s": 1.6, "total_at_most_s": 840.0 + 7690.0 + 1.6,
                              "line_runs_up_at_least_s": 28.0}}
    text = calibration_time.report(metrics)
    assert "| gt-5x5 (measured) | 97 s | 60 s | 1.62 |" in text
    assert "| gt-100x100 (at most, from its parts) | 2.37 h | 30.0 min | 4.74 |" in text
    assert "| columns | 77.1 | 70.4 |" in text
    assert "38.5 s of the\ngt-5x5's 77.1 s of columns (they take 2.00× it) and\n17.6 s of the 100-row column's 70.4 s (4.00×)" in text
    assert "draw\n2 mL from the supply" in text and "take at least 28 s, however" in text
