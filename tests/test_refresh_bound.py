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


# A row valve's flow with 1, 2, … pins open, made up so that the closed forms below are exact:
# summed travel 150, 170, 180, 185 mm/s up and 10 mm/s faster down.
AREA = 1e-4
FLOWS = [refresh_bound.RowFlow(up_m3_per_s=v * AREA, down_m3_per_s=(v + 0.010) * AREA, open_pins=n, pin_area_m2=AREA)
         for n, v in enumerate((0.150, 0.170, 0.180, 0.185), start=1)]


def _matrix(start, target, per_phase=False):
    return refresh_bound.matrix_bound(start, target, Device.simulated().params, FLOWS, switching_per_phase=per_phase)


def test_the_matrix_bound_has_the_closed_forms_of_simple_shapes():
    switching = Device.simulated().params["adapter"]["switching_time_s"]
    # Every column the same way: all columns open at once, the slowest row sets the time.
    target = np.tile([[0.010], [0.004], [0.0]], (1, 4))
    b = _matrix(np.zeros((3, 4)), target)
    assert b["seconds"] == pytest.approx(4 * 0.010 / 0.185 + 2 * switching, rel=1e-9)
    assert [p["columns"] for p in b["phases"]] == [[0, 1, 2, 3]]
    # A diagonal, with a flow that more open pins do not raise: the two rows cannot work at
    # once (a row moves all its open pins), so it takes twice the volume bound.
    params = Device.simulated().params
    even = [refresh_bound.RowFlow(0.150 * AREA, 0.160 * AREA, n, AREA) for n in (1, 2)]
    diagonal = np.diag([0.010, 0.010])
    up = refresh_bound.matrix_bound(np.zeros((2, 2)), diagonal, params, even)
    assert up["seconds"] == pytest.approx(2 * 0.010 / 0.150 + 2 * switching, rel=1e-9)
    down = refresh_bound.matrix_bound(diagonal, np.zeros((2, 2)), params, even)
    assert down["seconds"] == pytest.approx(2 * 0.010 / 0.160 + 2 * switching, rel=1e-9)
    # Where two open pins pass more than one, the programme finds the better way: both columns
    # up together by a = 0.010·0.160/0.310, then each column alone (its other row down by a).
    a = 0.010 * 0.160 / 0.310
    shared = _matrix(np.zeros((2, 2)), diagonal)
    assert shared["seconds"] == pytest.approx(2 * a / 0.170 + 2 * (0.010 - a) / 0.150 + 2 * switching, rel=1e-9)
    with pytest.raises(ValueError, match="at most 8 columns"):
        _matrix(np.zeros((2, 9)), np.zeros((2, 9)))
    with pytest.raises(ValueError, match="1 … 4 pins open"):
        refresh_bound.matrix_bound(np.zeros((1, 4)), np.zeros((1, 4)), Device.simulated().params, FLOWS[:3])


def test_the_matrix_bounds_phases_make_every_pins_way_and_bound_both_ways():
    params = Device.simulated().params
    rng = np.random.default_rng(3)
    for _ in range(5):
        start, target = rng.uniform(0, 0.04, (3, 4)), rng.uniform(0, 0.04, (3, 4))
        b, plan = _matrix(start, target), _matrix(start, target, per_phase=True)
        for result in (b, plan):
            made = np.zeros((3, 4))
            for phase in result["phases"]:
                made[:, phase["columns"]] += np.array(phase["row_moves_m"])[:, None]
                # No phase is shorter than its rows' moves over the shared flow.
                n = len(phase["columns"])
                need = max(n * abs(d) / (FLOWS[n - 1].travel_up_m_per_s if d > 0 else FLOWS[n - 1].travel_down_m_per_s)
                           for d in phase["row_moves_m"])
                assert phase["seconds"] >= need * (1 - 1e-6)
            np.testing.assert_allclose(made, target - start, atol=1e-9)
        # Never below the volume bound (its flow the best of any count), never above the best
        # plan, and that plan never slower than the grouped schedule's own.
        best = refresh_bound.RowFlow(FLOWS[-1].up_m3_per_s, FLOWS[-1].down_m3_per_s, 4, AREA)
        assert b["seconds"] >= refresh_bound.volume_bound(start, target, params, best)["rows_s"] + b["switching_s"] - 1e-9
        assert plan["seconds"] >= b["seconds"] - 1e-9
        assert plan["seconds"] <= refresh_bound.grouped_ideal(start, target, params, FLOWS)["seconds"] + 1e-9


def test_the_grouped_plan_groups_agreeing_columns_and_prices_each_group_by_its_slowest_row():
    params = Device.simulated().params
    switching = params["adapter"]["switching_time_s"]
    target = np.array([[0.010, 0.020, 0.010], [0.005, 0.0, 0.005]])
    g = refresh_bound.grouped_ideal(np.zeros((2, 3)), target, params, FLOWS)
    assert g["groups"] == [[0, 2], [1]]
    assert g["seconds"] == pytest.approx(2 * 0.010 / 0.170 + 0.020 / 0.150 + 3 * switching, rel=1e-12)


def test_a_refresh_plan_orders_its_phases_inside_the_stroke_and_ends_on_the_shape():
    params = Device.simulated().params
    start, target = np.zeros((3, 4)), np.array([[0.010, 0.020, 0.020, 0.010], [0.0, 0.010, 0.030, 0.0],
                                                 [0.040, 0.0, 0.0, 0.040]])
    plan = refresh_bound.plan_refresh(start, target, params, FLOWS, phase_overhead_s=0.04)
    stroke = params["pin"]["stroke_m"]
    for phase in plan["phases"]:
        assert phase["targets_m"].min() >= 0 and phase["targets_m"].max() <= stroke
    np.testing.assert_allclose(plan["phases"][-1]["targets_m"], target, atol=1e-9)
    # Never worse than the grouped schedule's plan priced the same way.
    grouped = refresh_bound.grouped_ideal(start, target, params, FLOWS)
    assert plan["seconds"] <= grouped["seconds"] + 0.04 * len(grouped["groups"]) + 1e-9
