"""Recordings keep memory bounded whatever the run's length and the array's size: a virtual-time
run keeps the newest window that fits the budget, a served recording streams to disk at a rate
chosen for the array, and its stop answers at once and gives the memory back."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

import digital_clay as dc
from digital_clay import load_recording
from digital_clay.device import RECORD_BUDGET_BYTES
from digital_clay.server import DeviceService, create_app
from digital_clay.server.service import RECORD_BYTES_PER_S

MIB = 1 << 20


def _peak_rss_after(script: str) -> dict:
    """Run ``script`` in a fresh interpreter; it prints a JSON dict, to which the process's peak
    resident memory (bytes) is added."""
    wrapped = script + "\nimport resource\n" \
        "out['peak_rss'] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024\n" \
        "print(json.dumps(out))\n"
    done = subprocess.run([sys.executable, "-c", "import json\n" + wrapped], capture_output=True, text=True,
                          timeout=600, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_an_hour_on_the_5x5_keeps_its_memory_within_the_budget():
    # An hour of device time would record ≈19 GB at every tick; the default budget keeps 1 GiB.
    out = _peak_rss_after(
        "import digital_clay as dc\n"
        "d = dc.Device.simulated(5, 5)\n"
        "import resource\n"
        "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024\n"
        "for _ in range(72):\n"
        "    d.run(50.0)\n"
        "cost = d.recording_cost\n"
        "out = {'base': base, 'window_s': cost['window_s'], 'bytes_per_s': cost['bytes_per_s'], 'time': d.time}\n")
    assert out["time"] == pytest.approx(3600.0)
    assert out["window_s"] * out["bytes_per_s"] <= RECORD_BUDGET_BYTES
    grown = out["peak_rss"] - out["base"]
    assert grown < RECORD_BUDGET_BYTES + 200 * MIB, f"grew {grown / MIB:.0f} MiB"
    assert 3600.0 * out["bytes_per_s"] > 10 * RECORD_BUDGET_BYTES  # without the window it would not fit


def test_a_minute_on_the_gt_100x100_keeps_its_memory_within_the_budget():
    # A second of the 100×100 at every tick is ≈2.5 GB (a minute would be ≈150 GB); the window
    # keeps what the budget holds (≈0.4 s). The minute runs with a flat shape on display, as a
    # user's first display leaves it: a fresh device has every column open with its pins on the
    # bottom stop, which the twin and the estimators integrate in full (≈0.04× real time).
    out = _peak_rss_after(
        "import digital_clay as dc, numpy as np\n"
        "d = dc.Device.simulated(100, 100, device='gt-100x100')\n"
        "d.reset(0.01)\n"
        "d.display(np.full((100, 100), 0.01))\n"
        "import resource\n"
        "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024\n"
        "start = d.time\n"
        "for _ in range(12):\n"
        "    d.run(5.0)\n"
        "cost = d.recording_cost\n"
        "out = {'base': base, 'window_s': cost['window_s'], 'bytes_per_s': cost['bytes_per_s'],\n"
        "       'ran_s': d.time - start}\n")
    assert out["ran_s"] == pytest.approx(60.0)
    assert out["window_s"] * out["bytes_per_s"] <= RECORD_BUDGET_BYTES and out["window_s"] < 1.0
    grown = out["peak_rss"] - out["base"]
    assert grown < RECORD_BUDGET_BYTES + 300 * MIB, f"grew {grown / MIB:.0f} MiB"
    assert 60.0 * out["bytes_per_s"] > 100 * RECORD_BUDGET_BYTES  # without the window it would not fit


def test_the_window_keeps_the_newest_ticks_and_says_how_many_were_forgotten():
    dev = dc.Device.simulated(2, 2)
    cost = dev.configure_recording(window_s=1.0)
    assert cost["window_s"] == pytest.approx(1.0)
    dev.display(np.full((2, 2), 0.02))
    dev.run(3.0)
    rec = dev.recording()
    assert 750 <= len(rec) <= 1000
    assert rec["time_s"][-1] == pytest.approx(dev.time - dev.period_s)
    assert rec.meta["forgotten_ticks"] + len(rec) == round(dev.time / dev.period_s)
    assert np.all(np.diff(rec["time_s"]) > 0)


def test_recording_fewer_channels_and_ticks_costs_less_and_keeps_what_was_chosen():
    dev = dc.Device.simulated(3, 3)
    full = dev.recording_cost
    cost = dev.configure_recording(channels=["display_target_m"], every=10)
    assert cost["rate_hz"] == pytest.approx(100.0)
    assert cost["bytes_per_s"] < full["bytes_per_s"] / 10
    dev.run(0.5)
    rec = dev.recording()
    assert len(rec) == 50 and rec.meta["every"] == 10
    assert "display_target_m" in rec.columns and "force_estimate_ekf_n" not in rec.columns
    assert np.allclose(np.diff(rec["time_s"]), 10 * dev.period_s)


@pytest.mark.parametrize("kw, needle", [
    ({"channels": ["no_such_channel"]}, "unknown channels no_such_channel"),
    ({"every": 0}, "every = 0"),
    ({"window_s": 1e6}, "over the budget"),
    ({"budget_bytes": 10}, "at least 1 MiB"),
])
def test_a_bad_recording_layout_is_refused_and_the_recording_kept(kw, needle):
    dev = dc.Device.simulated(1, 1)
    dev.run(0.2)
    before = dev.recording_cost
    with pytest.raises(ValueError, match=needle):
        dev.configure_recording(**kw)
    assert dev.recording_cost == before and len(dev.recording()) == 200


def test_a_served_gt_100x100_records_at_its_rate_and_stops_at_once(tmp_path):
    service = DeviceService.open("gt-100x100", record_dir=tmp_path)
    service.start()
    try:
        _record_and_stop(service, tmp_path)
    finally:
        service.stop()


def _record_and_stop(service, tmp_path):
    cost = service.recording_cost
    # The rate keeps within the served budget; a large array records what a replay draws.
    assert cost["bytes_per_s"] <= RECORD_BYTES_PER_S and cost["rate_hz"] < 1000.0
    assert set(cost["channels"]) <= {"display_target_m", "force_estimate_ekf_n", "hot_area"}
    with TestClient(create_app(service)) as client:
        state = client.get("/api/telemetry").json()
        assert state["recording"]["rate_hz"] == pytest.approx(cost["rate_hz"], rel=1e-3)
        assert client.post("/api/recording/start").status_code == 200
        time.sleep(3.0)
        asked = time.monotonic()
        stopped = client.post("/api/recording/stop")
        took = time.monotonic() - asked
        assert stopped.status_code == 200, stopped.text
        result = stopped.json()["result"]
        assert took < 10.0, f"the stop took {took:.1f} s"
        assert result["ticks"] >= 1 and result["bytes"] <= 4 * RECORD_BYTES_PER_S
        data = client.get("/api/recording.parquet")
        assert data.status_code == 200
        path = tmp_path / "down.parquet"
        path.write_bytes(data.content)
        rec = load_recording(path)
        assert rec["sensor_height_m"].shape[1] == 10_000 and rec.meta["every"] == cost["every"]
        assert np.all(np.diff(rec["time_s"]) > 0)
