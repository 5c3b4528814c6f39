//! Velocity estimators: from quantised, noisy displacement samples (and, for the model-aided
//! Kalman filter, the duty commands) to a velocity per pin.
//!
//! Every estimator works on all pins at once, keeps its state in arrays sized at construction
//! and never allocates in [`VelocityEstimator::update`].

mod abg;
mod difference;
mod kalman;
mod lae;

pub use abg::AlphaBetaGamma;
pub use difference::FilteredDifference;
pub use kalman::{KalmanSettings, ModelKalman};
pub use lae::LowAccelerationEstimator;

/// A velocity estimator over `pins` pins, sampled every `dt` seconds.
pub trait VelocityEstimator: Send {
    /// Short name, used in recordings (`velocity_estimate_<name>_m_per_s`).
    fn name(&self) -> &'static str;
    /// Start over from rest at the given heights, m.
    fn reset(&mut self, heights: &[f64]);
    /// Take this tick's measured heights (m) and the duties applied over the last period.
    fn update(&mut self, heights: &[f64], applied_duty: &[f64]);
    /// The current velocity estimate of every pin, m/s.
    fn velocity(&self) -> &[f64];
}

/// Coefficients `(b0, b1, b2, a1, a2)` of a 2nd-order Butterworth low-pass at `cutoff_hz` for a
/// sample rate `rate_hz` (bilinear transform with pre-warping, as `scipy.signal.butter`).
pub fn butterworth2(cutoff_hz: f64, rate_hz: f64) -> [f64; 5] {
    let k = (std::f64::consts::PI * cutoff_hz / rate_hz).tan();
    let norm = 1.0 / (1.0 + std::f64::consts::SQRT_2 * k + k * k);
    let b0 = k * k * norm;
    [
        b0,
        2.0 * b0,
        b0,
        2.0 * (k * k - 1.0) * norm,
        (1.0 - std::f64::consts::SQRT_2 * k + k * k) * norm,
    ]
}

/// Make a covariance matrix exactly symmetric again after an update's rounding.
pub(crate) fn symmetrize<const N: usize>(p: &mut [[f64; N]; N]) {
    for r in 0..N {
        for c in (r + 1)..N {
            let m = 0.5 * (p[r][c] + p[c][r]);
            p[r][c] = m;
            p[c][r] = m;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cell::feedforward::DutyLine;

    fn ramp_is_recovered(est: &mut dyn VelocityEstimator, duty: f64) {
        let (dt, speed) = (1e-3, 0.037);
        est.reset(&[0.01]);
        // The Kalman filter's bias state has the slowest transient.
        let ticks = if est.name() == "kalman" { 20_000 } else { 3000 };
        for k in 1..=ticks {
            let h = 0.01 + speed * k as f64 * dt;
            est.update(&[h], &[duty]);
        }
        let v = est.velocity()[0];
        assert!(
            (v - speed).abs() < 1e-9 * speed.max(1.0),
            "{}: {v} instead of {speed}",
            est.name()
        );
    }

    #[test]
    fn constant_velocity_ramps_are_recovered_exactly() {
        ramp_is_recovered(&mut FilteredDifference::new(1, 1e-3, 30.0), 0.0);
        ramp_is_recovered(&mut AlphaBetaGamma::new(1, 1e-3, 0.1), 0.0);
        ramp_is_recovered(
            &mut LowAccelerationEstimator::new(1, 1e-3, 0.707, 2.0 * std::f64::consts::PI * 50.0),
            0.0,
        );
        let line = DutyLine {
            up_slope: 4.22,
            up_offset: 0.18,
            down_slope: 4.22,
            down_offset: 0.18,
        };
        let settings = KalmanSettings {
            velocity_lag_s: 0.02,
            sensor_noise_m: 1e-4,
            resolution_m: 2.5e-4,
            velocity_noise_m_per_s: 2e-3,
            bias_noise_m_per_s: 1e-4,
            stroke_m: 1.0,
        };
        // With the matching duty, and with a wrong one (the bias absorbs the model error).
        ramp_is_recovered(&mut ModelKalman::new(vec![line], 1e-3, settings), line.duty(0.037));
        ramp_is_recovered(&mut ModelKalman::new(vec![line], 1e-3, settings), 0.5);
    }

    #[test]
    fn lae_gains_tend_to_the_continuous_ones() {
        let w = 2.0 * std::f64::consts::PI * 50.0;
        let (kd1, kd2) = LowAccelerationEstimator::gains(0.707, w, 1e-6);
        assert!((kd1 / (w * w) - 1.0).abs() < 1e-3 && (kd2 / (2.0 * 0.707 * w) - 1.0).abs() < 1e-3);
        // Overdamped designs are allowed too.
        let (kd1, kd2) = LowAccelerationEstimator::gains(1.5, w, 1e-3);
        assert!(kd1 > 0.0 && kd2 > 0.0);
    }

    #[test]
    fn duty_line_inverts() {
        let line = DutyLine {
            up_slope: 4.0,
            up_offset: 0.2,
            down_slope: 5.0,
            down_offset: 0.1,
        };
        for v in [-0.1, -0.01, 0.02, 0.15] {
            assert!((line.velocity(line.duty(v)) - v).abs() < 1e-12);
        }
        assert_eq!(line.velocity(0.15), 0.0);
    }
}
