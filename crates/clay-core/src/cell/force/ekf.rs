//! Extended Kalman filter on the nonlinear pin model.

use super::ForceObserver;
use crate::cell::feedforward::DutyLine;
use crate::cell::velocity::symmetrize;
use crate::params::DeviceFile;
use crate::physics::{orifice, PinModel};

/// The reduced pin model of [`NonlinearKalman`]: the nominal pin's [`PinModel`] (the same
/// parameters the twin integrates), the supply pressure it assumes, and the sensor's variance.
#[derive(Debug, Clone, PartialEq)]
pub struct EkfModel {
    /// The nominal pin.
    pub pin: PinModel,
    /// Supply-line pressure now, Pa gauge (the measured line pressure where known).
    pub supply: f64,
    /// Supply pressure at which the pins' duty lines were identified, Pa gauge: the valve
    /// openings are read from the lines at it.
    pub line_supply: f64,
    /// Measurement variance of the height sensor (noise + quantisation), m².
    pub measurement_variance: f64,
}

impl EkfModel {
    /// The nominal pin of a device file at the file's supply pressure.
    pub fn from_file(file: &DeviceFile) -> Self {
        Self {
            pin: PinModel::nominal(file),
            supply: file.supply.supply_pressure_pa,
            line_supply: file.supply.supply_pressure_pa,
            measurement_variance: file.sensor.noise_std_m.powi(2) + file.sensor.resolution_m.powi(2) / 12.0,
        }
    }

    /// Average valve opening (fraction of the orifice) that gives duty `u` its steady free
    /// speed on the pin's duty line: the valve's PWM, delays and dead band in one number.
    fn opening(&self, u: f64, line: &DutyLine) -> f64 {
        let m = &self.pin;
        let v = line.velocity(u);
        if v == 0.0 {
            return 0.0;
        }
        let q = m.a1 * v.abs();
        let rest = m.ret * m.a2 + m.mass * m.gravity;
        if v > 0.0 {
            let p1 = (rest + m.coulomb + m.viscous * v) / m.a1;
            q / (m.k_supply * orifice(self.line_supply - p1, m.laminar).max(1e-3))
        } else {
            let p1 = (rest - m.coulomb - m.viscous * v.abs()) / m.a1;
            q / (m.k_sink * orifice(p1 - m.sink, m.laminar).max(1e-3))
        }
    }

    /// Derivatives of `[y, v, p1, F]` under valve opening `a` in direction `dir`, with the
    /// chamber's capacitance `c1` (adapter open or sealed). Reduced from the twin's equations:
    /// the top chamber at the return pressure, leakage to it, Coulomb friction smoothed over
    /// 5 mm/s (the filter steps at 0.2 ms, not the twin's 50 µs).
    fn derivatives(&self, s: &[f64; 4], a: f64, dir: f64, c1: f64) -> [f64; 4] {
        let m = &self.pin;
        let [y, v, p1, f] = *s;
        let resting = (y <= 0.0 && v <= 0.0) || (y >= m.stroke && v >= 0.0);
        let v_free = if resting { 0.0 } else { v };
        let q = if dir >= 0.0 {
            m.k_supply * a * orifice(self.supply - p1, m.laminar)
        } else {
            -m.k_sink * a * orifice(p1 - m.sink, m.laminar)
        };
        let dp1 = (q - m.a1 * v_free - m.leakage * (p1 - m.ret)) / c1;
        let force =
            p1 * m.a1 - m.ret * m.a2 - m.viscous * v_free - m.coulomb * (v_free / 5e-3).tanh() - m.mass * m.gravity - f;
        let mut dv = force / m.mass;
        if (y <= 0.0 && v <= 0.0 && dv < 0.0) || (y >= m.stroke && v >= 0.0 && dv > 0.0) {
            dv = 0.0;
        }
        [v_free, dv, dp1, 0.0]
    }
}

/// Beyond the thesis (5.6): an extended Kalman filter on the nonlinear pin model with the
/// environment force as a random-walk state, `[y, v, p1, F]`, measuring the height. Because it
/// carries the bottom-chamber pressure through the orifice law and the membrane compliance, it
/// keeps estimating with the valve closed (the pin sinks into the compliance under a push),
/// with the duty saturated (the orifice law still holds) and at rest (the pressure a push
/// builds is in its state); what it cannot resolve at rest is a force inside the Coulomb
/// friction band.
#[derive(Debug, Clone)]
pub struct NonlinearKalman {
    model: EkfModel,
    lines: Vec<DutyLine>,
    dt: f64,
    substeps: u32,
    q: [f64; 4],
    s: Vec<[f64; 4]>,
    p: Vec<[[f64; 4]; 4]>,
    force: Vec<f64>,
    valid: Vec<bool>,
    /// Whether each pin's adapter was open on the last tick.
    was_connected: Vec<bool>,
    /// The pressure the membrane side trapped when each pin's adapter sealed, Pa.
    trapped: Vec<f64>,
}

/// A pin measured within this of an end stop rests on it, m (two sensor counts).
const END_STOP_BAND_M: f64 = 0.5e-3;

/// Prior variance of the force state at a (re)start, N².
const FORCE_PRIOR_VARIANCE: f64 = 1.0;

/// Standard deviation of the force prior when a settled pin is sealed, N (its friction band).
const SEALED_FORCE_PRIOR_N: f64 = 0.05;

/// Process noise per step of the force on a sealed pin, N.
const SEALED_FORCE_NOISE_N: f64 = 0.002;

/// Process noise per step of the chamber pressure while no oil flows in, Pa: what the leak's
/// uncertainty (±30 % of ≈2e-11 m³/s into the sealed compliance) adds in a tick.
const CLOSED_PRESSURE_NOISE_PA: f64 = 50.0;

/// Process noise per step of [`NonlinearKalman`]: height (m), velocity (m/s), pressure (Pa),
/// force (N).
pub const EKF_PROCESS_NOISE: [f64; 4] = [1e-6, 2e-3, 300.0, 0.02];

impl NonlinearKalman {
    /// For pins with the given duty lines, stepping every `dt` s.
    pub fn new(model: EkfModel, lines: Vec<DutyLine>, dt: f64) -> Self {
        let pins = lines.len();
        let q = EKF_PROCESS_NOISE.map(|x| x * x);
        Self {
            model,
            lines,
            dt,
            substeps: 5,
            q,
            s: vec![[0.0; 4]; pins],
            p: vec![[[0.0; 4]; 4]; pins],
            force: vec![0.0; pins],
            valid: vec![true; pins],
            was_connected: vec![true; pins],
            trapped: vec![0.0; pins],
        }
    }

    /// Restart pin `i`'s filter at rest at height `h` with chamber pressure `p1`, force 0.
    fn restart(&mut self, i: usize, h: f64, p1: f64) {
        let variances = [self.model.measurement_variance, 1e-4, 1e8, FORCE_PRIOR_VARIANCE];
        self.restart_with(i, [h, 0.0, p1, 0.0], variances);
    }

    /// Restart pin `i`'s filter at `state` with independent errors of `variances`.
    fn restart_with(&mut self, i: usize, state: [f64; 4], variances: [f64; 4]) {
        self.s[i] = state;
        let mut p0 = [[0.0; 4]; 4];
        for (j, var) in variances.into_iter().enumerate() {
            p0[j][j] = var;
        }
        self.p[i] = p0;
    }

    /// One tick of the model from state `s` (RK2 sub-steps).
    fn propagate(&self, s: &[f64; 4], a: f64, dir: f64, c1: f64) -> [f64; 4] {
        let h = self.dt / self.substeps as f64;
        let mut x = *s;
        for _ in 0..self.substeps {
            let k1 = self.model.derivatives(&x, a, dir, c1);
            let mid = [0, 1, 2, 3].map(|j| x[j] + 0.5 * h * k1[j]);
            let k2 = self.model.derivatives(&mid, a, dir, c1);
            x = [0, 1, 2, 3].map(|j| x[j] + h * k2[j]);
            x[0] = x[0].clamp(0.0, self.model.pin.stroke);
        }
        x
    }
}

impl ForceObserver for NonlinearKalman {
    fn name(&self) -> &'static str {
        "ekf"
    }

    fn reset(&mut self, heights: &[f64]) {
        let rest = self.model.pin.rest_pressure();
        for (i, &h) in heights.iter().enumerate() {
            self.restart(i, h, rest);
            self.trapped[i] = rest;
        }
        self.was_connected.fill(true);
        self.force.fill(0.0);
        self.valid.fill(true);
    }

    fn update(&mut self, heights: &[f64], _velocity: &[f64], applied_duty: &[f64], connected: &[bool]) {
        // Finite-difference steps for the Jacobian, per state.
        const STEP: [f64; 4] = [1e-6, 1e-4, 10.0, 1e-3];
        let m = &self.model.pin;
        let (c_open, c_sealed) = (m.c1_open, m.c1_sealed);
        let (rest, friction_band) = (m.rest_pressure(), m.coulomb / m.a1);
        let at_rest_variances = [
            self.model.measurement_variance,
            1e-8,
            friction_band * friction_band,
            SEALED_FORCE_PRIOR_N * SEALED_FORCE_PRIOR_N,
        ];
        for i in 0..self.force.len() {
            let sealed = !connected.get(i).copied().unwrap_or(true);
            if sealed == self.was_connected[i] {
                if sealed {
                    // The surface level seals a pin once it settled untouched; whatever the
                    // flow model's error while the pin was driven left in the state is dropped:
                    // restart at rest, the chamber at the pressure that holds the pin (within
                    // its friction band), no force. From here a push shows as a sink into the
                    // sealed compliance (A1²/C1 ≈ 480 N/m: 2 mm, 8 sensor counts per newton).
                    self.restart_with(i, [heights[i], 0.0, rest, 0.0], at_rest_variances);
                    // The membrane side traps the chamber's pressure as the adapter seals.
                    self.trapped[i] = self.s[i][2];
                } else {
                    // Opening mixes the two volumes again, conserving oil (as the twin does).
                    self.s[i][2] = (c_sealed * self.s[i][2] + (c_open - c_sealed) * self.trapped[i]) / c_open;
                }
                self.was_connected[i] = !sealed;
            }
            let u = applied_duty.get(i).copied().unwrap_or(0.0);
            let a = self.model.opening(u, &self.lines[i]);
            let dir = if u < 0.0 { -1.0 } else { 1.0 };
            let c1 = if sealed { c_sealed } else { c_open };
            let s = self.s[i];
            let pred = self.propagate(&s, a, dir, c1);
            let mut f = [[0.0; 4]; 4];
            for c in 0..4 {
                let mut sp = s;
                sp[c] += STEP[c];
                let moved = self.propagate(&sp, a, dir, c1);
                for r in 0..4 {
                    f[r][c] = (moved[r] - pred[r]) / STEP[c];
                }
            }
            let p = &self.p[i];
            let mut pp = [[0.0; 4]; 4];
            for r in 0..4 {
                for c in 0..4 {
                    let mut acc = 0.0;
                    for k in 0..4 {
                        for l in 0..4 {
                            acc += f[r][k] * p[k][l] * f[c][l];
                        }
                    }
                    pp[r][c] = acc;
                }
                pp[r][r] += self.q[r];
            }
            // With no flow in (valve closed or adapter sealed) the chamber's oil is known but
            // for the leak: the pressure follows the height through the compliance, and a
            // static push shows as a sink into it. Its process noise is the flow's; without
            // flow a random walk would let the pressure and the force drift together.
            if a == 0.0 || sealed {
                pp[2][2] += CLOSED_PRESSURE_NOISE_PA * CLOSED_PRESSURE_NOISE_PA - self.q[2];
            }
            // A sealed pin sees a push only through its sink, a count (0.25 mm) per ≈0.12 N:
            // the force walks slower there, or the sensor's dither would walk it too.
            if sealed {
                pp[3][3] += SEALED_FORCE_NOISE_N * SEALED_FORCE_NOISE_N - self.q[3];
            }
            let innovation = heights[i] - pred[0];
            let sv = pp[0][0] + self.model.measurement_variance;
            let k = [pp[0][0] / sv, pp[1][0] / sv, pp[2][0] / sv, pp[3][0] / sv];
            let mut post = [0.0; 4];
            for r in 0..4 {
                post[r] = pred[r] + k[r] * innovation;
            }
            post[0] = post[0].clamp(0.0, self.model.pin.stroke);
            let mut pn = [[0.0; 4]; 4];
            for r in 0..4 {
                for c in 0..4 {
                    pn[r][c] = pp[r][c] - k[r] * pp[0][c];
                }
            }
            symmetrize(&mut pn);
            let finite = post.iter().all(|x| x.is_finite()) && pn.iter().flatten().all(|x| x.is_finite());
            if finite {
                self.s[i] = post;
                self.p[i] = pn;
            }
            self.force[i] = self.s[i][3];
            // On an end stop the stop carries whatever pushes the pin into it: no force is seen
            // there (and a reading a count past the stop cannot be explained by any force).
            let y = heights[i];
            let on_stop = y <= END_STOP_BAND_M || y >= self.model.pin.stroke - END_STOP_BAND_M;
            self.valid[i] = finite && !on_stop;
        }
    }

    fn force(&self) -> &[f64] {
        &self.force
    }

    fn valid(&self) -> &[bool] {
        &self.valid
    }

    fn sees_sealed_pins(&self) -> bool {
        true
    }

    fn set_supply_pressure(&mut self, pa: f64) {
        self.model.supply = pa;
    }
}
