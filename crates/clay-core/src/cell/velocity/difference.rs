//! Filtered backward difference.

use super::{butterworth2, VelocityEstimator};

/// Backward difference `(x[k] − x[k−1]) / dt` through a 2nd-order Butterworth low-pass (direct
/// form II transposed).
#[derive(Debug, Clone)]
pub struct FilteredDifference {
    dt: f64,
    coeffs: [f64; 5],
    last: Vec<f64>,
    z1: Vec<f64>,
    z2: Vec<f64>,
    out: Vec<f64>,
}

impl FilteredDifference {
    /// For `pins` pins at period `dt` s with the low-pass at `cutoff_hz` (below Nyquist).
    pub fn new(pins: usize, dt: f64, cutoff_hz: f64) -> Self {
        Self {
            dt,
            coeffs: butterworth2(cutoff_hz, 1.0 / dt),
            last: vec![0.0; pins],
            z1: vec![0.0; pins],
            z2: vec![0.0; pins],
            out: vec![0.0; pins],
        }
    }
}

impl VelocityEstimator for FilteredDifference {
    fn name(&self) -> &'static str {
        "difference"
    }

    fn reset(&mut self, heights: &[f64]) {
        self.last.copy_from_slice(heights);
        self.z1.fill(0.0);
        self.z2.fill(0.0);
        self.out.fill(0.0);
    }

    fn update(&mut self, heights: &[f64], _applied_duty: &[f64]) {
        let [b0, b1, b2, a1, a2] = self.coeffs;
        for i in 0..heights.len() {
            let raw = (heights[i] - self.last[i]) / self.dt;
            self.last[i] = heights[i];
            let y = b0 * raw + self.z1[i];
            self.z1[i] = b1 * raw - a1 * y + self.z2[i];
            self.z2[i] = b2 * raw - a2 * y;
            self.out[i] = y;
        }
    }

    fn velocity(&self) -> &[f64] {
        &self.out
    }
}
