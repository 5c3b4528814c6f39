//! Alpha-beta-gamma filter (thesis 3.3).

use super::VelocityEstimator;

/// Steady-state alpha-beta-gamma filter (eq. 3.5–3.8): constant-acceleration prediction
/// corrected by the measurement residual with gains `[α, β/T, γ/(2T²)]`.
#[derive(Debug, Clone)]
pub struct AlphaBetaGamma {
    dt: f64,
    gains: [f64; 3],
    x: Vec<f64>,
    v: Vec<f64>,
    a: Vec<f64>,
}

impl AlphaBetaGamma {
    /// `β = 2(2 − α) − 4√(1 − α)` (eq. 3.7), `γ = β²/α` (eq. 3.8).
    pub fn gains(alpha: f64) -> (f64, f64, f64) {
        let beta = 2.0 * (2.0 - alpha) - 4.0 * (1.0 - alpha).sqrt();
        (alpha, beta, beta * beta / alpha)
    }

    /// For `pins` pins at period `dt` s with `alpha` in (0, 1).
    pub fn new(pins: usize, dt: f64, alpha: f64) -> Self {
        let (a, b, g) = Self::gains(alpha);
        Self {
            dt,
            gains: [a, b / dt, g / (2.0 * dt * dt)],
            x: vec![0.0; pins],
            v: vec![0.0; pins],
            a: vec![0.0; pins],
        }
    }
}

impl VelocityEstimator for AlphaBetaGamma {
    fn name(&self) -> &'static str {
        "abg"
    }

    fn reset(&mut self, heights: &[f64]) {
        self.x.copy_from_slice(heights);
        self.v.fill(0.0);
        self.a.fill(0.0);
    }

    fn update(&mut self, heights: &[f64], _applied_duty: &[f64]) {
        let t = self.dt;
        let [la, lb, lg] = self.gains;
        for i in 0..heights.len() {
            let xp = self.x[i] + t * self.v[i] + 0.5 * t * t * self.a[i];
            let vp = self.v[i] + t * self.a[i];
            let r = heights[i] - xp;
            self.x[i] = xp + la * r;
            self.v[i] = vp + lb * r;
            self.a[i] += lg * r;
        }
    }

    fn velocity(&self) -> &[f64] {
        &self.v
    }
}
