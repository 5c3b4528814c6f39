//! Velocity estimators: from quantised, noisy displacement samples (and, for the model-aided
//! Kalman filter, the duty commands) to a velocity per pin.
//!
//! Every estimator works on all pins at once, keeps its state in arrays sized at construction
//! and never allocates in [`VelocityEstimator::update`].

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

/// Velocity that a duty gives at steady state, from the identified feed-forward line
/// `|u| = slope·|v| + offset` of one pin (per direction), m/s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DutyLine {
    /// Duty per m/s going up.
    pub up_slope: f64,
    /// Duty at which upward motion starts.
    pub up_offset: f64,
    /// Duty per m/s going down (magnitude).
    pub down_slope: f64,
    /// Duty magnitude at which downward motion starts.
    pub down_offset: f64,
}

impl DutyLine {
    /// Steady velocity for signed duty `u`, m/s (0 inside the dead band).
    pub fn velocity(&self, u: f64) -> f64 {
        if u > self.up_offset {
            (u - self.up_offset) / self.up_slope
        } else if u < -self.down_offset {
            (u + self.down_offset) / self.down_slope
        } else {
            0.0
        }
    }

    /// Duty that gives velocity `v` at steady state (signed; 0 for `v = 0`).
    pub fn duty(&self, v: f64) -> f64 {
        if v > 0.0 {
            self.up_slope * v + self.up_offset
        } else if v < 0.0 {
            self.down_slope * v - self.down_offset
        } else {
            0.0
        }
    }
}

/// Noise and model settings of [`ModelKalman`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KalmanSettings {
    /// Time constant of the velocity's response to the duty, s (≈ 1/(2π·8 Hz)).
    pub velocity_lag_s: f64,
    /// Standard deviation of the sensor's analogue noise, m.
    pub sensor_noise_m: f64,
    /// Sensor resolution (quantisation step), m.
    pub resolution_m: f64,
    /// Velocity process noise per step, m/s (unmodelled accelerations).
    pub velocity_noise_m_per_s: f64,
    /// Random walk of the velocity bias per step, m/s (model error, contact, friction).
    pub bias_noise_m_per_s: f64,
    /// Stroke, m: the prediction knows the pin cannot pass its end stops.
    pub stroke_m: f64,
}

/// Model-aided Kalman filter on `[height, velocity, bias]`: the velocity relaxes with the
/// actuator's lag towards the speed the applied duty gives on the identified velocity–duty
/// line plus a slowly varying bias; the height integrates the velocity. The measurement model
/// is the quantised, noisy sensor (variance `σ² + Δ²/12`). Using the command lets it follow
/// accelerations without the lag a position-only filter needs to reject noise.
#[derive(Debug, Clone)]
pub struct ModelKalman {
    dt: f64,
    phi: f64,
    q: [f64; 3],
    r: f64,
    stroke: f64,
    lines: Vec<DutyLine>,
    s: Vec<[f64; 3]>,
    p: Vec<[[f64; 3]; 3]>,
    v: Vec<f64>,
}

impl ModelKalman {
    /// For one duty line per pin, at period `dt` s.
    pub fn new(lines: Vec<DutyLine>, dt: f64, settings: KalmanSettings) -> Self {
        let pins = lines.len();
        let k = settings;
        Self {
            dt,
            phi: (-dt / k.velocity_lag_s).exp(),
            q: [1e-12, k.velocity_noise_m_per_s.powi(2), k.bias_noise_m_per_s.powi(2)],
            r: k.sensor_noise_m.powi(2) + k.resolution_m.powi(2) / 12.0,
            stroke: k.stroke_m,
            lines,
            s: vec![[0.0; 3]; pins],
            p: vec![[[0.0; 3]; 3]; pins],
            v: vec![0.0; pins],
        }
    }

    fn initial_covariance(&self) -> [[f64; 3]; 3] {
        [[self.r, 0.0, 0.0], [0.0, 1e-4, 0.0], [0.0, 0.0, 1e-4]]
    }
}

impl VelocityEstimator for ModelKalman {
    fn name(&self) -> &'static str {
        "kalman"
    }

    fn reset(&mut self, heights: &[f64]) {
        let p0 = self.initial_covariance();
        for (i, &h) in heights.iter().enumerate() {
            self.s[i] = [h, 0.0, 0.0];
            self.p[i] = p0;
        }
        self.v.fill(0.0);
    }

    fn update(&mut self, heights: &[f64], applied_duty: &[f64]) {
        let (t, phi) = (self.dt, self.phi);
        for i in 0..heights.len() {
            let [x, v, d] = self.s[i];
            let u = applied_duty.get(i).copied().unwrap_or(0.0);
            let mut drive = self.lines[i].velocity(u) + d;
            // At an end stop the pin cannot move further into it, whatever the duty says.
            if (x <= 0.0 && drive < 0.0) || (x >= self.stroke && drive > 0.0) {
                drive = 0.0;
            }
            // Prediction: s' = F s + G drive with F = [[1, T, 0], [0, φ, 1−φ], [0, 0, 1]].
            let g = 1.0 - phi;
            let xp = x + t * v;
            let vp = phi * v + g * drive;
            let f = [[1.0, t, 0.0], [0.0, phi, g], [0.0, 0.0, 1.0]];
            let p = &self.p[i];
            let mut fp = [[0.0; 3]; 3];
            for r in 0..3 {
                for c in 0..3 {
                    fp[r][c] = f[r][0] * p[0][c] + f[r][1] * p[1][c] + f[r][2] * p[2][c];
                }
            }
            let mut pp = [[0.0; 3]; 3];
            for r in 0..3 {
                for c in 0..3 {
                    pp[r][c] = fp[r][0] * f[c][0] + fp[r][1] * f[c][1] + fp[r][2] * f[c][2];
                }
                pp[r][r] += self.q[r];
            }
            // Update with y = x + n.
            let innovation = heights[i] - xp;
            let s = pp[0][0] + self.r;
            let k = [pp[0][0] / s, pp[1][0] / s, pp[2][0] / s];
            self.s[i] = [xp + k[0] * innovation, vp + k[1] * innovation, d + k[2] * innovation];
            let mut pn = [[0.0; 3]; 3];
            for r in 0..3 {
                for c in 0..3 {
                    pn[r][c] = pp[r][c] - k[r] * pp[0][c];
                }
            }
            symmetrize(&mut pn);
            self.p[i] = pn;
            self.v[i] = self.s[i][1];
        }
    }

    fn velocity(&self) -> &[f64] {
        &self.v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
