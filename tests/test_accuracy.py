"""The twin against a tight-tolerance Radau solution of the same equations.

Tolerances: height 1 µm (1/250 of the sensor's 0.25 mm resolution), velocity 10 µm/s,
bottom pressure 5 Pa, spool lift 1e-9, supply-line pressure 5 Pa. The reference integrates between the valve's switching
events with rtol = 1e-10 (digital_clay.reference).
"""

import numpy as np
import pytest

import digital_clay
from digital_clay.reference import LineConstants, PinConstants, simulate_reference

TOLERANCES = {"height_m": 1e-6, "velocity_m_per_s": 1e-5, "p1_pa": 5.0, "spool_opening": 1e-9,
              "line_pressure_pa": 5.0}
COLUMNS = {"height_m": "true_height_m", "velocity_m_per_s": "velocity_m_per_s", "p1_pa": "p1_pa",
           "spool_opening": "spool_opening", "line_pressure_pa": "true_line_pressure_pa"}

CASES = {
    "step": (0.010, np.r_[np.zeros(20), np.full(200, 0.6)]),
    "sine": (0.024, 0.5 * np.sin(2 * np.pi * 3.0 * np.arange(300) * 1e-3)),
    "down-step": (0.040, np.r_[np.zeros(10), np.full(150, -0.7)]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_twin_matches_radau_reference(case):
    y0, duties = CASES[case]
    dev = digital_clay.Device.simulated(rows=1, cols=1, seed=0)
    constants = PinConstants.from_device(dev.params, dev.pin_models[0])
    dev.reset(y0)
    dev.play(duties)
    rec = dev.recording()
    # The pin draws from the supply line (its source valve open), as in the twin.
    ref = simulate_reference(constants, duties, dev.period_s, y0, line=LineConstants.from_device(dev.params))
    # The pin must actually move in the case, or the comparison proves little.
    assert np.ptp(ref["height_m"]) > 5e-3
    for key, column in COLUMNS.items():
        twin = rec[column] if rec[column].ndim == 1 else rec[column][:, 0]
        error = np.max(np.abs(twin - ref[key]))
        assert error <= TOLERANCES[key], f"{case}: {key} differs by {error:.3g} (tolerance {TOLERANCES[key]})"


def test_numpy_baseline_is_the_same_model():
    """The benchmark's baseline reaches the twin's steady speed within 2 % (it rounds valve
    edges to its 50 µs sub-steps, so it is not exact)."""
    from digital_clay.reference import NumpyTwin

    dev = digital_clay.Device.simulated(rows=1, cols=1, seed=0)
    constants = PinConstants.from_device(dev.params, dev.pin_models[0])
    dev.reset(0.005)
    dev.play(np.full(300, 0.5))
    twin_speed = np.mean(dev.recording()["velocity_m_per_s"][150:, 0])
    base = NumpyTwin(constants, pins=1, tick=dev.period_s, substeps=20, y0=0.005)
    speeds = []
    for k in range(300):
        base.step([0.5])
        speeds.append(base.v[0])
    assert abs(np.mean(speeds[150:]) / twin_speed - 1) < 0.02
