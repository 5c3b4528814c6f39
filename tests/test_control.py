"""Cell-level control on the twin: displacement P (eq. 3.14), velocity FF + P + D (eq. 3.15),
and the feed-forward committed in the device file."""

import numpy as np
import pytest

import digital_clay
from digital_clay import Device


def test_displacement_p_reaches_the_target_within_the_dead_band(pin):
    pin.reset(0.010)
    pin.track((0, 0), displacement=0.030, seconds=1.0)
    rec = pin.recording()
    assert np.all(np.abs(rec["row_duty"][:, 0]) <= 0.9 + 1e-12)  # the ±90 % limit
    final = pin.truth().height_m[0, 0]
    # P control stops where the error's duty falls into the dead band (≈0.18/150 m).
    assert abs(final - 0.030) < 1.5e-3
    assert np.all(rec["control_mode"][:, 0] == 1)
    assert np.allclose(rec["target_height_m"][:, 0], 0.030)


def test_velocity_control_follows_a_constant_target():
    dev = Device.simulated(seed=1)
    dev.reset(0.010)
    dev.track((0, 0), velocity=0.03, seconds=0.8, estimator="kalman", kv=5.0)
    rec = dev.recording()
    v = rec["velocity_m_per_s"][400:, 0]
    assert abs(np.mean(v) - 0.03) < 3e-3
    assert dev.estimator == "kalman"
    assert dev.gains((0, 0))["kv"] == 5.0


def test_release_returns_to_open_loop(pin):
    pin.reset(0.02)
    pin.track((0, 0), displacement=0.025, seconds=0.2)
    pin.release((0, 0))
    pin.open_loop([-0.5])
    pin.run(0.2)
    rec = pin.recording()
    assert rec["control_mode"][-1, 0] == 0
    assert pin.truth().height_m[0, 0] < 0.02


@pytest.mark.parametrize("kwargs, error, words", [
    (dict(), TypeError, "exactly one"),
    (dict(displacement=0.01, velocity=0.01, seconds=1), TypeError, "exactly one"),
    (dict(displacement=0.01), TypeError, "seconds"),
    (dict(displacement=0.1, seconds=0.1), ValueError, "[0, 0.048]"),
    (dict(velocity=5.0, seconds=0.1), ValueError, "velocity target (m/s) = 5 is not allowed; it must be finite and in [-1, 1]"),
    (dict(displacement=[0.01, float("nan")]), ValueError, "finite"),
    (dict(displacement=0.01, seconds=0.1, estimator="magic"), ValueError, "known: difference"),
    (dict(displacement=0.01, seconds=0.1, kq=1), TypeError, "unknown gain"),
    (dict(displacement=0.01, seconds=0.1, kp=-1), ValueError, "kp"),
    (dict(displacement=[0.01, 0.02], seconds=1), TypeError, "seconds= is only"),
])
def test_track_rejects_bad_arguments(pin, kwargs, error, words):
    with pytest.raises(error) as err:
        pin.track((0, 0), **kwargs)
    assert words in str(err.value), str(err.value)
    pin.track((0, 0), displacement=0.01, seconds=0.01)  # still works


def test_committed_feedforward_is_what_the_design_command_produces():
    from digital_clay.design import feedforward

    committed = digital_clay.load_device("gt-5x5")["feedforward"]
    fresh = feedforward.identify("gt-5x5", seed=0)
    assert committed["source"] == fresh["source"]
    for key in ("up_slope_s_per_m", "up_offset", "down_slope_s_per_m", "down_offset"):
        # Written with 6 significant digits: the committed values are exactly the rounded fresh ones.
        assert committed[key] == [float(f"{v:.6g}") for v in fresh[key]], key
    # Thesis Fig. 3.10 for pin (0,0): 4.22 duty per m/s, offset 0.1793.
    assert committed["up_slope_s_per_m"][0] == pytest.approx(4.22, rel=0.1)
    assert committed["up_offset"][0] == pytest.approx(0.1793, abs=0.03)
