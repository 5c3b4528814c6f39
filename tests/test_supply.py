"""The supply line and its pressure control: the targets on the twin, with the twin's line
off from the controllers' model, the rows' draw, bad setpoints and a lost pump."""

import math

import numpy as np
import pytest

from digital_clay import Device
from digital_clay.experiments import ch6
from digital_clay.units import PSI


def test_the_default_law_settles_a_15_psi_step_in_under_0_3_s_without_overshoot():
    step = ch6.run_step("default", 15.0, seconds=2.0)
    assert step["settle_s"] < 0.3 and step["overshoot_pct"] < 5.0, step
    assert abs(step["final_error_pa"]) < 0.02 * 15 * PSI


@pytest.mark.parametrize("hz", [1.0, 4.0])
def test_the_default_law_tracks_sines_within_ten_percent(hz):
    sine = ch6.run_sine("default", hz, seconds=2.0)
    assert sine["amplitude_error_pct"] < 10.0, sine


def test_the_thesis_law_has_the_character_of_its_figures():
    # Fig. 6.20: rise ≈0.25 s, settled in ≈2 s (its integral wound up over the rise keeps the
    # outlet shut until the overshoot unwinds it); the low margin of 6.2: on/off about the
    # setpoint it hunts at the outlet's dead band and never holds ±2 %, where ours settles for
    # good without switching either valve off.
    step = ch6.run_step("thesis", 15.0)
    assert 0.15 < step["rise_s"] < 0.35, step
    assert 1.0 < step["settle_5pct_s"] < 3.0, step
    assert step["settle_s"] > 5.0 and step["limit_cycle_pa"] > 0.3 * PSI, step
    ours = ch6.run_step("default", 15.0)
    assert ours["settle_s"] < 0.3 and ours["overshoot_pct"] < 5.0 and ours["limit_cycle_pa"] < 0.1 * PSI, ours
    hold = ours["trace"]["t"] > 5.0
    for valve in ("inlet", "outlet"):
        assert np.all(ours["trace"][valve][hold] > 0.0), f"the {valve} never shuts while the line is held"


def test_the_default_law_stays_within_twice_its_targets_with_the_line_30_percent_off(tmp_path):
    # One parameter at a time, and all of them off at once (every corner).
    rows = ch6.robustness() + ch6.robustness_corners()
    assert len(rows) == 2 * len(ch6.SWEPT) + 2 ** len(ch6.SWEPT)
    for r in rows:
        assert r["settle_s"] < 0.6 and r["overshoot_pct"] < 10.0, r
        assert r["sine_1hz_error_pct"] < 20.0 and r["sine_4hz_error_pct"] < 20.0, r


def test_a_full_refresh_keeps_the_line_within_one_psi():
    dist = ch6.refresh_disturbance()
    assert dist["default"]["max_deviation_psi"] < 1.0, dist["default"]["max_deviation_psi"]
    assert dist["default"]["max_error_mm"] <= 0.5 + 1e-9  # the sensor reads in 0.25 mm counts


@pytest.mark.parametrize("setpoint, error, words", [
    (float("nan"), ValueError, "supply pressure setpoint nan Pa"),
    (50e3, ValueError, "supply pressure setpoint 50000 Pa (7.3 psi) is not allowed"),
    (300e3, ValueError, "must be in [82700, 172400] Pa (12.0 to 25.0 psi)"),
    (([0.0, 1.0], [100e3, 300e3]), ValueError, "must be finite and in [82700, 172400]"),
    (([0.0, 1.0], [100e3]), ValueError, "equal length"),
    (([0.0, 1.0, 0.5], [100e3, 110e3, 120e3]), ValueError, "non-decreasing"),
    ("high", TypeError, "a pair (times_s, values)"),
])
def test_bad_setpoints_are_refused_and_the_present_one_stays(setpoint, error, words):
    dev = Device.simulated(rows=1, cols=1)
    dev.set_supply_pressure(18 * PSI)
    dev.run(0.5)
    with pytest.raises(error) as err:
        dev.set_supply_pressure(setpoint)
    assert words in str(err.value), str(err.value)
    with pytest.raises(ValueError, match="controller must be one of default, thesis"):
        dev.set_supply_pressure(18 * PSI, controller="pid")
    dev.run(0.5)
    assert dev.snapshot()["supply_target_pa"] == pytest.approx(18 * PSI)
    assert abs(dev.truth().line_pressure_pa - 18 * PSI) < 0.5 * PSI


def test_releasing_puts_the_line_back_on_its_regulator():
    dev = Device.simulated(rows=1, cols=1)
    dev.set_supply_pressure(15 * PSI)
    dev.run(1.0)
    assert abs(dev.truth().line_pressure_pa - 15 * PSI) < 0.5 * PSI
    dev.release_supply()
    dev.run(1.0)
    assert math.isnan(dev.snapshot()["supply_target_pa"])
    assert dev.truth().line_pressure_pa > 24 * PSI


def test_a_lost_pump_is_reported_by_the_supervisor():
    loss = ch6.pump_loss()
    assert loss["reported"] and loss["reported_after_s"] < 0.5, loss
    dev = Device.simulated(rows=1, cols=1)
    dev.run(1.0)
    assert dev.counters()["supply_lost"] == 0, "no false alarm on a healthy line"


def test_the_flow_valves_are_linear_above_their_dead_band():
    study = ch6.flow_duty()
    params = Device.simulated().params["supply_control"]
    for side in ("inlet", "outlet"):
        s = study[side]
        assert s["linear_r2"] > 0.99
        # The model-based law's flow-duty line agrees with the measured one.
        assert abs(s["zero_flow_duty"] - params["flow_valve_dead_band"]) < 0.05, s
        flows = np.array(s["flow_ml_s"])
        assert np.all(np.diff(flows) >= -1e-3), "flow never falls as the duty rises"


def test_pulsing_the_large_valves_hammers_the_line_beyond_the_regulator_and_the_vent():
    hammer = ch6.water_hammer(seconds=0.5)
    shut, pulsed, bare, micro = (hammer[k] for k in ch6.HAMMER_CASES)
    # The source pulsed against a shut vent: the line sits at the regulator (the thesis' finding).
    assert shut["line_ptp_psi"] < 0.05 and shut["force_ptp_n"] < 0.01, shut
    # Both at 50 %: the column pulls the line under the vent and piles up over the regulator at
    # the valve; without the pipe the line stays between the two.
    assert pulsed["line_min_psi"] < -1.0, pulsed
    assert pulsed["valve_end_max_psi"] > pulsed["regulator_psi"] + 2.0, pulsed
    assert bare["line_min_psi"] > -0.1 and bare["valve_end_max_psi"] <= bare["regulator_psi"] + 0.05, bare
    # Section 6.1.4: 27 psi with the large valves, 11 with the micro pairs.
    assert 24.0 < pulsed["line_ptp_psi"] < 32.0 and 9.0 < micro["line_ptp_psi"] < 13.0, (pulsed, micro)
    for case in hammer.values():
        assert all(np.isfinite(case["trace"][k]).all() for k in ("line", "valve", "force"))


def test_a_setpoint_right_after_a_release_is_reached():
    # Released, the line climbs back to its regulator; a setpoint given while it climbs must not
    # take the climbing line for the regulator's pressure (the ramp would then stall).
    for gap_s in (0.002, 0.005, 0.01, 0.05):
        dev = Device.simulated(rows=1, cols=1)
        dev.set_supply_pressure(14 * PSI)
        dev.run(1.0)
        dev.release_supply()
        dev.run(gap_s)
        dev.set_supply_pressure(20 * PSI)
        dev.run(1.0)
        assert abs(dev.truth().line_pressure_pa - 20 * PSI) < 0.4 * PSI, (gap_s, dev.truth().line_pressure_pa / PSI)


def test_the_lowest_setpoint_holds_without_a_false_pump_alarm():
    dev = Device.simulated(rows=1, cols=1)
    low = dev.params["supply_line"]["holding_pressure_pa"]
    dev.set_supply_pressure(low)
    dev.run(3.0)
    assert dev.counters()["supply_lost"] == 0
    assert abs(dev.truth().line_pressure_pa - low) < 0.5 * PSI


@pytest.mark.parametrize("controller", ["default", "thesis"])
def test_a_pump_lost_while_regulating_is_reported_and_the_line_sealed(controller):
    dev = Device.simulated(rows=1, cols=1)
    dev.set_supply_pressure(18 * PSI, controller=controller)
    dev.run(1.0)
    dev.set_pump_lost(True)
    dev.run(1.0)
    assert dev.counters()["supply_lost"] > 0
    # Sealed: no valve of the line open, the oil kept instead of drained into the dead pump.
    dev.clear_recording()
    dev.run(1.0)
    rec = dev.recording()
    assert np.all(rec["supply_inlet_duty"] == 0) and np.all(rec["supply_outlet_duty"] == 0)
    assert np.all(rec["supply_source_open"] == 0) and np.all(rec["supply_lost"] == 1)
    held = rec["true_line_pressure_pa"]
    assert np.ptp(held) < 0.2 * PSI, "the sealed line holds its pressure"
    # A new supply command (the pump back) clears it.
    dev.set_pump_lost(False)
    dev.set_supply_pressure(18 * PSI, controller=controller)
    dev.run(2.0)
    assert abs(dev.truth().line_pressure_pa - 18 * PSI) < 1.0 * PSI
    assert dev.recording()["supply_lost"][-1] == 0


def test_raising_the_thesis_gains_keeps_an_oscillation_that_grows_with_them(tmp_path):
    # Fig. 6.23: K_ff 4.5, K_P ×3 — an oscillation that does not die out, larger than at the
    # thesis' own gains (bounded on the twin by the valves' saturation).
    nominal = ch6.run_step("thesis", 15.0)
    dev = Device.simulated(rows=1, cols=1, device=ch6._raised_gains_device(tmp_path))
    trace = ch6._line(dev, "thesis", 15.0 * PSI, 10.0)
    raised = ch6.step_metrics(trace["t"], trace["p"], 15.0 * PSI)
    assert raised["settle_5pct_s"] == math.inf, raised
    assert raised["limit_cycle_pa"] > 1.5 * nominal["limit_cycle_pa"], (raised, nominal)
