"""The volume bound of a surface refresh: its closed form, and no schedule beating it."""

import numpy as np
import pytest

from digital_clay import Device, refresh_bound, shapes


@pytest.fixture(scope="module")
def flow():
    return refresh_bound.best_row_flow(cols=5)


def test_a_row_valve_passes_what_the_pins_summed_travel_says(flow):
    # The 5x5's row valve at 90 % duty: ≈175 mm/s of pin travel with one pin open, ≈195 with
    # five (more open pins lower the channel's pressure towards what holds a pin).
    one = refresh_bound.row_flow(open_pins=1)
    assert 0.15 < one.travel_up_m_per_s < 0.19 and 0.15 < one.travel_down_m_per_s < 0.19
    assert flow.up_m3_per_s >= one.up_m3_per_s and 0.18 < flow.travel_up_m_per_s < 0.22


def test_the_bound_is_the_slowest_rows_volume_over_its_flow(flow):
    params = Device.simulated().params
    area, switching = params["pin"]["bottom_area_m2"], params["adapter"]["switching_time_s"]
    start = np.zeros((5, 5))
    target = np.zeros((5, 5))
    target[3, :] = 0.010  # row 3 rises 5 × 10 mm
    target[1, :2] = 0.004  # row 1 rises 2 × 4 mm
    b = refresh_bound.volume_bound(start, target, params, flow)
    assert b["limiting_row"] == 3 and b["limited_by"] == "row valve"
    assert b["seconds"] == pytest.approx(5 * 0.010 * area / flow.up_m3_per_s + 2 * switching, rel=1e-12)
    # From 5 mm everywhere, a row that must both rise and sink pays both ways: row 3 rises
    # 4 × 5 mm and sinks 5 mm; rows 0, 2, 4 sink 5 × 5 mm; row 1 sinks 2 × 1 + 3 × 5 mm.
    target[3, 0] = 0.0
    both = refresh_bound.volume_bound(np.full((5, 5), 0.005), target, params, flow)
    up, down = area / flow.up_m3_per_s, area / flow.down_m3_per_s
    rows = [0.025 * down, 0.017 * down, 0.025 * down, 0.020 * up + 0.005 * down, 0.025 * down]
    assert both["rows_s"] == pytest.approx(max(rows), rel=1e-12)
    assert both["limiting_row"] == int(np.argmax(rows))
    with pytest.raises(ValueError, match="equal"):
        refresh_bound.volume_bound(np.zeros((5, 5)), np.zeros((4, 5)), params, flow)


@pytest.mark.parametrize("schedule", ["grouped", "column"])
def test_no_schedule_beats_the_bound(flow, schedule):
    params = Device.simulated().params
    for target in (shapes.sphere_cap(5, 5), shapes.random(5, 5, seed=1)):
        dev = Device.simulated(rows=5, cols=5)
        dev.set_recording(False)
        seconds = dev.display(target, schedule=schedule)["seconds"]
        bound = refresh_bound.volume_bound(np.zeros((5, 5)), target, params, flow)["seconds"]
        assert seconds > bound, (schedule, seconds, bound)
