"""The Python API: names, shapes, units, bad input, recordings, determinism, wall clock."""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import digital_clay
from digital_clay import Device, load_recording


def test_a_single_pin_moves_up_and_down(pin):
    pin.reset(0.005)
    pin.open_loop(row_duty=[0.6])
    pin.run(0.2)
    up = pin.truth()
    assert up.height_m.shape == (1, 1)
    assert up.height_m[0, 0] > 0.015 and up.velocity_m_per_s[0, 0] > 0.05
    pin.open_loop(row_duty=[-0.6])
    pin.run(0.2)
    assert pin.truth().height_m[0, 0] < up.height_m[0, 0]
    reading = pin.read()
    assert reading.heights_m.shape == (1, 1)
    assert abs(reading.heights_m[0, 0] - pin.truth().height_m[0, 0]) < 1e-3
    assert reading.line_pressure_pa == pytest.approx(172.4e3, abs=3e3)
    assert reading.time_s == pytest.approx(0.4)
    assert pin.time == pytest.approx(0.4)


def test_sensor_readings_are_quantised_to_the_resolution(pin):
    pin.reset(0.0123)
    heights = np.array([pin.read().heights_m[0, 0] for _ in range(200)])
    steps = heights / 0.25e-3
    assert np.allclose(steps, np.round(steps), atol=1e-9)
    assert np.all(np.abs(heights - 0.0123) <= 0.6e-3)


def test_independent_pins_take_the_device_pins_parameters():
    dev = Device.simulated(rows=25, cols=1)
    models = dev.pin_models
    assert len(models) == 25
    assert len({m["k_supply"] for m in models}) == 25  # the seeded spread: every pin differs
    assert Device.simulated(rows=3, cols=1).pin_models == models[:3]


def test_environments(pin):
    pin.set_environment(pin=(0, 0), kind="stop", height=0.010)
    pin.open_loop([0.5])
    pin.run(1.0)
    t = pin.truth()
    assert t.height_m[0, 0] == pytest.approx(0.010, abs=1e-4)
    assert t.contact_force_n[0, 0] > 0.5
    pin.set_environment(pin=(0, 0), kind="spring", stiffness=50.0, engage_height=0.0)
    pin.set_environment(pin=(0, 0), kind="finger", force=([0, 0.1, 0.5], [0.0, 1.0, 1.0]))
    pin.run(0.3)
    assert pin.truth().contact_force_n[0, 0] == pytest.approx(1.0)
    pin.set_environment(pin=(0, 0), kind="finger", height=0.002, stiffness=2000.0)
    pin.run(0.5)
    assert pin.truth().height_m[0, 0] < 0.003
    pin.set_environment(pin=(0, 0), kind="free")
    pin.run(0.01)
    assert pin.truth().contact_force_n[0, 0] == 0.0


@pytest.mark.parametrize("call, error, words", [
    (lambda d: d.open_loop(row_duty=[0.5, 0.5]), ValueError, "1 values"),
    (lambda d: d.open_loop(row_duty=[1.5]), ValueError, "[-1, 1]"),
    (lambda d: d.open_loop(row_duty=[float("nan")]), ValueError, "[-1, 1]"),
    (lambda d: d.open_loop(row_duty=[1.5]), ValueError, "row_duty[0] = 1.5 is not allowed"),
    (lambda d: d.display("sphere"), ValueError, "heights must be an array of numbers (m) of shape (1, 1); got str"),
    (lambda d: d.display(None), ValueError, "heights must be an array of numbers (m) of shape (1, 1); got NoneType"),
    (lambda d: d.run(1e6 + 0.4), ValueError, "seconds = 1000000.4 is not allowed"),
    (lambda d: d.set_environment(pin=(0, 0), kind="stop", height=float("nan")), ValueError,
     "height = nan is not allowed; it must be a finite number"),
    (lambda d: d.run(-1), ValueError, "seconds"),
    (lambda d: d.run(float("inf")), ValueError, "finite"),
    (lambda d: d.run("1"), TypeError, "number"),
    (lambda d: d.set_environment(pin=(1, 0), kind="free"), ValueError, "outside"),
    (lambda d: d.set_environment(pin=(0,), kind="free"), TypeError, "pair"),
    (lambda d: d.set_environment(pin=(0, 0), kind="wall"), ValueError, "free, spring, stop, finger"),
    (lambda d: d.set_environment(pin=(0, 0), kind="stop"), TypeError, "height"),
    (lambda d: d.set_environment(pin=(0, 0), kind="stop", height=0.2), ValueError, "stop height"),
    (lambda d: d.set_environment(pin=(0, 0), kind="spring", stiffness=-5), ValueError, "stiffness"),
    (lambda d: d.set_environment(pin=(0, 0), kind="spring", k=5), TypeError, "unexpected"),
    (lambda d: d.set_environment(pin=(0, 0), kind="finger"), TypeError, "exactly one"),
    (lambda d: d.set_environment(pin=(0, 0), kind="finger", force=([0, 1], [1.0])), ValueError, "equal length"),
    (lambda d: d.set_environment(pin=(0, 0), kind="finger", force=([1, 0], [1.0, 1.0])), ValueError, "non-decreasing"),
    (lambda d: d.reset(0.5), ValueError, "[0, 0.048]"),
    (lambda d: d.play(np.full((5, 2), 0.1)), ValueError, "shape"),
    (lambda d: d.play(np.full(5, 3.0)), ValueError, "[-1, 1]"),
])
def test_bad_arguments_say_what_is_allowed(pin, call, error, words):
    before = pin.truth()
    with pytest.raises(error) as err:
        call(pin)
    assert words in str(err.value), str(err.value)
    # Nothing was lost: the device is as it was and keeps working.
    after = pin.truth()
    assert np.array_equal(before.height_m, after.height_m)
    pin.open_loop([0.3])
    pin.run(0.01)


@pytest.mark.parametrize("kwargs, error", [
    ({"rows": 0}, ValueError), ({"cols": 2.5}, TypeError), ({"seed": -1}, ValueError),
    ({"device": "nope"}, ValueError), ({"period_s": 0.5}, ValueError), ({"rows": 0, "cols": 5}, ValueError),
])
def test_bad_construction(kwargs, error):
    with pytest.raises(error):
        Device.simulated(**kwargs)


def test_recording_roundtrip(tmp_path):
    dev = Device.simulated(rows=3, cols=1, seed=4)
    dev.play(np.tile([0.5, -0.2, 0.3], (100, 1)))
    rec = dev.recording()
    assert len(rec) == 100
    assert rec["sensor_height_m"].shape == (100, 3) and rec["row_duty"].shape == (100, 3)
    assert np.allclose(rec.pin("true_height_m", 0, 2), rec["true_height_m"][:, 2])
    path = rec.save(tmp_path / "run.parquet")
    back = load_recording(path)
    assert back.meta == rec.meta and back.meta["seed"] == 4
    for name in rec.columns:
        assert np.array_equal(back[name], rec[name], equal_nan=True), name
    schema = pq.read_schema(path)
    assert schema.field("p1_pa").metadata[b"unit"] == b"Pa"
    with pytest.raises(KeyError, match="columns"):
        rec["nope"]


def test_load_recording_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_recording(tmp_path / "missing.parquet")
    (tmp_path / "junk.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(ValueError, match="not a readable Parquet"):
        load_recording(tmp_path / "junk.parquet")
    pq.write_table(pa.table({"x": [1, 2]}), tmp_path / "other.parquet")
    with pytest.raises(ValueError, match="not a Digital Clay recording"):
        load_recording(tmp_path / "other.parquet")


def test_same_seed_gives_bit_identical_recordings():
    def record(seed):
        dev = Device.simulated(rows=2, cols=1, seed=seed)
        dev.set_environment(pin=(0, 1), kind="finger", force=([0, 0.2], [0.0, 0.8]))
        dev.play(np.tile([0.6, 0.4], (300, 1)))
        dev.open_loop([-0.5, 0.0])
        dev.run(0.2)
        return dev.recording()

    a, b, c = record(9), record(9), record(10)
    for name in a.columns:
        assert a[name].tobytes() == b[name].tobytes(), name
    assert a["sensor_height_m"].tobytes() != c["sensor_height_m"].tobytes()
    assert a["true_height_m"].tobytes() == c["true_height_m"].tobytes()  # noise only in the sensors


def test_wall_clock_loop_reports_jitter_and_takes_commands():
    dev = Device.simulated(rows=1, cols=1)
    dev.start_realtime(seconds=0.3)
    assert dev.running
    dev.open_loop([0.6])  # commands reach the running loop through the queue
    import time

    time.sleep(0.15)
    snap = dev.snapshot()
    assert snap["heights_m"].shape == (1, 1)
    report = dev.stop_realtime()
    assert not dev.running
    assert report["ticks"] > 0 and report["mean_period_s"] > 0
    assert report["p99_lateness_s"] >= report["p50_lateness_s"]
    rec = dev.recording()
    assert len(rec) == report["ticks"]
    assert np.all(rec["period_s"] > 0)
    with pytest.raises(RuntimeError, match="not running"):
        dev.stop_realtime()


def test_a_running_device_displays_takes_a_finger_and_publishes_its_signals():
    import time

    dev = Device.simulated(rows=3, cols=3, seed=4)
    dev.set_recording(False)
    assert "contact_force_n" in dev.signal_names and "force_estimate_ekf_n" in dev.signal_names
    dev.start_realtime(seconds=20.0)
    try:
        result = dev.display(np.full((3, 3), 0.01))
        assert result["seconds"] is None  # queued for the running loop
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            time.sleep(0.1)
            snap = dev.snapshot()
            if not snap["busy"] and np.all(np.abs(snap["heights_m"] - 0.01) < 0.6e-3):
                break
        assert np.all(np.abs(snap["heights_m"] - 0.01) < 0.6e-3), snap["heights_m"]
        assert np.allclose(snap["signals"]["display_target_m"], 0.01)
        dev.set_environment((1, 1), "finger", force=0.5)  # through the loop's environment queue
        with pytest.raises(ValueError, match="finger force"):
            dev.set_environment((0, 0), "finger", force=100.0)
        time.sleep(0.2)
        assert dev.snapshot()["signals"]["contact_force_n"][1, 1] == 0.5
        dev.stop_all()
        time.sleep(0.1)
        assert not any(dev.snapshot()["column_open"])
    finally:
        dev.stop_realtime()


def test_recordings_start_and_stop_while_the_loop_runs_without_a_gap():
    import time

    dev = Device.simulated(rows=2, cols=2, seed=1)
    dev.set_recording(False)
    dev.start_realtime(seconds=20.0)
    try:
        dev.start_recording(seconds=5.0)
        time.sleep(0.3)
        assert dev.running
        rec = dev.stop_recording()
        assert dev.running  # the loop never stopped
    finally:
        dev.stop_realtime()
    assert len(rec) > 100 and rec["sensor_height_m"].shape == (len(rec), 4)
    gaps = np.diff(rec["time_s"]) - dev.period_s * (1 + rec["skipped"][:-1])
    assert np.all(np.abs(gaps) < 1e-9)  # every tick in between, once
    assert "force_estimate_ekf_n" in rec.columns
    # Idle, the same calls work in virtual time.
    dev.start_recording(seconds=1.0)
    dev.run(0.1)
    assert len(dev.stop_recording()) == 100


def test_the_matrix_drive_moves_only_the_open_columns():
    dev = Device.simulated(rows=5, cols=5, seed=2)
    dev.open_loop(row_duty=[0.0] * 5, column_open=[False, False, True, False, False])
    dev.run(0.05)  # adapters follow their column valves after the switching time
    dev.reset(0.01)
    dev.open_loop(row_duty=[0.6] * 5)
    dev.run(0.2)
    h = dev.truth().height_m
    assert h.shape == (5, 5)
    assert np.all(h[:, 2] > 0.02)  # column x = 2 rose
    assert np.all(np.abs(np.delete(h, 2, axis=1) - 0.01) < 2e-4)  # the sealed ones held


@pytest.mark.parametrize("x, up, text", [
    (0.7217806999999998, False, "0.72178"), (0.29, False, "0.29"), (3000.0, False, "3000"), (1.0, True, "1"),
    (0.1234567, True, "0.123457"), (-0.7217806999999998, True, "-0.72178"), (1e-5, True, "1e-05"),
])
def test_a_bound_reads_rounded_into_its_range(x, up, text):
    from digital_clay.units import bound_text

    assert bound_text(x, up) == text
    assert (float(text) >= x) if up else (float(text) <= x)
