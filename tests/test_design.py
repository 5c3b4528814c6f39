"""Design toolkit (thesis ch. 4–5) against the thesis' numbers and independent references."""

import control
import numpy as np
import pytest
import scipy.signal as sig

from digital_clay.design.identify import identify, simulate_velocity
from digital_clay.design.models import device_parameters, linearize, thesis_table_4_2
from digital_clay.design.observers import ObserverDesignError, dob, pio
from digital_clay.recording import Recording

THESIS_POLES = np.array([-1.087e6, -2.372e4, -1.912e3, -200.0])
THESIS_PIO_POLES = [-2e6, -3e5, -3e3, -700]


def test_table_4_2_poles_with_the_valve_are_the_thesis_poles():
    poles = np.sort(linearize(thesis_table_4_2(fitted=True), valve=True).poles().real)
    assert np.allclose(poles, np.sort(THESIS_POLES), rtol=0.02), poles
    reduced = np.sort(linearize(thesis_table_4_2(fitted=True), order=2, valve=True).poles().real)
    # The reduced model (eq. 4.35) keeps the slow poles and drops the top chamber's −1e6 one.
    assert np.allclose(reduced, np.sort(THESIS_POLES)[1:], rtol=0.02), reduced


def test_linear_model_matches_python_control_and_is_consistent():
    sys = linearize(thesis_table_4_2(), valve=True)
    assert sys.ninputs == 2 and sys.noutputs == 1 and sys.nstates == 4
    # DC gain of the velocity channel from the state matrices = python-control's.
    A, B, C = (np.asarray(m) for m in (sys.A, sys.B, sys.C))
    assert np.isclose(control.dcgain(sys[0, 0]), (-C @ np.linalg.solve(A, B[:, :1])).item(), rtol=1e-9)
    retract = linearize(thesis_table_4_2(), direction="retract")
    assert np.isclose(control.dcgain(retract[0, 0]), -control.dcgain(linearize(thesis_table_4_2())[0, 0]))
    with pytest.raises(ValueError, match="direction"):
        linearize(thesis_table_4_2(), direction="up")
    with pytest.raises(ValueError, match="operating_point"):
        linearize(thesis_table_4_2(), operating_point={"x": 1})


def test_pio_gains_are_the_thesis_gains():
    design = pio(linearize(thesis_table_4_2()), THESIS_PIO_POLES, dt=1e-3)
    thesis_l1 = np.array([1.193e6, -1.844e13, 1.543e15])
    assert np.allclose(design.L1.ravel(), thesis_l1, rtol=0.03), design.L1.ravel()
    assert np.isclose(design.L2.item(), -7.071e5, rtol=0.03)
    assert np.allclose(design.L3.ravel(), [-1 / 0.01445, 0, 0])  # L3 = N (thesis: −68.97)
    # Raw SI states are hopeless for Ackermann; the scaled problem is well posed.
    assert design.conditioning["observability_condition_raw"] > 1e15
    assert design.conditioning["observability_condition_scaled"] < 1e6


def test_pio_discretisation_is_the_zero_order_hold():
    sys = linearize(thesis_table_4_2())
    design = pio(sys, THESIS_PIO_POLES, dt=1e-3)
    disc = control.sample_system(sys, 1e-3, method="zoh")
    assert np.allclose(design.Phi, disc.A, rtol=1e-6, atol=1e-12)
    assert np.allclose(design.Gamma.ravel(), np.asarray(disc.B)[:, 0], rtol=1e-6)
    assert np.allclose(design.F.ravel(), np.asarray(disc.B)[:, 1], rtol=1e-6, atol=1e-12)
    # The thesis' scaled discrete gains (L1·T²/2, L2·T) make the exact ZOH observer unstable;
    # the gains placed on the discrete model are stable with the slowest pole e^{−700 T}.
    assert design.discrete_spectral_radius > 1
    assert design.discrete_spectral_radius_placed == pytest.approx(np.exp(-0.7), rel=1e-6)


def test_pio_conditions_raise_named_errors():
    sys = linearize(thesis_table_4_2())
    with pytest.raises(ObserverDesignError, match="needs 4 poles"):
        pio(sys, [-1, -2, -3])
    with pytest.raises(ObserverDesignError, match="left half-plane"):
        pio(sys, [-1, -2, -3, 4])
    # Measuring p2 instead of the velocity, nothing about the pin's motion is seen: unobservable.
    A, B = np.asarray(sys.A), np.asarray(sys.B)
    blind = control.ss(np.diag([-1.0, -2.0, -3.0]), B, [[0, 0, 1.0]], [[0, 0]])
    with pytest.raises(ObserverDesignError, match="not observable"):
        pio(blind, THESIS_PIO_POLES)
    # A disturbance that enters a state the output cannot tell from the input: rank condition.
    hidden = control.ss(A, np.hstack([B[:, :1], np.zeros((3, 1))]), [[1.0, 0, 0]], [[0, 0]])
    with pytest.raises(ObserverDesignError, match="eq. 5.9"):
        pio(hidden, THESIS_PIO_POLES)


def test_dob_reproduces_eq_5_30_and_eq_5_36():
    design = dob(thesis_table_4_2(), cutoff_hz=30.0, dt=1e-3)
    b, a = design.q_discrete
    assert np.allclose(b, 1e-3 * np.array([0.0624, 0.2495, 0.3743, 0.2495, 0.0624]), rtol=3e-3)
    assert np.allclose(a, [1, -3.5078, 4.6409, -2.7427, 0.6105], atol=1e-4)
    # Eq. 5.29: the continuous Butterworth at 2π·30 rad/s.
    den = np.asarray(design.q_continuous.den[0][0])
    assert np.allclose(den / den[0], [1, 492.6, 1.2e5, 1.75e7, 1.26e9], rtol=0.02)
    num, den = design.valve
    assert np.allclose(num, [0, 0.002175], rtol=1e-3) and np.allclose(den, [1, -0.8187], rtol=1e-4)
    # Q has unit DC gain; (z^{-d} Q P⁻¹)·P = z^{-d} Q at any frequency (on the unit circle).
    assert np.isclose(np.sum(b) / np.sum(a), 1.0)
    w = np.array([0.01, 0.1, 0.5])
    qpi = sig.freqz(*design.q_inverse_plant, worN=w)[1]
    pd = control.sample_system(design.plant, 1e-3, method="zoh")
    p = np.array([complex(pd(np.exp(1j * wi))) for wi in w])
    q = sig.freqz(b, a, worN=w)[1]
    assert design.reflected_zeros.size == 0
    assert np.allclose(qpi * p, q * np.exp(-1j * w * design.delay), rtol=1e-6)


def test_dob_of_the_calibrated_pin_has_a_stable_inverse():
    """The calibrated pin's sampled plant has a zero beyond −1: it is reflected, and the
    inverse keeps the plant's DC behaviour."""
    design = dob(device_parameters(), cutoff_hz=30.0, dt=1e-3, valve_input_scale=1.0)
    assert design.reflected_zeros.size == 1 and abs(design.reflected_zeros[0]) > 1
    num, den = design.q_inverse_plant
    assert np.all(np.abs(np.roots(den)) < 1)
    # At low frequency the stable inverse still undoes the plant: |z^{-d}QP⁻¹·P| → 1.
    pd = control.sample_system(design.plant, 1e-3, method="zoh")
    w = np.array([1e-3, 5e-3])
    qpi = sig.freqz(num, den, worN=w)[1]
    p = np.array([complex(pd(np.exp(1j * wi))) for wi in w])
    assert np.allclose(np.abs(qpi * p), 1.0, rtol=2e-2)


def test_identify_recovers_known_parameters_from_a_noisy_synthetic_recording():
    """Tolerance: 2 % on each parameter with 1 mm/s white noise on the velocity."""
    truth = device_parameters()
    t = np.arange(3000) * 1e-3
    duty = 0.4 * np.sin(2 * np.pi * 2 * t) + 0.2 * np.sign(np.sin(2 * np.pi * 0.7 * t))
    v = simulate_velocity(truth, duty, 1e-3) + 1e-3 * np.random.default_rng(0).standard_normal(len(t))
    rec = Recording({"row_duty": duty[:, None], "velocity_m_per_s": v[:, None], "time_s": t},
                    {"period_s": 1e-3, "cols": 1})
    fit = ("kf1", "kp1", "damping_n_s_per_m")
    start = truth.with_values(kf1=truth.kf1 * 1.8, kp1=truth.kp1 * 0.5, damping_n_s_per_m=2.5)
    result = identify(rec, params=fit, start=start, dead_band=0.0)
    for name in fit:
        assert result.fitted[name] == pytest.approx(getattr(truth, name), rel=0.02), name
    assert result.cost_after < 0.01 * result.cost_before
    with pytest.raises(ValueError, match="params must name"):
        identify(rec, params=("mass",), start=start)


def test_the_larger_devices_are_what_design_grid_makes_of_the_5x5(tmp_path):
    """`devices/gt-30x30.toml` and `gt-100x100.toml` are the 5×5's file regenerated by
    `dclay design grid`, and they load: same pins, their own size, no per-pin feed-forward."""
    from digital_clay._devices import device_path, load_device
    from digital_clay.design.device_file import write_scaled_device

    for n in (30, 100):
        committed = device_path(f"gt-{n}x{n}").read_text()
        source = tmp_path / "gt-5x5.toml"
        source.write_text(device_path("gt-5x5").read_text())
        written = write_scaled_device(str(source), f"gt-{n}x{n}", n, n).read_text()
        assert written == committed, f"devices/gt-{n}x{n}.toml is not what `dclay design grid` writes"
        params = load_device(f"gt-{n}x{n}")
        five = load_device("gt-5x5")
        assert (params["device"]["rows"], params["device"]["cols"]) == (n, n)
        assert params["pin"] == five["pin"] and params["valve"] == five["valve"]
        assert params.get("feedforward") is None


def test_design_grid_rejects_a_bad_size_or_name():
    from digital_clay._devices import device_path
    from digital_clay.design.device_file import scaled_device_text

    text = device_path("gt-5x5").read_text()
    with pytest.raises(ValueError, match="rows and cols must be at least 1"):
        scaled_device_text(text, "x", 0, 5)
    with pytest.raises(ValueError, match="may use letters"):
        scaled_device_text(text, "bad name!", 5, 5)
