"""Velocity estimators: the loop's Rust implementations against scipy.signal, plus invariants.

The estimators are run offline (``digital_clay.estimation``, the same code as in the loop) on
the same input as the scipy reference; linear filters must agree to 1e-9 m/s.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from digital_clay import Device
from digital_clay.estimation import estimate_velocity

DT = 1e-3


def noisy_sine(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    x = 0.024 + 0.01 * np.sin(2 * np.pi * 0.7 * t) + 1e-4 * rng.standard_normal(n)
    return np.round(x / 2.5e-4) * 2.5e-4  # the sensor's quantisation


def test_filtered_difference_matches_scipy_butterworth():
    x = noisy_sine()
    ours = estimate_velocity("difference", x, DT, cutoff_hz=30.0)
    b, a = signal.butter(2, 30.0, fs=1 / DT)
    raw = np.r_[0.0, np.diff(x) / DT]
    ref = signal.lfilter(b, a, raw)
    assert np.max(np.abs(ours - ref)) < 1e-9


def _steady_state_filter(A, B, C, x, x0):
    """Output of x̂(k) = A x̂(k−1) + B y(k), v(k) = C x̂(k) via scipy.signal.dlsim."""
    system = (A, B.reshape(-1, 1), (C @ A).reshape(1, -1), (C @ B).reshape(1, 1), DT)
    _, out, _ = signal.dlsim(system, x[1:], x0=x0)
    return out[:, 0]


def test_alpha_beta_gamma_matches_its_state_space_form():
    x = noisy_sine()
    alpha = 0.1
    beta = 2 * (2 - alpha) - 4 * np.sqrt(1 - alpha)  # eq. 3.7
    gamma = beta**2 / alpha  # eq. 3.8
    F = np.array([[1, DT, DT**2 / 2], [0, 1, DT], [0, 0, 1]])
    L = np.array([alpha, beta / DT, gamma / (2 * DT**2)])  # eq. 3.6
    H = np.array([[1.0, 0, 0]])
    A = (np.eye(3) - np.outer(L, H)) @ F
    ref = _steady_state_filter(A, L, np.array([0, 1.0, 0]), x, np.array([x[0], 0, 0]))
    ours = estimate_velocity("abg", x, DT, alpha=alpha)
    assert np.max(np.abs(ours[1:] - ref)) < 1e-9


def lae_matrices(kd1, kd2):
    M = np.array([[1 - kd1 * DT**2 / 2, DT - kd2 * DT**2 / 2], [-kd1 * DT, 1 - kd2 * DT]])
    N = np.array([kd1 * DT**2 / 2, kd1 * DT])
    return M, N


@pytest.mark.parametrize("zeta, hz", [(0.707, 50.0), (0.707, 20.0), (1.2, 30.0)])
def test_lae_places_the_continuous_poles_and_matches_scipy(zeta, hz):
    w = 2 * np.pi * hz
    s = np.roots([1, 2 * zeta * w, w * w])
    z = np.exp(s * DT)
    # Gains from z² + a1 z + a2 = (z − z1)(z − z2), as derived in the estimator's docs.
    a1, a2 = -np.real(z.sum()), np.real(z.prod())
    kd1, kd2 = (1 + a1 + a2) / DT**2, (3 + a1 - a2) / (2 * DT)
    M, N = lae_matrices(kd1, kd2)
    assert np.allclose(np.sort_complex(np.linalg.eigvals(M)), np.sort_complex(z), atol=1e-12)
    x = noisy_sine()
    ref = _steady_state_filter(M, N, np.array([0, 1.0]), x, np.array([x[0], 0]))
    ours = estimate_velocity("lae", x, DT, zeta=zeta, omega_rad_s=w)
    assert np.max(np.abs(ours[1:] - ref)) < 1e-9


def test_thesis_eq_3_13_gains_would_be_unstable():
    """Eq. 3.13's K_D2 = K2/T does not discretise eq. 3.11: at T = 1 ms its loop is unstable."""
    w = 2 * np.pi * 50
    M, _ = lae_matrices(w * w, 2 * 0.707 * w / DT)
    assert np.max(np.abs(np.linalg.eigvals(M))) > 1


@pytest.mark.parametrize("kind", ["difference", "abg", "lae", "kalman"])
def test_a_constant_velocity_ramp_is_recovered_exactly(kind):
    n = 20000 if kind == "kalman" else 3000
    x = 0.005 + 0.021 * np.arange(n) * DT
    v = estimate_velocity(kind, x, DT, duty=np.full(n, 0.4), stroke_m=1.0) if kind == "kalman" else \
        estimate_velocity(kind, x, DT)
    assert abs(v[-1] - 0.021) < 1e-9


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["difference", "abg", "lae", "kalman"]), st.integers(0, 2**31 - 1),
       st.floats(1e-4, 0.048))
def test_bounded_input_gives_bounded_finite_output(kind, seed, amplitude):
    rng = np.random.default_rng(seed)
    n = 800
    x = np.clip(rng.uniform(0, amplitude, n), 0, 0.048)  # the worst kind of input: white jumps
    duty = rng.uniform(-1, 1, n)
    v = estimate_velocity(kind, x, DT, duty=duty)
    assert np.all(np.isfinite(v))
    # A stable filter of differences of samples in [0, A] stays within a few A/T.
    assert np.max(np.abs(v)) < 20 * amplitude / DT + 10.0


def test_the_recording_holds_every_estimate(pin):
    pin.reset(0.02)
    pin.track((0, 0), displacement=0.03, seconds=0.3)
    rec = pin.recording()
    for name in pin.estimators:
        column = rec[f"velocity_estimate_{name}_m_per_s"]
        assert column.shape == (300, 1) and np.all(np.isfinite(column))
    assert set(pin.estimators) == {"difference", "abg", "lae", "kalman"}
    # The loop's estimates are those of the offline function on the recorded samples.
    offline = estimate_velocity("lae", rec["sensor_height_m"][:, 0], DT)
    assert np.allclose(offline, rec["velocity_estimate_lae_m_per_s"][:, 0], atol=1e-12)


def test_estimation_errors():
    with pytest.raises(ValueError, match="unknown estimator"):
        estimate_velocity("magic", np.zeros(10), DT)
    with pytest.raises(TypeError, match="takes options"):
        estimate_velocity("abg", np.zeros(10), DT, zeta=1.0)
    with pytest.raises(ValueError, match="alpha"):
        estimate_velocity("abg", np.zeros(10), DT, alpha=1.5)
    with pytest.raises(ValueError, match="cutoff_hz"):
        estimate_velocity("difference", np.zeros(10), DT, cutoff_hz=900.0)
