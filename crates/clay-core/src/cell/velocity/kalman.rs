//! Model-aided Kalman velocity filter.

use super::{symmetrize, VelocityEstimator};
use crate::cell::feedforward::DutyLine;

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
    /// Whether every pin's line gives no speed at zero duty: a pin given none (a sealed one)
    /// then needs no read of its line.
    still_at_zero_duty: bool,
    s: Vec<[f64; 3]>,
    /// The covariance, one for every pin: the filter is linear and time-invariant (the duty
    /// enters the state, not the covariance) and every pin starts from the same one, so the
    /// Riccati recursion is the same for all of them and runs once a tick.
    p: [[f64; 3]; 3],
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
            still_at_zero_duty: lines.iter().all(|l| l.velocity(0.0) == 0.0),
            lines,
            s: vec![[0.0; 3]; pins],
            p: [[0.0; 3]; 3],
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
        for (i, &h) in heights.iter().enumerate() {
            self.s[i] = [h, 0.0, 0.0];
        }
        self.p = self.initial_covariance();
        self.v.fill(0.0);
    }

    fn update(&mut self, heights: &[f64], applied_duty: &[f64]) {
        let (t, phi) = (self.dt, self.phi);
        let g = 1.0 - phi;
        // The covariance and gain of this tick, shared by every pin: P⁻ = F·P·Fᵀ + Q with
        // F = [[1, T, 0], [0, φ, 1−φ], [0, 0, 1]], then the update with y = x + n.
        let f = [[1.0, t, 0.0], [0.0, phi, g], [0.0, 0.0, 1.0]];
        let p = &self.p;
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
        let s = pp[0][0] + self.r;
        let k = [pp[0][0] / s, pp[1][0] / s, pp[2][0] / s];
        let mut pn = [[0.0; 3]; 3];
        for r in 0..3 {
            for c in 0..3 {
                pn[r][c] = pp[r][c] - k[r] * pp[0][c];
            }
        }
        symmetrize(&mut pn);
        self.p = pn;
        for i in 0..heights.len() {
            let [x, v, d] = self.s[i];
            let u = applied_duty.get(i).copied().unwrap_or(0.0);
            let speed = if u == 0.0 && self.still_at_zero_duty {
                0.0
            } else {
                self.lines[i].velocity(u)
            };
            let mut drive = speed + d;
            // At an end stop the pin cannot move further into it, whatever the duty says.
            if (x <= 0.0 && drive < 0.0) || (x >= self.stroke && drive > 0.0) {
                drive = 0.0;
            }
            let xp = x + t * v;
            let vp = phi * v + g * drive;
            let innovation = heights[i] - xp;
            self.s[i] = [xp + k[0] * innovation, vp + k[1] * innovation, d + k[2] * innovation];
            self.v[i] = self.s[i][1];
        }
    }

    fn velocity(&self) -> &[f64] {
        &self.v
    }
}
