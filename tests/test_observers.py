"""Force observers in the loop: committed designs, validity flags, and the EKF beyond the
thesis' limits."""

import numpy as np
import pytest

import digital_clay
from digital_clay import Device
from digital_clay.design import observer_gains


def test_committed_observer_designs_are_what_the_design_command_produces():
    committed = digital_clay.load_device("gt-5x5")["observers"]
    fresh = observer_gains.design("gt-5x5")
    assert committed["source"] == fresh["source"]
    for key, value in fresh.items():
        if key == "source":
            continue
        # The same design to well within what any gain needs (1e-6 relative); the last of the
        # written digits follow the linear-algebra libraries' rounding, which differs between
        # releases of numpy and scipy.
        np.testing.assert_allclose(np.asarray(committed[key], float), np.asarray(value, float), rtol=1e-6,
                                   atol=1e-12, err_msg=key)


def test_every_observer_is_recorded_with_its_flag(pin):
    pin.reset(0.02)
    pin.run(0.1)
    rec = pin.recording()
    for name in ("pio", "dob", "ekf"):
        assert rec[f"force_estimate_{name}_n"].shape == (100, 1)
        assert np.all(np.isfinite(rec[f"force_estimate_{name}_n"]))
    # Valve closed at rest: the linear observers declare themselves blind.
    assert not rec["force_valid_pio"][50:].any() and not rec["force_valid_dob"][50:].any()


def test_ekf_sees_a_push_at_rest_with_the_valve_closed():
    """Thesis 5.6 limit 2: no estimate without motion or flow. The push sinks the pin into the
    open adapter's compliance; the EKF's pressure state carries the force."""
    dev = Device.simulated(seed=3)
    dev.reset(0.020)
    dev.open_loop([0.0])
    dev.run(0.5)
    dev.set_environment(pin=(0, 0), kind="finger", force=([0.0, 0.3], [0.0, 0.3]))
    dev.run(1.5)
    rec = dev.recording()
    true = rec["contact_force_n"][-200:, 0]
    ekf = rec["force_estimate_ekf_n"][-200:, 0]
    assert np.allclose(true, 0.3)
    assert abs(np.mean(ekf) - 0.3) < 0.08, np.mean(ekf)
    assert not rec["force_valid_pio"][-200:, 0].any()


def test_ekf_sees_a_push_against_a_saturated_valve():
    """Thesis 5.6 limit 1: the input saturates. The pin is driven up at 95 % duty into a finger
    that holds it (a stiff pad at 30 mm): the EKF still reads the force."""
    dev = Device.simulated(seed=4)
    dev.reset(0.010)
    dev.set_environment(pin=(0, 0), kind="finger", height=0.030, stiffness=3000.0)
    dev.open_loop([0.95])
    dev.run(1.5)
    rec = dev.recording()
    true = rec["contact_force_n"][-300:, 0]
    ekf = rec["force_estimate_ekf_n"][-300:, 0]
    assert true.mean() > 0.3
    assert abs(ekf.mean() - true.mean()) < 0.15, (ekf.mean(), true.mean())
