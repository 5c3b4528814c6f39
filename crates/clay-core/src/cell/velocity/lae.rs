//! Low-acceleration estimator (thesis 3.3).

use super::VelocityEstimator;

/// Low-acceleration estimator (eq. 3.9–3.13): a double integrator made to track the measured
/// height by a PD law. The discrete gains place the closed-loop poles at `exp(s·T)` of the
/// continuous design `s² + 2ζω s + ω²`, which gives `K_D1 = (1 + a1 + a2)/T²`,
/// `K_D2 = (3 + a1 − a2)/(2T)` for the desired `z² + a1 z + a2`; both tend to `ω²` and `2ζω`
/// as `T → 0` (eq. 3.13's `K_D2 = K2/T` does not).
#[derive(Debug, Clone)]
pub struct LowAccelerationEstimator {
    dt: f64,
    kd1: f64,
    kd2: f64,
    x: Vec<f64>,
    v: Vec<f64>,
}

impl LowAccelerationEstimator {
    /// Discrete gains `(K_D1, K_D2)` for damping `zeta`, bandwidth `omega` rad/s, period `dt`.
    pub fn gains(zeta: f64, omega: f64, dt: f64) -> (f64, f64) {
        let sigma = zeta * omega;
        let (a1, a2) = if zeta < 1.0 {
            let wd = omega * (1.0 - zeta * zeta).sqrt();
            (-2.0 * (-sigma * dt).exp() * (wd * dt).cos(), (-2.0 * sigma * dt).exp())
        } else {
            // Real poles s = −ζω ± ω√(ζ² − 1).
            let r = omega * (zeta * zeta - 1.0).sqrt();
            let (z1, z2) = (((-sigma + r) * dt).exp(), ((-sigma - r) * dt).exp());
            (-(z1 + z2), z1 * z2)
        };
        ((1.0 + a1 + a2) / (dt * dt), (3.0 + a1 - a2) / (2.0 * dt))
    }

    /// For `pins` pins at period `dt` s.
    pub fn new(pins: usize, dt: f64, zeta: f64, omega: f64) -> Self {
        let (kd1, kd2) = Self::gains(zeta, omega, dt);
        Self {
            dt,
            kd1,
            kd2,
            x: vec![0.0; pins],
            v: vec![0.0; pins],
        }
    }
}

impl VelocityEstimator for LowAccelerationEstimator {
    fn name(&self) -> &'static str {
        "lae"
    }

    fn reset(&mut self, heights: &[f64]) {
        self.x.copy_from_slice(heights);
        self.v.fill(0.0);
    }

    fn update(&mut self, heights: &[f64], _applied_duty: &[f64]) {
        let t = self.dt;
        for i in 0..heights.len() {
            let a = self.kd1 * (heights[i] - self.x[i]) - self.kd2 * self.v[i];
            self.x[i] += t * self.v[i] + 0.5 * t * t * a;
            self.v[i] += t * a;
        }
    }

    fn velocity(&self) -> &[f64] {
        &self.v
    }
}
